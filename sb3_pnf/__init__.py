"""sb3_pnf: model-based offline RL (COMBO) and Perturb-and-Filter unseen state augmentation for Stable-Baselines3."""

from sb3_pnf.version import __version__

__all__ = ["__version__"]
