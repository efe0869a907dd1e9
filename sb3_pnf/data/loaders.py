"""Readers and writers for the on-disk formats offline RL datasets come in.

Every reader returns the same thing: a dict of per-transition numpy arrays in D4RL's layout

* ``observations`` (N, obs_dim), ``actions`` (N, act_dim), ``rewards`` (N,),
* ``next_observations`` (N, obs_dim), always taken **within** the episode,
* ``terminals`` (N,) bool (true MDP termination), ``timeouts`` (N,) bool (truncation / episode cut).

D4RL's own ``qlearning_dataset`` takes ``next_obs = obs[i + 1]`` and so crosses episode boundaries; we never do:
when a file has no ``next_observations``, the last transition of every episode (a terminal or a timeout) is dropped
unless the file marks it terminal (its next state is then never used, so a copy of the state is stored).
"""

from __future__ import annotations

import os
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import minari
import numpy as np

from sb3_pnf.common.errors import DatasetError
from sb3_pnf.common.io import atomic_open, atomic_path

REQUIRED_KEYS = ("observations", "actions", "rewards")
ARRAY_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
# What numpy / zipfile raise on a damaged .npz: zipfile raises NotImplementedError for a corrupted header field
# (an unknown compression method, "encryption" flag or zip version).
_NPZ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError)


def flatten_observations(observations: Any, space: Any = None) -> np.ndarray:
    """
    Flatten a batch of observations the way ``gymnasium.wrappers.FlattenObservation`` flattens one.

    gymnasium's ``Dict`` space keeps its keys sorted, and ``spaces.flatten`` concatenates the sub-spaces in that
    order (PointMaze: ``[achieved_goal, desired_goal, observation]``), so we do the same for a batch.

    :param observations: array (T, ...) or a (nested) dict of arrays with a leading batch dimension
    :param space: the dataset's observation space, used for the key order when given
    :return: float array (T, flat_dim)
    """
    if isinstance(observations, Mapping):
        sub_spaces = space.spaces if space is not None and hasattr(space, "spaces") else None
        keys = list(sub_spaces.keys()) if sub_spaces is not None else sorted(observations)
        parts = [flatten_observations(observations[key], sub_spaces[key] if sub_spaces else None) for key in keys]
        return np.concatenate(parts, axis=1)
    array = np.asarray(observations)
    return array.reshape(array.shape[0], -1)


