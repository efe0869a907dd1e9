"""
Atomic, self-verifying training checkpoints and exact resume for :class:`~sb3_pnf.COMBO` and :class:`~sb3_pnf.COMBOPnF`.

A checkpoint is **one zip file**: the model zip that ``model.save`` writes (so ``COMBO.load``, ``predict`` and the
zoo's ``-i/--trained-agent`` read it as they read any model) plus two entries that SB3 ignores:

* ``sb3_pnf/training_state.pt``: the RNG states of python, numpy and torch (CPU and CUDA), the step counters, the
  statistics accumulated since the last log dump and, optionally, the model rollout buffer;
* ``sb3_pnf/manifest.json``, written **last**: format version, algorithm, step, and the size and SHA-256 of every
  other entry.

The file is written under a temporary name in the destination folder, flushed to disk (``fsync``) and moved into
place with ``os.replace``: the final name only ever holds a complete checkpoint, and a kill at any point leaves
either the previous file or the new one. :func:`verify_checkpoint` re-hashes every entry, so a truncated or
bit-flipped file is refused instead of loaded.

Loading a checkpoint (:func:`load_checkpoint`, or ``COMBO.load`` on the file) restores the RNG states and the rollout
buffer and marks the model so that ``learn(total_timesteps)`` *continues the run up to* ``total_timesteps``: the step
counter, the learning-rate schedules (progress ``1 - num_timesteps / total_timesteps``), the rollout schedule and α
continue where they were. On CPU a resumed run is bit-identical to an uninterrupted one (see docs/reliability.md).

Model zips (and so checkpoints) contain pickled Python objects, as every SB3 model does: load only files you trust.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import random
import re
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_pnf.common.errors import CheckpointError, DivergenceError
from sb3_pnf.version import __version__

CHECKPOINT_FORMAT = "sb3_pnf.checkpoint"
CHECKPOINT_VERSION = 1
STATE_ENTRY = "sb3_pnf/training_state.pt"
MANIFEST_ENTRY = "sb3_pnf/manifest.json"
_TMP_PATTERN = re.compile(r"\.(\d+)\.[0-9a-f]{8}\.tmp")
_BUFFER_FIELDS = ("observations", "actions", "rewards", "next_observations", "dones")




# ---------------------------------------------------------------------------------------------------- RNG states
def get_rng_states() -> dict[str, Any]:
    """The global RNG states of python, numpy (legacy global generator) and torch (CPU, and CUDA when initialised)."""
    name, keys, pos, has_gauss, cached_gaussian = np.random.get_state()
    cuda = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else []
    return {
        "python": random.getstate(),
        "numpy": {
            "name": str(name),
            "keys": th.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached_gaussian),
        },
        "torch": th.get_rng_state(),
        "cuda": list(cuda),
    }


def set_rng_states(states: dict[str, Any]) -> None:
    """Restore states returned by :func:`get_rng_states` (CUDA states only when the device count matches)."""
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    np_state = states["numpy"]
    np.random.set_state(
        (
            np_state["name"],
            np_state["keys"].numpy().astype(np.uint32),
            np_state["pos"],
            np_state["has_gauss"],
            np_state["cached_gaussian"],
        )
    )
    th.set_rng_state(states["torch"])
    cuda = states.get("cuda") or []
    if cuda and th.cuda.is_available():
        if len(cuda) == th.cuda.device_count():
            th.cuda.set_rng_state_all(cuda)
        else:
            warnings.warn(
                f"The checkpoint holds {len(cuda)} CUDA RNG states but {th.cuda.device_count()} devices are visible: "
                "CUDA RNG states not restored, the resumed run will not repeat the original one exactly."
            )


# ---------------------------------------------------------------------------------------------------- divergence
def check_finite_training_state(model: Any) -> None:
    """
    Raise :class:`~sb3_pnf.common.errors.DivergenceError` if an accumulated loss / Q-value statistic, a network
    parameter or buffer (policy, critics, targets, dynamics) or the entropy coefficient is NaN or inf.

    One host synchronisation. Called before every checkpoint, so a diverged model is never written.

    :param model: a COMBO / COMBOPnF model
    """
    if hasattr(model, "_check_divergence"):
        model._check_divergence()
    named: list[tuple[str, th.Tensor]] = []
    for owner in ("policy", "dynamics"):
        module = getattr(model, owner, None)
        if isinstance(module, th.nn.Module):
            named += [(f"{owner}.{n}", t) for n, t in module.named_parameters()]
            named += [(f"{owner}.{n}", t) for n, t in module.named_buffers() if t.is_floating_point()]
    log_ent_coef = getattr(model, "log_ent_coef", None)
    if isinstance(log_ent_coef, th.Tensor):
        named.append(("log_ent_coef", log_ent_coef))
    if not named:
        return
    finite = th.stack([th.isfinite(t.detach()).all() for _, t in named])
    if bool(finite.all()):
        return
    bad = [name for (name, _), ok in zip(named, finite.cpu().tolist()) if not ok]
    raise DivergenceError(
        f"{bad[0]} contains NaN or inf at gradient step {getattr(model, 'num_timesteps', '?')} (non-finite: {bad[:5]}"
        f"{' ...' if len(bad) > 5 else ''}). No checkpoint was written; the previous ones are kept. Lower the learning "
        "rates, raise cql_weight or set rollout_obs_bound, and resume from "
        "sb3_pnf.common.checkpoint.latest_checkpoint(folder)."
    )


# ---------------------------------------------------------------------------------------------------- writing
def _fsync_path(path: Path, directory: bool = False) -> None:
    """Flush a file (or a folder's entries) to disk; best effort where the platform cannot open folders."""
    try:
        fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _sha256(stream: Any) -> tuple[str, int]:
    digest, size = hashlib.sha256(), 0
    for chunk in iter(lambda: stream.read(1 << 20), b""):
        digest.update(chunk)
        size += len(chunk)
    return digest.hexdigest(), size


def _algorithm_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def dataset_fingerprint(dataset: Any) -> dict[str, Any] | None:
    """A cheap fingerprint of an :class:`~sb3_pnf.data.OfflineDataset` (sizes and sums), to notice a resume on other data."""
    if dataset is None or not hasattr(dataset, "observations"):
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


def _rollout_buffer_state(buffer: Any) -> dict[str, Any]:
    size = int(buffer.size)
    return {
        "capacity": int(buffer.capacity),
        "pos": int(buffer.pos),
        "size": size,
        # Rows [0, size) hold every stored transition (the ring is filled from 0 before it wraps).
        **{field: getattr(buffer, field)[:size].detach().cpu().clone() for field in _BUFFER_FIELDS},
    }


def training_state(model: Any, include_rollout_buffer: bool = True) -> dict[str, Any]:
    """What a checkpoint adds to the model zip: RNG states, counters, pending log statistics, the rollout buffer."""
    buffer = getattr(model, "model_buffer", None)
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "algorithm": _algorithm_name(type(model)),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "total_timesteps": int(getattr(model, "_total_timesteps", 0)),
        "progress_remaining": float(getattr(model, "_current_progress_remaining", 1.0)),
        "rng": get_rng_states(),
        "stat_sums": {k: v.detach().cpu().clone() for k, v in getattr(model, "_stat_sums", {}).items()},
        "stat_count": int(getattr(model, "_stat_count", 0)),
        "last_dump_step": int(getattr(model, "_last_dump_step", model.num_timesteps)),
        "rollout_stats": {k: float(v) for k, v in getattr(model, "_rollout_stats", {}).items()},
        "rollout_buffer": _rollout_buffer_state(buffer) if include_rollout_buffer and buffer is not None else None,
        "dataset": dataset_fingerprint(getattr(model, "dataset", None)),
    }


