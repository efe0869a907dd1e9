"""Build a task's envs, and register the task names as gymnasium ids.

* :func:`make_env` — the evaluation env with its wrappers (flat ``Box`` observations, ``info["is_success"]``,
  ``info["normalized_score"]``);
* :func:`make_base_env` — the env without them (Dict observations for PointMaze), also its data-collection variant;
* :func:`register_task_envs` — ``gym.make("pointmaze-umaze-v0")`` builds :func:`make_env` (``import sb3_pnf``
  calls it).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import mujoco

from sb3_pnf.envs.tasks import TASKS, TaskSpec, get_task
from sb3_pnf.envs.wrappers import wrap_task_env

_robotics_registered = False
#: Part of the notice gymnasium-robotics prints on import (farama_notifications) about envs no task uses.
ROBOTICS_NOTICE = "reward functions were updated in v1.2.1 without an environment version update"


def _register_robotics() -> None:
    """Register gymnasium-robotics' envs once."""
    global _robotics_registered
    if not _robotics_registered:
        # Imported here, not at the top: it takes seconds and registers hundreds of envs, and only the maze and
        # pen tasks need it. Its import prints a notice about the Relocate / Hammer / Door Dense rewards (none of
        # them is a task here) on every command: that one line is dropped, anything else it prints passes through.
        printed = io.StringIO()
        with contextlib.redirect_stderr(printed):
            import gymnasium_robotics
        sys.stderr.writelines(line for line in printed.getvalue().splitlines(keepends=True) if ROBOTICS_NOTICE not in line)
        gym.register_envs(gymnasium_robotics)
        _robotics_registered = True


def resolve_env_id(spec: TaskSpec) -> str:
    """The registered gymnasium id of the task's env (first registered of ``env_id_aliases``)."""
    if spec.family in ("maze", "pen"):
        _register_robotics()
    for env_id in spec.env_id_aliases:
        if env_id in gym.registry:
            return env_id
    raise gym.error.NameNotFound(f"None of {spec.env_id_aliases} is registered with gymnasium (task {spec.name!r}).")


def make_base_env(task: str | TaskSpec, collect: bool = False, **kwargs: Any) -> gym.Env:
    """
    The task's env without the evaluation wrappers (Dict observations for PointMaze).

    :param task: task name or spec.
    :param collect: build the data-collection variant (``collect_env_kwargs``; PointMaze resamples goals).
    :param kwargs: passed to ``gym.make`` (override ``max_episode_steps``, ``render_mode``, env kwargs).
    """
    spec = get_task(task)
    env_kwargs: dict[str, Any] = {**spec.env_kwargs, **(spec.collect_env_kwargs if collect else {})}
    env_kwargs.setdefault("max_episode_steps", spec.max_episode_steps)
    env_kwargs.update(kwargs)
    with _mujoco_warnings_as_python_warnings():
        env = gym.make(resolve_env_id(spec), **env_kwargs)
    _remove_maze_xml(env)
    return env


class MujocoWarning(UserWarning):
    """A warning MuJoCo gave while compiling a task's model."""


@contextlib.contextmanager
def _mujoco_warnings_as_python_warnings() -> Iterator[None]:
    """
    MuJoCo's warnings while a model compiles, as Python warnings (shown once, filterable).

    MuJoCo's default handler prints them and appends them to ``MUJOCO_LOG.TXT`` in the working directory: gymnasium's
    HalfCheetah model, for one, uses a deprecated compiler attribute (``settotalmass``), so every HalfCheetah env
    built left that file in the user's folder.
    """
    # Collected, and warned about once MuJoCo has returned: an exception raised inside its callback (a warning under
    # `-W error`) would abort the process
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
    for message in messages:
        warnings.warn(f"MuJoCo: {message}", MujocoWarning, stacklevel=4)


def _remove_maze_xml(env: gym.Env) -> None:
    """
    Delete the maze's generated MuJoCo XML once the env has loaded it.

    gymnasium-robotics writes every maze it builds to ``ant_maze<time>.xml`` in the system's temporary folder and never
    deletes it: a study builds thousands of maze envs (evaluation, simulator checks), which left thousands of files.
    The simulation keeps the compiled model; nothing reads the file again.
    """
    path = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if isinstance(path, str) and os.path.basename(path).startswith("ant_maze"):
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)


def make_env(task: str | TaskSpec, **kwargs: Any) -> gym.Env:
    """
    The task's evaluation env with all its wrappers and flat ``Box`` observations.

    Usable as a gymnasium entry point (``gym.register(id, entry_point="sb3_pnf.envs.factory:make_env",
    kwargs={"task": name})``) and from the zoo (see :class:`~sb3_pnf.envs.wrappers.TaskWrapper`).

    :param task: task name (or alias, or spec).
    :param kwargs: passed to ``gym.make`` of the base env (``render_mode``, ``max_episode_steps``, ...).
    :return: the wrapped env: PointMaze with its fixed evaluation goal and flattened observation
        (``[achieved_goal, desired_goal, observation]``), ``info["is_success"]`` where the env reports success,
        and ``info["normalized_score"]`` at the end of each episode.
    """
    spec = get_task(task)
    return wrap_task_env(make_base_env(spec, **kwargs), spec)


def register_task_envs() -> list[str]:
    """
    Register every task name of :data:`sb3_pnf.envs.tasks.TASKS` as a gymnasium id.

    ``gym.make("pointmaze-umaze-v0")`` then builds :func:`make_env` (flat observations, ``info["is_success"]``,
    ``info["normalized_score"]``). Ids that are already registered are left alone. ``import sb3_pnf`` calls it.

    :return: the ids registered by this call.
    """
    added = []
    for name in TASKS:
        if name in gym.registry:
            continue
        # The base env brings its own TimeLimit, checker and order enforcement: none added twice.
        gym.register(
            id=name,
            entry_point="sb3_pnf.envs.factory:make_env",
            kwargs={"task": name},
            disable_env_checker=True,
            order_enforce=False,
        )
        added.append(name)
    return added
