"""``OfflineDataset``: a fixed set of transitions held as torch tensors on the training device."""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_pnf.common.errors import DatasetError
from sb3_pnf.data import loaders
from sb3_pnf.data.store import ensure_dataset
from sb3_pnf.envs.tasks import TASKS


class TransitionBatch(NamedTuple):
    """A batch of transitions; ``dones`` is 1.0 where the episode *terminated* (not where it was truncated)."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    rewards: th.Tensor
    dones: th.Tensor


class OfflineDataset:
    """
    Transitions (s, a, r, s', terminated, truncated) as float32 tensors on one device.

    Sampling draws indices with ``torch.randint`` on that device, so a training step never leaves it.
    Actions are stored in the policy's [-1, 1] range (SB3's squashed policies act there); use
    :meth:`from_arrays` with an ``action_space`` to rescale a dataset recorded in the env's units.

    :param observations: (N, obs_dim)
    :param actions: (N, act_dim), already in [-1, 1]
    :param rewards: (N,) or (N, 1)
    :param next_observations: (N, obs_dim)
    :param terminations: (N,) true terminations (the TD target is cut there)
    :param truncations: (N,) timeouts (kept for analysis; the TD target bootstraps through them)
    :param device: where the tensors live
    """

    def __init__(
        self,
        observations: th.Tensor | np.ndarray,
        actions: th.Tensor | np.ndarray,
        rewards: th.Tensor | np.ndarray,
        next_observations: th.Tensor | np.ndarray,
        terminations: th.Tensor | np.ndarray,
        truncations: th.Tensor | np.ndarray | None = None,
        device: th.device | str = "cpu",
    ) -> None:
        self.device = th.device(device)

        def as_tensor(x: Any) -> th.Tensor:
            return th.as_tensor(np.asarray(x) if not isinstance(x, th.Tensor) else x, dtype=th.float32, device=self.device)

        self.observations = as_tensor(observations)
        self.actions = as_tensor(actions)
        self.rewards = as_tensor(rewards).reshape(-1, 1)
        self.next_observations = as_tensor(next_observations)
        self.terminations = as_tensor(terminations).reshape(-1, 1)
        n = len(self.observations)
        if truncations is None:
            truncations = th.zeros(n, device=self.device)
        self.truncations = as_tensor(truncations).reshape(-1, 1)
        if n == 0:
            raise DatasetError("The dataset is empty (0 transitions). Pass a dataset with at least one transition.")
        for name in ("actions", "rewards", "next_observations", "terminations", "truncations"):
            if len(getattr(self, name)) != n:
                raise DatasetError(
                    f"Inconsistent dataset lengths: '{name}' has {len(getattr(self, name))} rows, 'observations' has {n}."
                )
        if self.observations.ndim != 2 or self.actions.ndim != 2 or self.next_observations.shape != self.observations.shape:
            raise DatasetError(
                f"Expected observations (N, obs_dim), actions (N, act_dim) and next_observations like observations; got "
                f"{tuple(self.observations.shape)}, {tuple(self.actions.shape)}, {tuple(self.next_observations.shape)}."
            )
        for name in ("observations", "actions", "rewards", "next_observations"):
            finite = th.isfinite(getattr(self, name)).all(dim=-1)
            if not bool(finite.all()):
                bad = (~finite).nonzero().flatten()[:5].tolist()
                raise DatasetError(
                    f"The dataset's '{name}' contain NaN or inf ({int((~finite).sum())} rows, first at {bad}). "
                    "Clean or drop those transitions before training."
                )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(
        cls,
        arrays: Mapping[str, Any],
        action_space: spaces.Box | None = None,
        device: th.device | str = "cpu",
        clip_actions: bool = False,
        dataset_fraction: float = 1.0,
    ) -> OfflineDataset:
        """
        Build from D4RL-style arrays (see :mod:`sb3_pnf.data.loaders`).

        :param arrays: dict with ``observations, actions, rewards, next_observations, terminals[, timeouts]``
        :param action_space: the env's action space; actions are checked against it and rescaled to [-1, 1]
        :param clip_actions: clip actions that leave the action space instead of raising
        :param dataset_fraction: keep this contiguous prefix of the transitions (the paper's dataset-size study)

        float32 arrays are not copied (a 1 M-transition dataset would otherwise be held twice while loading): on the
        CPU the tensors may share memory with ``arrays``, so do not modify them in place afterwards.
        """
        if not 0.0 < dataset_fraction <= 1.0:
            raise DatasetError(f"dataset_fraction must be in (0, 1], got {dataset_fraction}.")
        arrays = as_numeric_arrays(arrays)
        missing = [k for k in ("observations", "actions", "rewards", "next_observations", "terminals") if k not in arrays]
        if missing:
            raise DatasetError(
                f"Dataset arrays are missing {missing}. Provide observations, actions, rewards, next_observations, "
                "terminals (and optionally timeouts)."
            )
        n = len(arrays["observations"])
        keep = max(1, round(n * dataset_fraction)) if n else 0
        get = {k: np.asarray(v)[:keep] for k, v in arrays.items() if v is not None}
        actions = get["actions"].astype(np.float32, copy=False)
        if actions.ndim == 1:
            actions = actions[:, None]
        if action_space is not None:
            actions = _actions_to_unit_range(actions, action_space, clip_actions)
        return cls(
            observations=get["observations"].astype(np.float32, copy=False),
            actions=actions,
            rewards=get["rewards"].astype(np.float32, copy=False),
            next_observations=get["next_observations"].astype(np.float32, copy=False),
            terminations=get["terminals"].astype(np.float32),
            truncations=get["timeouts"].astype(np.float32) if "timeouts" in get else None,
            device=device,
        )

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.observations)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    def sample(self, batch_size: int, generator: th.Generator | None = None) -> TransitionBatch:
        """Uniformly sample ``batch_size`` transitions (with replacement), on the dataset's device."""
        idx = th.randint(len(self), (batch_size,), device=self.device, generator=generator)
        return self.get(idx)

    def get(self, idx: th.Tensor) -> TransitionBatch:
        return TransitionBatch(
            self.observations[idx], self.actions[idx], self.next_observations[idx], self.rewards[idx], self.terminations[idx]
        )

    def sample_observations(self, n: int, generator: th.Generator | None = None) -> th.Tensor:
        """Uniformly sample ``n`` observations (rollout start states)."""
        idx = th.randint(len(self), (n,), device=self.device, generator=generator)
        return self.observations[idx]

    def to(self, device: th.device | str) -> OfflineDataset:
        device = th.device(device)
        if device == self.device:
            return self
        return OfflineDataset(
            self.observations, self.actions, self.rewards, self.next_observations, self.terminations, self.truncations, device
        )

    def numpy(self) -> dict[str, np.ndarray]:
        """The transitions as D4RL arrays (actions in [-1, 1])."""
        return {
            "observations": self.observations.cpu().numpy(),
            "actions": self.actions.cpu().numpy(),
            "rewards": self.rewards.cpu().numpy().reshape(-1),
            "next_observations": self.next_observations.cpu().numpy(),
            "terminals": self.terminations.cpu().numpy().reshape(-1).astype(bool),
            "timeouts": self.truncations.cpu().numpy().reshape(-1).astype(bool),
        }

    def __repr__(self) -> str:
        return f"OfflineDataset(n={len(self)}, obs_dim={self.obs_dim}, act_dim={self.act_dim}, device={self.device})"


def as_numeric_arrays(arrays: Mapping[str, Any]) -> dict[str, Any]:
    """
    Check the D4RL arrays of ``arrays``: numbers (float, int or bool), one row per transition, one length for all.

    ``None`` values count as absent; keys other than the D4RL ones are passed through untouched.

    :raises DatasetError: ragged rows, a scalar, a non-numeric dtype (strings, objects, complex), or different lengths
    """
    out: dict[str, Any] = {}
    for key, value in arrays.items():
        if key not in loaders.ARRAY_KEYS:
            out[key] = value
            continue
        if value is None:
            continue
        try:
            array = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise DatasetError(f"Dataset '{key}' is ragged: every row must have the same shape ({exc}).") from exc
        if array.dtype.kind not in "biuf":
            raise DatasetError(
                f"Dataset '{key}' has dtype {array.dtype}; expected numbers (float, int or bool). Convert it, e.g. with "
                "np.asarray(x, dtype=np.float32), or check that the file is a D4RL-layout dataset."
            )
        if array.ndim == 0:
            raise DatasetError(f"Dataset '{key}' is a scalar; it needs one row per transition.")
        out[key] = array
    lengths = {key: len(value) for key, value in out.items() if key in loaders.ARRAY_KEYS}
    if len(set(lengths.values())) > 1:
        raise DatasetError(
            f"Inconsistent dataset lengths (rows per array: {lengths}): every array needs one row per transition; "
            "re-export the dataset."
        )
    return out


def _actions_to_unit_range(actions: np.ndarray, space: spaces.Box, clip: bool) -> np.ndarray:
    """Check actions against the env's Box and rescale them to [-1, 1] (where SB3's squashed policies act)."""
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    if actions.shape[1:] != low.shape:
        raise DatasetError(
            f"Dataset actions have shape {actions.shape[1:]} per transition but the env's action space is {space}. "
            "Use the dataset recorded for this env."
        )
    # Float noise from recorders (e.g. 1.0000001) is clipped silently; real violations are an error unless asked.
    tol = 1e-4 * np.maximum(1.0, high - low)
    outside = np.logical_or(actions < low - tol, actions > high + tol).any(axis=1)
    if outside.any() and not clip:
        raise DatasetError(
            f"{int(outside.sum())} dataset actions lie outside the env's action space [{low.min()}, {high.max()}] "
            f"(e.g. row {int(np.flatnonzero(outside)[0])}). Pass clip_actions=True to clip them, or check that the "
            "dataset belongs to this env."
        )
    if outside.any():
        warnings.warn(f"Clipped {int(outside.sum())} dataset actions into the action space.")
    actions = np.clip(actions, low, high)
    return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)


