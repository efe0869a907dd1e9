"""COMBO: SAC + CQL on a mix of dataset and model-rollout transitions."""

from sb3_pnf.combo.buffers import ModelRolloutBuffer
from sb3_pnf.combo.combo import COMBO
from sb3_pnf.combo.policies import COMBOPolicy, EnsembleCritic, MlpPolicy
from sb3_pnf.combo.rollouts import ModelRollouts

__all__ = ["COMBO", "COMBOPolicy", "EnsembleCritic", "MlpPolicy", "ModelRolloutBuffer", "ModelRollouts"]
