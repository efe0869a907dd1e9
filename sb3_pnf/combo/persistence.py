"""
COMBO's persistence, as objects and functions the algorithm calls by name: what a model zip pickles
(:data:`NOT_SAVED`, :data:`EXTRA_STATE_DICTS`), the checks a file passes before it is unpickled
(:func:`check_model_file`), atomic saves (:func:`write_model`), and the training state a checkpoint stores beside the
zip (:class:`TrainingState`; the checkpoint *format* is :mod:`sb3_pnf.common.checkpoint`; the checkpoint callback
and ``load_checkpoint`` are :mod:`sb3_pnf.training.checkpoints`).

``COMBO.save`` / ``load`` / ``_excluded_save_params`` / ``_get_torch_save_params`` / ``get_training_state`` /
``set_training_state`` are written in :mod:`sb3_pnf.combo.combo` and delegate here. A zip pickles the model's
``__dict__``: attribute names are part of the file format, so they are never renamed.
"""

from __future__ import annotations

import dataclasses
import io
import os
import pathlib
import warnings
from collections.abc import Callable
from typing import Any

import torch as th

from sb3_pnf.common import checkpoint
from sb3_pnf.common.errors import CheckpointError
from sb3_pnf.common.interrupts import interrupts_deferred
from sb3_pnf.common.io import atomic_path
from sb3_pnf.data.dataset import OfflineDataset

# Data, not model state (rebuilt, never pickled), and attributes that only live while a model is in memory.
NOT_SAVED = (
    "dataset",
    "model_buffer",
    "rollouts",  # the rollout component: its buffer is data, its stats go into the training state
    "_rollout_stats",  # a view of rollouts.stats (zips of earlier versions pickled it; it is rebuilt at load)
    "dynamics",  # its weights go through _get_torch_save_params like every other network
    "_dataset_source",
    "_dynamics_source",
    "_stat_sums",
    "_continue_run",  # set by set_training_state (loading a checkpoint), never saved
    "_dataset_name",  # only used to resolve the task's dims, which are saved resolved
    "_warned_no_task",
)

# Modules whose state dicts a zip stores besides SB3's (policy, optimisers): ``dynamics.pth``.
EXTRA_STATE_DICTS = ("dynamics",)


@dataclasses.dataclass
class TrainingState:
    """
    What a checkpoint stores besides the model zip (``sb3_pnf/training_state.pt``) so that a resumed run repeats the
    original one. :meth:`to_dict` is the stored form (tensors on the CPU, numbers, strings, lists and dicts: loadable
    with ``torch.load(weights_only=True)``); :meth:`from_dict` reads it back, the checkpoint's own entries
    (format, version, algorithm) and a missing ``dataset`` of older files included.
    """

    num_timesteps: int
    n_updates: int
    total_timesteps: int
    progress_remaining: float
    rng: dict[str, Any]  # the global RNG states (sb3_pnf.common.rng)
    stat_sums: dict[str, th.Tensor]  # the training statistics accumulated since the last log dump
    stat_count: int
    last_dump_step: int
    rollout_stats: dict[str, float]  # the last rollout's statistics
    rollout_buffer: dict[str, Any] | None  # ModelRolloutBuffer.get_state(); None: the resumed run rolls out afresh
    dataset: dict[str, Any] | None = None  # dataset_fingerprint() of the training data

    def to_dict(self) -> dict[str, Any]:
        """The stored form, in the order of the fields."""
        return {
            "num_timesteps": int(self.num_timesteps),
            "n_updates": int(self.n_updates),
            "total_timesteps": int(self.total_timesteps),
            "progress_remaining": float(self.progress_remaining),
            "rng": self.rng,
            "stat_sums": {k: v.detach().cpu().clone() for k, v in self.stat_sums.items()},
            "stat_count": int(self.stat_count),
            "last_dump_step": int(self.last_dump_step),
            "rollout_stats": {k: float(v) for k, v in self.rollout_stats.items()},
            "rollout_buffer": self.rollout_buffer,
            "dataset": self.dataset,
        }

    @classmethod
    def from_dict(cls, state: dict[str, Any]) -> TrainingState:
        """:meth:`to_dict`'s output (or a checkpoint's whole training-state entry) as a :class:`TrainingState`."""
        return cls(**{f.name: state[f.name] for f in dataclasses.fields(cls) if f.name in state})

    def warn_if_other_dataset(self, dataset: OfflineDataset | None) -> None:
        """Warn when ``dataset`` is not the data this state was trained on (the run continues on it)."""
        current = dataset_fingerprint(dataset)
        if self.dataset is not None and current is not None and self.dataset != current:
            warnings.warn(
                f"The dataset given to resume differs from the one the checkpoint was trained on ({current} vs "
                f"{self.dataset}): the run continues on the new data."
            )