def save_checkpoint(model: Any, path: str | os.PathLike, include_rollout_buffer: bool = True) -> Path:
    """
    Write a checkpoint atomically: model zip + training state + manifest, to a temporary name, then ``os.replace``.

    Nothing is written if the model has diverged (NaN/inf): :class:`~sb3_pnf.common.errors.DivergenceError` is raised
    and the files already on disk are left as they are. An ``OSError`` (disk full, I/O error) leaves no partial file.

    :param model: a COMBO / COMBOPnF model
    :param path: destination file (``.zip`` is appended when there is no suffix)
    :param include_rollout_buffer: also store the model rollout buffer, so that the resumed run repeats the original one
        exactly (otherwise it starts with a fresh rollout). Size: ``buffer size * (2 obs_dim + act_dim + 2) * 4`` bytes
    :return: the checkpoint's path
    """
    check_finite_training_state(model)
    final = Path(path)
    if final.suffix == "":
        final = final.with_suffix(".zip")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
    try:
        model.save(tmp)
        state = training_state(model, include_rollout_buffer)
        with zipfile.ZipFile(tmp, "a") as archive, archive.open(STATE_ENTRY, "w", force_zip64=True) as entry:
            th.save(state, entry)
        entries: dict[str, dict[str, Any]] = {}
        with zipfile.ZipFile(tmp) as archive:
            for info in archive.infolist():
                with archive.open(info) as entry:
                    digest, size = _sha256(entry)
                entries[info.filename] = {"size": size, "sha256": digest}
        buffer = state["rollout_buffer"]
        manifest = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "algorithm": state["algorithm"],
            "num_timesteps": state["num_timesteps"],
            "total_timesteps": state["total_timesteps"],
            "rollout_buffer_size": None if buffer is None else buffer["size"],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "versions": {"sb3_pnf": __version__, "torch": th.__version__},
            "entries": entries,
        }
        with zipfile.ZipFile(tmp, "a") as archive:
            archive.writestr(MANIFEST_ENTRY, json.dumps(manifest, indent=1))
        _fsync_path(tmp)
        os.replace(tmp, final)
        _fsync_path(final.parent, directory=True)
    finally:
        tmp.unlink(missing_ok=True)
    return final


