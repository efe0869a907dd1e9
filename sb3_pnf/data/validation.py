"""Check that a loaded dataset belongs to an env: keys, lengths, env id, observation layout and sizes, finiteness."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_pnf.common.errors import DatasetError
from sb3_pnf.data.loaders import ARRAY_KEYS, load_minari
from sb3_pnf.envs.factory import make_env
from sb3_pnf.envs.tasks import TaskSpec, get_task


class DatasetMismatchError(DatasetError):
    """A dataset that does not belong to the env it is used with (other env, other observation layout)."""


def _base_observation_space(env: gym.Env) -> gym.spaces.Space:
    """Observation space of the innermost env (a Dict for PointMaze even under FlattenObservation)."""
    return env.unwrapped.observation_space


def validate_against_env(
    arrays: Mapping[str, np.ndarray],
    env: gym.Env | str | TaskSpec,
    *,
    observation_space: gym.spaces.Space | None = None,
    env_id: str | None = None,
    name: str = "dataset",
) -> None:
    """
    Check that a loaded dataset belongs to an env; raise a :class:`DatasetMismatchError` saying what differs.

    :param arrays: the per-transition arrays (``observations``, ``actions``, ``rewards``,
        ``next_observations``, ``terminals``, ``timeouts``) as the loaders return them (flat observations).
    :param env: the evaluation env, or a task name / spec (its :func:`~sb3_pnf.envs.factory.make_env` is built).
    :param observation_space: the dataset's own observation space (Minari stores it), to tell a Dict dataset
        from a flat one before flattening hides the difference.
    :param env_id: the id of the env the dataset was recorded in (Minari's ``env_spec.id``), if known.
    :param name: how to call the dataset in messages (its id or path).
    :raises DatasetMismatchError: on missing keys, inconsistent lengths, another env, another observation
        layout or action size, or non-finite values.
    """
    if isinstance(env, (str, TaskSpec)):
        spec = get_task(env)
        env = make_env(spec)
        close_env = True
    else:
        spec, close_env = None, False
    try:
        missing = [k for k in ARRAY_KEYS if k not in arrays]
        if missing:
            raise DatasetMismatchError(f"{name}: missing arrays {missing} (have {sorted(arrays)}).")
        n = len(arrays["observations"])
        lengths = {k: len(arrays[k]) for k in ARRAY_KEYS}
        if len(set(lengths.values())) != 1:
            raise DatasetMismatchError(f"{name}: per-transition arrays have different lengths: {lengths}.")
        if n == 0:
            raise DatasetMismatchError(f"{name}: the dataset is empty.")

        env_name = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        if env_id is not None:
            expected = spec.env_id_aliases if spec is not None else ((env.unwrapped.spec.id,) if env.unwrapped.spec else ())
            if expected and env_id not in expected:
                same_family = {i.rsplit("-v", 1)[0] for i in expected} == {env_id.rsplit("-v", 1)[0]}
                if not same_family:
                    raise DatasetMismatchError(
                        f"{name} was recorded in {env_id!r}, but the env is {expected[0]!r}: a dataset of another env."
                    )
                warnings.warn(f"{name} was recorded in {env_id!r}; the env is {expected[0]!r} (another version).")

        base_space = _base_observation_space(env)
        if observation_space is not None:
            data_dict = isinstance(observation_space, spaces.Dict)
            env_dict = isinstance(base_space, spaces.Dict)
            if data_dict != env_dict:
                raise DatasetMismatchError(
                    f"{name} stores {'Dict' if data_dict else 'flat'} observations ({observation_space}) but {env_name} "
                    f"has {'Dict' if env_dict else 'flat'} observations ({base_space}): a dataset of another env."
                )
            if data_dict and env_dict:
                data_keys = {k: s.shape for k, s in observation_space.spaces.items()}
                env_keys = {k: s.shape for k, s in base_space.spaces.items()}
                if data_keys != env_keys:
                    raise DatasetMismatchError(
                        f"{name} observation keys/shapes {data_keys} differ from {env_name}'s {env_keys}."
                    )

        obs_dim = spaces.flatdim(env.observation_space)
        obs = np.asarray(arrays["observations"])
        if obs.ndim != 2 or obs.shape[1] != obs_dim:
            hint = ""
            if isinstance(base_space, spaces.Dict):
                layout = ", ".join(f"{k}({spaces.flatdim(s)})" for k, s in base_space.spaces.items())
                hint = f" {env_name}'s flat observation is [{layout}] (gymnasium's FlattenObservation order)" + (
                    "; D4RL's maze2d files store only [qpos, qvel] (4) without the goal, and in D4RL's own maze"
                    " coordinates: use Minari's D4RL/pointmaze datasets or generate the local ones instead."
                    if obs.ndim == 2 and obs.shape[1] == 4
                    else "."
                )
            raise DatasetMismatchError(
                f"{name}: observations of shape {obs.shape[1:]} do not match {env_name}'s observation size {obs_dim}.{hint}"
            )
        if np.asarray(arrays["next_observations"]).shape != obs.shape:
            raise DatasetMismatchError(f"{name}: next_observations shape differs from observations {obs.shape}.")
        act = np.asarray(arrays["actions"])
        act_dim = spaces.flatdim(env.action_space)
        if act.ndim != 2 or act.shape[1] != act_dim:
            raise DatasetMismatchError(
                f"{name}: actions of shape {act.shape[1:]} do not match {env_name}'s action size {act_dim}."
            )
        for key in ("observations", "next_observations", "actions", "rewards"):
            if not np.all(np.isfinite(np.asarray(arrays[key], dtype=np.float64))):
                raise DatasetMismatchError(f"{name}: non-finite values in {key!r}.")
        if isinstance(env.action_space, spaces.Box):
            outside = np.mean((act < env.action_space.low - 1e-4) | (act > env.action_space.high + 1e-4))
            if outside > 0:
                warnings.warn(
                    f"{name}: {outside:.2%} of the action entries lie outside {env_name}'s action bounds "
                    "(they will be clipped by the env, not by the dataset)."
                )
    finally:
        if close_env:
            env.close()


def validate_minari_dataset(
    dataset: Any, env: gym.Env | str | TaskSpec, arrays: Mapping[str, np.ndarray] | None = None
) -> None:
    """
    :func:`validate_against_env` for a ``minari.MinariDataset`` (uses its stored env id and observation space).

    :param dataset: the Minari dataset.
    :param env: the evaluation env, or a task name / spec.
    :param arrays: the dataset's loaded arrays; loaded with ``sb3_pnf.data.loaders.load_minari`` if None.
    """
    if arrays is None:
        arrays = load_minari(dataset)
    env_spec = dataset.spec.env_spec
    validate_against_env(
        arrays,
        env,
        observation_space=dataset.observation_space,
        env_id=env_spec.id if env_spec is not None else None,
        name=f"Minari dataset {dataset.id!r}",
    )
