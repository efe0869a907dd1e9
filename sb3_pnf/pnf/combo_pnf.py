"""
COMBOPnF: COMBO whose rollouts also start from unseen states found by Perturb and Filter. In the paper's numbering:
Algorithm 3 (model-based offline RL with state augmentation), which is COMBO's loop (Algorithm 1) with each batch of
rollout start states augmented by PnF (Algorithm 2, :func:`sb3_pnf.pnf.perturb_and_filter`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from typing import Any

import torch as th

from sb3_pnf.combo.combo import COMBO
from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.dynamics import UNCERTAINTY_ESTIMATORS
from sb3_pnf.pnf.augment import PerturbationSpace, check_pnf_arguments, perturb_and_filter


class COMBOPnF(COMBO):
    """
    COMBO with Perturb-and-Filter unseen-state augmentation of the rollout start states (the paper's Algorithm 3).

    Before every model rollout, ``floor(f_aug * rollout_batch_size)`` of the dataset start states are replaced by
    augmented ones (:func:`sb3_pnf.pnf.perturb_and_filter`): seen states moved along ``±∇ₛ Q(s, π(s))`` (or a random
    direction) and kept only where the dynamics ensemble's uncertainty lies between the seen states' quantiles.
    ``f_aug=0`` is exactly COMBO (same random draws, same losses).

    Q(s, π(s)) is the mean of the critic ensemble at the policy's reparameterised action (so the gradient flows
    through π); u(s) is the chosen estimator at (s, π(s)) with π's deterministic action.

    :param f_aug: fraction of each rollout start batch replaced by augmented states, in [0, 1]
    :param n_steps: Q-gradient steps per perturbation (PnF-Rand takes a single step, as in the paper)
    :param delta_max: maximum step size δmax (η ~ U(-δmax, δmax))
    :param perturbation: "qgrad" (PnF), "random" (PnF-Rand) or "none" (the *Filter only* control: the filter
        re-selects seen states, nothing moves)
    :param sign: "both", "positive" (η ~ U(0, δmax)) or "negative" (η ~ U(-δmax, 0))
    :param normalize_gradient: PnF-Qgrad steps along the unit direction ``∇ₛQ / |∇ₛQ|`` rather than the raw gradient
        (the paper's), so that δmax is a distance in observation units, as for PnF-Rand, and a δmax tuned on one task
        means the same move on another whatever its Q scale (a raw step grows with Q: docs/algorithms/combo_pnf.md)
    :param uncertainty: "max_deviation" (default), "max_aleatoric" or "ensemble_std"
    :param uncertainty_members: ensemble members the uncertainty is computed over: "elites" (default, as the
        COMBO / MOPO code the paper used: its disagreement is taken over the elites selected after fitting) or "all"
    :param filter_quantiles: (low, high) quantiles of the seen states' uncertainty that bound the accepted band
    :param max_rounds: bound on perturb-and-filter rounds per rollout
    :param use_filter: False keeps every perturbed state (the *Perturb only* control: PnF's moves without the
        uncertainty filter)
    :param perturb_mask: which observation dimensions a perturbation moves: ``"auto"`` (the task's declaration for
        the tasks of :mod:`sb3_pnf.envs` — PointMaze and pen keep their goal; otherwise every dimension), ``None``
        (every dimension) or a sequence of ``obs_dim`` booleans
    :param tied_dims: ``(dependent, source)`` pairs of dimensions that move together (the dependent by the source's
        change; e.g. PointMaze's ``achieved_goal`` and position): ``"auto"`` (the task's; with an explicit
        ``perturb_mask``, those of the task's ties whose dependent the mask holds and whose source it moves) or a
        sequence of pairs; dependents must be masked out of ``perturb_mask``
    :param kwargs: everything :class:`COMBO` takes
    """

    def __init__(
        self,
        *args: Any,
        f_aug: float = 0.5,
        n_steps: int = 1,
        delta_max: float = 0.01,
        perturbation: str = "qgrad",
        sign: str = "both",
        normalize_gradient: bool = False,
        uncertainty: str = "max_deviation",
        uncertainty_members: str = "elites",
        filter_quantiles: tuple[float, float] = (0.25, 0.75),
        max_rounds: int = 10,
        use_filter: bool = True,
        perturb_mask: str | Sequence[bool] | None = "auto",
        tied_dims: str | Sequence[tuple[int, int]] = "auto",
        **kwargs: Any,
    ) -> None:
        if not 0.0 <= f_aug <= 1.0:
            raise ConfigurationError(f"f_aug must be in [0, 1] (the paper uses 0.5, 0.9 or 1.0), got {f_aug!r}.")
        check_pnf_arguments(n_steps, delta_max, perturbation, sign, tuple(filter_quantiles), max_rounds)
        if uncertainty not in UNCERTAINTY_ESTIMATORS:
            raise ConfigurationError(f"uncertainty must be one of {UNCERTAINTY_ESTIMATORS}, got {uncertainty!r}.")
        if uncertainty_members not in ("all", "elites"):
            raise ConfigurationError(f"uncertainty_members must be 'all' or 'elites', got {uncertainty_members!r}.")
        if perturbation != "qgrad" and n_steps != 1:
            warnings.warn(f"perturbation={perturbation!r} takes a single step (or none): n_steps is ignored.")
        for name, flag in (("use_filter", use_filter), ("normalize_gradient", normalize_gradient)):
            if not isinstance(flag, bool):
                raise ConfigurationError(f"{name} must be True or False, got {flag!r}.")
        if normalize_gradient and perturbation != "qgrad":
            warnings.warn(f"perturbation={perturbation!r} follows no Q-gradient: normalize_gradient is ignored.")
        if perturbation == "none" and not use_filter:
            raise ConfigurationError(
                "perturbation='none' with use_filter=False would replace start states by copies of seen states: "
                "that is COMBO (use f_aug=0)."
            )
        self.f_aug = f_aug
        self.delta_max = delta_max
        self.perturbation = perturbation
        self.sign = sign
        self.normalize_gradient = normalize_gradient
        self.uncertainty = uncertainty
        self.uncertainty_members = uncertainty_members
        self.filter_quantiles = tuple(float(q) for q in filter_quantiles)
        self.max_rounds = max_rounds
        self.use_filter = use_filter
        self.perturb_mask = perturb_mask
        self.tied_dims = tied_dims
        self._pnf_stats: dict[str, float] = {}
        init_setup_model = kwargs.pop("_init_setup_model", True)
        super().__init__(*args, _init_setup_model=False, **kwargs)
        # Set after SAC's __init__, which sets SB3's own n_steps (its n-step returns) to 1.
        self.n_steps = n_steps
        if init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        # SB3's OffPolicyAlgorithm reads n_steps as its n-step return while it sets up the online replay buffer, which
        # offline training never uses: let it see 1 (no n-step returns); afterwards n_steps is PnF's again.
        n_steps, self.n_steps = self.n_steps, 1
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps
        self.perturbation_space = self._resolve_perturbation_space()
        # Saved resolved (plain lists), so a loaded model perturbs the same dimensions without its env.
        self.perturb_mask = self.perturbation_space.movable.tolist()
        self.tied_dims = [list(tie) for tie in self.perturbation_space.ties]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "perturbation_space"]  # rebuilt from perturb_mask / tied_dims

    @classmethod
    def load(cls, path: Any, *args: Any, **kwargs: Any) -> COMBOPnF:  # type: ignore[override]
        """
        :meth:`COMBO.load`; ``n_steps=K`` (as the zoo's ``-i`` passes the yaml's hyperparameters) sets the perturbation
        steps. Older zips, which stored ``n_steps`` as ``perturb_steps``, load with their value.
        """
        model = super().load(path, *args, **kwargs)
        legacy = model.__dict__.pop("perturb_steps", None)  # set by SB3's load from an older zip's data
        if legacy is not None and "n_steps" not in kwargs:
            model.n_steps = legacy
        return model

    @property
    def perturb_steps(self) -> int:
        """The earlier name of ``n_steps``, the Q-gradient steps per perturbation (read-only)."""
        return self.n_steps

    def _resolve_perturbation_space(self) -> PerturbationSpace:
        """``perturb_mask`` / ``tied_dims`` as a :class:`PerturbationSpace` ("auto": from the env's task)."""
        obs_dim = int(math.prod(self.observation_space.shape))
        setting = "perturb_mask" if self.perturb_mask == "auto" else "tied_dims"
        spec = self._auto_task_spec(setting) if "auto" in (self.perturb_mask, self.tied_dims) else None
        mask = self.perturb_mask
        if isinstance(mask, str):
            if mask != "auto":
                raise ConfigurationError(f"perturb_mask must be 'auto', None or {obs_dim} booleans, got {mask!r}.")
            mask = spec.perturbable_dims(obs_dim) if spec is not None else None
        if mask is None:
            mask = [True] * obs_dim
        mask = [bool(m) for m in mask]
        if len(mask) != obs_dim:
            raise ConfigurationError(
                f"perturb_mask has {len(mask)} entries but observations have {obs_dim} dimensions: give one boolean per "
                "dimension (True: the perturbation may move it)."
            )
        ties = self.tied_dims
        if isinstance(ties, str):
            if ties != "auto":
                raise ConfigurationError(f"tied_dims must be 'auto' or a sequence of (dependent, source) pairs, got {ties!r}.")
            # The task's ties that fit the mask: a tie whose dependent the user lets move, or whose source the user
            # holds, is the user's explicit choice and is left out.
            ties = [(d, src) for d, src in (spec.tied_dims if spec is not None else ()) if not mask[d] and mask[src]]
        try:
            pairs = [(int(d), int(s)) for d, s in ties]
        except (TypeError, ValueError):
            raise ConfigurationError(f"tied_dims must be (dependent, source) pairs of ints, got {ties!r}.") from None
        return PerturbationSpace(mask, pairs).to(self.device)

    def _uncertainty(self, states: th.Tensor) -> th.Tensor:
        """u(s) with this model's estimator and members (PnF's filter)."""
        return self.state_uncertainty(states, kind=self.uncertainty, members=self.uncertainty_members)

    def _rollout_start_states(self, n: int) -> th.Tensor:
        start_states = super()._rollout_start_states(n)
        n_aug = math.floor(self.f_aug * n)
        if n_aug == 0:
            return start_states
        start = time.perf_counter()
        with self._autocast():
            result = perturb_and_filter(
                start_states,
                n_aug,
                uncertainty_fn=self._uncertainty,
                q_value_fn=self.policy_q_value,
                n_steps=self.n_steps,
                delta_max=self.delta_max,
                perturbation=self.perturbation,
                sign=self.sign,
                filter_quantiles=self.filter_quantiles,  # type: ignore[arg-type]
                max_rounds=self.max_rounds,
                space=self.perturbation_space,
                use_filter=self.use_filter,
                normalize_gradient=self.normalize_gradient,
            )
        if result.stats["pnf/shortfall"] > 0 and self.verbose >= 1:
            hint = "Try another delta_max or more max_rounds."
            if self.perturbation == "qgrad" and not self.normalize_gradient:
                # The usual cause on a task with large returns: the raw step is δ·∇ₛQ, which grows with Q's scale.
                hint = (
                    "A raw Q-gradient step grows with Q's scale: try a smaller delta_max, or normalize_gradient=True "
                    "(delta_max then a distance)."
                )
            print(
                f"PnF: only {n_aug - int(result.stats['pnf/shortfall'])} of {n_aug} perturbed states passed the uncertainty "
                f"filter in {self.max_rounds} rounds; the rest are seen states. {hint}"
            )
        self._pnf_stats = {**result.stats, "pnf/time_s": time.perf_counter() - start}
        # Replace the first n_aug start states (they are i.i.d. draws, so which ones does not matter).
        return th.cat([result.states.float(), start_states[n_aug:]])

    def dump_logs(self) -> None:
        for key, value in self._pnf_stats.items():
            self.logger.record(key, value)
        super().dump_logs()