# ---------------------------------------------------------------------------------------------------- reading
def _resolve_zip_path(path: str | os.PathLike) -> Path:
    resolved = Path(path)
    if not resolved.exists() and resolved.suffix == "":
        resolved = resolved.with_suffix(".zip")  # SB3's convention
    if not resolved.is_file():
        raise FileNotFoundError(f"No model or checkpoint file at '{path}'. Check the path.")
    return resolved


def _corrupt(path: Path, what: str) -> CheckpointError:
    return CheckpointError(
        f"'{path}' {what}: the file is truncated or corrupt (an interrupted copy or a disk error). Use an intact copy, "
        "or the previous checkpoint: sb3_pnf.common.checkpoint.latest_checkpoint(folder) skips broken files."
    )


def _open_zip(path: Path) -> zipfile.ZipFile:
    """
    Open a model zip strictly: its first entry must start at byte 0. A cut-short file can otherwise be read as one of
    the zips stored inside it (every ``.pth`` entry is a torch zip with its own directory).
    """
    archive = zipfile.ZipFile(path)
    if not archive.infolist() or min(info.header_offset for info in archive.infolist()) != 0:
        archive.close()
        raise zipfile.BadZipFile("its zip directory is missing (the file is cut short)")
    return archive


def verify_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """
    Check that ``path`` is a complete checkpoint: its manifest is present and every entry has the recorded size and
    SHA-256.

    :return: the manifest (``algorithm``, ``num_timesteps``, ``total_timesteps``, ``rollout_buffer_size``, ...)
    :raises FileNotFoundError: no such file
    :raises CheckpointError: not a checkpoint, incomplete, truncated, or corrupt
    """
    resolved = _resolve_zip_path(path)
    try:
        with _open_zip(resolved) as archive:
            names = set(archive.namelist())
            if MANIFEST_ENTRY not in names:
                raise CheckpointError(
                    f"'{resolved}' has no checkpoint manifest: it is a plain model zip (written by model.save, load it "
                    "with COMBO.load) or was not written by sb3_pnf.common.checkpoint.save_checkpoint."
                )
            manifest = json.loads(archive.read(MANIFEST_ENTRY))
            if manifest.get("format") != CHECKPOINT_FORMAT:
                raise CheckpointError(f"'{resolved}' has a manifest of another format ({manifest.get('format')!r}).")
            if int(manifest.get("version", 0)) > CHECKPOINT_VERSION:
                raise CheckpointError(
                    f"'{resolved}' was written by a newer sb3_pnf (checkpoint format {manifest['version']}): upgrade sb3_pnf."
                )
            for name, meta in manifest["entries"].items():
                if name not in names:
                    raise _corrupt(resolved, f"lacks its entry {name!r}")
                with archive.open(name) as entry:
                    digest, size = _sha256(entry)
                if (size, digest) != (meta["size"], meta["sha256"]):
                    raise _corrupt(resolved, f"has a damaged entry {name!r} (checksum mismatch)")
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, KeyError, TypeError) as exc:
        raise _corrupt(resolved, f"cannot be read ({type(exc).__name__}: {exc})") from exc
    return manifest


