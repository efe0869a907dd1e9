"""Composable ``gymnasium.Wrapper`` s that turn the gymnasium(-robotics) envs into offline-RL evaluation envs.

* :class:`PointMazeEvalGoal` — D4RL's evaluation protocol for Maze2D: one fixed goal cell per maze.
* :class:`SuccessInfo` — ``info["success"]`` (PointMaze, Adroit) → ``info["is_success"]`` (what SB3's
  ``EvalCallback`` reads to report a success rate).
* :class:`NormalizedScore` — D4RL's normalised score of the finished episode in the final ``info``.
* :func:`wrap_task_env` / :class:`TaskWrapper` — the whole stack for a task name, for Python and for the
  zoo's ``env_wrapper:`` key.

Observations are flattened with gymnasium's own :class:`~gymnasium.wrappers.FlattenObservation` so that the
layout (Dict keys sorted: ``[achieved_goal, desired_goal, observation]``) is exactly the one the dataset
loader uses for Dict-observation datasets.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.core import ActType, ObsType

from sb3_pnf.envs.tasks import TaskSpec, get_task, normalized_score


class PointMazeEvalGoal(gym.Wrapper[ObsType, ActType, ObsType, ActType]):
    """
    Evaluate PointMaze with a fixed goal cell, as D4RL's ``maze2d-*`` evaluation envs do.

    At every reset the goal is placed in ``goal_cell`` (gymnasium-robotics still adds its uniform position
    noise of ±0.25 · cell size) and the ball starts in a random free cell away from it. Options given to
    ``reset`` take precedence, so ``options={"goal_cell": ..., "reset_cell": ...}`` still works for scripted
    episodes.

    Pair it with ``continuing_task=True, reset_target=False`` (the task catalogue does): the episode then runs
    to the time limit and the sparse return counts the steps spent at the goal, like D4RL's.

    :param env: a PointMaze env (``PointMaze_*-v3``, any wrapper depth).
    :param goal_cell: ``(row, col)`` of the evaluation goal in the maze map.
    """

    def __init__(self, env: gym.Env[ObsType, ActType], goal_cell: tuple[int, int]) -> None:
        super().__init__(env)
        maze = getattr(env.unwrapped, "maze", None)
        if maze is None:
            raise TypeError(f"PointMazeEvalGoal needs a PointMaze env (with a `maze` attribute), got {env.unwrapped!r}.")
        row, col = (int(v) for v in goal_cell)
        maze_map = maze.maze_map
        if not (0 <= row < len(maze_map) and 0 <= col < len(maze_map[0])) or maze_map[row][col] == 1:
            raise ValueError(f"goal_cell {goal_cell} is a wall or outside the {len(maze_map)}x{len(maze_map[0])} maze.")
        self.goal_cell = (row, col)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
        merged = {"goal_cell": np.array(self.goal_cell)}
        merged.update(options or {})
        return self.env.reset(seed=seed, options=merged)


class SuccessInfo(gym.Wrapper[ObsType, ActType, ObsType, ActType]):
    """
    Copy the env's success flag into ``info["is_success"]``, the key SB3's ``EvalCallback`` reads.

    SB3 reads the flag in the info of the episode's last step. With ``min_success_steps=None`` that is the
    env's own flag at that step (PointMaze: the ball is at the goal when time runs out). With an integer,
    the episode counts as a success once the flag has been true on at least that many steps, not necessarily in a
    row; the pen uses 21, Adroit's DAPG evaluation (``goal_achieved`` on more than 20 of the episode's steps).

    :param env: the env to wrap.
    :param success_key: the env's info key (``"success"`` for PointMaze and Adroit).
    :param min_success_steps: ``None`` for the per-step flag, else the number of successful steps needed.
    """

    def __init__(
        self, env: gym.Env[ObsType, ActType], success_key: str = "success", min_success_steps: int | None = None
    ) -> None:
        super().__init__(env)
        if min_success_steps is not None and min_success_steps < 1:
            raise ValueError(f"min_success_steps must be >= 1 or None, got {min_success_steps}.")
        self.success_key = success_key
        self.min_success_steps = min_success_steps
        self._n_success = 0

    def _add_flag(self, info: dict[str, Any]) -> dict[str, Any]:
        success = bool(info.get(self.success_key, False))
        self._n_success += int(success)
        info["success_steps"] = self._n_success
        info["is_success"] = success if self.min_success_steps is None else self._n_success >= self.min_success_steps
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._n_success = 0
        info = dict(info)
        # The reset state is not a step taken: it does not count towards min_success_steps.
        info["is_success"] = bool(info.get(self.success_key, False)) if self.min_success_steps is None else False
        info["success_steps"] = 0
        return obs, info

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._add_flag(dict(info))


class NormalizedScore(gym.Wrapper[ObsType, ActType, ObsType, ActType]):
    """
    Add the finished episode's return and D4RL-style normalised score to the final ``info``.

    On the step that ends an episode (terminated or truncated — put it outside the ``TimeLimit``, as
    :func:`wrap_task_env` does) the info gets ``episode_return`` and ``normalized_score``. Rewards are summed
    as the env emits them, so wrap *before* any reward scaling.

    :param env: the env to wrap.
    :param ref_min: reference return of a random policy.
    :param ref_max: reference return of an expert.
    """

    def __init__(self, env: gym.Env[ObsType, ActType], ref_min: float, ref_max: float) -> None:
        super().__init__(env)
        if not np.isfinite(ref_min) or not np.isfinite(ref_max) or ref_max == ref_min:
            raise ValueError(f"Reference scores must be finite and distinct, got ref_min={ref_min}, ref_max={ref_max}.")
        self.ref_min = float(ref_min)
        self.ref_max = float(ref_max)
        self._return = 0.0

    def get_normalized_score(self, episode_return: float) -> float:
        """Normalised score of an episode return (D4RL's ``env.get_normalized_score`` times 100)."""
        return float(normalized_score(episode_return, self.ref_min, self.ref_max))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
        self._return = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._return += float(reward)
        if terminated or truncated:
            info = dict(info)
            info["episode_return"] = self._return
            info["normalized_score"] = self.get_normalized_score(self._return)
        return obs, reward, terminated, truncated, info


def wrap_task_env(env: gym.Env, task: str | TaskSpec) -> gym.Env:
    """
    Apply a task's evaluation wrappers to an env built from the task's ``env_id`` / ``env_kwargs``.

    Order (inside out): fixed evaluation goal (mazes), success flag, normalised score, flattening of Dict
    observations. The result has a flat ``Box`` observation space.

    :param env: the base env (e.g. from ``gym.make(task.env_id, **task.env_kwargs)``).
    :param task: a :class:`~sb3_pnf.envs.tasks.TaskSpec` (or a task name).
    :return: the wrapped env.
    """
    spec = get_task(task)
    if spec.eval_goal_cell is not None:
        env = PointMazeEvalGoal(env, spec.eval_goal_cell)
    if spec.success_key is not None:
        env = SuccessInfo(env, spec.success_key, spec.min_success_steps)
    if spec.ref_min_score is not None and spec.ref_max_score is not None:
        env = NormalizedScore(env, spec.ref_min_score, spec.ref_max_score)
    if isinstance(env.observation_space, spaces.Dict):
        env = gym.wrappers.FlattenObservation(env)
    return env


class TaskWrapper(gym.Wrapper):
    """
    The evaluation wrappers of a task, as one wrapper class for rl-zoo3's ``env_wrapper:`` key.

    The zoo builds the env from its ``--env`` id and then calls the wrapper; this one applies
    :func:`wrap_task_env` for ``task``::

        env_wrapper:
          - sb3_pnf.envs.wrappers.TaskWrapper:
              task: pointmaze-umaze-v0

    The env given must be the task's base env (e.g. ``--env PointMaze_UMaze-v3 --env-kwargs
    continuing_task:True reset_target:False``); :func:`sb3_pnf.envs.make_env` builds both in one call.

    :param env: the task's base env.
    :param task: task name (see :data:`sb3_pnf.envs.tasks.TASKS`).
    """

    def __init__(self, env: gym.Env, task: str) -> None:
        spec = get_task(task)
        base_id = env.spec.id if env.spec is not None else None
        if base_id is not None and base_id not in spec.env_id_aliases:
            raise ValueError(f"TaskWrapper(task={task!r}) expects the env {spec.env_id!r}, got {base_id!r}.")
        super().__init__(wrap_task_env(env, spec))
        self.task = spec