def read_dataset_arrays(source: Any) -> dict[str, np.ndarray]:
    """
    Turn any supported dataset source into D4RL arrays.

    :param source: a path to ``.hdf5``/``.h5``/``.npz``; a local Minari dataset id; a task name of
        :data:`sb3_pnf.envs.tasks.TASKS` (its dataset is generated on first use, :func:`sb3_pnf.data.store.ensure_dataset`);
        a ``minari.MinariDataset``; a dict of arrays; or an SB3 ``ReplayBuffer``.
    """
    if isinstance(source, Mapping):
        return as_numeric_arrays(source)
    if isinstance(source, ReplayBuffer):
        return loaders.arrays_from_replay_buffer(source)
    if isinstance(source, (str, os.PathLike)):
        text = os.fspath(source)
        suffix = Path(text).suffix.lower()
        if suffix in (".hdf5", ".h5"):
            return loaders.load_hdf5(text)
        if suffix == ".npz":
            return loaders.load_npz(text)
        if Path(text).exists():
            raise DatasetError(f"'{text}' is a file of unknown type: use .hdf5/.h5 (D4RL layout) or .npz.")
        return loaders.load_minari(ensure_dataset(text) if text in TASKS else text)
    if hasattr(source, "iterate_episodes") and hasattr(source, "observation_space"):
        return loaders.load_minari(source)
    raise DatasetError(
        f"Unsupported dataset source of type {type(source).__name__}. Pass a path (.hdf5/.npz), a Minari dataset id, "
        "a task name, a minari.MinariDataset, a dict of arrays, an SB3 ReplayBuffer or an OfflineDataset."
    )


