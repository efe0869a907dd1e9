"""COMBO: Conservative Offline Model-Based policy optimisation (Yu et al., 2021) as a Stable-Baselines3 algorithm.

Read top to bottom:

1. ``__init__`` / ``_setup_model``: SAC's actor and a vectorised critic ensemble, the offline dataset on the device,
   a Gaussian dynamics ensemble and the model rollouts (:class:`~sb3_pnf.combo.rollouts.ModelRollouts`, with their
   FIFO buffer). No online replay buffer is allocated.
2. ``learn``: fit the dynamics (if not fitted yet), then one gradient step per ``num_timesteps``; every
   ``rollout_freq`` steps, branched rollouts of ``rollout_length`` steps start from ``rollout_batch_size`` dataset
   states. SB3 callbacks are driven exactly as SB3 drives them.
3. ``_gradient_step``: **the COMBO loss** — SAC's entropy, actor and TD losses on a batch mixing real
   (``real_ratio``) and model transitions, plus the CQL term

       beta * ( T * logsumexp_a Q(s, a) / T  over s ~ rho_s   -   E_{(s,a) ~ D} Q(s, a) ).

   Each term is a pure function of :mod:`sb3_pnf.combo.losses` (read the loss there, top to bottom); the step
   computes their inputs in fused network passes.

Its other jobs have rooms of their own in :mod:`sb3_pnf.combo`, components the class holds or calls by name:
``rollouts`` (:class:`~sb3_pnf.combo.rollouts.ModelRollouts`, held as ``self.rollouts``), ``validation``, ``task``,
``dynamics_setup``, ``precision`` (the autocast context, ``precision="auto"``), ``diagnostics`` (statistics, log dumps,
divergence checks) and ``persistence`` (model files, the checkpoint's training state). ``COMBO`` subclasses SAC alone,
and every SB3 method it overrides is written here (``_setup_model``, ``train``, ``learn``, ``_setup_learn``,
``_update_learning_rate``, ``dump_logs``, ``save``, ``load``, ``_excluded_save_params``, ``_get_torch_save_params``),
delegating to its room. Defaults follow the public COMBO implementations (OfflineRL-Kit): see docs/algorithms/combo.md.
"""

from __future__ import annotations

import contextlib
import io
import os
import pathlib
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, update_learning_rate

from sb3_pnf.combo import diagnostics, losses, persistence
from sb3_pnf.combo.buffers import ModelRolloutBuffer
from sb3_pnf.combo.dynamics_setup import fit_on_dataset, make_dynamics
from sb3_pnf.combo.policies import COMBOPolicy
from sb3_pnf.combo.precision import autocast, critic_update_rows, resolve_precision, time_critic_pass
from sb3_pnf.combo.rollouts import ModelRollouts
from sb3_pnf.combo.task import (
    find_model_task,
    resolve_reward_fn,
    resolve_rollout_task_dims,
    resolve_termination_fn,
    warn_no_task,
)
from sb3_pnf.combo.validation import (
    RHO_S_CHOICES,
    check_flat_observations,
    check_hyperparameters,
    check_sb3_hyperparameters,
)
from sb3_pnf.common import checkpoint
from sb3_pnf.common.errors import ConfigurationError, DatasetError
from sb3_pnf.common.rng import get_rng_states, set_rng_states
from sb3_pnf.data.dataset import OfflineDataset, TransitionBatch, make_offline_dataset
from sb3_pnf.dynamics import EnsembleDynamics, ModelEnv, ModelStep, get_reward_fn
from sb3_pnf.envs.tasks import TaskSpec

SelfCOMBO = TypeVar("SelfCOMBO", bound="COMBO")

