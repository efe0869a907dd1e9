"""Perturb and Filter (PnF) unseen-state augmentation and the COMBOPnF algorithm."""

from sb3_pnf.pnf.augment import (
    PERTURBATIONS,
    SIGNS,
    PerturbationSpace,
    PnFResult,
    perturb_and_filter,
    perturbation_candidates,
    q_gradient,
    random_unit_directions,
    uncertainty_band,
)
from sb3_pnf.pnf.combo_pnf import COMBOPnF

__all__ = [
    "PERTURBATIONS",
    "SIGNS",
    "COMBOPnF",
    "PerturbationSpace",
    "PnFResult",
    "perturb_and_filter",
    "perturbation_candidates",
    "q_gradient",
    "random_unit_directions",
    "uncertainty_band",
]