def _family(cls: type) -> str:
    from sb3_pnf.pnf import COMBOPnF

    return "COMBOPnF" if issubclass(cls, COMBOPnF) else "COMBO"


def check_model_file(path: str | os.PathLike | io.BufferedIOBase, algorithm_class: type) -> dict[str, Any] | None:
    """
    Refuse, before SB3 unpickles anything, a model file that ``algorithm_class.load`` cannot use.

    Called by ``COMBO.load``. A file object is passed through unchecked.

    :return: the manifest when the file is a checkpoint (see :func:`verify_checkpoint`), else None
    :raises FileNotFoundError: no such file
    :raises CheckpointError: truncated or corrupt, not an SB3 model zip, or written by another algorithm
    """
    if not isinstance(path, (str, os.PathLike)):
        return None
    resolved = _resolve_zip_path(path)
    try:
        with _open_zip(resolved) as archive:
            names = set(archive.namelist())
            damaged = archive.testzip() if MANIFEST_ENTRY not in names else None  # checkpoints: SHA-256 below
            if damaged is not None:
                raise _corrupt(resolved, f"has a damaged entry {damaged!r} (CRC mismatch)")
            if "data" not in names:
                raise CheckpointError(
                    f"'{resolved}' is a zip but not a Stable-Baselines3 model (no 'data' entry). Pass a file written by "
                    "model.save or sb3_pnf.common.checkpoint.save_checkpoint."
                )
            data = json.loads(archive.read("data"))
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
        raise _corrupt(resolved, f"cannot be read as a model zip ({type(exc).__name__}: {exc})") from exc
    wanted = algorithm_class.__name__
    if "dynamics.pth" not in names or "rollout_freq" not in data:
        policy = data.get("policy_class", {})
        origin = policy.get("__module__", "unknown") if isinstance(policy, dict) else "unknown"
        raise CheckpointError(
            f"'{resolved}' was saved by another algorithm (its policy comes from {origin!r}), not by {wanted}: load it "
            "with that algorithm's load() (e.g. stable_baselines3.SAC.load), or train a COMBO / COMBOPnF model."
        )
    saved = "COMBOPnF" if "f_aug" in data else "COMBO"
    if saved != _family(algorithm_class):
        raise CheckpointError(f"'{resolved}' was saved by {saved}, not {wanted}: load it with {saved}.load.")
    if MANIFEST_ENTRY not in names:
        return None
    manifest = verify_checkpoint(resolved)
    saved_name = manifest["algorithm"].rpartition(":")[2]
    if saved_name != algorithm_class.__qualname__:
        raise CheckpointError(
            f"'{resolved}' is a checkpoint of {saved_name}, not {wanted}: load it with {saved_name}.load or "
            "sb3_pnf.common.checkpoint.load_checkpoint (which picks the class)."
        )
    return manifest