__all__ = ["COMBO", "RHO_S_CHOICES"]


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
    :param target_entropy: "auto" (``-|A|``, minus the action dimension) or a float
    :param target_update_interval: gradient steps between target updates
    :param real_ratio: fraction f of each batch drawn from the dataset (the rest from model rollouts)
    :param cql_weight: β, the weight of the CQL term
    :param cql_n_actions: actions sampled per state for each of uniform, ``π(·|s)`` and ``π(·|s')``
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
    :param rollout_obs_bound: model states with any ``|feature|`` above this are dropped (and counted); None keeps all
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
    :param reward_fn: the reward of model rollouts: None (default) the ensemble's learned reward, as COMBO; "auto"
        the task's known reward function where the task has one (PointMaze's sparse or dense goal reward of the
        predicted next state: :mod:`sb3_pnf.dynamics.reward`), the learned one elsewhere; a name of
        :data:`sb3_pnf.dynamics.REWARD_FNS`; or a callable ``fn(obs, act, next_obs) -> (N, 1)``. "auto" is
        resolved when the model is set up and saved as the name it chose. Dataset transitions keep their rewards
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
        reward_fn: str | Callable | None = None,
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
        self.reward_fn = reward_fn
        self.dataset_fraction = dataset_fraction
        self.clip_actions = clip_actions
        self.precision = precision
        self.precision_reason = ""  # why "auto" chose self.precision (saved with the model)
        # Not pickled with the model (see persistence.NOT_SAVED): data and rollouts are rebuilt, never saved.
        self._dataset_source = dataset
        self._dynamics_source = dynamics
        self.dataset: OfflineDataset | None = None
        self.model_buffer: ModelRolloutBuffer | None = None
        self.dynamics: EnsembleDynamics | None = None
        self._dataset_name: str | None = None  # set with the data (set_dataset): it may name the task
        self._warned_no_task = False  # see _auto_task_spec
        self._continue_run = False  # set by set_training_state: the next learn continues the checkpoint's run
        check_hyperparameters({**vars(self), "batch_size": batch_size, "tau": tau, "gamma": gamma})  # the settings above
        check_flat_observations(env)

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
    def _setup_model(self) -> None:
        check_sb3_hyperparameters(vars(self))
        if not isinstance(self.observation_space, spaces.Box):
            raise DatasetError(
                f"COMBO needs a flat Box observation space, got {type(self.observation_space).__name__}. Wrap the env with "
                "gymnasium.wrappers.FlattenObservation or build it with sb3_pnf.envs.make_env(task)."
            )
        super()._setup_model()
        self.replay_buffer = None  # see buffer_size=1 above: offline training samples self.dataset instead
        # "auto" becomes fp32 or bf16 (a loaded model comes back with the precision it chose: nothing is timed again).
        requested = self.precision
        self.precision, reason = resolve_precision(requested, self.device, self._time_precisions, self.verbose)
        if requested == "auto":
            self.precision_reason = reason

        # Separate learning rates for actor / critic / alpha, as in the public COMBO implementations.
        self.actor_lr_schedule = FloatSchedule(self.actor_learning_rate)
        self.ent_coef_lr_schedule = FloatSchedule(self.ent_coef_learning_rate)
        update_learning_rate(self.actor.optimizer, self.actor_lr_schedule(1.0))
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.ent_coef_lr_schedule(1.0))

        obs_dim = int(np.prod(self.observation_space.shape))
        act_dim = int(np.prod(self.action_space.shape))
        self.dynamics, self.dynamics_kwargs = make_dynamics(
            self._dynamics_source,
            obs_dim,
            act_dim,
            self.dynamics_kwargs,
            termination_fn=lambda: resolve_termination_fn(self.termination_fn, self.env),
            device=self.device,
        )
        self._dynamics_source = None
        if self.dataset is not None and not isinstance(self.dataset, OfflineDataset):
            # COMBO.load(path, dataset=...): SB3's load sets the attribute itself before calling _setup_model.
            self._dataset_source, self.dataset = self.dataset, None
        if self._dataset_source is not None:
            self.set_dataset(self._dataset_source)
        capacity = self.rollout_batch_size * self.rollout_length * self.model_retain_rollouts
        self.model_buffer = ModelRolloutBuffer(capacity, obs_dim, act_dim, self.device)
        # Looked up at every rollout, not bound now: a subclass's hook (COMBOPnF) and a hook replaced on the instance
        # both take effect
        self.rollouts = ModelRollouts(
            self.model_buffer,
            start_states=lambda n: self._rollout_start_states(n),
            action_fn=lambda obs: self.policy.action_log_prob(obs)[0],
        )
        self._stat_sums: dict[str, th.Tensor] = {}
        self._stat_count = 0
        self.rollout_task_dims, tied = resolve_rollout_task_dims(
            self.rollout_task_dims, obs_dim, lambda: self._auto_task_spec("rollout_task_dims")
        )
        if tied is not None:  # saved with the model (plain lists), so a loaded model keeps them without its env
            self.rollout_tied_dims = tied
        self.reward_fn = resolve_reward_fn(self.reward_fn, lambda: self._auto_task_spec("reward_fn"))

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

    # ------------------------------------------------------------------ helpers
    def _update_learning_rate(self, optimizers: Any = None) -> None:
        progress = self._current_progress_remaining
        update_learning_rate(self.critic.optimizer, self.lr_schedule(progress))
        update_learning_rate(self.actor.optimizer, self.actor_lr_schedule(progress))
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.ent_coef_lr_schedule(progress))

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

    # ------------------------------------------------------------------ precision (precision.py)
    def _autocast(self) -> contextlib.AbstractContextManager:
        """bfloat16 autocast for the networks' matmuls when precision='bf16' (weights and losses stay float32)."""
        return autocast(self.precision, self.device)

    def _time_precisions(self, repeats: int = 3) -> dict[str, float]:
        """fp32 and bf16 seconds of a critic pass at the critic update's shape (the bulk of a gradient step)."""
        rows = critic_update_rows(self.batch_size, self.real_ratio, self.rho_s, self.cql_n_actions)
        obs_dim, act_dim = int(np.prod(self.observation_space.shape)), int(np.prod(self.action_space.shape))
        return time_critic_pass(self.critic, rows, obs_dim, act_dim, self.device, repeats)

    # ------------------------------------------------------------------ the task (task.py)
    def task_spec(self) -> TaskSpec | None:
        """
        The task of :mod:`sb3_pnf.envs` this model trains on, from the env's id (a task name, or a task's base env
        such as ``PointMaze_UMaze-v3``) and the dataset's name (see :func:`sb3_pnf.envs.find_task`); None when
        neither names one.
        """
        return find_model_task(self.env, self._dataset_name)

    def _auto_task_spec(self, setting: str) -> TaskSpec | None:
        """:meth:`task_spec` for a setting left at ``"auto"``; warns once when a goal-conditioned env names no task."""
        spec = self.task_spec()
        if spec is None and not self._warned_no_task:
            self._warned_no_task = warn_no_task(self.env, setting)
        return spec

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
        """
        One COMBO update: α, critics (TD + CQL), actor, target networks. The loss of each is a function of
        :mod:`sb3_pnf.combo.losses`; this method computes their inputs in fused passes (the order of the updates and
        the α each loss uses are SB3 SAC's: see that module).
        """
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
            ent_coef_loss = losses.ent_coef_loss(self.log_ent_coef, log_prob_pi, self.target_entropy)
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
            target_q = losses.td_target(rewards, dones, next_q, next_log_prob, ent_coef, self.gamma, self.deterministic_backup)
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
        td_loss = losses.td_loss(q_data, target_q)

        # --- 3. CQL term: push Q down on a soft maximum over sampled actions, up on the dataset's actions (the
        # real part of the batch; with real_ratio=0 there are none).
        push_down = losses.cql_push_down(
            q_random,
            q_pi,
            q_next_pi,
            pi_log_prob.reshape(n_cql, n_samples),
            next_pi_log_prob.reshape(n_cql, n_samples),
            act_dim,
            self.cql_temperature,
            self.cql_importance_sampling,
        )
        push_up = losses.cql_push_up(q_data[:, :n_real])
        cql_loss = losses.cql_loss(push_down, push_up, self.cql_weight)
        critic_loss = (td_loss + cql_loss).sum()  # one loss per critic, summed: each critic gets its own gradient

        self.critic.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic.optimizer.step()

        # --- 4. Actor: maximise min_i Q_i(s, π(s)) - α log π(s), with the updated critics. The backward asks for
        # the actor's and α's gradients only, so that it computes no critic weight gradients to throw away.
        with self._autocast():
            q_pi_actor = self.critic.q_values(obs, actions_pi).float().min(dim=0).values
        actor_loss = losses.actor_loss(log_prob_pi, q_pi_actor, ent_coef)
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

    # ------------------------------------------------------------------ dynamics and model rollouts
    def fit_dynamics(
        self,
        max_epochs: int | None = None,
        progress_bar: bool | None = None,
        checkpoint: str | os.PathLike | None = None,
    ) -> dict[str, Any]:
        """
        Fit the dynamics ensemble on the dataset (holdout early stopping, elites).

        :param max_epochs: cap on epochs (default: ``dynamics_max_epochs``)
        :param progress_bar: show a bar over epochs (default: with ``verbose >= 1``)
        :param checkpoint: a file for the fit's state after every epoch, continued from when a fit of the same data,
            settings and seed was interrupted (:meth:`EnsembleDynamics.fit <sb3_pnf.dynamics.ensemble.EnsembleDynamics.fit>`)
        :return: the fitting history
        """
        if self.dataset is None:
            raise DatasetError("No dataset: pass dataset= to the constructor or call set_dataset() before fitting.")
        assert self.dynamics is not None
        return fit_on_dataset(
            self.dynamics,
            self.dataset,
            max_epochs=max_epochs if max_epochs is not None else self.dynamics_max_epochs,
            progress_bar=self.verbose >= 1 if progress_bar is None else progress_bar,
            logger=getattr(self, "_logger", None),
            verbose=self.verbose,
            checkpoint=checkpoint,
        )

    def _rollout_start_states(self, n: int) -> th.Tensor:
        """The start-state hook of the rollouts: dataset states (COMBOPnF replaces some by unseen ones)."""
        assert self.dataset is not None
        return self.dataset.sample_observations(n)

    def model_env(self) -> ModelEnv:
        """
        The dynamics as a batched env with this model's rollout settings (obs bound, task dims, reward, precision).

        Built at every rollout from the current attributes, so a replaced ``dynamics`` takes effect at once.
        """
        assert self.dynamics is not None
        return ModelEnv(
            self.dynamics,
            obs_bound=self.rollout_obs_bound,
            autocast=self._autocast,
            task_dims=self.rollout_task_dims,  # type: ignore[arg-type]
            tied_dims=[tuple(tie) for tie in self.rollout_tied_dims],  # type: ignore[misc]
            reward_fn=get_reward_fn(self.reward_fn),
        )

    def model_rollout(self, start_obs: th.Tensor, horizon: int) -> Iterator[ModelStep]:
        """Branched model rollouts with the current (stochastic) policy: the steps of :meth:`ModelEnv.rollout`."""
        return self.rollouts.steps(self.model_env(), start_obs, horizon)

    def rollout(self) -> dict[str, float]:
        """Branched model rollouts of ``rollout_length`` steps with the current policy into the rollout buffer."""
        # Evaluation mode from the start states on: COMBOPnF's start states already query the policy
        self.policy.set_training_mode(False)
        stats = self.rollouts.collect(self.model_env(), self.rollout_batch_size, self.rollout_length, self.num_timesteps)
        self.policy.set_training_mode(True)
        return stats

    @property
    def _rollout_stats(self) -> dict[str, float]:
        """The last rollout's statistics (logged with every dump); kept by :attr:`rollouts`."""
        return self.rollouts.stats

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
        if self._continue_run:  # loaded from a checkpoint: total_timesteps is the run's budget
            self._continue_run = False
            total_timesteps, reset_num_timesteps = persistence.continued_budget(
                total_timesteps, reset_num_timesteps, self.num_timesteps
            )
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

    # ------------------------------------------------------------------ statistics and logs (diagnostics.py)
    def _accumulate(self, **stats: th.Tensor) -> None:
        """Sum per-step statistics as device tensors; they are read (one host sync) only when logs are dumped."""
        diagnostics.accumulate(self._stat_sums, stats)
        self._stat_count += 1

    def dump_logs(self) -> None:
        """
        SB3's log dump: the training statistics averaged since the last dump (one host sync; a NaN or inf raises
        :class:`~sb3_pnf.common.errors.DivergenceError`), the last rollout's statistics, the precision and the step rate.
        """
        now = time.perf_counter()
        steps = self.num_timesteps - getattr(self, "_last_dump_step", 0)
        elapsed = max(now - getattr(self, "_last_dump_time", now), 1e-9)
        records = {
            **diagnostics.averages(self._stat_sums, self._stat_count, self.num_timesteps),
            **self.rollouts.stats,
            "train/n_updates": self._n_updates,
            "train/precision": self.precision,
            "time/total_timesteps": self.num_timesteps,
            "time/steps_per_s": steps / elapsed,
            "time/time_elapsed": int((time.time_ns() - self.start_time) / 1e9),
        }
        diagnostics.dump(self.logger, records, self.num_timesteps)
        self._stat_sums, self._stat_count = {}, 0
        self._last_dump_time, self._last_dump_step = now, self.num_timesteps

    def _check_divergence(self) -> None:
        """Raise :class:`DivergenceError` if an accumulated loss or Q-value statistic is NaN or inf (one host sync)."""
        if self._stat_count > 0:
            diagnostics.check_statistics(self._stat_sums, getattr(self, "_last_dump_step", 0), self.num_timesteps)

    def check_finite(self) -> None:
        """
        Raise :class:`DivergenceError` if an accumulated loss / Q-value statistic, a network parameter or buffer
        (policy, critics, targets, dynamics) or the entropy coefficient is NaN or inf. One host synchronisation;
        called before every checkpoint, so a diverged model is never written.
        """
        self._check_divergence()
        networks = {"policy": self.policy, "dynamics": self.dynamics}
        diagnostics.check_networks(networks, getattr(self, "log_ent_coef", None), self.num_timesteps)

    # ------------------------------------------------------------------ files and checkpoints (persistence.py)
    def _excluded_save_params(self) -> list[str]:
        """SB3's, and what a COMBO zip never pickles (:data:`~sb3_pnf.combo.persistence.NOT_SAVED`)."""
        return [*super()._excluded_save_params(), *persistence.NOT_SAVED]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        """SB3's, and the dynamics ensemble's weights (:data:`~sb3_pnf.combo.persistence.EXTRA_STATE_DICTS`)."""
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, *persistence.EXTRA_STATE_DICTS], variables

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
        sb3_save = super().save
        persistence.write_model(path, lambda target: sb3_save(target, exclude=exclude, include=include), type(self))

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
        manifest = persistence.check_model_file(path, cls)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if manifest is not None:
            model.set_training_state(checkpoint.read_training_state(path))  # type: ignore[arg-type]
        return model

    def get_training_state(self, include_rollout_buffer: bool = True) -> dict[str, Any]:
        """
        What a checkpoint stores besides the model zip so that a resumed run repeats the original one: the step
        counters and learning progress, the statistics accumulated since the last log dump, the last rollout's
        statistics, the global RNG states, a fingerprint of the dataset and (optionally) the rollout buffer
        (:class:`~sb3_pnf.combo.persistence.TrainingState`).

        :param include_rollout_buffer: include the rollout buffer (``buffer size * (2 obs_dim + act_dim + 2) * 4``
            bytes); without it the resumed run starts with a fresh rollout
        :return: tensors (on the CPU), numbers, strings, lists and dicts: loadable with ``torch.load(weights_only=True)``
        """
        buffer = self.model_buffer if include_rollout_buffer else None
        return persistence.TrainingState(
            num_timesteps=self.num_timesteps,
            n_updates=self._n_updates,
            total_timesteps=self._total_timesteps,
            progress_remaining=self._current_progress_remaining,
            rng=get_rng_states(),
            stat_sums=self._stat_sums,
            stat_count=self._stat_count,
            last_dump_step=getattr(self, "_last_dump_step", self.num_timesteps),
            rollout_stats=self.rollouts.stats,
            rollout_buffer=buffer.get_state() if buffer is not None else None,
            dataset=persistence.dataset_fingerprint(self.dataset),
        ).to_dict()

    def set_training_state(self, state: dict[str, Any]) -> None:
        """
        Restore :meth:`get_training_state`'s output (the RNG states included) and mark the model so that the next
        ``learn(total_timesteps)`` continues the run up to ``total_timesteps``.
        """
        saved = persistence.TrainingState.from_dict(state)
        self.num_timesteps = saved.num_timesteps
        self._n_updates = saved.n_updates
        self._total_timesteps = saved.total_timesteps
        self._current_progress_remaining = saved.progress_remaining
        self._stat_sums = {k: v.to(self.device) for k, v in saved.stat_sums.items()}
        self._stat_count = saved.stat_count
        self._last_dump_step = saved.last_dump_step
        self.rollouts.stats = dict(saved.rollout_stats)
        if saved.rollout_buffer is not None and self.model_buffer is not None:
            self.model_buffer.set_state(saved.rollout_buffer)
        saved.warn_if_other_dataset(self.dataset)
        set_rng_states(saved.rng)
        self._continue_run = True
