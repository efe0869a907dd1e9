"""The model as an environment (as mbrl-lib's ``ModelEnv``): batched model steps and branched rollouts.

:meth:`ModelEnv.step` takes one model step for a batch of states and actions: each row is sampled from an elite drawn
at random (:meth:`EnsembleDynamics.step`), with its reward (the model's, or a known reward function's of the
predicted next state) and the termination function's verdict; rows whose next
state or reward is not finite, or whose next state leaves ``obs_bound``, are dropped (and counted), never propagated.
:meth:`ModelEnv.rollout` runs ``horizon`` such steps from start states with an action function, in chunks of rows,
continuing from the kept, non-terminal next states. COMBO's rollouts and the analyses both run on it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import torch as th

from sb3_pnf.dynamics.ensemble import EnsembleDynamics
from sb3_pnf.dynamics.reward import RewardFn

# In chunks: 50 000-row temporaries (40-50 MB each) are above glibc's mmap threshold, so every one of them would be
# fresh pages to fault in; 8192-row chunks reuse memory (1.7x faster rollouts measured).
ROLLOUT_CHUNK_ROWS = 8192


@dataclass
class ModelStep:
    """
    The kept rows of one model step (see :meth:`ModelEnv.step`).

    :param obs: (n, obs_dim) states
    :param actions: (n, act_dim) actions
    :param rewards: (n, 1) rewards
    :param next_obs: (n, obs_dim) next states
    :param terminated: (n,) bool, the termination function's verdict on (obs, actions, next_obs)
    :param n_dropped: rows dropped (non-finite, or outside the bound)
    :param t: the step's index in its rollout (0 for the first step)
    """

    obs: th.Tensor
    actions: th.Tensor
    rewards: th.Tensor
    next_obs: th.Tensor
    terminated: th.Tensor
    n_dropped: int
    t: int = 0


class ModelEnv:
    """
    Batched model steps and rollouts of a dynamics ensemble.

    :param dynamics: the (fitted) ensemble
    :param obs_bound: next states with any ``|feature|`` above it are dropped; None keeps every finite state
    :param chunk_rows: rows per model step in :meth:`rollout`
    :param autocast: context manager factory entered around the action function and the model step (COMBO's
        bf16 autocast); the kept rows are float32
    :param generator: torch generator for the elite assignment and the model's noise (None: the global one)
    :param task_dims: observation dimensions that are the task, not the state (a goal): held at their value, as
        in an evaluation episode, instead of taken from the model (which learnt, from data collected with goals
        resampled on arrival, that a goal jumps when it is reached)
    :param tied_dims: ``(dependent, source)`` pairs: the dependent moves by the source's predicted change (PointMaze's
        ``achieved_goal`` stays equal to the predicted position)
    :param reward_fn: a known reward function ``fn(obs, act, next_obs) -> (n, 1)`` (:mod:`sb3_pnf.dynamics.reward`)
        computed on the next state after the task and tied dims are set, instead of the model's learned reward;
        None keeps the learned one
    """

    def __init__(
        self,
        dynamics: EnsembleDynamics,
        obs_bound: float | None = None,
        chunk_rows: int = ROLLOUT_CHUNK_ROWS,
        autocast: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
        generator: th.Generator | None = None,
        task_dims: Sequence[int] = (),
        tied_dims: Sequence[tuple[int, int]] = (),
        reward_fn: RewardFn | None = None,
    ) -> None:
        self.dynamics = dynamics
        self.obs_bound = obs_bound
        self.chunk_rows = chunk_rows
        self.autocast = autocast
        self.generator = generator
        self.reward_fn = reward_fn
        device = dynamics.input_mean.device
        self._task = th.tensor([int(d) for d in task_dims], dtype=th.long, device=device)
        self._dependent = th.tensor([int(d) for d, _ in tied_dims], dtype=th.long, device=device)
        self._source = th.tensor([int(s) for _, s in tied_dims], dtype=th.long, device=device)

    def _keep_task_and_ties(self, obs: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        if self._task.numel():
            next_obs[:, self._task] = obs[:, self._task]
        if self._dependent.numel():
            next_obs[:, self._dependent] = obs[:, self._dependent] + next_obs[:, self._source] - obs[:, self._source]
        return next_obs

    @th.no_grad()
    def step(self, obs: th.Tensor, actions: th.Tensor, t: int = 0) -> ModelStep:
        """One model step for a batch; only the rows that are finite and inside the bound are returned."""
        with self.autocast():
            next_obs, rewards, terminated = self.dynamics.step(obs, actions.float(), generator=self.generator)
        next_obs, rewards = self._keep_task_and_ties(obs, next_obs.float()), rewards.float()
        if self.reward_fn is not None:
            rewards = self.reward_fn(obs, actions, next_obs).float().reshape(-1, 1)
        valid = th.isfinite(next_obs).all(dim=1) & th.isfinite(rewards).squeeze(1)
        if self.obs_bound is not None:
            valid &= (next_obs.abs() <= self.obs_bound).all(dim=1)
        keep = valid.nonzero().squeeze(1)  # one host sync per step (never per gradient step)
        n_dropped = valid.numel() - keep.numel()
        return ModelStep(obs[keep], actions[keep], rewards[keep], next_obs[keep], terminated.reshape(-1)[keep], n_dropped, t)

    @th.no_grad()
    def rollout(self, start_obs: th.Tensor, horizon: int, action_fn: Callable[[th.Tensor], th.Tensor]) -> Iterator[ModelStep]:
        """
        Branched rollouts of ``horizon`` steps: yields the :class:`ModelStep` of every chunk of every step, in order.

        A rollout branch ends when it terminates or is dropped; the rollout ends early when no branch is left.

        :param start_obs: (n, obs_dim) start states
        :param horizon: steps
        :param action_fn: states -> actions (e.g. the policy's sampled actions)
        """
        obs = start_obs
        for t in range(horizon):
            continuing = []
            for chunk in obs.split(self.chunk_rows):
                with self.autocast():
                    actions = action_fn(chunk)
                step = self.step(chunk, actions, t)
                yield step
                continuing.append(step.next_obs[~step.terminated])
            obs = th.cat(continuing)
            if obs.shape[0] == 0:
                return
