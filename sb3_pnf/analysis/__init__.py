"""Analyses and plots of the paper: learning curves, uncertainty vs true model error, nearest-neighbour distances of
rollout states, score vs dataset fraction, the uncertainty filter against the step size.
``python -m sb3_pnf.analysis --help`` writes them as PNGs."""

from sb3_pnf.analysis.filter_response import filter_response
from sb3_pnf.analysis.plots import (
    plot_dataset_fraction,
    plot_filter_response,
    plot_learning_curves,
    plot_nn_distances,
    plot_uncertainty_vs_error,
)
from sb3_pnf.analysis.runs import Run, aggregate_curves, expand_runs, parse_groups
from sb3_pnf.analysis.studies import (
    CATEGORIES,
    categorize,
    load_model,
    load_run_model,
    nearest_neighbor_distances,
    perturb_states,
    rollout_states,
    uncertainty_vs_error,
    unseen_state_distances,
)

__all__ = [
    "CATEGORIES",
    "Run",
    "aggregate_curves",
    "categorize",
    "expand_runs",
    "filter_response",
    "load_model",
    "load_run_model",
    "nearest_neighbor_distances",
    "parse_groups",
    "perturb_states",
    "plot_dataset_fraction",
    "plot_filter_response",
    "plot_learning_curves",
    "plot_nn_distances",
    "plot_uncertainty_vs_error",
    "rollout_states",
    "uncertainty_vs_error",
    "unseen_state_distances",
]
