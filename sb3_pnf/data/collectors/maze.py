"""The maze recipe (``maze_waypoint``, D4RL's Maze2D): Q-iteration waypoints + PD controller + Gaussian action noise.

The ball runs in the continuing task with goal resampling (``continuing_task=True, reset_target=True``); the
stream is cut into episodes at each goal arrival (truncated, as Minari's D4RL/pointmaze datasets do), the next
episode starting where the last ended with the new goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer

from sb3_pnf.data.collectors.episodes import EpisodeRecorder, progress
from sb3_pnf.envs.factory import make_base_env
from sb3_pnf.envs.maze_planner import WaypointController
from sb3_pnf.envs.tasks import TaskSpec


def collect_maze(
    spec: TaskSpec, steps: int, seed: int = 0, noise: float = 0.5, verbose: int = 1
) -> tuple[list[EpisodeBuffer], Any]:
    """
    D4RL's Maze2D recipe: waypoint controller + N(0, noise²) action noise, continuing task with new goals.

    :return: (episodes, EnvSpec of the collection env).
    """
    # The time limit is the whole stream: the env never resets, goals are resampled on arrival.
    env = make_base_env(spec, collect=True, max_episode_steps=steps)
    controller = WaypointController(env.unwrapped.maze)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    recorder = EpisodeRecorder(obs, info)
    episodes = []
    try:
        with progress(steps, f"{spec.name} (waypoint controller, σ={noise})", verbose) as bar:
            for t in range(steps):
                action = np.clip(controller(obs) + rng.normal(0.0, noise, size=2), -1.0, 1.0).astype(np.float32)
                next_obs, reward, terminated, truncated, info = env.step(action)
                last = t == steps - 1
                arrived = bool(info["success"])
                end = terminated or truncated or arrived or last
                recorder.add(action, next_obs, reward, terminated, end and not terminated, info)
                if end:
                    episodes.append(recorder.to_buffer(len(episodes)))
                    if last:
                        break
                    if terminated or truncated:  # pragma: no cover - the continuing task does neither before `last`
                        obs, info = env.reset()
                    else:
                        # The env has already drawn the next goal; the agent's next observation carries it.
                        obs = {**next_obs, "desired_goal": np.array(env.unwrapped.goal, dtype=np.float64)}
                    recorder = EpisodeRecorder(obs, info)
                else:
                    obs = next_obs
                bar.update(1)
            bar.update(bar.total - bar.n)
    finally:
        env.close()
    return episodes, env.spec