def _restore_rollout_buffer(model: Any, saved: dict[str, Any]) -> None:
    buffer = model.model_buffer
    shapes = (tuple(saved["observations"].shape[1:]), tuple(saved["actions"].shape[1:]))
    if shapes != (tuple(buffer.observations.shape[1:]), tuple(buffer.actions.shape[1:])):
        warnings.warn(f"The checkpoint's rollout buffer has other dimensions {shapes}: not restored (a new rollout is made).")
        return
    buffer.reset()
    if saved["capacity"] == buffer.capacity:
        for field in _BUFFER_FIELDS:
            getattr(buffer, field)[: saved["size"]] = saved[field].to(buffer.device)
        buffer.pos, buffer.size = saved["pos"], saved["size"]
        return
    # Another capacity (e.g. rollout_batch_size changed at load): keep the newest transitions, oldest first.
    size, pos = saved["size"], saved["pos"]
    order = th.arange(size) if size < saved["capacity"] else (th.arange(size) + pos) % size
    ordered = {field: saved[field][order].to(buffer.device) for field in _BUFFER_FIELDS}
    buffer.add(ordered["observations"], ordered["actions"], ordered["rewards"], ordered["next_observations"], ordered["dones"])


def restore_training_state(model: Any, path: str | os.PathLike, manifest: dict[str, Any] | None = None) -> Any:
    """
    Give a model loaded from a checkpoint its RNG states, counters, pending statistics and rollout buffer back, and
    mark it so that the next ``learn(total_timesteps)`` continues the run (called by ``COMBO.load``).

    :param model: the model ``COMBO.load`` built from ``path``
    :param path: the checkpoint
    :param manifest: its verified manifest (verified again when None)
    :return: the model
    """
    resolved = _resolve_zip_path(path)
    if manifest is None:
        verify_checkpoint(resolved)
    with zipfile.ZipFile(resolved) as archive, archive.open(STATE_ENTRY) as entry:
        state = th.load(entry, map_location="cpu", weights_only=True)
    model.num_timesteps = state["num_timesteps"]
    model._n_updates = state["n_updates"]
    model._total_timesteps = state["total_timesteps"]
    model._current_progress_remaining = state["progress_remaining"]
    device = model.device
    model._stat_sums = {k: v.to(device) for k, v in state["stat_sums"].items()}
    model._stat_count = state["stat_count"]
    model._last_dump_step = state["last_dump_step"]
    model._rollout_stats = dict(state["rollout_stats"])
    if state["rollout_buffer"] is not None and getattr(model, "model_buffer", None) is not None:
        _restore_rollout_buffer(model, state["rollout_buffer"])
    saved_data, current = state.get("dataset"), dataset_fingerprint(getattr(model, "dataset", None))
    if saved_data is not None and current is not None and saved_data != current:
        warnings.warn(
            f"The dataset given to resume differs from the one the checkpoint was trained on ({current} vs {saved_data}): "
            "the run continues on the new data."
        )
    set_rng_states(state["rng"])
    model._continue_run = True
    return model


def _checkpoint_classes() -> dict[str, type]:
    from sb3_pnf.combo import COMBO
    from sb3_pnf.pnf import COMBOPnF

    return {_algorithm_name(cls): cls for cls in (COMBO, COMBOPnF)}