def continued_budget(total_timesteps: int, reset_num_timesteps: bool, num_timesteps: int) -> tuple[int, bool]:
    """
    ``learn``'s budget for a model loaded from a checkpoint (:mod:`sb3_pnf.training.checkpoints`, the zoo's ``-i``):
    ``total_timesteps`` is the run's, so that the step counter, lr schedules, rollout schedule, α and RNG streams go
    on from the checkpoint's ``num_timesteps``.

    :return: the ``total_timesteps`` and ``reset_num_timesteps`` to pass on to SB3's ``_setup_learn``
    """
    if reset_num_timesteps:
        return max(total_timesteps - num_timesteps, 0), False
    return total_timesteps, reset_num_timesteps


def check_model_file(path: str | pathlib.Path | io.BufferedIOBase, cls: type) -> dict[str, Any] | None:
    """
    Refuse, before SB3 unpickles anything, a file that ``cls.load`` cannot use: a truncated or corrupt file, a zip of
    another algorithm or of the other class (a file object passes unchecked).

    :param path: the model zip or checkpoint
    :param cls: the class that loads it
    :return: the verified manifest when the file is a checkpoint, else None
    :raises CheckpointError: naming the class (or function) to load the file with
    """
    if not isinstance(path, (str, os.PathLike)):
        return None
    model_file = checkpoint.read_model_file(path)
    if model_file.algorithm is None:
        policy = model_file.data.get("policy_class", {})
        origin = policy.get("__module__", "unknown") if isinstance(policy, dict) else "unknown"
        raise CheckpointError(
            f"'{model_file.path}' was saved by another algorithm (its policy comes from {origin!r}), not by "
            f"{cls.__name__}: load it with that algorithm's load() (e.g. stable_baselines3.SAC.load), or train a "
            "COMBO / COMBOPnF model."
        )
    saved = model_file.algorithm.rpartition(":")[2]
    if saved != cls.__qualname__:
        also = ""
        if model_file.is_checkpoint:
            also = " or sb3_pnf.training.checkpoints.load_checkpoint (which picks the class)"
        raise CheckpointError(
            f"'{model_file.path}' was saved by {saved}, not {cls.__name__}: load it with {saved}.load{also}."
        )
    return checkpoint.verify_checkpoint(model_file.path) if model_file.is_checkpoint else None


def write_model(
    path: str | pathlib.Path | io.BufferedIOBase, save_zip: Callable[[pathlib.Path | io.BytesIO], None], cls: type
) -> None:
    """
    Write a model zip with an entry naming its class (so ``load`` knows the algorithm of any file), atomically: the
    zip is written to a temporary file in the same folder and moved into place, so a kill during a save never
    leaves a truncated file where a valid model was (or is expected).

    :param path: a path (``.zip`` is appended when there is no suffix, SB3's convention) or a binary file object
    :param save_zip: writes the zip to its argument (SB3's ``save`` with the model's ``exclude`` / ``include``)
    :param cls: the model's class, named in the entry
    """

    def write(target: pathlib.Path | io.BytesIO) -> None:
        save_zip(target)
        checkpoint.write_class_entry(target, checkpoint.class_name(cls))

    if isinstance(path, io.BufferedIOBase):
        with interrupts_deferred():  # as atomic_path does: an interrupt waits for the write's end
            buffer = io.BytesIO()
            write(buffer)
            path.write(buffer.getvalue())
        return
    final = pathlib.Path(path)
    if final.suffix == "":
        final = final.with_suffix(".zip")
    with atomic_path(final) as tmp:
        write(tmp)


def dataset_fingerprint(dataset: OfflineDataset | None) -> dict[str, Any] | None:
    """A cheap fingerprint of a dataset (sizes and sums), to notice a resume on other data."""
    if dataset is None:
        return None
    sums = th.stack([dataset.observations.double().sum(), dataset.actions.double().sum(), dataset.rewards.double().sum()])
    obs_sum, act_sum, reward_sum = sums.cpu().tolist()
    return {
        "n": len(dataset),
        "obs_dim": int(dataset.obs_dim),
        "act_dim": int(dataset.act_dim),
        "obs_sum": obs_sum,
        "act_sum": act_sum,
        "reward_sum": reward_sum,
    }
