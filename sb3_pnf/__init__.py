"""sb3_pnf: model-based offline RL (COMBO) and Perturb-and-Filter unseen state augmentation for Stable-Baselines3."""

from sb3_pnf.combo import COMBO, COMBOPolicy
from sb3_pnf.data import OfflineDataset
from sb3_pnf.dynamics import EnsembleDynamics
from sb3_pnf.pnf import COMBOPnF, perturb_and_filter
from sb3_pnf.version import __version__

__all__ = ["COMBO", "COMBOPnF", "COMBOPolicy", "EnsembleDynamics", "OfflineDataset", "__version__", "perturb_and_filter"]
