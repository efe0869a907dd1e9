"""True one-step transitions from flat observations: set the simulator state from an observation and step it.

This is what the paper's "true model error" needs (Figure 1: mean absolute difference between the model's
next-state and reward predictions and the true ones; computed by :func:`sb3_pnf.training.evaluation.true_model_error`).
It works where an observation determines the simulator state:

* PointMaze (``pointmaze-*``): the flat observation is ``[achieved_goal, desired_goal, observation]`` with
  ``observation = [qpos, qvel]`` of the ball; the goal is set from ``desired_goal``.
* Hopper, Walker2d, HalfCheetah (``*-random/medium/...``): the observation is ``[qpos[1:], qvel]``; the excluded
  x position is set to 0 (rewards and dynamics are translation invariant in x). Hopper and Walker2d clip the
  observed velocities to ±10, so a state whose true velocity was clipped is reconstructed with the clipped value.

Adroit Pen is not supported: its observation does not determine the hand's simulator state.

A state the simulator cannot step (MuJoCo finds NaN, Inf or huge values in its positions, velocities or
accelerations, calls the simulation unstable and resets it: a perturbed or model-predicted state that cannot occur,
e.g. a walker deep in the floor) has no true transition: :meth:`SimulatorDynamics.step` returns NaN for it, and
MuJoCo's warning about it is neither printed nor appended to ``MUJOCO_LOG.TXT`` in the working directory.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from sb3_pnf.envs.factory import make_base_env
from sb3_pnf.envs.tasks import UnknownTaskError, get_task

#: Task families whose simulator state can be set from an observation.
SUPPORTED_FAMILIES = ("maze", "hopper", "walker2d", "halfcheetah")


#: MuJoCo's warnings that it found the simulation unstable (and reset it).
UNSTABLE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)


@contextlib.contextmanager
def _mujoco_warnings_silenced() -> Iterator[None]:
    """MuJoCo's default warning handler prints each warning and appends it to MUJOCO_LOG.TXT in the working directory;
    the simulator reads its warning counters instead."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _family(task: Any) -> str | None:
    spec = get_task(task)
    if spec.family == "maze":
        return "maze"
    if spec.family == "locomotion":
        return spec.name.split("-", 1)[0]
    return None


def supports_true_dynamics(task: Any) -> bool:
    """Whether :class:`SimulatorDynamics` can reproduce the task's transitions from observations."""
    try:
        return _family(task) in SUPPORTED_FAMILIES
    except (UnknownTaskError, KeyError, ValueError):
        return False


