"""The ``random`` recipe (D4RL's ``*-random``): uniform actions, episodes ended by the env or its time limit."""

from __future__ import annotations

from typing import Any

from minari.data_collector.episode_buffer import EpisodeBuffer

from sb3_pnf.data.collectors.episodes import rollout_episodes
from sb3_pnf.envs.factory import make_base_env
from sb3_pnf.envs.tasks import TaskSpec


def collect_random(spec: TaskSpec, steps: int, seed: int = 0, verbose: int = 1) -> tuple[list[EpisodeBuffer], Any]:
    """Uniformly random actions (D4RL's ``*-random``). :return: (episodes, EnvSpec of the collection env)."""
    env = make_base_env(spec, collect=True)
    try:
        episodes = rollout_episodes(env, None, steps, seed, verbose, desc=f"{spec.name} (random)")
    finally:
        env.close()
    return episodes, env.spec
