"""The paper's analyses computed from trained models: uncertainty vs true model error, nearest-neighbour distances.

* :func:`uncertainty_vs_error` — Figure 1: states reached by model rollouts from perturbed dataset states, their
  epistemic uncertainty, their true one-step model error and their category (low / mid / high against the 0.25 /
  0.75 quantiles of the uncertainty on seen states).
* :func:`unseen_state_distances` — Figure 6: L2 distance from every unseen state visited by the model rollouts of a
  trained COMBO / PnF-Qgrad / PnF-Rand model (the states the model predicted at steps 1..H, start states not
  counted; with ``f_aug = 1``, as in the paper) to its nearest neighbour in the whole dataset, for several horizons.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch as th

from sb3_pnf.combo import COMBO
from sb3_pnf.data.store import resolve_dataset
from sb3_pnf.envs.simulator import SimulatorDynamics
from sb3_pnf.envs.tasks import TASKS, get_task
from sb3_pnf.pnf import PerturbationSpace, perturbation_candidates, uncertainty_band
from sb3_pnf.training.checkpoints import model_class
from sb3_pnf.training.evaluation import true_model_error

#: Category names of the paper's Figure 1, in the order of :func:`categorize`'s codes.
CATEGORIES = ("low", "mid", "high")


def categorize(uncertainty: Any, u_low: float, u_high: float) -> np.ndarray:
    """0 (low: ``u <= u_low``), 1 (mid: inside PnF's open band), 2 (high: ``u >= u_high``)."""
    u = np.asarray(uncertainty, dtype=np.float64)
    return np.where(u <= u_low, 0, np.where(u >= u_high, 2, 1))


def load_model(path: str | Any, dataset: Any = None, device: str = "auto") -> COMBO:
    """
    Load a saved COMBO / COMBOPnF model (the class is read from the zip) and optionally set its dataset.

    :param path: the ``.zip``
    :param dataset: any dataset source COMBO takes (task name, Minari id, path, ...)
    :param device: torch device
    """
    model = model_class(path).load(path, device=device)
    if dataset is not None:
        model.set_dataset(dataset)
    return model


def load_run_model(run: Any, best: bool = False, device: str = "auto", dataset: str | None = None) -> COMBO:
    """
    Load a recorded run's model with the dataset it was trained on (from its ``config.yml``).

    :param dataset: the dataset to load instead of the one ``config.yml`` names (e.g. a stored copy of that file)
    """
    params = run.hyperparams
    if "dataset" not in params and dataset is None:
        raise ValueError(f"{run.path}: its config.yml names no dataset; load the model with load_model(path, dataset=...).")
    data = resolve_dataset(
        dataset if dataset is not None else params["dataset"],
        steps=params.get("dataset_steps"),
        seed=int(params.get("dataset_seed", 0)),
        sac_steps=params.get("dataset_sac_steps"),
        expert=params.get("dataset_expert"),
        expert_sha256=params.get("dataset_expert_sha256"),
        verbose=0,
    )
    return load_model(run.model_path(best=best), dataset=data, device=device)


def perturbation_space(model: Any, task: str | None = None) -> PerturbationSpace:
    """
    The dimensions PnF moves for this model: a COMBOPnF model's own; otherwise the task's declaration (so that a
    COMBO baseline is measured over the same dimensions as the PnF runs it is compared with), else all dimensions.
    """
    space = getattr(model, "perturbation_space", None)
    if space is not None:
        return space
    obs_dim = int(math.prod(model.observation_space.shape))
    if task is not None and task in TASKS:
        spec = get_task(task)
        return PerturbationSpace(spec.perturbable_dims(obs_dim), spec.tied_dims)
    return PerturbationSpace.full(obs_dim)


@contextlib.contextmanager
def _overrides(model: Any, **values: Any) -> Iterator[None]:
    saved = {k: getattr(model, k) for k, v in values.items() if v is not None and hasattr(model, k)}
    for k in saved:
        setattr(model, k, values[k])
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(model, k, v)


def rollout_states(
    model: COMBO, horizon: int, n_starts: int, start_states: th.Tensor | None = None, seed: int | None = 0
) -> list[th.Tensor]:
    """
    Branched model rollouts as COMBO runs them (:meth:`COMBO.model_rollout`: stochastic policy, a random elite per
    row, ``rollout_obs_bound``, chunks), without filling the model's buffer.

    :param model: a COMBO / COMBOPnF model with a dataset
    :param horizon: rollout length
    :param n_starts: start states (drawn as the model draws them: PnF replaces ``f_aug`` of them)
    :param start_states: use these instead
    :param seed: torch seed for reproducibility (None: leave the global generator alone)
    :return: the states of each step, ``[s_0, s_1, ..., s_H]`` (terminated branches end, dropped ones are left out)
    """
    if seed is not None:
        th.manual_seed(seed)
    model.policy.set_training_mode(False)
    obs = start_states if start_states is not None else model._rollout_start_states(n_starts)
    reached: list[list[th.Tensor]] = [[] for _ in range(horizon)]
    for step in model.model_rollout(obs, horizon):
        reached[step.t].append(step.next_obs)
    return [obs.detach(), *(th.cat(parts) for parts in reached if parts)]


def perturb_states(
    model: COMBO,
    states: th.Tensor,
    delta_max: float | None = None,
    n_steps: int | None = None,
    perturbation: str | None = None,
    sign: str | None = None,
    space: PerturbationSpace | None = None,
    normalize_gradient: bool | None = None,
) -> th.Tensor:
    """
    PnF's perturbation step without the filter (every iterate), with the model's settings unless overridden.

    :param model: a COMBO / COMBOPnF model (COMBO: pass ``delta_max``; ``perturbation`` defaults to "qgrad")
    :param states: (n, obs_dim) seen states
    :param space: the dimensions that move (default: a COMBOPnF model's own, else all; pass
        :func:`perturbation_space` ``(model, task)`` to move a COMBO model's states as PnF would on that task)
    :param normalize_gradient: unit Q-gradient steps (default: the model's own setting, else the raw step)
    :return: (n * n_steps, obs_dim) candidates
    """
    return perturbation_candidates(
        states,
        model.policy_q_value,
        n_steps=int(n_steps if n_steps is not None else getattr(model, "perturb_steps", 1)),
        delta_max=float(delta_max if delta_max is not None else getattr(model, "delta_max", 0.01)),
        perturbation=perturbation or getattr(model, "perturbation", "qgrad"),
        sign=sign or getattr(model, "sign", "both"),
        space=space if space is not None else getattr(model, "perturbation_space", None),
        normalize_gradient=bool(
            normalize_gradient if normalize_gradient is not None else getattr(model, "normalize_gradient", False)
        ),
    ).detach()


def uncertainty_vs_error(
    model: COMBO,
    task: str,
    n_states: int = 1000,
    horizon: int = 1,
    perturb: bool = True,
    n_reference: int = 5000,
    uncertainty: str | None = None,
    filter_quantiles: Sequence[float] | None = None,
    seed: int = 0,
    **perturb_kwargs: Any,
) -> dict[str, np.ndarray]:
    """
    The paper's Figure 1 data: uncertainty and true one-step model error on states reached by model rollouts.

    Start states are dataset states, perturbed as PnF does (``perturb=True``; unfiltered, all iterates); model
    rollouts of ``horizon`` steps follow; every state reached (the perturbed start included) is a point, evaluated
    at π's deterministic action. Categories use the ``filter_quantiles`` (default the model's, else 0.25 / 0.75) of the
    uncertainty on ``n_reference`` dataset states.

    :param model: a trained COMBO / COMBOPnF model with its dataset set
    :param task: the task (its simulator gives the true transitions; see :mod:`sb3_pnf.envs.simulator`)
    :param n_states: points wanted (subsampled uniformly)
    :param horizon: model rollout steps after the perturbation
    :param perturb: perturb the start states (else plain dataset starts, as COMBO's rollouts)
    :param n_reference: dataset states for the category bounds
    :param uncertainty: estimator (default the model's, ``max_deviation`` for COMBO)
    :param filter_quantiles: category bounds as quantiles of the seen states' uncertainty
    :param seed: seed
    :param perturb_kwargs: overrides of :func:`perturb_states` (``delta_max``, ``n_steps``, ``perturbation``, ``sign``,
        ``normalize_gradient``)
    :return: ``uncertainty``, ``model_error``, ``category`` (n,), ``u_low``, ``u_high`` (scalars as 0-d arrays)
    """
    th.manual_seed(seed)
    kind = uncertainty or getattr(model, "uncertainty", "max_deviation")
    members = getattr(model, "uncertainty_members", "all")
    band = tuple(filter_quantiles or getattr(model, "filter_quantiles", (0.25, 0.75)))
    dataset = model.dataset
    model.policy.set_training_mode(False)

    def u_of(obs: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return model.state_uncertainty(obs, kind=kind, members=members).float()

    reference = dataset.sample_observations(min(n_reference, len(dataset)))
    u_low, u_high = (float(bound) for bound in uncertainty_band(u_of, reference, band))
    n_starts = max(1, math.ceil(n_states / (horizon + 1)))
    starts = dataset.sample_observations(n_starts)
    if perturb:
        starts = perturb_states(model, starts, space=perturbation_space(model, task), **perturb_kwargs)
    points = th.cat(rollout_states(model, horizon, n_starts, start_states=starts, seed=None))
    if points.shape[0] > n_states:
        points = points[th.randperm(points.shape[0], device=points.device)[:n_states]]
    u = u_of(points)
    with th.no_grad():
        actions = model.actor(points, deterministic=True)
    simulator = SimulatorDynamics(task, seed=seed)
    try:
        error = true_model_error(model.dynamics, simulator, points.cpu().numpy(), actions.cpu().numpy())
    finally:
        simulator.close()
    u_np = u.cpu().numpy()
    return {
        "uncertainty": u_np,
        "model_error": error,
        "category": categorize(u_np, u_low, u_high),
        "u_low": np.asarray(u_low),
        "u_high": np.asarray(u_high),
    }


#: Up to this many dimensions a k-d tree finds the nearest neighbours (exact, in float64); above it the chunked
#: matrix product is faster. Measured (``/proc/cpuinfo``: AMD EPYC, AVX2, 2 cores, beside a study; 20 000 queries):
#: 2-D against 400 000 states 0.22 s by tree, 110 s by matrix product; 17-D against 100 000 states 54 s by tree, 23 s
#: by matrix product. The mazes measure 2-D positions, so a report's histograms take seconds instead of minutes.
KD_TREE_MAX_DIM = 8


#: The largest (queries x reference) block of squared distances :func:`nearest_neighbor_distances` holds at once. A
#: D4RL-size reference (walker2d medium-replay: 370 000 states) made 2 048-query blocks of 3 GB, and with the matrix
#: product's temporaries a report peaked at 11.5 GB beside a running study.
NN_BLOCK_BYTES = 256 * 2**20


def nearest_neighbor_distances(
    queries: Any, reference: Any, chunk: int = 2048, max_block_bytes: int = NN_BLOCK_BYTES
) -> np.ndarray:
    """
    L2 distance from each query to its nearest neighbour in ``reference`` (exact).

    In up to :data:`KD_TREE_MAX_DIM` dimensions by a k-d tree (``scipy.spatial.cKDTree``). Above, candidates come from
    a chunked matrix-product distance and the distance to the chosen neighbour is recomputed directly, so a query
    equal to a reference row gets exactly 0 either way.

    :param queries: (m, d)
    :param reference: (n, d)
    :param chunk: at most this many queries per block of the matrix product
    :param max_block_bytes: and at most this many bytes of distances per block (``4 * queries * n``), so the memory
        stays bounded however large the reference
    :return: (m,) float32
    """
    q = th.as_tensor(np.asarray(queries) if not isinstance(queries, th.Tensor) else queries, dtype=th.float32)
    r = th.as_tensor(np.asarray(reference) if not isinstance(reference, th.Tensor) else reference, dtype=th.float32)
    if q.shape[0] == 0:
        return np.zeros(0, dtype=np.float32)
    if q.shape[1] <= KD_TREE_MAX_DIM:
        from scipy.spatial import cKDTree

        distances, _ = cKDTree(r.cpu().numpy()).query(q.cpu().numpy(), k=1)
        return distances.astype(np.float32)
    r = r.to(q.device)
    r_sq = (r * r).sum(dim=1)
    chunk = max(1, min(chunk, max_block_bytes // (4 * max(r.shape[0], 1))))
    out = []
    with th.no_grad():
        for start in range(0, q.shape[0], chunk):
            block = q[start : start + chunk]
            # |r|^2 - 2 q.r in one (chunk, n) buffer (addmm writes the product into the broadcast |r|^2): the squared
            # distance less the query's own |q|^2, which is the same along a row, so the row's argmin is the nearest
            # reference; the distance itself is recomputed below from the difference, exactly
            rank_key = th.addmm(r_sq[None, :], block, r.T, alpha=-2.0)
            nearest = rank_key.argmin(dim=1)
            out.append((block - r[nearest]).norm(dim=1))
    return th.cat(out).cpu().numpy()


def visited_states(model: Any, horizon: int, n_starts: int, seed: int = 0) -> th.Tensor:
    """
    The states the model *predicted* in branched rollouts of ``horizon`` steps: steps 1..H, pooled.

    The start states are left out for every algorithm: they are dataset states for COMBO and, for COMBOPnF, the
    perturbed states PnF chose, so counting them would give PnF ``n_starts`` more states than COMBO at every horizon
    (at horizon 1, twice as many). Without terminations or dropped states this is ``n_starts * horizon`` states for
    COMBO and COMBOPnF alike.

    :param model: a trained model with its dataset
    :param horizon: rollout length
    :param n_starts: rollout start states (drawn as the model draws them)
    :param seed: torch seed of the rollouts
    :return: (n, obs_dim) predicted states
    """
    starts, *steps = rollout_states(model, int(horizon), n_starts, seed=seed)
    if not steps:
        return starts[:0]
    return th.cat(steps)


def unseen_state_distances(
    model: Any,
    horizons: Sequence[int] = (1, 5, 10),
    n_starts: int = 2000,
    f_aug: float | None = 1.0,
    max_queries: int = 20_000,
    seed: int = 0,
    task: str | None = None,
) -> dict[int, np.ndarray]:
    """
    Nearest-neighbour L2 distance to the dataset of every *unseen* state visited by the model's rollouts (Figure 6).

    As the paper's Figure 6, the states counted are those *visited by the model rollouts*: the states the model
    predicted at steps 1..H (:func:`visited_states`), for every variant alike. The start states are not counted
    (COMBO's are dataset states; COMBOPnF's, drawn with ``f_aug`` of them augmented by PnF, 1.0 by default as in the
    paper, are PnF's perturbed states, not model predictions). Predicted states that are in the dataset (distance 0)
    are dropped, the rest is subsampled to ``max_queries``.

    :param model: a trained model with its dataset
    :param horizons: rollout lengths
    :param n_starts: rollout start states
    :param f_aug: overrides the model's ``f_aug`` (COMBOPnF only; None keeps it)
    :param max_queries: cap on the states whose distance is computed
    :param seed: seed
    :param task: the task, for the dimensions distances are measured over when the model is not a COMBOPnF (see
        :func:`perturbation_space`: the agent's own state, goals left out)
    :return: horizon -> distances
    """
    space = perturbation_space(model, task)
    movable = space.movable.to(model.dataset.observations.device)
    reference = model.dataset.observations[:, movable]
    result: dict[int, np.ndarray] = {}
    with _overrides(model, f_aug=f_aug):
        for horizon in horizons:
            states = visited_states(model, int(horizon), n_starts, seed=seed + int(horizon))
            if states.shape[0] > max_queries:
                states = states[th.randperm(states.shape[0], device=states.device)[:max_queries]]
            distances = nearest_neighbor_distances(states[:, movable], reference)
            result[int(horizon)] = distances[distances > 1e-6]
    return result
