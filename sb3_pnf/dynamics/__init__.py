"""Gaussian dynamics ensemble (model of ``p(s' - s, r | s, a)``) and static termination functions."""

from sb3_pnf.dynamics.ensemble import UNCERTAINTY_ESTIMATORS, EnsembleDynamics
from sb3_pnf.dynamics.model import EnsembleGaussianMLP, EnsembleLinear
from sb3_pnf.dynamics.termination import (
    TERMINATION_FNS,
    get_termination_fn,
    hopper_termination_fn,
    no_termination_fn,
    termination_family,
    walker2d_termination_fn,
)

__all__ = [
    "TERMINATION_FNS",
    "UNCERTAINTY_ESTIMATORS",
    "EnsembleDynamics",
    "EnsembleGaussianMLP",
    "EnsembleLinear",
    "get_termination_fn",
    "hopper_termination_fn",
    "no_termination_fn",
    "termination_family",
    "walker2d_termination_fn",
]
