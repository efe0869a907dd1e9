"""Perturb and Filter (PnF): unseen-state augmentation of rollout start states (Algorithm 2 of the paper).

Given a batch of seen states S and a wanted number ``n_aug`` of unseen states:

1. ``u_low, u_high`` = the (0.25, 0.75) quantiles of the uncertainty u(s) over S;
2. perturb: draw one step size ``eta_s ~ U(-delta_max, delta_max)`` per state (``U(0, delta_max)`` /
   ``U(-delta_max, 0)`` for the sign ablations) and take ``n_steps`` steps ``s <- s + eta_s * grad_s Q(s, pi(s))``
   (PnF-Qgrad; eta fixed across the steps), or one step ``s <- s + eta_s * d`` along a direction ``d`` drawn
   uniformly on the unit sphere (PnF-Rand); every iterate is a candidate. ``normalize_gradient`` (not in the
   paper) steps along ``grad / |grad|`` instead, so that ``delta_max`` is a distance in observation units, as for
   PnF-Rand, whatever the scale of Q;
3. filter: keep candidates with ``u_low < u(s) < u_high`` — not so close to the data that they add nothing, not so
   far that the model is wrong there;
4. repeat until ``n_aug`` candidates passed (at most ``max_rounds`` rounds), subsample uniformly to ``n_aug``.
   If fewer passed, the rest is filled with seen states and the shortfall is reported.

Only the agent's own state moves (:class:`PerturbationSpace`): goal dimensions of goal-conditioned observations
stay, and dimensions tied to others (PointMaze's ``achieved_goal`` = position) move with their source, so a
perturbed state is a state that can occur.

Two controls separate the filter from the perturbation (they are not in the paper): ``perturbation="none"``
(*Filter only*: the candidates are the seen states, the filter re-selects among them) and ``use_filter=False``
(*Perturb only*: every candidate is kept).

Everything is batched on the device; the only Python loops are over the ``n_steps`` steps and the rounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch as th

from sb3_pnf.common.errors import ConfigurationError

#: "none" is the *Filter only* control: the candidates are the seen states themselves, so only the filter acts.
PERTURBATIONS = ("qgrad", "random", "none")
SIGNS = ("both", "positive", "negative")


@dataclass
class PnFResult:
    """
    Output of :func:`perturb_and_filter`.

    :param states: (n_aug, obs_dim) the augmented start states
    :param augmented: (n_aug,) bool, False for the seen states that filled a shortfall
    :param stats: candidates filtered, iterates made (perturbed states), accepted, rounds, u_low, u_high, mean L2
        distance moved, shortfall
    """

    states: th.Tensor
    augmented: th.Tensor
    stats: dict[str, float] = field(default_factory=dict)


class PerturbationSpace:
    """
    The dimensions of a state that a perturbation may move, and the dimensions tied to them.

    ``movable`` dimensions take the step; a ``(dependent, source)`` tie moves the dependent by the source's change
    (a copy of the position, or a position minus a fixed goal, stays consistent); every other dimension (a goal)
    stays. Directions are projected onto this space: a Q-gradient by the chain rule (the source's component
    collects the dependent's), a random direction is drawn uniformly on the unit sphere of the movable dimensions.

    :param movable: (obs_dim,) bool mask of the dimensions that move
    :param ties: ``(dependent, source)`` index pairs; dependents must not be movable, sources must be
    """

    def __init__(self, movable: Sequence[bool] | th.Tensor, ties: Sequence[tuple[int, int]] = ()) -> None:
        movable = th.as_tensor(movable, dtype=th.bool).reshape(-1)
        obs_dim = movable.numel()
        ties = tuple((int(d), int(s)) for d, s in ties)
        if not bool(movable.any()):
            raise ConfigurationError("perturb_mask must let at least one observation dimension move.")
        for dependent, source in ties:
            if not (0 <= dependent < obs_dim and 0 <= source < obs_dim):
                raise ConfigurationError(f"tied_dims pair {(dependent, source)} is outside the {obs_dim} observation dims.")
            if bool(movable[dependent]) or not bool(movable[source]):
                raise ConfigurationError(
                    f"tied_dims pair {(dependent, source)}: the dependent {dependent} must be masked out of perturb_mask "
                    f"and the source {source} must be in it."
                )
        self.movable = movable
        self.ties = ties
        # A plain Python flag: checked on every step, it must not cost a device sync.
        self._full = bool(movable.all()) and not ties
        self._dependent = th.tensor([d for d, _ in ties], dtype=th.long)
        self._source = th.tensor([s for _, s in ties], dtype=th.long)

    @classmethod
    def full(cls, obs_dim: int) -> PerturbationSpace:
        """Every dimension moves (locomotion, or data without a declared layout)."""
        return cls([True] * obs_dim)

    @property
    def is_full(self) -> bool:
        """Every dimension moves and none is tied: the plain steps of Algorithm 2."""
        return self._full

    def to(self, device: th.device) -> PerturbationSpace:
        """Move the masks to ``device`` (in place) and return the space."""
        self.movable, self._dependent, self._source = (t.to(device) for t in (self.movable, self._dependent, self._source))
        return self

    def project(self, direction: th.Tensor) -> th.Tensor:
        """A direction in the full state space (e.g. ∇ₛQ) as a step in this space (chain rule through the ties)."""
        if self.is_full:
            return direction
        if self.ties:
            direction = direction.index_add(1, self._source, direction[:, self._dependent])
        return direction * self.movable

    def random_directions(self, n: int, device: th.device, generator: th.Generator | None = None) -> th.Tensor:
        """Unit directions drawn uniformly on the sphere of the movable dimensions, (n, obs_dim)."""
        if self.is_full:
            return random_unit_directions(n, self.movable.numel(), device, generator)
        directions = th.randn(n, self.movable.numel(), device=device, generator=generator) * self.movable
        return directions / directions.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def step(self, states: th.Tensor, delta: th.Tensor) -> th.Tensor:
        """``states + delta`` (delta zero outside the movable dims), with tied dependents following their sources."""
        moved = states + delta
        if self.ties:
            moved[:, self._dependent] = states[:, self._dependent] + delta[:, self._source]
        return moved

    def distance(self, a: th.Tensor, b: th.Tensor) -> th.Tensor:
        """L2 distance over the movable dimensions (ties and goals add nothing new)."""
        diff = a - b
        return (diff if self.is_full else diff[:, self.movable]).norm(dim=1)


def check_pnf_arguments(
    n_steps: int,
    delta_max: float,
    perturbation: str,
    sign: str,
    filter_quantiles: tuple[float, float],
    max_rounds: int,
) -> None:
    """Raise :class:`ConfigurationError` (what is wrong, what to use) for invalid PnF settings."""
    if not isinstance(n_steps, int) or n_steps < 1:
        raise ConfigurationError(f"n_steps must be an int >= 1 (the paper uses 1, 2, 4 or 8), got {n_steps!r}.")
    if not delta_max > 0:
        raise ConfigurationError(f"delta_max must be > 0 (the paper searches 1e-5 ... 0.5), got {delta_max!r}.")
    if perturbation not in PERTURBATIONS:
        raise ConfigurationError(f"perturbation must be one of {PERTURBATIONS}, got {perturbation!r}.")
    if sign not in SIGNS:
        raise ConfigurationError(f"sign must be one of {SIGNS}, got {sign!r}.")
    try:
        low, high = (float(q) for q in filter_quantiles)
    except (TypeError, ValueError):
        raise ConfigurationError(f"filter_quantiles must be a pair (low, high), got {filter_quantiles!r}.") from None
    if not 0.0 <= low < high <= 1.0:
        raise ConfigurationError(f"filter_quantiles must satisfy 0 <= low < high <= 1, got {filter_quantiles!r}.")
    if not isinstance(max_rounds, int) or max_rounds < 1:
        raise ConfigurationError(f"max_rounds must be an int >= 1, got {max_rounds!r}.")


def _require_q_value_fn(perturbation: str, q_value_fn: Callable[[th.Tensor], th.Tensor] | None) -> None:
    if perturbation == "qgrad" and q_value_fn is None:
        raise ConfigurationError("perturbation='qgrad' needs q_value_fn (s -> Q(s, pi(s))); pass it or use 'random'.")


def sample_step_sizes(
    n: int, delta_max: float, sign: str, device: th.device, generator: th.Generator | None = None
) -> th.Tensor:
    """One step size per state, (n, 1): U(-δ, δ) for "both", U(0, δ) for "positive", U(-δ, 0) for "negative"."""
    u = th.rand(n, 1, device=device, generator=generator)
    if sign == "both":
        return (2.0 * u - 1.0) * delta_max
    if sign == "positive":
        return u * delta_max
    return -u * delta_max


def random_unit_directions(n: int, dim: int, device: th.device, generator: th.Generator | None = None) -> th.Tensor:
    """Directions drawn uniformly on the unit sphere (normalised standard Gaussians), (n, dim)."""
    d = th.randn(n, dim, device=device, generator=generator)
    return d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)


# Rows per network evaluation inside PnF. The uncertainty runs every ensemble member on every candidate, so
# evaluating 100 000 candidates at once would hold members x rows x width activations (GBs); chunks bound that.
CHUNK_ROWS = 4096


def _chunked(fn: Callable[[th.Tensor], th.Tensor], states: th.Tensor, chunk: int = CHUNK_ROWS) -> th.Tensor:
    if states.shape[0] <= chunk:
        return fn(states)
    return th.cat([fn(part) for part in states.split(chunk)])


def q_gradient(q_value_fn: Callable[[th.Tensor], th.Tensor], states: th.Tensor, chunk: int = CHUNK_ROWS) -> th.Tensor:
    """∇ₛ Q(s, π(s)) for a batch; only the input gradient is computed (no parameter gradients accumulate)."""

    def grad_of(part: th.Tensor) -> th.Tensor:
        with th.enable_grad():
            s = part.detach().requires_grad_(True)
            (grad,) = th.autograd.grad(q_value_fn(s).sum(), s)
        return grad

    return _chunked(grad_of, states, chunk)


def perturbation_candidates(
    states: th.Tensor,
    q_value_fn: Callable[[th.Tensor], th.Tensor] | None,
    n_steps: int = 1,
    delta_max: float = 0.01,
    perturbation: str = "qgrad",
    sign: str = "both",
    generator: th.Generator | None = None,
    space: PerturbationSpace | None = None,
    normalize_gradient: bool = False,
) -> th.Tensor:
    """
    The perturbation step of Algorithm 2 for a batch of seen states, without the filter: every candidate.

    One step size ``eta_s`` is drawn per state; PnF-Qgrad takes ``n_steps`` steps ``s <- s + eta_s * grad_s Q(s, pi(s))``
    and every iterate is a candidate; PnF-Rand takes one step ``s <- s + eta_s * d`` along a random unit direction.
    With ``normalize_gradient`` each Q-gradient step is ``eta_s * g / |g|`` (``g`` the gradient projected on the
    movable dimensions), so a step moves ``|eta_s|`` exactly.

    :param states: (n, obs_dim) seen states
    :param q_value_fn: s -> Q(s, π(s)), differentiable in s (needed for "qgrad", unused for "random")
    :param n_steps: Q-gradient steps (PnF-Rand always takes one)
    :param delta_max: maximum step size δmax
    :param perturbation: "qgrad", "random" or "none" (the states themselves: the *Filter only* control)
    :param sign: "both", "positive" or "negative" (see :func:`sample_step_sizes`)
    :param generator: optional torch generator
    :param space: the dimensions that move (default: all of them)
    :param normalize_gradient: step along the unit Q-gradient direction (``delta_max`` a distance, independent of the
        scale of Q) instead of the raw gradient (the paper's Algorithm 2)
    :return: (n_steps * n, obs_dim) for "qgrad" (the k-th iterates of all states, k = 1 .. n_steps, one block each),
        (n, obs_dim) for "random" and "none"
    """
    if perturbation == "none":
        return states.clone()
    n, obs_dim = states.shape
    eta = sample_step_sizes(n, delta_max, sign, states.device, generator)
    # A full space takes exactly Algorithm 2's steps (the same random draws as without one).
    space = space or PerturbationSpace.full(obs_dim)
    space = space.to(states.device)
    if perturbation == "random":
        return space.step(states, eta * space.random_directions(n, states.device, generator))
    _require_q_value_fn(perturbation, q_value_fn)
    iterates, s = [], states
    for _ in range(n_steps):
        direction = space.project(q_gradient(q_value_fn, s))
        if normalize_gradient:
            # A zero gradient (a flat critic) stays a zero step rather than a division by zero.
            direction = direction / direction.norm(dim=1, keepdim=True).clamp_min(1e-12)
        s = space.step(s, eta * direction)
        iterates.append(s)
    return th.cat(iterates)


def uncertainty_band(
    uncertainty_fn: Callable[[th.Tensor], th.Tensor], states: th.Tensor, filter_quantiles: tuple[float, float]
) -> tuple[th.Tensor, th.Tensor]:
    """``u_low, u_high``: the ``filter_quantiles`` of the uncertainty over the seen ``states`` (0-d tensors)."""
    with th.no_grad():
        u_seen = _chunked(uncertainty_fn, states).reshape(-1).float()
        bounds = th.quantile(u_seen, th.tensor(filter_quantiles, device=states.device, dtype=u_seen.dtype))
    return bounds[0], bounds[1]


def perturb_and_filter(
    states: th.Tensor,
    n_aug: int,
    uncertainty_fn: Callable[[th.Tensor], th.Tensor],
    q_value_fn: Callable[[th.Tensor], th.Tensor] | None = None,
    n_steps: int = 1,
    delta_max: float = 0.01,
    perturbation: str = "qgrad",
    sign: str = "both",
    filter_quantiles: tuple[float, float] = (0.25, 0.75),
    max_rounds: int = 10,
    generator: th.Generator | None = None,
    space: PerturbationSpace | None = None,
    use_filter: bool = True,
    normalize_gradient: bool = False,
) -> PnFResult:
    """
    Find ``n_aug`` unseen states near ``states`` whose model uncertainty lies inside the seen states' quantile band.

    :param states: (n, obs_dim) seen states (the rollout start batch)
    :param n_aug: number of augmented states wanted
    :param uncertainty_fn: s -> u(s) of shape (n,), e.g. the dynamics' ``max_deviation`` at (s, π(s))
    :param q_value_fn: s -> Q(s, π(s)) of shape (n,), differentiable in s (through π's reparameterised action);
        required for ``perturbation="qgrad"``
    :param n_steps: Q-gradient steps per round (every iterate is a candidate); PnF-Rand always takes one step
    :param delta_max: maximum step size δmax
    :param perturbation: "qgrad" (PnF), "random" (PnF-Rand) or "none" (the *Filter only* control: candidates are
        the seen states themselves)
    :param sign: "both", "positive" (ascend Q only) or "negative" (descend Q only)
    :param filter_quantiles: (low, high) quantiles of u over ``states`` that bound the accepted band
    :param max_rounds: bound on perturb-and-filter rounds (the loop never runs forever)
    :param generator: optional torch generator for reproducible draws
    :param space: the dimensions that move (default: all); distances are measured over its movable dims
    :param use_filter: False keeps every candidate (the *Perturb only* control); the band is still computed and
        reported
    :param normalize_gradient: PnF-Qgrad steps along ``grad / |grad|`` (``delta_max`` a distance in observation
        units) instead of the raw gradient (see :func:`perturbation_candidates`)
    :return: :class:`PnFResult`
    """
    check_pnf_arguments(n_steps, delta_max, perturbation, sign, filter_quantiles, max_rounds)
    _require_q_value_fn(perturbation, q_value_fn)
    if states.ndim != 2 or states.shape[0] == 0:
        raise ConfigurationError(f"states must be a non-empty (n, obs_dim) batch, got shape {tuple(states.shape)}.")
    if n_aug < 0:
        raise ConfigurationError(f"n_aug must be >= 0, got {n_aug}.")
    device, n_seen = states.device, states.shape[0]
    states = states.detach()
    space = (space or PerturbationSpace.full(states.shape[1])).to(device)
    if n_aug == 0:
        return PnFResult(states[:0], th.zeros(0, dtype=th.bool, device=device), {"pnf/n_aug": 0.0})

    u_low, u_high = uncertainty_band(uncertainty_fn, states, filter_quantiles)

    steps = n_steps if perturbation == "qgrad" else 1
    # Every candidate costs a full-ensemble uncertainty evaluation, so each round filters only as many candidates as
    # should yield the missing states: the band holds (high - low) of the seen states, which is the first round's
    # guess of the acceptance rate; later ones use the rate observed so far, with a 25 % margin. The rounds filter
    # successive slices of a random order of one *pass*, Algorithm 2's candidates of one iteration of its while
    # loop (every seen state perturbed once, with its own step size), so the states kept are a uniform subsample of
    # what Algorithm 2 keeps; a new pass (fresh step sizes) starts only when a pass's candidates are used up. With
    # one candidate per state the pass's states are perturbed slice by slice (the same draws, made as needed); with
    # n_steps > 1 the whole pass is perturbed at once (the cheap part: n_steps Q-gradients), because perturbing only a
    # few states would draw the iterates in bundles of one origin each (docs/fidelity.md).
    acceptance_guess = filter_quantiles[1] - filter_quantiles[0] if use_filter else 1.0
    accepted: list[th.Tensor] = []
    accepted_distance: list[th.Tensor] = []
    n_accepted = 0
    n_candidates = 0
    n_iterates = 0  # perturbed states made (each a Q-gradient step for PnF-Qgrad), filtered or not
    pass_size = n_seen * steps
    cursor = pass_size  # nothing left of a pass: the first round starts one
    order = pass_candidates = pass_origins = states[:0]
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        rate = n_accepted / n_candidates if n_accepted > 0 else acceptance_guess / rounds
        wanted = max(1, math.ceil(1.25 * (n_aug - n_accepted) / max(rate, 1e-3)))
        if cursor >= pass_size:  # a new pass
            order, cursor = th.randperm(n_seen, device=device, generator=generator), 0
            if steps > 1:
                pass_origins = states[order]
                pass_candidates = perturbation_candidates(pass_origins, q_value_fn, steps, delta_max, perturbation,
                                                          sign, generator, space, normalize_gradient)  # fmt: skip
                pass_origins = pass_origins.repeat(steps, 1)  # candidate i's seen state (one block per step)
                n_iterates += pass_size
                whole = wanted >= pass_size
                order = th.arange(pass_size, device=device) if whole else th.randperm(pass_size, device=device,
                                                                                      generator=generator)  # fmt: skip
        take = order[cursor : cursor + wanted]
        cursor += take.numel()
        if steps > 1:
            candidates, origins = pass_candidates[take], pass_origins[take]
        else:
            origins = states[take]
            candidates = perturbation_candidates(origins, q_value_fn, steps, delta_max, perturbation, sign, generator,
                                                 space, normalize_gradient)  # fmt: skip
            n_iterates += candidates.shape[0]
        with th.no_grad():
            if use_filter:
                u = _chunked(uncertainty_fn, candidates).reshape(-1).float()
                keep = (u > u_low) & (u < u_high)
            else:  # Perturb only: no candidate's uncertainty is needed
                keep = th.ones(candidates.shape[0], dtype=th.bool, device=device)
            kept = candidates[keep]
        accepted.append(kept)
        accepted_distance.append(space.distance(kept, origins[keep]))
        n_candidates += candidates.shape[0]
        n_accepted += kept.shape[0]  # host sync: once per round
        if n_accepted >= n_aug:
            break

    pool = th.cat(accepted)
    distance = th.cat(accepted_distance)
    if pool.shape[0] > n_aug:  # uniform subsample to exactly n_aug
        pick = th.randperm(pool.shape[0], device=device, generator=generator)[:n_aug]
        pool, distance = pool[pick], distance[pick]
    shortfall = n_aug - pool.shape[0]
    augmented = th.ones(pool.shape[0], dtype=th.bool, device=device)
    if shortfall > 0:  # not enough unseen states passed: fill with seen ones and say so in the stats
        fill = states[th.randint(n_seen, (shortfall,), device=device, generator=generator)]
        pool = th.cat([pool, fill])
        augmented = th.cat([augmented, th.zeros(shortfall, dtype=th.bool, device=device)])
    stats = {
        "pnf/n_aug": float(n_aug),
        "pnf/candidates": float(n_candidates),
        "pnf/iterates": float(n_iterates),
        "pnf/accepted": float(n_accepted),
        "pnf/acceptance_rate": n_accepted / max(n_candidates, 1),
        "pnf/rounds": float(rounds),
        "pnf/u_low": float(u_low),
        "pnf/u_high": float(u_high),
        "pnf/mean_l2_distance": float(distance.mean()) if distance.numel() else 0.0,
        "pnf/shortfall": float(shortfall),
    }
    return PnFResult(pool, augmented, stats)