def next_observations_within_episodes(
    observations: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """
    Build ``next_observations`` for a flat D4RL file that does not store them, without crossing episodes.

    :return: (next_observations, keep) where ``keep`` masks the transitions that have a valid next state: the last
        step of an episode cut by a timeout (or the end of the file) has none and is dropped; a terminal step keeps
        its own observation as a placeholder (the TD target ignores it).
    """
    n = len(observations)
    next_obs = np.empty_like(observations)
    next_obs[:-1] = observations[1:]
    next_obs[-1] = observations[-1]
    keep = np.ones(n, dtype=bool)
    # A timeout (or the final row) has its successor in a different episode: no valid next state.
    cut = np.logical_and(timeouts, np.logical_not(terminals))
    cut[-1] = cut[-1] or not terminals[-1]
    keep[cut] = False
    # Terminal steps: the successor belongs to the next episode, replace it by the state itself.
    term_idx = np.flatnonzero(terminals)
    next_obs[term_idx] = observations[term_idx]
    return next_obs, keep


def _finalise(arrays: dict[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
    """Check presence and lengths, fill optional keys, cast dtypes."""
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise DatasetError(
            f"{source}: missing key(s) {missing}. A dataset needs {list(REQUIRED_KEYS)} plus 'terminals' "
            "(and optionally 'timeouts', 'next_observations'), as in D4RL's HDF5 layout."
        )
    n = len(arrays["observations"])
    terminals = np.asarray(arrays.get("terminals", np.zeros(n, dtype=bool))).reshape(-1).astype(bool)
    timeouts = np.asarray(arrays.get("timeouts", np.zeros(n, dtype=bool))).reshape(-1).astype(bool)
    out = {
        "observations": np.asarray(arrays["observations"]),
        "actions": np.asarray(arrays["actions"]),
        "rewards": np.asarray(arrays["rewards"]).reshape(-1),
        "terminals": terminals,
        "timeouts": timeouts,
    }
    for key, value in out.items():
        if len(value) != n:
            raise DatasetError(
                f"{source}: '{key}' has {len(value)} rows but 'observations' has {n}. All arrays must hold one row per "
                "transition; re-export the dataset."
            )
    if "next_observations" in arrays and arrays["next_observations"] is not None:
        next_obs = np.asarray(arrays["next_observations"])
        if len(next_obs) != n:
            raise DatasetError(f"{source}: 'next_observations' has {len(next_obs)} rows but 'observations' has {n}.")
        out["next_observations"] = next_obs
    else:
        if "terminals" not in arrays:
            raise DatasetError(
                f"{source}: no 'next_observations' and no 'terminals': episode boundaries are unknown, so next states "
                "cannot be built. Add 'terminals' (and 'timeouts') or 'next_observations'."
            )
        next_obs, keep = next_observations_within_episodes(out["observations"], terminals, timeouts)
        out["next_observations"] = next_obs
        out = {k: v[keep] for k, v in out.items()}
    return out


def load_hdf5(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """
    Read a D4RL-layout HDF5 file (``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts``,
    optional ``next_observations``).

    :param path: file path
    :return: the arrays (see module docstring)
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"HDF5 dataset '{path}' does not exist. Check the path.")
    try:
        with h5py.File(path, "r") as f:
            arrays = {key: f[key][()] for key in ARRAY_KEYS if key in f and isinstance(f[key], h5py.Dataset)}
    except (OSError, KeyError, ValueError, RuntimeError, TypeError) as exc:  # h5py raises all of these on damaged files
        raise DatasetError(
            f"Could not read HDF5 dataset '{path}': {exc}. The file is truncated or corrupt; download or regenerate it."
        ) from exc
    return _finalise(arrays, f"HDF5 file '{path}'")


def save_hdf5(arrays: Mapping[str, np.ndarray], path: str | os.PathLike) -> Path:
    """
    Write arrays in D4RL's HDF5 layout, atomically (:func:`sb3_pnf.common.io.atomic_path`: a temporary file in the
    same folder, then ``os.replace``), so an interrupted write never leaves a file that looks valid.
    """
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for key in ARRAY_KEYS:
            if key in arrays:
                f.create_dataset(key, data=np.asarray(arrays[key]))
    return path


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read an ``.npz`` archive holding the D4RL keys."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"npz dataset '{path}' does not exist. Check the path.")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except _NPZ_ERRORS as exc:
        raise DatasetError(f"Could not read npz dataset '{path}': {exc}. The file is truncated or corrupt.") from exc
    return _finalise(arrays, f"npz file '{path}'")


CACHE_NAME = "sb3_pnf_transitions.npz"


def _data_files_signature(data_path: Path) -> np.ndarray:
    """(size, mtime_ns) of every file of a Minari dataset's data folder: changes whenever the data does."""
    files = sorted(p for p in data_path.iterdir() if p.is_file() and p.name != CACHE_NAME)
    return np.array([[p.stat().st_size, p.stat().st_mtime_ns] for p in files], dtype=np.int64)


def load_minari(dataset: Any, cache: bool = True) -> dict[str, np.ndarray]:
    """
    Read a Minari dataset (an id of a locally stored dataset, or a ``minari.MinariDataset``) episode by episode.

    Minari stores ``T + 1`` observations per episode, so ``next_observations`` are exact and never cross episodes.
    Dict observations are flattened in ``FlattenObservation``'s order.

    Minari reads one episode at a time (a 1 M-step maze dataset of 11 000 episodes takes about 45 s), so the flat
    arrays are cached as ``sb3_pnf_transitions.npz`` in the dataset's data folder, next to Minari's files, and
    reused while those files are unchanged (size and modification time). ``cache=False`` neither reads nor writes it.
    """
    if isinstance(dataset, str):
        dataset_id = dataset
        local = set(minari.list_local_datasets().keys())
        if dataset_id not in local:
            raise DatasetError(
                f"Minari dataset '{dataset_id}' is not stored locally (MINARI_DATASETS_PATH="
                f"{os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')}). Download it with "
                f"`minari download {dataset_id}` on a machine with network access and copy the folder over, or generate "
                "a local equivalent with `python -m sb3_pnf.data collect TASK` (see docs/datasets.md)."
            )
        try:
            dataset = minari.load_dataset(dataset_id)
        except Exception as exc:  # minari raises assorted errors for broken folders
            raise DatasetError(f"Could not load Minari dataset '{dataset_id}': {exc}") from exc
    data_path = Path(getattr(dataset.storage, "data_path", "")) if hasattr(dataset, "storage") else None
    use_cache = cache and data_path is not None and data_path.is_dir() and os.access(data_path, os.W_OK)
    if use_cache:
        assert data_path is not None
        signature = _data_files_signature(data_path)
        cached = data_path / CACHE_NAME
        if cached.is_file():
            try:
                with np.load(cached, allow_pickle=False) as stored:
                    if np.array_equal(stored["signature"], signature):
                        return {k: stored[k] for k in ARRAY_KEYS}
            except (*_NPZ_ERRORS, KeyError):
                pass  # unreadable cache: rebuild it below
    space = dataset.observation_space
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ARRAY_KEYS}
    for episode in dataset.iterate_episodes():
        obs = flatten_observations(episode.observations, space)
        steps = len(episode.actions)
        parts["observations"].append(obs[:steps])
        parts["next_observations"].append(obs[1 : steps + 1])
        parts["actions"].append(np.asarray(episode.actions).reshape(steps, -1))
        parts["rewards"].append(np.asarray(episode.rewards).reshape(-1))
        parts["terminals"].append(np.asarray(episode.terminations).reshape(-1).astype(bool))
        parts["timeouts"].append(np.asarray(episode.truncations).reshape(-1).astype(bool))
    if not parts["observations"]:
        raise DatasetError(f"Minari dataset '{dataset.id}' holds no episodes.")
    arrays = _finalise({k: np.concatenate(v) for k, v in parts.items()}, f"Minari dataset '{dataset.id}'")
    if use_cache:
        assert data_path is not None
        try:
            with atomic_open(data_path / CACHE_NAME, "wb") as f:  # a half-written cache is never read
                np.savez(f, signature=signature, **arrays)
        except OSError:
            pass  # a read-only or full disk only costs the speed-up (atomic_open removed its temporary file)
    return arrays


def arrays_from_replay_buffer(buffer: Any) -> dict[str, np.ndarray]:
    """Take the filled part of an SB3 ``ReplayBuffer`` (all envs) as D4RL arrays."""
    n = buffer.buffer_size if buffer.full else buffer.pos
    if n == 0:
        raise DatasetError("The replay buffer is empty: collect transitions before using it as a dataset.")

    def flat(x: np.ndarray) -> np.ndarray:
        x = x[:n]
        return x.reshape(n * x.shape[1], *x.shape[2:]) if x.ndim >= 2 else x

    next_obs = buffer.next_observations if not buffer.optimize_memory_usage else np.roll(buffer.observations, -1, axis=0)
    timeouts = flat(buffer.timeouts).astype(bool)
    dones = flat(buffer.dones).astype(bool)
    # SB3 stores done = terminated or truncated, and timeouts = truncated.
    terminals = np.logical_and(dones, np.logical_not(timeouts))
    return _finalise(
        {
            "observations": flat(buffer.observations).reshape(n * buffer.n_envs, -1),
            "actions": flat(buffer.actions).reshape(n * buffer.n_envs, -1),
            "rewards": flat(buffer.rewards),
            "next_observations": flat(next_obs).reshape(n * buffer.n_envs, -1),
            "terminals": terminals,
            "timeouts": timeouts,
        },
        "replay buffer",
    )
