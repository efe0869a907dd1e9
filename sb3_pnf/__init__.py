"""sb3_pnf: model-based offline RL (COMBO) and Perturb-and-Filter unseen state augmentation for Stable-Baselines3."""

from sb3_pnf.combo import COMBO, COMBOPolicy
from sb3_pnf.data import OfflineDataset
from sb3_pnf.dynamics import EnsembleDynamics
from sb3_pnf.envs.factory import register_task_envs
from sb3_pnf.pnf import COMBOPnF, perturb_and_filter
from sb3_pnf.version import __version__

# Task names ("pointmaze-umaze-v0", "hopper-medium-v0", ...) become gymnasium ids on import: gym.make(task) and
# the zoo's --env build sb3_pnf.envs.make_env(task) (flat observations, is_success, normalised score).
register_task_envs()

__all__ = ["COMBO", "COMBOPnF", "COMBOPolicy", "EnsembleDynamics", "OfflineDataset", "__version__", "perturb_and_filter"]