def make_offline_dataset(
    source: Any,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: th.device | str = "cpu",
    dataset_fraction: float = 1.0,
    clip_actions: bool = False,
) -> OfflineDataset:
    """
    Load ``source`` (see :func:`read_dataset_arrays`, or an ``OfflineDataset``) and validate it against the spaces.

    :raises DatasetError: on missing keys, shape mismatches, NaN/inf, empty data, unknown ids
    """
    if not isinstance(action_space, spaces.Box):
        raise DatasetError(f"COMBO needs a continuous (Box) action space, got {action_space}.")
    if not isinstance(observation_space, spaces.Box):
        raise DatasetError(
            f"The env's observation space is {type(observation_space).__name__}; COMBO's MlpPolicy needs a flat Box. "
            "Wrap the env with gymnasium.wrappers.FlattenObservation (datasets are flattened the same way) or build it "
            "with sb3_pnf.envs.make_env(task)."
        )
    if isinstance(source, OfflineDataset):
        dataset = source.to(device)
        if dataset_fraction < 1.0:
            dataset = OfflineDataset.from_arrays(dataset.numpy(), None, device, dataset_fraction=dataset_fraction)
    else:
        arrays = as_numeric_arrays(read_dataset_arrays(source))
        obs = arrays.get("observations")
        if obs is not None and len(obs) == 0:
            raise DatasetError("The dataset is empty (0 transitions). Pass a dataset with at least one transition.")
        if obs is not None and obs.ndim != 2:
            obs_shape = obs.shape[1:]
            raise DatasetError(
                f"Dataset observations have shape {obs_shape} per transition but must be flat vectors like the env's "
                f"{observation_space.shape}. Flatten them (sb3_pnf.data.loaders.flatten_observations)."
            )
        dataset = OfflineDataset.from_arrays(
            arrays, action_space, device, clip_actions=clip_actions, dataset_fraction=dataset_fraction
        )
    if dataset.obs_dim != int(np.prod(observation_space.shape)):
        raise DatasetError(
            f"Dataset observations have {dataset.obs_dim} features but the env's observation space has shape "
            f"{observation_space.shape}. Use the dataset recorded for this env (Dict observations: flatten the env with "
            "FlattenObservation, as the loaders flatten the dataset)."
        )
    if dataset.act_dim != int(np.prod(action_space.shape)):
        raise DatasetError(
            f"Dataset actions have {dataset.act_dim} dimensions but the env's action space has shape {action_space.shape}."
        )
    return dataset