class SimulatorDynamics:
    """
    The task's simulator as a batched one-step model ``(s, a) -> (s', r)`` on flat observations.

    :param task: task name (:func:`~sb3_pnf.envs.get_task`) (or a ``TaskSpec``)
    :param seed: seed of the env's reset (only used once, to initialise the simulator)
    :raises ValueError: for tasks whose state cannot be set from an observation (see :data:`SUPPORTED_FAMILIES`)
    """

    def __init__(self, task: Any, seed: int = 0) -> None:
        self.spec = get_task(task)
        self.family = _family(self.spec)
        if self.family not in SUPPORTED_FAMILIES:
            raise ValueError(
                f"Task {self.spec.name!r} ({self.spec.family}): its observation does not determine the simulator state, "
                f"so true model errors cannot be computed. Supported: {', '.join(SUPPORTED_FAMILIES)}."
            )
        self.env = make_base_env(self.spec)
        self.env.reset(seed=seed)
        self.base = self.env.unwrapped
        self.action_space: spaces.Box = self.env.action_space  # type: ignore[assignment]
        if self.family == "maze":
            self.dict_space: spaces.Dict = self.base.observation_space  # type: ignore[assignment]
            self.obs_dim = spaces.flatdim(self.dict_space)
        else:
            self.nq, self.nv = int(self.base.model.nq), int(self.base.model.nv)
            self.obs_dim = self.nq - 1 + self.nv
            expected = int(np.prod(self.env.observation_space.shape))
            if expected != self.obs_dim:
                raise ValueError(
                    f"{self.spec.env_id}: observation size {expected} is not nq - 1 + nv = {self.obs_dim}; the env must "
                    "exclude only the x position from its observation (exclude_current_positions_from_observation=True)."
                )

    def close(self) -> None:
        self.env.close()

    def _env_action(self, action: np.ndarray) -> np.ndarray:
        """Policy / dataset actions live in [-1, 1]: rescale to the env's bounds."""
        low, high = self.action_space.low, self.action_space.high
        return low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)

    def set_state(self, observation: np.ndarray) -> None:
        """Put the simulator in the state the flat observation describes."""
        obs = np.asarray(observation, dtype=np.float64)
        if self.family == "maze":
            parts = spaces.unflatten(self.dict_space, obs)
            self.base.goal = np.asarray(parts["desired_goal"], dtype=np.float64).copy()
            ball = np.asarray(parts["observation"], dtype=np.float64)
            self.base.point_env.set_state(ball[:2], ball[2:4])
        else:
            qpos = np.concatenate([[0.0], obs[: self.nq - 1]])
            qvel = obs[self.nq - 1 : self.nq - 1 + self.nv]
            self.base.set_state(qpos, qvel)

    def in_wall(self, observations: np.ndarray) -> np.ndarray:
        """
        Which maze observations put the ball in a wall cell or outside the maze: states that cannot occur (e.g.
        perturbed ones).

        :param observations: (N, obs_dim) flat observations
        :return: (N,) bool
        :raises ValueError: for a task that is not a maze
        """
        if self.family != "maze":
            raise ValueError(f"Task {self.spec.name!r} has no maze walls; in_wall is for PointMaze tasks.")
        maze = self.base.maze
        rows, cols = len(maze.maze_map), len(maze.maze_map[0])
        walls = []
        for obs in np.asarray(observations, dtype=np.float64):
            position = np.asarray(spaces.unflatten(self.dict_space, obs)["observation"])[:2]
            row, col = maze.cell_xy_to_rowcol(position)
            walls.append(not (0 <= row < rows and 0 <= col < cols) or maze.maze_map[row][col] == 1)
        return np.asarray(walls, dtype=bool)

    def step_one(self, observation: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, float]:
        """
        True ``(s', r)`` from one flat observation and one action in [-1, 1]; NaN where MuJoCo finds the state
        unstable (it has no true transition).
        """
        data = self._data()
        for warning in UNSTABLE_WARNINGS:  # setting the state runs MuJoCo's checks too: count from here
            data.warning[warning].number = 0
        with _mujoco_warnings_silenced():
            self.set_state(observation)
            next_obs, reward, *_ = self.base.step(self._env_action(np.asarray(action, dtype=np.float64)))
        if any(data.warning[warning].number for warning in UNSTABLE_WARNINGS):
            return np.full(self.obs_dim, np.nan, dtype=np.float32), float("nan")
        if self.family == "maze":
            next_obs = spaces.flatten(self.dict_space, next_obs)
        return np.asarray(next_obs, dtype=np.float32), float(reward)

    def _data(self) -> Any:
        """The ``mujoco.MjData`` that steps (PointMaze's lives in its point env)."""
        return self.base.point_env.data if self.family == "maze" else self.base.data

    def step(self, observations: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        True transitions of a batch.

        :param observations: (N, obs_dim) flat observations
        :param actions: (N, act_dim) actions in [-1, 1]
        :return: next observations (N, obs_dim) and rewards (N,), NaN rows for the states MuJoCo finds unstable
        """
        observations = np.asarray(observations, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        if observations.ndim != 2 or observations.shape[1] != self.obs_dim:
            raise ValueError(f"observations must be (N, {self.obs_dim}), got {observations.shape}.")
        next_obs = np.empty((len(observations), self.obs_dim), dtype=np.float32)
        rewards = np.empty(len(observations), dtype=np.float32)
        for i, (obs, act) in enumerate(zip(observations, actions)):
            next_obs[i], rewards[i] = self.step_one(obs, act)
        return next_obs, rewards


__all__ = ["SUPPORTED_FAMILIES", "UNSTABLE_WARNINGS", "SimulatorDynamics", "supports_true_dynamics"]