def load_checkpoint(
    path: str | os.PathLike,
    env: Any = None,
    dataset: Any = None,
    device: th.device | str = "auto",
    algorithm_class: type | None = None,
    **kwargs: Any,
) -> Any:
    """
    Load a checkpoint to continue its run: ``load_checkpoint(path, env, dataset).learn(total_timesteps)`` trains from
    the checkpoint's step up to ``total_timesteps`` exactly as the interrupted run would have.

    :param path: a checkpoint file, or a folder (its newest valid checkpoint is used)
    :param env: the environment (spaces, evaluation)
    :param dataset: the offline dataset (any source ``COMBO`` takes); needed to train, not to ``predict``
    :param device: where to load the model
    :param algorithm_class: the class to load with; default: the one recorded in the manifest (COMBO or COMBOPnF)
    :param kwargs: attributes to override, as in SB3's ``load``
    :return: the model
    :raises FileNotFoundError: no such file, or no valid checkpoint in the folder
    :raises CheckpointError: incomplete, corrupt, or of another algorithm
    """
    target = Path(path)
    if target.is_dir():
        latest = latest_checkpoint(target)
        if latest is None:
            raise FileNotFoundError(f"No valid checkpoint in the folder '{target}'.")
        target = latest
    manifest = verify_checkpoint(target)
    if algorithm_class is None:
        algorithm_class = _checkpoint_classes().get(manifest["algorithm"])
        if algorithm_class is None:
            raise CheckpointError(
                f"'{target}' is a checkpoint of {manifest['algorithm']}: pass algorithm_class= to load it with that class."
            )
    if dataset is not None:
        kwargs["dataset"] = dataset
    return algorithm_class.load(target, env=env, device=device, **kwargs)


def _checkpoint_step(path: Path, name_prefix: str | None) -> int | None:
    prefix = re.escape(name_prefix) if name_prefix is not None else r".+"
    match = re.fullmatch(rf"{prefix}_(\d+)_steps\.zip", path.name)
    return int(match.group(1)) if match else None


def list_checkpoints(directory: str | os.PathLike, name_prefix: str | None = None) -> list[Path]:
    """Files named ``{name_prefix}_{step}_steps.zip`` in ``directory``, oldest step first (not verified)."""
    folder = Path(directory)
    if not folder.is_dir():
        return []
    found = [(step, p) for p in folder.iterdir() if p.is_file() and (step := _checkpoint_step(p, name_prefix)) is not None]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | os.PathLike, name_prefix: str | None = None) -> Path | None:
    """
    The newest checkpoint of ``directory`` that passes :func:`verify_checkpoint` (broken ones are skipped with a warning).

    :param directory: a folder written by :class:`AtomicCheckpointCallback`
    :param name_prefix: only files ``{name_prefix}_{step}_steps.zip``; None: any prefix
    :return: its path, or None when there is none
    """
    for candidate in reversed(list_checkpoints(directory, name_prefix)):
        try:
            verify_checkpoint(candidate)
        except CheckpointError as exc:
            warnings.warn(f"Skipping checkpoint {candidate}: {exc}")
            continue
        return candidate
    return None


def remove_stale_temporary_files(directory: str | os.PathLike) -> list[Path]:
    """Delete temporary files that saves killed mid-write left in ``directory`` (only those of processes that are gone)."""
    removed = []
    folder = Path(directory)
    if not folder.is_dir():
        return removed
    for candidate in folder.glob(".*.tmp"):
        match = _TMP_PATTERN.search(candidate.name)
        if match is None:
            continue
        pid = int(match.group(1))
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue  # its writer is still running
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        candidate.unlink(missing_ok=True)
        removed.append(candidate)
    return removed


