"""The ``replay`` recipe (pen): the env replays a demonstration file from each episode's recorded initial state.

Accepted files: D4RL's pen ``.hdf5`` with ``infos/qpos``, ``infos/qvel``, ``infos/desired_orien``, or DAPG's demo
``.pickle``. The observations are the env's, so the dataset matches the simulator version installed here.
"""

from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer

from sb3_pnf.common.errors import DatasetError
from sb3_pnf.data.collectors.episodes import EpisodeRecorder, progress
from sb3_pnf.envs.factory import make_base_env
from sb3_pnf.envs.tasks import TaskSpec


def _state_at(group: Any, key: str, index: int) -> np.ndarray:
    return np.asarray(group[key][index])


def read_demonstrations(path: str | os.PathLike) -> list[dict[str, Any]]:
    """
    Read pen demonstrations as ``[{"actions": (T, 24), "init_state": {qpos, qvel, desired_orien}, "observations": ...}]``.

    Accepted: D4RL's hand ``.hdf5`` (``actions``, ``timeouts`` / ``terminals``, ``infos/qpos``, ``infos/qvel``,
    ``infos/desired_orien``) and DAPG's demo ``.pickle`` (a list of paths with ``actions`` and ``init_state_dict``).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"Demonstration file '{path}' does not exist.")
    if path.suffix in (".pkl", ".pickle"):
        with open(path, "rb") as f:
            paths = pickle.load(f)
        try:
            return [
                {
                    "actions": np.asarray(p["actions"], dtype=np.float32),
                    "init_state": p["init_state_dict"],
                    "observations": p.get("observations"),
                }
                for p in paths
            ]
        except (TypeError, KeyError) as exc:
            raise DatasetError(
                f"{path}: expected DAPG's demo format (list of dicts with 'actions', 'init_state_dict')."
            ) from exc
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("actions", "infos/qpos", "infos/qvel", "infos/desired_orien") if k not in f]
            if missing:
                raise DatasetError(
                    f"{path}: a replayable demonstration file needs {missing} (D4RL's hand_dapg layout stores the simulator "
                    "state in infos/)."
                )
            actions = f["actions"][()]
            n = len(actions)
            ends = np.zeros(n, dtype=bool)
            for key in ("timeouts", "terminals"):
                if key in f:
                    ends |= np.asarray(f[key][()], dtype=bool).reshape(-1)
            ends[-1] = True
            observations = f["observations"][()] if "observations" in f else None
            starts = np.concatenate([[0], np.flatnonzero(ends[:-1]) + 1])
            stops = np.flatnonzero(ends) + 1
            demos = []
            for a, b in zip(starts, stops, strict=True):
                init = {k: _state_at(f["infos"], k, a) for k in ("qpos", "qvel", "desired_orien")}
                demos.append(
                    {
                        "actions": actions[a:b],
                        "init_state": init,
                        "observations": None if observations is None else observations[a:b],
                    }
                )
    except OSError as exc:
        raise DatasetError(f"Could not read demonstration file '{path}': {exc} (truncated or corrupt?).") from exc
    return demos


def collect_replay(
    spec: TaskSpec, demos_path: str | os.PathLike, seed: int = 0, verbose: int = 1
) -> tuple[list[EpisodeBuffer], Any]:
    """
    Replay demonstrations in the env from their initial states (as Minari re-created D4RL's pen datasets).

    Observations are the env's, so the dataset is consistent with the simulator version installed here.

    :return: (episodes, EnvSpec of the collection env).
    """
    demos = read_demonstrations(demos_path)
    horizon = max(len(d["actions"]) for d in demos)
    env = make_base_env(spec, collect=True, max_episode_steps=horizon)
    episodes = []
    max_drift = 0.0
    try:
        with progress(sum(len(d["actions"]) for d in demos), f"{spec.name} (replay {Path(demos_path).name})", verbose) as bar:
            for i, demo in enumerate(demos):
                obs, info = env.reset(
                    seed=seed + i, options={"initial_state_dict": {k: np.asarray(v) for k, v in demo["init_state"].items()}}
                )
                if demo.get("observations") is not None:
                    max_drift = max(max_drift, float(np.max(np.abs(obs - demo["observations"][0]))))
                recorder = EpisodeRecorder(obs, info)
                for t, action in enumerate(demo["actions"]):
                    obs, reward, terminated, truncated, info = env.step(action)
                    last = t == len(demo["actions"]) - 1
                    recorder.add(action, obs, reward, terminated, (truncated or last) and not terminated, info)
                    bar.update(1)
                    if terminated:
                        break
                episodes.append(recorder.to_buffer(i, seed=seed + i))
    finally:
        env.close()
    if max_drift > 1e-3:
        warnings.warn(f"Replayed initial observations differ from the file's by up to {max_drift:.3g}: another env version?")
    return episodes, env.spec
