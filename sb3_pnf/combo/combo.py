"""COMBO: Conservative Offline Model-Based policy optimisation (Yu et al., 2021) as a Stable-Baselines3 algorithm.

Read top to bottom:

1. ``__init__`` / ``_setup_model``: SAC's actor and a vectorised critic ensemble, the offline dataset on the device,
   a Gaussian dynamics ensemble and a FIFO buffer for model rollouts. No online replay buffer is allocated.
2. ``learn``: fit the dynamics (if not fitted yet), then one gradient step per ``num_timesteps``; every
   ``rollout_freq`` steps, branched rollouts of ``rollout_length`` steps start from ``rollout_batch_size`` dataset
   states. SB3 callbacks are driven exactly as SB3 drives them.
3. ``_gradient_step``: **the COMBO loss** — SAC's entropy, actor and TD losses on a batch mixing real
   (``real_ratio``) and model transitions, plus the CQL term

       beta * ( T * logsumexp_a Q(s, a) / T  over s ~ rho_s   -   E_{(s,a) ~ D} Q(s, a) ).

Defaults follow the public COMBO implementations (OfflineRL-Kit): see the README.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import pathlib
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, update_learning_rate
from torch.nn import functional as F

from sb3_pnf.combo.buffers import ModelRolloutBuffer
from sb3_pnf.combo.policies import COMBOPolicy
from sb3_pnf.common import checkpoint
from sb3_pnf.common.errors import CheckpointError, ConfigurationError, DatasetError, DivergenceError
from sb3_pnf.common.io import atomic_path
from sb3_pnf.common.precision import PRECISIONS, choose_precision, detect_capability, warn_emulated_bf16
from sb3_pnf.common.rng import get_rng_states, set_rng_states
from sb3_pnf.data.dataset import OfflineDataset, TransitionBatch, make_offline_dataset
from sb3_pnf.dynamics import EnsembleDynamics, ModelEnv, ModelStep, get_termination_fn
from sb3_pnf.envs.tasks import TaskSpec, find_task

SelfCOMBO = TypeVar("SelfCOMBO", bound="COMBO")

RHO_S_CHOICES = ("model", "mix")


class COMBO(SAC):
    """
    COMBO: SAC + CQL penalty on model rollouts, trained from a fixed dataset.

    ``learn(total_timesteps)`` counts **gradient steps**; the env is used only for its spaces (and by evaluation
    callbacks), it is never stepped by the algorithm.

    :param policy: "MlpPolicy" or a :class:`COMBOPolicy` subclass
    :param env: the environment (spaces and evaluation); a flat Box observation space
    :param dataset: the offline data: a path (.hdf5 D4RL layout / .npz), a local Minari id, a task name of
        :mod:`sb3_pnf.envs`, a ``minari.MinariDataset``, a dict of arrays, an SB3 ``ReplayBuffer`` or an
        :class:`OfflineDataset`. Required for ``learn`` (not for ``load`` + ``predict``)
    :param learning_rate: critic learning rate (constant or SB3 schedule)
    :param actor_learning_rate: actor learning rate (constant or schedule)
    :param ent_coef_learning_rate: learning rate of the entropy coefficient α
    :param batch_size: transitions per gradient step (real + model)
    :param tau: target network soft-update coefficient
    :param gamma: discount factor
    :param ent_coef: "auto" (learnt α, "auto_0.1" for another initial value) or a fixed float
    :param target_entropy: "auto" (-|A|) or a float
    :param target_update_interval: gradient steps between target updates
    :param real_ratio: fraction f of each batch drawn from the dataset (the rest from model rollouts)
    :param cql_weight: β, the weight of the CQL term
    :param cql_n_actions: actions sampled per state for each of uniform, π(·|s) and π(·|s')
    :param cql_importance_sampling: subtract the sampling log-densities inside the logsumexp (CQL(H) with
        importance sampling, as in the public COMBO code); otherwise a plain logsumexp over the sampled Q-values
    :param cql_temperature: temperature T of the logsumexp
    :param rho_s: states whose Q-values are pushed down: "mix" (the whole mixed batch: COMBO's ρ = d_f, the f-mixture
        of data and model states, as OfflineRL-Kit's default and the polixir code the paper built on) or "model" (the
        rollout part of the batch only)
    :param deterministic_backup: leave the entropy bonus out of the TD target
    :param rollout_freq: gradient steps between model rollouts
    :param rollout_batch_size: start states per rollout
    :param rollout_length: horizon H of each rollout
    :param model_retain_rollouts: the rollout buffer keeps this many rollouts' worth of transitions
    :param rollout_obs_bound: model states with any |feature| above this are dropped (and counted); None keeps all
        finite states. Non-finite model states are always dropped
    :param rollout_task_dims: observation dimensions held at their value during model rollouts because they are the
        task, not the state (a goal, as in an evaluation episode): ``"auto"`` (the task's declaration for the tasks of
        :mod:`sb3_pnf.envs`, with its tied dimensions following their source — PointMaze's goal and achieved_goal),
        ``None`` (the model predicts every dimension) or a sequence of dimension indices
    :param dynamics: a (possibly fitted) :class:`EnsembleDynamics`, or a path to one saved with ``save``;
        ``None`` builds one from ``dynamics_kwargs``
    :param dynamics_kwargs: constructor arguments of :class:`EnsembleDynamics` (members, sizes, ...)
    :param dynamics_max_epochs: cap on the dynamics fitting epochs (None: early stopping only)
    :param termination_fn: name of a known termination function ("hopper", "walker2d"), a callable, None for no
        termination, or "auto" to pick it from the env id
    :param dataset_fraction: keep this contiguous prefix of the dataset
    :param clip_actions: clip dataset actions that leave the action space instead of raising
    :param precision: "fp32"; "bf16" to run the networks' matmuls under bfloat16 autocast (float32 master
        weights, optimiser states and losses: fast only on hardware with native bf16, it warns elsewhere); or "auto":
        bf16 where the device has it natively and it measures faster at this model's shapes, else fp32
        (:mod:`sb3_pnf.common.precision`). The choice is logged (``train/precision``) and saved with the model, so an
        "auto" model loads with the precision it chose
    :param stats_window_size: kept for SB3 compatibility
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: extra arguments of the policy (``net_arch``, ``n_critics``, ...)
    :param verbose: 0 silent, 1 info (fitting progress bar and log tables)
    :param seed: random seed
    :param device: "auto", "cpu" or "cuda"
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": COMBOPolicy}
    policy: COMBOPolicy

    def __init__(
        self,
        policy: str | type[COMBOPolicy],
        env: GymEnv | str,
        dataset: Any = None,
        learning_rate: float | Schedule = 3e-4,
        actor_learning_rate: float | Schedule = 1e-4,
        ent_coef_learning_rate: float | Schedule = 1e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        ent_coef: str | float = "auto",
        target_entropy: str | float = "auto",
        target_update_interval: int = 1,
        real_ratio: float = 0.5,
        cql_weight: float = 1.0,
        cql_n_actions: int = 10,
        cql_importance_sampling: bool = True,
        cql_temperature: float = 1.0,
        rho_s: str = "mix",
        deterministic_backup: bool = True,
        rollout_freq: int = 1000,
        rollout_batch_size: int = 50_000,
        rollout_length: int = 5,
        model_retain_rollouts: int = 5,
        rollout_obs_bound: float | None = None,
        rollout_task_dims: str | Sequence[int] | None = "auto",
        dynamics: EnsembleDynamics | str | None = None,
        dynamics_kwargs: dict[str, Any] | None = None,
        dynamics_max_epochs: int | None = None,
        termination_fn: str | Callable | None = "auto",
        dataset_fraction: float = 1.0,
        clip_actions: bool = False,
        precision: str = "fp32",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        self.actor_learning_rate = actor_learning_rate
        self.ent_coef_learning_rate = ent_coef_learning_rate
        self.real_ratio = real_ratio
        self.cql_weight = cql_weight
        self.cql_n_actions = cql_n_actions
        self.cql_importance_sampling = cql_importance_sampling
        self.cql_temperature = cql_temperature
        self.rho_s = rho_s
        self.deterministic_backup = deterministic_backup
        self.rollout_freq = rollout_freq
        self.rollout_batch_size = rollout_batch_size
        self.rollout_length = rollout_length
        self.model_retain_rollouts = model_retain_rollouts
        self.rollout_obs_bound = rollout_obs_bound
        self.rollout_task_dims = rollout_task_dims
        self.rollout_tied_dims: list[list[int]] = []  # filled from the task when rollout_task_dims is "auto"
        self.dynamics_kwargs = dict(dynamics_kwargs or {})
        self.dynamics_max_epochs = dynamics_max_epochs
        self.termination_fn = termination_fn
        self.dataset_fraction = dataset_fraction
        self.clip_actions = clip_actions
        self.precision = precision
        self.precision_reason = ""  # why "auto" chose self.precision (saved with the model)
        # Not pickled with the model (see _excluded_save_params): data and rollouts are rebuilt, never saved.
        self._dataset_source = dataset
        self._dynamics_source = dynamics
        self.dataset: OfflineDataset | None = None
        self.model_buffer: ModelRolloutBuffer | None = None
        self.dynamics: EnsembleDynamics | None = None
        self._validate_hyperparameters(batch_size, tau, gamma)
        if isinstance(getattr(env, "observation_space", None), spaces.Dict):
            raise ConfigurationError(
                "The env has Dict observations; COMBO's MlpPolicy needs a flat Box. Wrap the env with "
                "gymnasium.wrappers.FlattenObservation (datasets are flattened the same way) or build it with "
                "sb3_pnf.envs.make_env(task)."
            )

        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=1,  # offline: SB3's online replay buffer is never used, so keep it minimal
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=1,
            gradient_steps=1,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    def _validate_hyperparameters(self, batch_size: int, tau: float, gamma: float) -> None:
        """Reject bad settings before any work starts, saying what to change."""

        def require(ok: bool, message: str) -> None:
            if not ok:
                raise ConfigurationError(message)

        # Types first, so that a string or None is a ConfigurationError and never a TypeError of a comparison below.
        def is_number(value: Any) -> bool:
            return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)

        numbers = dict(tau=tau, gamma=gamma, real_ratio=self.real_ratio, cql_weight=self.cql_weight)
        numbers.update(cql_temperature=self.cql_temperature, dataset_fraction=self.dataset_fraction)
        if self.rollout_obs_bound is not None:
            numbers["rollout_obs_bound"] = self.rollout_obs_bound
        for name, value in numbers.items():
            require(is_number(value) and math.isfinite(value), f"{name} must be a finite number, got {value!r}.")
        for name in ("cql_n_actions", "rollout_freq", "rollout_batch_size", "rollout_length", "model_retain_rollouts"):
            value = getattr(self, name)
            require(is_number(value) and float(value).is_integer(), f"{name} must be a positive int, got {value!r}.")
        require(
            isinstance(batch_size, (int, np.integer)) and batch_size > 0,
            f"batch_size must be a positive int, got {batch_size}.",
        )
        require(0.0 <= self.real_ratio <= 1.0, f"real_ratio must be in [0, 1], got {self.real_ratio}.")
        require(0.0 < tau <= 1.0, f"tau must be in (0, 1], got {tau}.")
        require(0.0 <= gamma <= 1.0, f"gamma must be in [0, 1], got {gamma}.")
        require(self.cql_weight >= 0.0, f"cql_weight must be >= 0, got {self.cql_weight}.")
        require(self.cql_n_actions >= 1, f"cql_n_actions must be >= 1, got {self.cql_n_actions}.")
        require(self.cql_temperature > 0.0, f"cql_temperature must be > 0, got {self.cql_temperature}.")
        require(self.rho_s in RHO_S_CHOICES, f"rho_s must be one of {RHO_S_CHOICES}, got {self.rho_s!r}.")
        require(self.precision in PRECISIONS, f"precision must be one of {PRECISIONS}, got {self.precision!r}.")
        for name in ("rollout_freq", "rollout_batch_size", "rollout_length", "model_retain_rollouts"):
            value = getattr(self, name)
            require(isinstance(value, (int, np.integer)) and value >= 1, f"{name} must be a positive int, got {value}.")
        require(
            not (self.rho_s == "model" and self.real_ratio >= 1.0),
            "rho_s='model' pushes Q down on model states, but real_ratio=1 leaves none in the batch: "
            "use real_ratio < 1 or rho_s='mix'.",
        )
        require(0.0 < self.dataset_fraction <= 1.0, f"dataset_fraction must be in (0, 1], got {self.dataset_fraction}.")
        require(
            self.rollout_obs_bound is None or self.rollout_obs_bound > 0,
            f"rollout_obs_bound must be positive or None, got {self.rollout_obs_bound}.",
        )

    def _validate_sb3_hyperparameters(self) -> None:
        """Check the settings SB3's constructor stores (learning rates, α, target entropy) before they are used."""
        for name in ("learning_rate", "actor_learning_rate", "ent_coef_learning_rate"):
            value = getattr(self, name)
            if not callable(value) and not (
                isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and 0.0 <= value < math.inf
            ):
                raise ConfigurationError(f"{name} must be a number >= 0 or a schedule (callable), got {value!r}.")
        ent_coef = self.ent_coef
        if isinstance(ent_coef, str):
            value = ent_coef[len("auto_") :] if ent_coef.startswith("auto_") else ("1.0" if ent_coef == "auto" else "")
            try:
                ent_coef = float(value)
            except ValueError:
                ent_coef = math.nan
        if not (isinstance(ent_coef, (int, float, np.number)) and 0.0 < ent_coef < math.inf):
            raise ConfigurationError(f"ent_coef must be 'auto', 'auto_<init>' or a float > 0, got {self.ent_coef!r}.")
        target = self.target_entropy
        if target != "auto" and not (isinstance(target, (int, float, np.number)) and math.isfinite(target)):
            raise ConfigurationError(f"target_entropy must be 'auto' or a finite float, got {target!r}.")
        interval = self.target_update_interval
        if not (isinstance(interval, (int, np.integer)) and not isinstance(interval, bool) and interval >= 1):
            raise ConfigurationError(f"target_update_interval must be a positive int, got {interval!r}.")

    def _setup_model(self) -> None:
        self._validate_sb3_hyperparameters()
        if not isinstance(self.observation_space, spaces.Box):
            raise DatasetError(
                f"COMBO needs a flat Box observation space, got {type(self.observation_space).__name__}. Wrap the env with "
                "gymnasium.wrappers.FlattenObservation or build it with sb3_pnf.envs.make_env(task)."
            )
        super()._setup_model()
        self.replay_buffer = None  # see buffer_size=1 above: offline training samples self.dataset instead
        self._resolve_precision()

        # Separate learning rates for actor / critic / alpha, as in the public COMBO implementations.
        self.actor_lr_schedule = FloatSchedule(self.actor_learning_rate)
        self.ent_coef_lr_schedule = FloatSchedule(self.ent_coef_learning_rate)
        update_learning_rate(self.actor.optimizer, self.actor_lr_schedule(1.0))
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.ent_coef_lr_schedule(1.0))

        obs_dim = int(np.prod(self.observation_space.shape))
        act_dim = int(np.prod(self.action_space.shape))
        self.dynamics = self._make_dynamics(obs_dim, act_dim)
        if self.dataset is not None and not isinstance(self.dataset, OfflineDataset):
            # COMBO.load(path, dataset=...): SB3's load sets the attribute itself before calling _setup_model.
            self._dataset_source, self.dataset = self.dataset, None
        if self._dataset_source is not None:
            self.set_dataset(self._dataset_source)
        self.model_buffer = ModelRolloutBuffer(
            self.rollout_batch_size * self.rollout_length * self.model_retain_rollouts, obs_dim, act_dim, self.device
        )
        self._stat_sums: dict[str, th.Tensor] = {}
        self._stat_count = 0
        self._rollout_stats: dict[str, float] = {}
        self._resolve_rollout_task_dims(obs_dim)

    def task_spec(self) -> TaskSpec | None:
        """
        The task of :mod:`sb3_pnf.envs` this model trains on, from the env's id (a task name, or a task's base env
        such as ``PointMaze_UMaze-v3``) and the dataset's name (see :func:`sb3_pnf.envs.find_task`); None when
        neither names one.
        """
        env_id = None
        if self.env is not None:
            env_spec = self.env.get_attr("spec")[0]
            env_id = env_spec.id if env_spec is not None else None
        return find_task(env_id, getattr(self, "_dataset_name", None))

    def _auto_task_spec(self, setting: str) -> TaskSpec | None:
        """
        :meth:`task_spec` for a setting left at ``"auto"``; warns (once) when the env is goal-conditioned (Dict
        observations under its wrappers) but names no task, because then every dimension, the goal included, is
        treated as the agent's state.
        """
        spec = self.task_spec()
        if spec is None and self.env is not None and not getattr(self, "_warned_no_task", False):
            with contextlib.suppress(Exception):  # an env whose unwrapped object cannot be reached: nothing to say
                inner = self.env.get_attr("unwrapped")[0].observation_space
                if isinstance(inner, spaces.Dict):
                    self._warned_no_task = True
                    warnings.warn(
                        f"{setting}='auto' found no task of sb3_pnf.envs for this goal-conditioned env (Dict "
                        "observations): PnF will perturb the goal and model rollouts will not hold it. Build the env "
                        "with sb3_pnf.envs.make_env(task) or pass a task's dataset name, or set perturb_mask / "
                        "tied_dims / rollout_task_dims explicitly.",
                        stacklevel=3,
                    )
        return spec

    def _resolve_rollout_task_dims(self, obs_dim: int) -> None:
        """``rollout_task_dims`` ("auto": the task's goal dims and ties) as index lists, saved with the model."""
        dims = self.rollout_task_dims
        if isinstance(dims, str):
            if dims != "auto":
                raise ConfigurationError(f"rollout_task_dims must be 'auto', None or dimension indices, got {dims!r}.")
            spec = self._auto_task_spec("rollout_task_dims")
            dims = list(spec.fixed_dims) if spec is not None else []
            # Saved with the model (a plain list), so a loaded model keeps them without its env.
            self.rollout_tied_dims = [list(tie) for tie in spec.tied_dims] if spec is not None else []
        dims = [int(d) for d in (dims or [])]
        if any(not 0 <= d < obs_dim for d in dims):
            raise ConfigurationError(f"rollout_task_dims {dims} are outside the {obs_dim} observation dimensions.")
        self.rollout_task_dims = dims

    def _resolve_termination_fn(self) -> str | Callable | None:
        """'auto' -> the family of the env id when a termination function is known for it, else none."""
        if self.termination_fn != "auto":
            return self.termination_fn
        env_id = None
        if self.env is not None:
            spec = self.env.get_attr("spec")[0]
            env_id = spec.id if spec is not None else None
        if env_id is None:
            return None
        try:
            get_termination_fn(env_id)
        except ValueError:
            return None
        return env_id

    def _make_dynamics(self, obs_dim: int, act_dim: int) -> EnsembleDynamics:
        source = self._dynamics_source
        if isinstance(source, str):
            source = EnsembleDynamics.load(source, device=self.device)
        if isinstance(source, EnsembleDynamics):
            config = source.config
            if (config["obs_dim"], config["act_dim"]) != (obs_dim, act_dim):
                raise ConfigurationError(
                    f"The given dynamics model predicts obs_dim={config['obs_dim']}, act_dim={config['act_dim']} but the env "
                    f"has obs_dim={obs_dim}, act_dim={act_dim}. Fit a dynamics model on this env's dataset."
                )
            # Remember its architecture so that `load` rebuilds the same module before loading its weights.
            self.dynamics_kwargs = {k: v for k, v in config.items() if k not in ("obs_dim", "act_dim", "device")}
            self._dynamics_source = None
            return source.to(self.device)
        kwargs = dict(self.dynamics_kwargs)
        kwargs.setdefault("termination_fn", self._resolve_termination_fn())
        self.dynamics_kwargs = kwargs
        try:
            return EnsembleDynamics(obs_dim, act_dim, device=self.device, **kwargs)
        except (TypeError, ValueError) as exc:  # unknown or out-of-range dynamics_kwargs / termination_fn
            raise ConfigurationError(f"Bad dynamics_kwargs or termination_fn: {exc}") from exc

    def set_dataset(self, dataset: Any) -> None:
        """Load and validate a dataset (any supported source) and put it on the training device."""
        # A dataset named by its task (or a Minari / D4RL id of one) tells the task when the env's id does not.
        name = getattr(getattr(dataset, "spec", None), "dataset_id", None) if not isinstance(dataset, str) else dataset
        self._dataset_name = name if isinstance(name, str) else None
        self.dataset = make_offline_dataset(
            dataset,
            self.observation_space,
            self.action_space,
            device=self.device,
            dataset_fraction=self.dataset_fraction,
            clip_actions=self.clip_actions,
        )
        self._dataset_source = None

    def _excluded_save_params(self) -> list[str]:
        # Datasets and rollouts are data, not model state: never pickled. The dynamics' weights go through
        # _get_torch_save_params like every other network.
        return [
            *super()._excluded_save_params(),
            "dataset",
            "model_buffer",
            "dynamics",
            "_dataset_source",
            "_dynamics_source",
            "_stat_sums",
            "_continue_run",  # set by set_training_state (loading a checkpoint), never saved
            "_dataset_name",  # only used to resolve the task's dims, which are saved resolved
            "_warned_no_task",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "dynamics"], variables

    # ------------------------------------------------------------------ helpers
    def _autocast(self) -> contextlib.AbstractContextManager:
        """bfloat16 autocast for the networks' matmuls when precision='bf16' (weights and losses stay float32)."""
        if self.precision == "bf16":
            return th.autocast(device_type=self.device.type, dtype=th.bfloat16)
        return contextlib.nullcontext()

    def _resolve_precision(self) -> None:
        """
        Turn ``precision`` into the one the model runs in: "auto" becomes "fp32" or "bf16" (see
        :func:`~sb3_pnf.common.precision.choose_precision`), an explicit "bf16" on a device without native bf16 warns
        once. A loaded model comes back with the precision it chose and keeps it.
        """
        requested = self.precision
        capability = detect_capability(self.device)
        timings = self._time_precisions() if requested == "auto" and capability.native_bf16 else None
        self.precision, reason = choose_precision(requested, capability, timings)
        if requested == "auto":
            self.precision_reason = reason
            if self.verbose >= 1:
                print(f"precision: {self.precision} ({reason})")
        elif self.precision == "bf16":
            warn_emulated_bf16(capability)

    def _time_precisions(self, repeats: int = 3) -> dict[str, float]:
        """
        Seconds of one critic forward and backward at the critic update's shape (the bulk of a gradient step), in
        fp32 and under bf16 autocast, alternated; the best of ``repeats`` each after a warm-up. Random inputs from a
        private generator (the global RNG streams, hence seeded runs, are untouched); no gradient is stored.
        """
        n_real = round(self.batch_size * self.real_ratio)
        n_cql = self.batch_size - n_real if self.rho_s == "model" else self.batch_size
        rows = self.batch_size + 3 * self.cql_n_actions * n_cql
        generator = th.Generator(device=self.device).manual_seed(0)
        obs_dim, act_dim = int(np.prod(self.observation_space.shape)), int(np.prod(self.action_space.shape))
        obs = th.randn(rows, obs_dim, device=self.device, generator=generator)
        actions = th.rand(rows, act_dim, device=self.device, generator=generator) * 2.0 - 1.0
        params = list(self.critic.parameters())

        def critic_pass(dtype: th.dtype | None) -> float:
            start = time.perf_counter()
            autocast = th.autocast(self.device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()
            with autocast:
                q = self.critic.q_values(obs, actions).float()
            th.autograd.grad(q.square().mean(), params)
            if self.device.type == "cuda":
                th.cuda.synchronize(self.device)
            return time.perf_counter() - start

        samples: dict[str, list[float]] = {"fp32": [], "bf16": []}
        for i in range(repeats + 1):
            for name, dtype in (("fp32", None), ("bf16", th.bfloat16)):
                seconds = critic_pass(dtype)
                if i > 0:  # the first round warms both up
                    samples[name].append(seconds)
        return {name: min(values) for name, values in samples.items()}

    def _update_learning_rate(self, optimizers: Any = None) -> None:
        progress = self._current_progress_remaining
        update_learning_rate(self.critic.optimizer, self.lr_schedule(progress))
        update_learning_rate(self.actor.optimizer, self.actor_lr_schedule(progress))
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.ent_coef_lr_schedule(progress))

    def _accumulate(self, **stats: th.Tensor) -> None:
        """Sum per-step statistics as device tensors; they are read (one host sync) only when logs are dumped."""
        for key, value in stats.items():
            value = value.detach().float()
            self._stat_sums[key] = self._stat_sums[key] + value if key in self._stat_sums else value.clone()
        self._stat_count += 1

    def policy_q_value(self, states: th.Tensor) -> th.Tensor:
        """
        Q(s, π(s)): the mean of the critic ensemble at the policy's reparameterised action, (N,). Differentiable in
        ``s`` (through π's action): PnF's Q-gradient steps use it.
        """
        actions, _ = self.policy.action_log_prob(states)
        return self.critic.q_values(states, actions).mean(dim=0).squeeze(-1)

    def state_uncertainty(self, states: th.Tensor, kind: str = "max_deviation", members: str = "all") -> th.Tensor:
        """The dynamics' uncertainty u(s) at (s, π's deterministic action), (N,) (see ``EnsembleDynamics.uncertainty``)."""
        assert self.dynamics is not None
        return self.dynamics.uncertainty(states, self.actor(states, deterministic=True), kind=kind, members=members)

    # ------------------------------------------------------------------ the COMBO loss
    def _sample_batch(self) -> tuple[TransitionBatch, int]:
        """Mixed batch: ``real_ratio`` of it from the dataset, the rest from the model rollout buffer."""
        assert self.dataset is not None and self.model_buffer is not None
        n_real = round(self.batch_size * self.real_ratio)
        n_model = self.batch_size - n_real
        if n_model == 0:
            return self.dataset.sample(n_real), n_real
        model = self.model_buffer.sample(n_model)
        if n_real == 0:
            return model, 0
        real = self.dataset.sample(n_real)
        return TransitionBatch(*(th.cat([r, m], dim=0) for r, m in zip(real, model))), n_real

    def _gradient_step(self) -> None:
        """One COMBO update: α, critics (TD + CQL), actor, target networks."""
        batch, n_real = self._sample_batch()
        obs, actions, next_obs, rewards, dones = batch
        batch_size, act_dim = obs.shape[0], actions.shape[1]
        n_samples = self.cql_n_actions

        # --- 1. Entropy coefficient α (SAC): keep the policy's entropy near the target. Its loss is built here; its
        # gradient comes out of the actor's backward (step 4): the two graphs are disjoint (the α loss sees log π
        # detached, the actor loss sees α detached, at its value before this update), so one backward gives each
        # the gradient of its own loss, and the step uses the same α as an α update made first would.
        with self._autocast():
            mean_pi, log_std_pi = self.policy.action_dist_params(obs)
        actions_pi, log_prob_pi = self.policy.sample_action(mean_pi, log_std_pi)
        if self.ent_coef_optimizer is not None:
            ent_coef = th.exp(self.log_ent_coef.detach())
            ent_coef_loss = -(self.log_ent_coef * (log_prob_pi + self.target_entropy).detach()).mean()
        else:
            ent_coef = self.ent_coef_tensor
            ent_coef_loss = th.zeros((), device=self.device)

        # --- 2. Critic: TD target on the mixed batch.
        # States where the CQL term pushes Q down: the rollout part of the batch ("model") or all of it ("mix").
        cql_rows = slice(n_real, None) if self.rho_s == "model" else slice(None)
        n_cql = batch_size - n_real if self.rho_s == "model" else batch_size

        def repeat(rows: th.Tensor) -> th.Tensor:  # each CQL state's row, N times in a row
            return rows[cql_rows].repeat_interleave(n_samples, dim=0)

        repeated_obs = repeat(obs)
        with th.no_grad():
            # Every action the critic update needs: a' ~ π(·|s'), and N samples of π(·|s) and of π(·|s'). The actor
            # network runs once per distinct state (s' here; s is step 1's pass, detached): the N samples of a state
            # share its mean and log-std and differ only by their noise.
            with self._autocast():
                next_mean, next_log_std = self.policy.action_dist_params(next_obs)
            mean_pi, log_std_pi = mean_pi.detach(), log_std_pi.detach()
            sampled, sampled_log_prob = self.policy.sample_action(
                th.cat([next_mean, repeat(mean_pi), repeat(next_mean)]),
                th.cat([next_log_std, repeat(log_std_pi), repeat(next_log_std)]),
            )
            next_actions, pi_actions, next_pi_actions = sampled.split([batch_size, n_cql * n_samples, n_cql * n_samples])
            next_log_prob, pi_log_prob, next_pi_log_prob = sampled_log_prob.split(
                [batch_size, n_cql * n_samples, n_cql * n_samples]
            )
            with self._autocast():
                next_q = self.critic_target.q_values(next_obs, next_actions).float().min(dim=0).values
            if not self.deterministic_backup:
                next_q = next_q - ent_coef * next_log_prob
            target_q = rewards + (1.0 - dones) * self.gamma * next_q
        random_actions = th.rand(n_cql * n_samples, act_dim, device=self.device) * 2.0 - 1.0

        # All critic evaluations of the step in one batched pass: the batch's (s, a), then for each CQL state
        # N uniform actions, N actions of π(·|s) and N actions of π(·|s') — all evaluated at s, as CQL does.
        with self._autocast():
            q_all = self.critic.q_values(
                th.cat([obs, repeated_obs, repeated_obs, repeated_obs]),
                th.cat([actions, random_actions, pi_actions, next_pi_actions]),
            ).float()  # (n_critics, batch_size + 3 N n_cql, 1)
        q_data = q_all[:, :batch_size]
        q_random, q_pi, q_next_pi = (
            q.reshape(-1, n_cql, n_samples) for q in q_all[:, batch_size:].split(n_cql * n_samples, dim=1)
        )
        td_loss = F.mse_loss(q_data, target_q.unsqueeze(0).expand_as(q_data), reduction="none").mean(dim=(1, 2))

        # --- 3. CQL term: push Q down on a soft maximum over sampled actions, up on the dataset's actions.
        if self.cql_importance_sampling:
            # Importance weights of the proposals: uniform density (1/2)^|A| on [-1, 1]^|A|, π's own log-probs.
            q_random = q_random - act_dim * math.log(0.5)
            q_pi = q_pi - pi_log_prob.reshape(1, n_cql, n_samples)
            q_next_pi = q_next_pi - next_pi_log_prob.reshape(1, n_cql, n_samples)
        sampled_q = th.cat([q_random, q_pi, q_next_pi], dim=2)  # (n_critics, n_cql, 3N)
        temperature = self.cql_temperature
        push_down = (th.logsumexp(sampled_q / temperature, dim=2) * temperature).mean(dim=1)
        # Push up on dataset pairs only (the real part of the batch). With real_ratio=0 there are none.
        push_up = q_data[:, :n_real].mean(dim=(1, 2)) if n_real > 0 else th.zeros_like(push_down)
        cql_loss = self.cql_weight * (push_down - push_up)
        critic_loss = (td_loss + cql_loss).sum()  # one loss per critic, summed: each critic gets its own gradient

        self.critic.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic.optimizer.step()

        # --- 4. Actor: maximise min_i Q_i(s, π(s)) - α log π(s), with the updated critics. The backward asks for
        # the actor's and α's gradients only, so that it computes no critic weight gradients to throw away.
        with self._autocast():
            q_pi_actor = self.critic.q_values(obs, actions_pi).float().min(dim=0).values
        actor_loss = (ent_coef * log_prob_pi - q_pi_actor).mean()
        self.actor.optimizer.zero_grad(set_to_none=True)
        trained = list(self.actor.parameters())
        if self.ent_coef_optimizer is not None:
            self.ent_coef_optimizer.zero_grad(set_to_none=True)
            trained.append(self.log_ent_coef)
        (actor_loss + ent_coef_loss).backward(inputs=trained)
        self.actor.optimizer.step()
        if self.ent_coef_optimizer is not None:
            self.ent_coef_optimizer.step()

        # --- 5. Target critics: Polyak averaging.
        self._n_updates += 1
        if self._n_updates % self.target_update_interval == 0:
            with th.no_grad():
                target_params = list(self.critic_target.parameters())
                th._foreach_lerp_(target_params, list(self.critic.parameters()), self.tau)

        self._accumulate(
            actor_loss=actor_loss,
            critic_loss=critic_loss / q_all.shape[0],
            td_loss=td_loss.mean(),
            cql_loss=cql_loss.mean(),
            cql_push_down=push_down.mean(),
            dataset_q=push_up.mean(),
            ent_coef=ent_coef.reshape(()),
            ent_coef_loss=ent_coef_loss,
            entropy=-log_prob_pi.mean(),
            q_target=target_q.mean(),
        )

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` COMBO updates (SB3's signature; ``batch_size`` is ``self.batch_size``)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate()
        for _ in range(gradient_steps):
            self._gradient_step()

    # ------------------------------------------------------------------ model rollouts
    def fit_dynamics(self, max_epochs: int | None = None, progress_bar: bool | None = None) -> dict[str, Any]:
        """Fit the dynamics ensemble on the dataset (holdout early stopping, elites). Returns the fitting history."""
        if self.dataset is None:
            raise DatasetError("No dataset: pass dataset= to the constructor or call set_dataset() before fitting.")
        assert self.dynamics is not None
        # Per-epoch dynamics curves go to the file outputs (csv, tensorboard, ...); the console gets the progress
        # bar and one summary instead of a table per epoch.
        logger = getattr(self, "_logger", None)
        if logger is not None:
            logger = Logger(logger.dir, [f for f in logger.output_formats if not isinstance(f, HumanOutputFormat)])
        history = self.dynamics.fit(
            self.dataset.observations,
            self.dataset.actions,
            self.dataset.next_observations,
            self.dataset.rewards,
            max_epochs=max_epochs if max_epochs is not None else self.dynamics_max_epochs,
            progress_bar=self.verbose >= 1 if progress_bar is None else progress_bar,
            logger=logger,
        )
        if self.verbose >= 1:
            print(
                f"Dynamics fitted in {history['epochs']} epochs ({history['fit_time_s']:.1f} s): holdout MSE "
                f"{history['holdout_mse'][-1]:.4g}, elites {history['elites']}"
            )
        return history

    def _rollout_start_states(self, n: int) -> th.Tensor:
        """States the branched rollouts start from: dataset states (COMBOPnF replaces some by unseen ones)."""
        assert self.dataset is not None
        return self.dataset.sample_observations(n)

    def model_env(self) -> ModelEnv:
        """The dynamics as a batched env with this model's rollout settings (``rollout_obs_bound``, precision)."""
        assert self.dynamics is not None
        return ModelEnv(
            self.dynamics,
            obs_bound=self.rollout_obs_bound,
            autocast=self._autocast,
            task_dims=self.rollout_task_dims,
            tied_dims=[tuple(tie) for tie in self.rollout_tied_dims],
        )

    def model_rollout(self, start_obs: th.Tensor, horizon: int) -> Iterator[ModelStep]:
        """Branched model rollouts with the current (stochastic) policy: the steps of :meth:`ModelEnv.rollout`."""
        return self.model_env().rollout(start_obs, horizon, self._rollout_actions)

    def _rollout_actions(self, obs: th.Tensor) -> th.Tensor:
        actions, _ = self.policy.action_log_prob(obs)
        return actions

    @th.no_grad()
    def rollout(self) -> dict[str, float]:
        """Branched model rollouts of ``rollout_length`` steps with the current policy into the rollout buffer."""
        assert self.dynamics is not None and self.model_buffer is not None
        start = time.perf_counter()
        self.policy.set_training_mode(False)
        obs = self._rollout_start_states(self.rollout_batch_size)
        if not bool(th.isfinite(obs).all()):  # one host sync per rollout
            raise DivergenceError(
                f"rollout start states contain NaN or inf at gradient step {self.num_timesteps} (PnF perturbations or "
                "Q-gradients diverged). Lower delta_max or the learning rates; resume from the last good checkpoint."
            )
        added = th.zeros((), device=self.device)
        dropped = th.zeros((), device=self.device)
        terminated_count = th.zeros((), device=self.device)
        reward_sum = th.zeros((), device=self.device)
        for step in self.model_rollout(obs, self.rollout_length):
            self.model_buffer.add(step.obs, step.actions, step.rewards, step.next_obs, step.terminated.float())
            added += step.obs.shape[0]
            dropped += step.n_dropped
            terminated_count += step.terminated.sum()
            reward_sum += step.rewards.sum()
        self.policy.set_training_mode(True)
        n_added = float(added)
        self._rollout_stats = {
            "rollout/num_transitions": n_added,
            "rollout/dropped_states": float(dropped),
            "rollout/terminal_rate": float(terminated_count) / max(n_added, 1.0),
            "rollout/reward_mean": float(reward_sum) / max(n_added, 1.0),
            "rollout/buffer_size": float(len(self.model_buffer)),
            "rollout/time_s": time.perf_counter() - start,
        }
        return self._rollout_stats

    # ------------------------------------------------------------------ the offline learn loop
    def learn(
        self: SelfCOMBO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "COMBO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCOMBO:
        """
        Train for ``total_timesteps`` gradient steps.

        :param total_timesteps: number of gradient steps
        :param callback: SB3 callback(s): ``on_step`` is called once per gradient step
        :param log_interval: gradient steps between two log dumps
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: start counting from 0 (False continues a loaded or earlier run)
        :param progress_bar: tqdm/rich progress bar over the gradient steps
        """
        if self.dataset is None:
            raise DatasetError(
                "COMBO.learn needs a dataset: pass dataset=... to the constructor (or to COMBO.load), or call set_dataset()."
            )
        if not isinstance(total_timesteps, (int, np.integer)) or total_timesteps < 0:
            raise ConfigurationError(f"total_timesteps must be a non-negative int, got {total_timesteps!r}.")
        if getattr(self, "_continue_run", False):
            # Loaded from a checkpoint (sb3_pnf.training.checkpoints, the zoo's -i): total_timesteps is the run's budget;
            # the step counter, lr schedules, rollout schedule, α and RNG streams go on from the checkpoint.
            self._continue_run = False
            if reset_num_timesteps:
                total_timesteps, reset_num_timesteps = max(total_timesteps - self.num_timesteps, 0), False
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert self.dynamics is not None and self.model_buffer is not None
        # real_ratio=1 trains on the dataset alone (model-free CQL): no model to fit, no rollouts to make.
        uses_model = self.real_ratio < 1.0
        if uses_model and not self.dynamics.is_fitted:
            self.fit_dynamics()

        callback.on_training_start(locals(), globals())
        self._last_dump_time = time.perf_counter()
        self._last_dump_step = self.num_timesteps
        while self.num_timesteps < total_timesteps:
            if self.num_timesteps % self.rollout_freq == 0:
                self._check_divergence()  # a NaN loss or Q-value never reaches a rollout or a checkpoint
            # A new rollout every rollout_freq steps, and whenever the buffer is empty (fresh or resumed runs).
            if uses_model and (len(self.model_buffer) == 0 or self.num_timesteps % self.rollout_freq == 0):
                callback.on_rollout_start()
                self.rollout()
                callback.on_rollout_end()
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval > 0 and self.num_timesteps % log_interval == 0:
                self.dump_logs()
        if self._stat_count > 0:
            self.dump_logs()
        callback.on_training_end()
        return self

    def _check_divergence(self) -> None:
        """Raise :class:`DivergenceError` if an accumulated loss or Q-value statistic is NaN or inf (one host sync)."""
        if self._stat_count == 0:
            return
        keys = list(self._stat_sums)
        finite = th.stack([th.isfinite(self._stat_sums[k]) for k in keys]).cpu().tolist()
        bad = [key for key, ok in zip(keys, finite) if not ok]
        if bad:
            raise DivergenceError(
                f"train/{bad[0]} became NaN or inf between gradient steps {getattr(self, '_last_dump_step', 0)} and "
                f"{self.num_timesteps} (non-finite: {bad}). Lower the learning rates, raise cql_weight or set "
                "rollout_obs_bound; resume from the last good checkpoint."
            )

    def dump_logs(self) -> None:
        """Write the averaged training statistics (one host sync) and raise if any diverged."""
        now = time.perf_counter()
        steps = self.num_timesteps - getattr(self, "_last_dump_step", 0)
        elapsed = max(now - getattr(self, "_last_dump_time", now), 1e-9)
        if self._stat_count > 0:
            keys = list(self._stat_sums)
            values = (th.stack([self._stat_sums[k] for k in keys]) / self._stat_count).cpu().tolist()
            for key, value in zip(keys, values):
                if not math.isfinite(value):
                    raise DivergenceError(
                        f"train/{key} became {value} at gradient step {self.num_timesteps}. Lower the learning rates, "
                        "raise cql_weight or set rollout_obs_bound; resume from the last good checkpoint."
                    )
                self.logger.record(f"train/{key}", value)
        for key, value in self._rollout_stats.items():
            self.logger.record(key, value)
        self.logger.record("train/n_updates", self._n_updates)
        self.logger.record("train/precision", self.precision, exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps)
        self.logger.record("time/steps_per_s", steps / elapsed)
        self.logger.record("time/time_elapsed", int((time.time_ns() - self.start_time) / 1e9))
        self.logger.dump(step=self.num_timesteps)
        self._stat_sums, self._stat_count = {}, 0
        self._last_dump_time, self._last_dump_step = now, self.num_timesteps

    # ------------------------------------------------------------------ training state (checkpoints)
    def check_finite(self) -> None:
        """
        Raise :class:`DivergenceError` if an accumulated loss / Q-value statistic, a network parameter or buffer
        (policy, critics, targets, dynamics) or the entropy coefficient is NaN or inf. One host synchronisation;
        called before every checkpoint, so a diverged model is never written.
        """
        self._check_divergence()
        named: list[tuple[str, th.Tensor]] = []
        for owner in ("policy", "dynamics"):
            module = getattr(self, owner, None)
            if isinstance(module, th.nn.Module):
                named += [(f"{owner}.{n}", t) for n, t in module.named_parameters()]
                named += [(f"{owner}.{n}", t) for n, t in module.named_buffers() if t.is_floating_point()]
        log_ent_coef = getattr(self, "log_ent_coef", None)  # only with a learnt α (ent_coef="auto")
        if isinstance(log_ent_coef, th.Tensor):
            named.append(("log_ent_coef", log_ent_coef))
        finite = th.stack([th.isfinite(t.detach()).all() for _, t in named])
        if bool(finite.all()):
            return
        bad = [name for (name, _), ok in zip(named, finite.cpu().tolist()) if not ok]
        raise DivergenceError(
            f"{bad[0]} contains NaN or inf at gradient step {self.num_timesteps} (non-finite: {bad[:5]}"
            f"{' ...' if len(bad) > 5 else ''}). No checkpoint was written; the previous ones are kept. Lower the learning "
            "rates, raise cql_weight or set rollout_obs_bound, and resume from "
            "sb3_pnf.common.checkpoint.latest_checkpoint(folder)."
        )

    def get_training_state(self, include_rollout_buffer: bool = True) -> dict[str, Any]:
        """
        What a checkpoint stores besides the model zip so that a resumed run repeats the original one: the step
        counters and learning progress, the statistics accumulated since the last log dump, the last rollout's
        statistics, the global RNG states, a fingerprint of the dataset and (optionally) the rollout buffer.

        :param include_rollout_buffer: include the rollout buffer (``buffer size * (2 obs_dim + act_dim + 2) * 4``
            bytes); without it the resumed run starts with a fresh rollout
        :return: tensors (on the CPU), numbers, strings, lists and dicts: loadable with ``torch.load(weights_only=True)``
        """
        buffer = self.model_buffer
        return {
            "num_timesteps": int(self.num_timesteps),
            "n_updates": int(self._n_updates),
            "total_timesteps": int(self._total_timesteps),
            "progress_remaining": float(self._current_progress_remaining),
            "rng": get_rng_states(),
            "stat_sums": {k: v.detach().cpu().clone() for k, v in self._stat_sums.items()},
            "stat_count": int(self._stat_count),
            "last_dump_step": int(getattr(self, "_last_dump_step", self.num_timesteps)),
            "rollout_stats": {k: float(v) for k, v in self._rollout_stats.items()},
            "rollout_buffer": buffer.get_state() if include_rollout_buffer and buffer is not None else None,
            "dataset": _dataset_fingerprint(self.dataset),
        }

    def set_training_state(self, state: dict[str, Any]) -> None:
        """
        Restore :meth:`get_training_state`'s output (the RNG states included) and mark the model so that the next
        ``learn(total_timesteps)`` continues the run up to ``total_timesteps``.
        """
        self.num_timesteps = state["num_timesteps"]
        self._n_updates = state["n_updates"]
        self._total_timesteps = state["total_timesteps"]
        self._current_progress_remaining = state["progress_remaining"]
        self._stat_sums = {k: v.to(self.device) for k, v in state["stat_sums"].items()}
        self._stat_count = state["stat_count"]
        self._last_dump_step = state["last_dump_step"]
        self._rollout_stats = dict(state["rollout_stats"])
        if state["rollout_buffer"] is not None and self.model_buffer is not None:
            self.model_buffer.set_state(state["rollout_buffer"])
        saved_data, current = state.get("dataset"), _dataset_fingerprint(self.dataset)
        if saved_data is not None and current is not None and saved_data != current:
            warnings.warn(
                f"The dataset given to resume differs from the one the checkpoint was trained on ({current} vs {saved_data}): "
                "the run continues on the new data."
            )
        set_rng_states(state["rng"])
        self._continue_run = True

    # ------------------------------------------------------------------ SB3 plumbing
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfCOMBO],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfCOMBO:
        """
        SB3's ``load``, after checking the file: a truncated or corrupt file, or a zip of another algorithm, raises
        :class:`~sb3_pnf.common.errors.CheckpointError` before anything is unpickled. A checkpoint (written by
        :func:`sb3_pnf.training.checkpoints.save_checkpoint`) also gets its training state back
        (:meth:`set_training_state`): the next ``learn(total_timesteps)`` continues its run up to ``total_timesteps``
        (as the zoo's ``-i`` does). Pass ``dataset=...`` to train. Model zips are pickles: load only files you trust.
        """
        manifest = cls._check_model_file(path)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if manifest is not None:
            model.set_training_state(checkpoint.read_training_state(path))  # type: ignore[arg-type]
        return model

    @classmethod
    def _check_model_file(cls, path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any] | None:
        """
        Refuse, before SB3 unpickles anything, a file that ``cls.load`` cannot use (a file object passes unchecked).

        :return: the verified manifest when the file is a checkpoint, else None
        """
        if not isinstance(path, (str, os.PathLike)):
            return None
        model_file = checkpoint.read_model_file(path)
        if model_file.algorithm is None:
            policy = model_file.data.get("policy_class", {})
            origin = policy.get("__module__", "unknown") if isinstance(policy, dict) else "unknown"
            raise CheckpointError(
                f"'{model_file.path}' was saved by another algorithm (its policy comes from {origin!r}), not by "
                f"{cls.__name__}: load it with that algorithm's load() (e.g. stable_baselines3.SAC.load), or train a "
                "COMBO / COMBOPnF model."
            )
        saved = model_file.algorithm.rpartition(":")[2]
        if saved != cls.__qualname__:
            also = ""
            if model_file.is_checkpoint:
                also = " or sb3_pnf.training.checkpoints.load_checkpoint (which picks the class)"
            raise CheckpointError(
                f"'{model_file.path}' was saved by {saved}, not {cls.__name__}: load it with {saved}.load{also}."
            )
        return checkpoint.verify_checkpoint(model_file.path) if model_file.is_checkpoint else None

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save`` plus an entry naming the class (so ``load`` knows the algorithm of any file), made atomic: the
        zip is written to a temporary file in the same folder and moved into place, so a kill during a save never
        leaves a truncated file where a valid model was (or is expected).
        """
        if isinstance(path, io.BufferedIOBase):
            buffer = io.BytesIO()
            self._save_zip(buffer, exclude, include)
            path.write(buffer.getvalue())
            return
        final = pathlib.Path(path)
        if final.suffix == "":
            final = final.with_suffix(".zip")  # SB3's own convention
        with atomic_path(final) as tmp:
            self._save_zip(tmp, exclude, include)

    def _save_zip(
        self, target: pathlib.Path | io.BytesIO, exclude: Iterable[str] | None, include: Iterable[str] | None
    ) -> None:
        super().save(target, exclude=exclude, include=include)
        checkpoint.write_class_entry(target, checkpoint.class_name(type(self)))

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        # OffPolicyAlgorithm._setup_learn touches the online replay buffer; BaseAlgorithm's is all we need.
        return BaseAlgorithm._setup_learn(
            self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )


def _dataset_fingerprint(dataset: OfflineDataset | None) -> dict[str, Any] | None:
    """A cheap fingerprint of a dataset (sizes and sums), to notice a resume on other data."""
    if dataset is None:
        return None
    sums = th.stack([dataset.observations.double().sum(), dataset.actions.double().sum(), dataset.rewards.double().sum()])
    obs_sum, act_sum, reward_sum = sums.cpu().tolist()
    return {
        "n": len(dataset),
        "obs_dim": int(dataset.obs_dim),
        "act_dim": int(dataset.act_dim),
        "obs_sum": obs_sum,
        "act_sum": act_sum,
        "reward_sum": reward_sum,
    }
