"""
``ModelRollouts``: COMBO's branched model rollouts, a component of the algorithm as mbrl-lib keeps its ``ModelEnv``
apart from its agent.

It owns the rollout buffer, the model env built from the model's rollout settings, the filling of the buffer and the
statistics of the last rollout. Where a rollout starts is the algorithm's hook, ``_rollout_start_states(n)``: COMBO
draws dataset states, COMBOPnF replaces some of them by unseen ones (Perturb and Filter).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING

import torch as th

from sb3_pnf.combo.buffers import ModelRolloutBuffer
from sb3_pnf.common.errors import DivergenceError
from sb3_pnf.dynamics import ModelEnv, ModelStep, get_reward_fn

if TYPE_CHECKING:  # for the annotations only: combo.py builds this component
    from sb3_pnf.combo.combo import COMBO


class ModelRollouts:
    """
    Branched rollouts of ``rollout_length`` model steps from ``rollout_batch_size`` start states with the model's
    current (stochastic) policy, into a FIFO buffer that keeps ``model_retain_rollouts`` rollouts.

    The model's dynamics, policy, precision and rollout settings are read at every rollout (as SB3's callbacks read
    their model), so a replaced dynamics model or a subclass's start-state hook takes effect at once.

    :param algo: the COMBO model the rollouts serve
    """

    def __init__(self, algo: COMBO) -> None:
        self.algo = algo
        obs_dim = math.prod(algo.observation_space.shape)
        act_dim = math.prod(algo.action_space.shape)  # type: ignore[arg-type]
        capacity = algo.rollout_batch_size * algo.rollout_length * algo.model_retain_rollouts
        self.buffer = ModelRolloutBuffer(capacity, obs_dim, act_dim, algo.device)
        self.stats: dict[str, float] = {}  # of the last rollout: logged with every dump, saved in checkpoints

    def model_env(self) -> ModelEnv:
        """The dynamics as a batched env with the model's rollout settings (obs bound, task dims, reward, precision)."""
        algo = self.algo
        assert algo.dynamics is not None
        return ModelEnv(
            algo.dynamics,
            obs_bound=algo.rollout_obs_bound,
            autocast=algo._autocast,
            task_dims=algo.rollout_task_dims,  # type: ignore[arg-type]
            tied_dims=[tuple(tie) for tie in algo.rollout_tied_dims],  # type: ignore[misc]
            reward_fn=get_reward_fn(algo.reward_fn),
        )

    def steps(self, start_obs: th.Tensor, horizon: int) -> Iterator[ModelStep]:
        """The steps of :meth:`ModelEnv.rollout` from ``start_obs`` with the policy's stochastic actions."""
        return self.model_env().rollout(start_obs, horizon, self._actions)

    def _actions(self, obs: th.Tensor) -> th.Tensor:
        actions, _ = self.algo.policy.action_log_prob(obs)
        return actions

    @th.no_grad()
    def collect(self) -> dict[str, float]:
        """One rollout into the buffer; returns (and keeps in :attr:`stats`) its statistics."""
        algo = self.algo
        start = time.perf_counter()
        algo.policy.set_training_mode(False)
        obs = algo._rollout_start_states(algo.rollout_batch_size)
        if not bool(th.isfinite(obs).all()):  # one host sync per rollout
            raise DivergenceError(
                f"rollout start states contain NaN or inf at gradient step {algo.num_timesteps} (PnF perturbations or "
                "Q-gradients diverged). Lower delta_max or the learning rates; resume from the last good checkpoint."
            )
        # Device-side counters: one host sync at the end instead of one per step.
        added, dropped, terminated, reward_sum = (th.zeros((), device=algo.device) for _ in range(4))
        for step in self.steps(obs, algo.rollout_length):
            self.buffer.add(step.obs, step.actions, step.rewards, step.next_obs, step.terminated.float())
            added += step.obs.shape[0]
            dropped += step.n_dropped
            terminated += step.terminated.sum()
            reward_sum += step.rewards.sum()
        algo.policy.set_training_mode(True)
        n_added = float(added)
        self.stats = {
            "rollout/num_transitions": n_added,
            "rollout/dropped_states": float(dropped),
            "rollout/terminal_rate": float(terminated) / max(n_added, 1.0),
            "rollout/reward_mean": float(reward_sum) / max(n_added, 1.0),
            "rollout/buffer_size": float(len(self.buffer)),
            "rollout/time_s": time.perf_counter() - start,
        }
        return self.stats
