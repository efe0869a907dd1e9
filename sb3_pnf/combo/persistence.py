"""
COMBO's persistence: what a model zip pickles, the checks a file passes before it is unpickled, atomic saves, and the
training state a checkpoint stores beside the zip (the checkpoint *format* is :mod:`sb3_pnf.common.checkpoint`; the
checkpoint callback and ``load_checkpoint`` are :mod:`sb3_pnf.training.checkpoints`).

Kept as a mixin of the algorithm class so that ``save`` / ``load`` / ``get_training_state`` / ``set_training_state``
stay COMBO's methods with SB3's signatures. A zip pickles the model's ``__dict__``: attribute names are part of the
file format, so they are never renamed here.
"""

from __future__ import annotations

import io
import os
import pathlib
import warnings
from collections.abc import Iterable
from typing import Any, TypeVar

import torch as th
from stable_baselines3.common.type_aliases import GymEnv

from sb3_pnf.common import checkpoint
from sb3_pnf.common.errors import CheckpointError
from sb3_pnf.common.interrupts import interrupts_deferred
from sb3_pnf.common.io import atomic_path
from sb3_pnf.common.rng import get_rng_states, set_rng_states
from sb3_pnf.data.dataset import OfflineDataset

SelfModel = TypeVar("SelfModel", bound="PersistenceMixin")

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


class PersistenceMixin:
    """Checked, atomic model files and the training state of checkpoints; mixed into :class:`~sb3_pnf.COMBO`."""

    # ------------------------------------------------------------------ what a zip holds
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *NOT_SAVED]  # type: ignore[misc]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()  # type: ignore[misc]
        return [*state_dicts, "dynamics"], variables

    # ------------------------------------------------------------------ training state (checkpoints)
    def get_training_state(self, include_rollout_buffer: bool = True) -> dict[str, Any]:
        """
        What a checkpoint stores besides the model zip so that a resumed run repeats the original one: the step
        counters and learning progress, the statistics accumulated since the last log dump, the last rollout's
        statistics, the global RNG states, a fingerprint of the dataset and (optionally) the rollout buffer.

        :param include_rollout_buffer: include the rollout buffer (``buffer size * (2 obs_dim + act_dim + 2) * 4``
            bytes); without it the resumed run starts with a fresh rollout
        :return: tensors (on the CPU), numbers, strings, lists and dicts: loadable with ``torch.load(weights_only=True)``
        """
        buffer = self.model_buffer
        return {
            "num_timesteps": int(self.num_timesteps),
            "n_updates": int(self._n_updates),
            "total_timesteps": int(self._total_timesteps),
            "progress_remaining": float(self._current_progress_remaining),
            "rng": get_rng_states(),
            "stat_sums": {k: v.detach().cpu().clone() for k, v in self._stat_sums.items()},
            "stat_count": int(self._stat_count),
            "last_dump_step": int(getattr(self, "_last_dump_step", self.num_timesteps)),
            "rollout_stats": {k: float(v) for k, v in self.rollouts.stats.items()},
            "rollout_buffer": buffer.get_state() if include_rollout_buffer and buffer is not None else None,
            "dataset": dataset_fingerprint(self.dataset),
        }

    def set_training_state(self, state: dict[str, Any]) -> None:
        """
        Restore :meth:`get_training_state`'s output (the RNG states included) and mark the model so that the next
        ``learn(total_timesteps)`` continues the run up to ``total_timesteps``.
        """
        self.num_timesteps = state["num_timesteps"]
        self._n_updates = state["n_updates"]
        self._total_timesteps = state["total_timesteps"]
        self._current_progress_remaining = state["progress_remaining"]
        self._stat_sums = {k: v.to(self.device) for k, v in state["stat_sums"].items()}
        self._stat_count = state["stat_count"]
        self._last_dump_step = state["last_dump_step"]
        self.rollouts.stats = dict(state["rollout_stats"])
        if state["rollout_buffer"] is not None and self.model_buffer is not None:
            self.model_buffer.set_state(state["rollout_buffer"])
        saved_data, current = state.get("dataset"), dataset_fingerprint(self.dataset)
        if saved_data is not None and current is not None and saved_data != current:
            warnings.warn(
                f"The dataset given to resume differs from the one the checkpoint was trained on ({current} vs {saved_data}): "
                "the run continues on the new data."
            )
        set_rng_states(state["rng"])
        self._continue_run = True

    def _continue_loaded_run(self, total_timesteps: int, reset_num_timesteps: bool) -> tuple[int, bool]:
        """
        Loaded from a checkpoint (:mod:`sb3_pnf.training.checkpoints`, the zoo's ``-i``): ``total_timesteps`` is the
        run's budget, and the step counter, lr schedules, rollout schedule, α and RNG streams go on from the checkpoint.
        """
        if not getattr(self, "_continue_run", False):
            return total_timesteps, reset_num_timesteps
        self._continue_run = False
        if reset_num_timesteps:
            return max(total_timesteps - self.num_timesteps, 0), False
        return total_timesteps, reset_num_timesteps

    # ------------------------------------------------------------------ save / load
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfModel],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfModel:
        """
        SB3's ``load``, after checking the file: a truncated or corrupt file, or a zip of another algorithm, raises
        :class:`~sb3_pnf.common.errors.CheckpointError` before anything is unpickled. A checkpoint (written by
        :func:`sb3_pnf.training.checkpoints.save_checkpoint`) also gets its training state back
        (:meth:`set_training_state`): the next ``learn(total_timesteps)`` continues its run up to ``total_timesteps``
        (as the zoo's ``-i`` does). Pass ``dataset=...`` to train. Model zips are pickles: load only files you trust.
        """
        manifest = cls._check_model_file(path)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)  # type: ignore[misc]
        if manifest is not None:
            model.set_training_state(checkpoint.read_training_state(path))  # type: ignore[arg-type]
        return model

    @classmethod
    def _check_model_file(cls, path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any] | None:
        """
        Refuse, before SB3 unpickles anything, a file that ``cls.load`` cannot use (a file object passes unchecked).

        :return: the verified manifest when the file is a checkpoint, else None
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

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save`` plus an entry naming the class (so ``load`` knows the algorithm of any file), made atomic: the
        zip is written to a temporary file in the same folder and moved into place, so a kill during a save never
        leaves a truncated file where a valid model was (or is expected).
        """
        if isinstance(path, io.BufferedIOBase):
            with interrupts_deferred():  # as atomic_path does: an interrupt waits for the write's end
                buffer = io.BytesIO()
                self._save_zip(buffer, exclude, include)
                path.write(buffer.getvalue())
            return
        final = pathlib.Path(path)
        if final.suffix == "":
            final = final.with_suffix(".zip")  # SB3's own convention
        with atomic_path(final) as tmp:
            self._save_zip(tmp, exclude, include)

    def _save_zip(
        self, target: pathlib.Path | io.BytesIO, exclude: Iterable[str] | None, include: Iterable[str] | None
    ) -> None:
        super().save(target, exclude=exclude, include=include)  # type: ignore[misc]
        checkpoint.write_class_entry(target, checkpoint.class_name(type(self)))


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
