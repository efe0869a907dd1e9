"""Episodes as Minari stores them: a recorder, a policy rollout, and the flat D4RL arrays of a rollout.

Terminations and truncations are kept apart, and every episode stores its ``T + 1`` observations, so
``next_observations`` never cross an episode boundary.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer
from tqdm.auto import tqdm

from sb3_pnf.data.loaders import ARRAY_KEYS

#: ``obs -> action`` in the env's units.
Policy = Callable[[Any], np.ndarray]


class EpisodeRecorder:
    """
    Accumulate one episode (``T + 1`` observations, ``T`` actions / rewards / flags) for a Minari ``EpisodeBuffer``.

    :param first_obs: the episode's first observation (array or Dict of arrays).
    :param first_info: the info that came with it; only the ``success`` flag is kept.
    """

    def __init__(self, first_obs: Any, first_info: dict[str, Any] | None = None) -> None:
        self.observations = [first_obs]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminations: list[bool] = []
        self.truncations: list[bool] = []
        # Envs that report success (PointMaze, Adroit) get it stored per step; Adroit reports it from the first step
        # only, so the reset state then counts as not successful.
        self.success: list[bool] | None = [bool(first_info["success"])] if first_info and "success" in first_info else None
        self._success_known = self.success is not None

    def __len__(self) -> int:
        return len(self.actions)

    def add(
        self, action: np.ndarray, obs: Any, reward: float, terminated: bool, truncated: bool, info: dict[str, Any]
    ) -> None:
        """Record one step."""
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.observations.append(obs)
        self.rewards.append(float(reward))
        self.terminations.append(bool(terminated))
        self.truncations.append(bool(truncated))
        if self.success is None and not self._success_known and "success" in info:
            self.success = [False]
        self._success_known = True
        if self.success is not None:
            self.success.append(bool(info.get("success", False)))

    def to_buffer(self, episode_id: int, seed: int | None = None) -> EpisodeBuffer:
        """The episode as a ``minari.data_collector.EpisodeBuffer`` (numpy arrays, no jax needed)."""
        if isinstance(self.observations[0], dict):
            observations: Any = {k: np.stack([np.asarray(o[k]) for o in self.observations]) for k in self.observations[0]}
        else:
            observations = np.stack([np.asarray(o) for o in self.observations])
        infos = {"success": np.asarray(self.success, dtype=bool)} if self.success is not None else None
        return EpisodeBuffer(
            id=episode_id,
            seed=seed,
            observations=observations,
            actions=np.stack(self.actions),
            rewards=list(self.rewards),
            terminations=list(self.terminations),
            truncations=list(self.truncations),
            infos=infos,
        )


def progress(total: int, desc: str, verbose: int) -> tqdm:
    """The collectors' progress bar (steps), shown when ``verbose >= 1``."""
    return tqdm(total=total, desc=desc, unit="step", disable=verbose < 1, mininterval=0.5, smoothing=0.05)


def rollout_episodes(
    env: Any,
    policy: Policy | None,
    steps: int,
    seed: int,
    verbose: int = 1,
    desc: str = "collect",
    first_episode_id: int = 0,
) -> list[EpisodeBuffer]:
    """
    Run ``policy`` (None: uniform random actions) for exactly ``steps`` transitions, resetting on episode end.

    The last episode, cut by the step budget, is marked truncated.

    :return: Minari ``EpisodeBuffer`` s.
    """
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    recorder = EpisodeRecorder(obs, info)
    episodes = []
    with progress(steps, desc, verbose) as bar:
        for t in range(steps):
            action = env.action_space.sample() if policy is None else policy(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            last = t == steps - 1
            recorder.add(action, obs, reward, terminated, truncated or (last and not terminated), info)
            if terminated or truncated or last:
                episodes.append(recorder.to_buffer(first_episode_id + len(episodes)))
                if not last:
                    obs, info = env.reset()
                    recorder = EpisodeRecorder(obs, info)
            bar.update(1)
    return episodes


def collect_transitions(
    env: Any, steps: int, policy: Policy | None = None, seed: int = 0, verbose: int = 0
) -> dict[str, np.ndarray]:
    """
    Run ``policy`` (None: uniform random actions) on a flat-observation env and return D4RL arrays
    (``observations, actions, rewards, next_observations, terminals, timeouts``), next states within episodes.

    :param env: a gymnasium env or an env id
    :param steps: number of transitions
    :param policy: ``obs -> action`` in the env's units, or None for uniform random actions
    :param seed: seed of the first reset and of the action space
    :param verbose: 1 shows a progress bar
    """
    env = gym.make(env) if isinstance(env, str) else env
    episodes = rollout_episodes(env, policy, steps, seed, verbose=verbose)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_KEYS}
    for episode in episodes:
        obs = np.asarray(episode.observations)
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(np.asarray(episode.actions))
        parts["rewards"].append(np.asarray(episode.rewards, dtype=np.float64))
        parts["terminals"].append(np.asarray(episode.terminations, dtype=bool))
        parts["timeouts"].append(np.asarray(episode.truncations, dtype=bool))
    return {k: np.concatenate(v) for k, v in parts.items()}
