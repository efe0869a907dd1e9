"""How PnF's uncertainty filter responds to the size of the perturbation, measured on a trained model.

PnF keeps a perturbed state when its uncertainty lies inside the (0.25, 0.75) quantile band of the seen states'
uncertainty. The method relies on the ensemble's uncertainty rising as a state leaves the data, so that the band
rejects far states (where the model is wrong) and near-copies alike. :func:`filter_response` checks that premise
for one model: for each step size δmax it perturbs dataset states as PnF does (every iterate, no filter), and
reports how far they moved, where their uncertainty falls against the band (the *mid* share is the filter's
acceptance rate), and — where the task's simulator gives the true transition — how wrong the model is on the states
the filter keeps and on those it rejects. If the mid share stays at the band's width while the true error grows, the
filter cannot tell moved states from seen ones on this task, whatever δmax a study tries.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_pnf.analysis.studies import nearest_neighbor_distances, perturb_states, perturbation_space
from sb3_pnf.common.stats import spearman
from sb3_pnf.envs.simulator import SimulatorDynamics, supports_true_dynamics
from sb3_pnf.pnf import uncertainty_band
from sb3_pnf.training.evaluation import true_model_error

#: The step sizes of the CPU study's tuning grid, then larger ones, so the curve reaches where the filter rejects.
DEFAULT_DELTAS = (0.001, 0.01, 0.1, 0.5, 1.0, 2.0, 4.0)

#: The perturbations a response can probe: PnF-Qgrad's raw gradient step (the paper's), its unit-direction step
#: (``normalize_gradient=True``: δmax a distance) and PnF-Rand's random unit direction.
RESPONSE_PERTURBATIONS = ("qgrad", "qgrad-unit", "random")


def _mean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def filter_response(
    model: Any,
    task: str | None = None,
    delta_maxes: Sequence[float] = DEFAULT_DELTAS,
    perturbations: Sequence[str] = ("qgrad", "random"),
    n_steps: int = 1,
    n_states: int = 1000,
    n_reference: int = 5000,
    seed: int = 0,
) -> dict[str, Any]:
    """
    The filter's response to the perturbation size: one row per (perturbation, δmax), plus the seen states (δmax 0).

    Uncertainty is the model's own estimator over its own members (a COMBO model: ``max_deviation`` over all
    members), at π's deterministic action, against the band of ``n_reference`` dataset states as in training. The
    candidates are every iterate of ``n_steps`` steps from ``n_states`` dataset states (the same states for every row).

    :param model: a trained COMBO / COMBOPnF model with its dataset set
    :param task: the task (its simulator gives the true model error; None or an unsupported task: errors are NaN)
    :param delta_maxes: the step sizes δmax
    :param perturbations: any of "qgrad" (PnF-Qgrad's raw gradient steps), "qgrad-unit" (its unit-direction steps,
        ``normalize_gradient=True``) and "random" (PnF-Rand, always one step)
    :param n_steps: Q-gradient steps of PnF-Qgrad
    :param n_states: dataset states perturbed
    :param n_reference: dataset states the band is computed on
    :param seed: torch and simulator seed
    :return: ``band`` (u_low, u_high, quantiles, estimator, members) and ``rows``; each row: ``perturbation``,
        ``delta_max``, ``n_candidates``, ``mean_move`` (L2 over the movable dimensions), ``median_nn_distance`` (to the
        whole dataset), ``share_low`` / ``share_mid`` (the acceptance rate) / ``share_high``,
        ``median_uncertainty``, ``mean_error`` / ``mean_error_kept`` / ``mean_error_high`` (true one-step error of
        all candidates, of the kept ones, of those rejected as too uncertain, over the states the simulator can
        step), ``spearman_uncertainty_error``, ``share_unstable`` (the states MuJoCo finds unstable: they cannot
        occur and have no true error) and, on mazes, ``wall_share`` / ``wall_share_kept`` (positions inside a wall:
        states that cannot occur either)
    """
    if isinstance(perturbations, str):
        perturbations = (perturbations,)
    for kind in perturbations:
        if kind not in RESPONSE_PERTURBATIONS:
            raise ValueError(f"perturbations must be among {RESPONSE_PERTURBATIONS}, got {kind!r}.")
    for name, value in (("n_steps", n_steps), ("n_states", n_states), ("n_reference", n_reference)):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}.")
    if any(not delta > 0 for delta in delta_maxes):
        raise ValueError(f"every delta_max must be > 0, got {list(delta_maxes)} (the seen states are always row 0).")
    th.manual_seed(seed)
    estimator = getattr(model, "uncertainty", "max_deviation")
    members = getattr(model, "uncertainty_members", "all")
    quantiles = tuple(float(q) for q in getattr(model, "filter_quantiles", (0.25, 0.75)))
    dataset = model.dataset
    model.policy.set_training_mode(False)

    def uncertainty_of(obs: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return model.state_uncertainty(obs, kind=estimator, members=members).float()

    u_low, u_high = (float(b) for b in uncertainty_band(uncertainty_of, dataset.sample_observations(n_reference), quantiles))
    space = perturbation_space(model, task)  # a COMBO model's states move as PnF's would on this task
    movable = space.movable.to(dataset.observations.device)
    reference = dataset.observations[:, movable]
    starts = dataset.sample_observations(n_states)
    simulator = SimulatorDynamics(task, seed=seed) if task is not None and supports_true_dynamics(task) else None
    is_maze = simulator is not None and simulator.family == "maze"

    def row(kind: str, delta: float, candidates: th.Tensor) -> dict[str, Any]:
        origins = starts.repeat(candidates.shape[0] // starts.shape[0], 1)
        u = uncertainty_of(candidates).cpu().numpy()
        low, high = u <= u_low, u >= u_high
        kept = ~low & ~high
        obs = candidates.cpu().numpy()
        if simulator is not None:
            with th.no_grad():
                actions = model.actor(candidates, deterministic=True).cpu().numpy()
            error = true_model_error(model.dynamics, simulator, obs, actions)
        else:
            error = np.full(len(u), np.nan)
        result = {
            "perturbation": kind,
            "delta_max": delta,
            "n_candidates": len(u),
            "mean_move": float((candidates - origins)[:, movable].norm(dim=1).mean()),
            "median_nn_distance": float(np.median(nearest_neighbor_distances(candidates[:, movable], reference))),
            "share_low": float(low.mean()),
            "share_mid": float(kept.mean()),
            "share_high": float(high.mean()),
            "median_uncertainty": float(np.median(u)),
            "mean_error": _mean(error),
            "mean_error_kept": _mean(error[kept]),
            "mean_error_high": _mean(error[high]),
            "spearman_uncertainty_error": spearman(u, error),  # as DynamicsDiagnosticsCallback logs it
            # states the simulator cannot step (they cannot occur): no true error, so outside the error means
            "share_unstable": float(np.isnan(error).mean()) if simulator is not None else float("nan"),
        }
        if is_maze:
            walls = simulator.in_wall(obs)
            result["wall_share"] = float(walls.mean())
            result["wall_share_kept"] = float(walls[kept].mean()) if kept.any() else float("nan")
        return result

    try:
        rows = [row("seen", 0.0, starts)]
        for kind in perturbations:
            unit = kind == "qgrad-unit"
            perturbation = "qgrad" if unit else kind
            steps = n_steps if perturbation == "qgrad" else 1
            for delta in delta_maxes:
                candidates = perturb_states(model, starts, float(delta), steps, perturbation, space=space,
                                            normalize_gradient=unit)  # fmt: skip
                rows.append(row(kind, float(delta), candidates))
    finally:
        if simulator is not None:
            simulator.close()
    band = {"u_low": u_low, "u_high": u_high, "quantiles": list(quantiles), "estimator": estimator, "members": members}
    return {"band": band, "n_steps": n_steps, "n_states": n_states, "rows": rows}


def response_json(response: dict[str, Any], **extra: Any) -> str:
    """:func:`filter_response`'s result (plus ``extra`` keys) as strict JSON: a NaN (no true error) becomes null."""
    rows = [{k: (None if isinstance(v, float) and v != v else v) for k, v in row.items()} for row in response["rows"]]
    return json.dumps({**response, "rows": rows, **extra}, indent=1, allow_nan=False) + "\n"