# ---------------------------------------------------------------------------------------------------- callback
class AtomicCheckpointCallback(BaseCallback):
    """
    Save a checkpoint (see :func:`save_checkpoint`) every ``save_freq`` gradient steps, keeping the newest ``keep_last``.

    Unlike SB3's ``CheckpointCallback`` the schedule follows the model's step counter, not the callback's calls, so a
    resumed run saves at the same steps as the original one. A failed save (``OSError``: disk full, I/O error) is
    reported and retried at the next save; ``max_failures`` failures in a row stop training with the error. A diverged
    model (NaN/inf) raises :class:`~sb3_pnf.common.errors.DivergenceError` and is not written.

    Resume with ``load_checkpoint(save_path, env, dataset).learn(total_timesteps, callback=...)`` (the folder's newest
    valid checkpoint) or with the zoo's ``-i {save_path}/{name_prefix}_{step}_steps.zip``.

    :param save_freq: gradient steps between checkpoints
    :param save_path: folder of the checkpoints
    :param name_prefix: files are ``{name_prefix}_{step}_steps.zip``
    :param keep_last: how many checkpoints to keep (older ones are deleted after a new one is in place); None keeps all
    :param include_rollout_buffer: store the rollout buffer (exact resume) or not (smaller files)
    :param save_on_training_end: also save when ``learn`` ends (if that step is not saved yet)
    :param max_failures: consecutive failed saves tolerated before the error is raised
    :param verbose: 1 prints every checkpoint written
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str | os.PathLike,
        name_prefix: str = "combo",
        keep_last: int | None = 3,
        include_rollout_buffer: bool = True,
        save_on_training_end: bool = False,
        max_failures: int = 3,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        from sb3_pnf.common.errors import ConfigurationError

        if not isinstance(save_freq, (int, np.integer)) or save_freq < 1:
            raise ConfigurationError(f"save_freq must be a positive int, got {save_freq!r}.")
        if keep_last is not None and (not isinstance(keep_last, (int, np.integer)) or keep_last < 1):
            raise ConfigurationError(f"keep_last must be a positive int or None (keep all), got {keep_last!r}.")
        if not isinstance(max_failures, (int, np.integer)) or max_failures < 1:
            raise ConfigurationError(f"max_failures must be a positive int, got {max_failures!r}.")
        self.save_freq = int(save_freq)
        self.save_path = Path(save_path)
        self.name_prefix = name_prefix
        self.keep_last = keep_last
        self.include_rollout_buffer = include_rollout_buffer
        self.save_on_training_end = save_on_training_end
        self.max_failures = int(max_failures)
        self.failures = 0
        self.last_saved_step: int | None = None

    def checkpoint_path(self, step: int) -> Path:
        return self.save_path / f"{self.name_prefix}_{step}_steps.zip"

    def _on_training_start(self) -> None:
        self.save_path.mkdir(parents=True, exist_ok=True)
        remove_stale_temporary_files(self.save_path)
        existing = list_checkpoints(self.save_path, self.name_prefix)
        later = [p for p in existing if (_checkpoint_step(p, None) or 0) > self.num_timesteps]
        if later:
            warnings.warn(
                f"{self.save_path} already holds checkpoints of later steps than {self.num_timesteps} ({later[-1].name}): "
                "this run overwrites them as it reaches those steps, and latest_checkpoint() picks them until then. "
                "Use a new save_path for a new run."
            )

    def save(self) -> Path | None:
        """Write the checkpoint of the current step now; returns its path (None if the write failed and was tolerated)."""
        step = int(self.model.num_timesteps)
        try:
            path = save_checkpoint(self.model, self.checkpoint_path(step), self.include_rollout_buffer)
        except OSError as exc:
            self.failures += 1
            if self.failures >= self.max_failures:
                raise
            warnings.warn(
                f"Checkpoint at step {step} could not be written ({exc}); training goes on and the next save retries "
                f"({self.failures}/{self.max_failures} failures in a row)."
            )
            return None
        self.failures = 0
        self.last_saved_step = step
        if self.verbose >= 1:
            print(f"Saved checkpoint {path}")
        self.logger.record("checkpoint/step", step)
        if self.keep_last is not None:
            # Only older steps of this prefix are rotated out, never the new file nor files of later steps.
            older = [p for p in list_checkpoints(self.save_path, self.name_prefix) if (_checkpoint_step(p, None) or 0) < step]
            for old in older[: max(len(older) - (self.keep_last - 1), 0)]:
                old.unlink(missing_ok=True)
        return path

    def _on_step(self) -> bool:
        if self.model.num_timesteps % self.save_freq == 0:
            self.save()
        return True

    def _on_training_end(self) -> None:
        if self.save_on_training_end and self.last_saved_step != self.model.num_timesteps:
            self.save()
