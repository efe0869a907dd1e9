"""
The file format of model zips and self-verifying training checkpoints (no algorithm here: see
:mod:`sb3_pnf.training.checkpoints` for saving and loading models, and ``COMBO.get_training_state``).

A model zip is what Stable-Baselines3's ``save`` writes, plus :data:`CLASS_ENTRY`, a tiny entry naming the class that
wrote it (``"module:qualname"``). A checkpoint is **one zip file**: a model zip (so ``COMBO.load``, ``predict`` and the
zoo's ``-i/--trained-agent`` read it as they read any model) plus two entries that SB3 ignores:

* :data:`STATE_ENTRY` (``sb3_pnf/training_state.pt``): the training state of the algorithm (RNG states, step counters,
  statistics accumulated since the last log dump, optionally the model rollout buffer), read with
  ``torch.load(weights_only=True)``;
* :data:`MANIFEST_ENTRY` (``sb3_pnf/manifest.json``), written **last**: format version, algorithm class, step, and the
  size and SHA-256 of every other entry.

The file is written under a temporary name in the destination folder, flushed to disk and moved into place
(:mod:`sb3_pnf.common.io`): the final name only ever holds a complete checkpoint, and a kill at any point leaves either
the previous file or the new one. :func:`verify_checkpoint` re-hashes every entry, so a truncated or bit-flipped file
is refused instead of loaded.

Model zips (and so checkpoints) contain pickled Python objects, as every SB3 model does: load only files you trust.
"""

from __future__ import annotations

import json
import os
import re
import time
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import torch as th

from sb3_pnf.common.errors import CheckpointError
from sb3_pnf.common.io import atomic_path, sha256_stream
from sb3_pnf.version import __version__

CHECKPOINT_FORMAT = "sb3_pnf.checkpoint"
CHECKPOINT_VERSION = 1
STATE_ENTRY = "sb3_pnf/training_state.pt"
MANIFEST_ENTRY = "sb3_pnf/manifest.json"
CLASS_ENTRY = "sb3_pnf/class.json"
_CHECKPOINT_NAME = re.compile(r"(?P<prefix>.+)_(?P<step>\d+)_steps\.zip")


def class_name(cls: type) -> str:
    """How files name a class: ``"module:qualname"``."""
    return f"{cls.__module__}:{cls.__qualname__}"


# ---------------------------------------------------------------------------------------------------- writing
def write_class_entry(archive_file: str | os.PathLike | IO[bytes], name: str) -> None:
    """
    Add :data:`CLASS_ENTRY` to a model zip that SB3's ``save`` just wrote.

    :param archive_file: the zip (a path, or a seekable binary stream)
    :param name: the class, as :func:`class_name` writes it
    """
    with zipfile.ZipFile(archive_file, "a") as archive:
        archive.writestr(CLASS_ENTRY, json.dumps({"class": name}))


def _entry_checksums(path: Path) -> dict[str, dict[str, Any]]:
    entries: dict[str, dict[str, Any]] = {}
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            with archive.open(info) as entry:
                digest, size = sha256_stream(entry)
            entries[info.filename] = {"size": size, "sha256": digest}
    return entries


def write_checkpoint(
    path: str | os.PathLike,
    save_model: Callable[[Path], None],
    state: dict[str, Any],
    algorithm: str,
    summary: dict[str, Any],
) -> Path:
    """
    Write a checkpoint atomically: model zip, training state, then the manifest, under a temporary name moved into place.

    An ``OSError`` (disk full, I/O error) or any other error leaves no partial file and the previous file intact.

    :param path: destination file (``.zip`` is appended when there is no suffix)
    :param save_model: writes the model zip to the path it is given (``model.save``)
    :param state: the training state (tensors, numbers, strings, lists, dicts: loadable with ``weights_only=True``)
    :param algorithm: the model's class (:func:`class_name`)
    :param summary: JSON-friendly fields copied into the manifest (``num_timesteps``, ...)
    :return: the checkpoint's path
    """
    final = Path(path)
    if final.suffix == "":
        final = final.with_suffix(".zip")
    with atomic_path(final) as tmp:
        save_model(tmp)
        entry_state = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "algorithm": algorithm, **state}
        with zipfile.ZipFile(tmp, "a") as archive, archive.open(STATE_ENTRY, "w", force_zip64=True) as entry:
            th.save(entry_state, entry)
        manifest = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "algorithm": algorithm,
            **summary,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "versions": {"sb3_pnf": __version__, "torch": th.__version__},
            "entries": _entry_checksums(tmp),
        }
        with zipfile.ZipFile(tmp, "a") as archive:
            archive.writestr(MANIFEST_ENTRY, json.dumps(manifest, indent=1))
    return final


# ---------------------------------------------------------------------------------------------------- reading
def resolve_zip_path(path: str | os.PathLike) -> Path:
    """The file ``path`` names (``.zip`` appended when there is no such file and no suffix, as SB3 does)."""
    resolved = Path(path)
    if not resolved.exists() and resolved.suffix == "":
        resolved = resolved.with_suffix(".zip")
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
    resolved = resolve_zip_path(path)
    try:
        with _open_zip(resolved) as archive:
            names = set(archive.namelist())
            if MANIFEST_ENTRY not in names:
                raise CheckpointError(
                    f"'{resolved}' has no checkpoint manifest: it is a plain model zip (written by model.save, load it "
                    "with COMBO.load) or was not written by sb3_pnf.training.checkpoints.save_checkpoint."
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
                    digest, size = sha256_stream(entry)
                if (size, digest) != (meta["size"], meta["sha256"]):
                    raise _corrupt(resolved, f"has a damaged entry {name!r} (checksum mismatch)")
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, KeyError, TypeError) as exc:
        raise _corrupt(resolved, f"cannot be read ({type(exc).__name__}: {exc})") from exc
    return manifest


def read_training_state(path: str | os.PathLike) -> dict[str, Any]:
    """The training state of a checkpoint (call :func:`verify_checkpoint` first); tensors are loaded on the CPU."""
    with zipfile.ZipFile(resolve_zip_path(path)) as archive, archive.open(STATE_ENTRY) as entry:
        return th.load(entry, map_location="cpu", weights_only=True)


@dataclass(frozen=True)
class ModelFile:
    """
    What :func:`read_model_file` found in a model zip.

    :param path: the file
    :param data: SB3's ``data`` entry (the saved attributes, as JSON)
    :param algorithm: the class that wrote it (``"module:qualname"``); None: not a model of sb3_pnf
    :param is_checkpoint: it has a checkpoint manifest (not verified yet: :func:`verify_checkpoint`)
    """

    path: Path
    data: dict[str, Any]
    algorithm: str | None
    is_checkpoint: bool


def _first_version_class(names: set[str], data: dict[str, Any]) -> str | None:
    # Model zips of the first version (before the class entry; tests/fixtures/*_v0.zip) name no class: a COMBO model
    # is told by its dynamics weights and rollout settings, COMBOPnF by its f_aug. The only place that guesses.
    if "dynamics.pth" not in names or "rollout_freq" not in data:
        return None
    return "sb3_pnf.pnf.combo_pnf:COMBOPnF" if "f_aug" in data else "sb3_pnf.combo.combo:COMBO"


def read_model_file(path: str | os.PathLike) -> ModelFile:
    """
    Read a model zip's saved attributes and the class that wrote it, before anything is unpickled.

    The class is the one :data:`CLASS_ENTRY` names, else the checkpoint manifest's, else (files of the first version)
    the one their saved attributes show.

    :raises FileNotFoundError: no such file
    :raises CheckpointError: truncated or corrupt, or not an SB3 model zip
    """
    resolved = resolve_zip_path(path)
    try:
        with _open_zip(resolved) as archive:
            names = set(archive.namelist())
            is_checkpoint = MANIFEST_ENTRY in names
            damaged = None if is_checkpoint else archive.testzip()  # checkpoints: SHA-256 in verify_checkpoint
            if damaged is not None:
                raise _corrupt(resolved, f"has a damaged entry {damaged!r} (CRC mismatch)")
            if "data" not in names:
                raise CheckpointError(
                    f"'{resolved}' is a zip but not a Stable-Baselines3 model (no 'data' entry). Pass a file written by "
                    "model.save or sb3_pnf.training.checkpoints.save_checkpoint."
                )
            data = json.loads(archive.read("data"))
            if CLASS_ENTRY in names:
                algorithm = json.loads(archive.read(CLASS_ENTRY))["class"]
            elif is_checkpoint:
                algorithm = json.loads(archive.read(MANIFEST_ENTRY))["algorithm"]
            else:
                algorithm = _first_version_class(names, data)
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, KeyError, TypeError) as exc:
        raise _corrupt(resolved, f"cannot be read as a model zip ({type(exc).__name__}: {exc})") from exc
    return ModelFile(resolved, data, algorithm, is_checkpoint)


# ---------------------------------------------------------------------------------------------------- folders
def checkpoint_step(path: str | os.PathLike, name_prefix: str | None = None) -> int | None:
    """The step of a file named ``{name_prefix}_{step}_steps.zip`` (any prefix when None); None for other names."""
    match = _CHECKPOINT_NAME.fullmatch(Path(path).name)
    if match is None or (name_prefix is not None and match["prefix"] != name_prefix):
        return None
    return int(match["step"])


def list_checkpoints(directory: str | os.PathLike, name_prefix: str | None = None) -> list[Path]:
    """Files named ``{name_prefix}_{step}_steps.zip`` in ``directory``, oldest step first (not verified)."""
    folder = Path(directory)
    if not folder.is_dir():
        return []
    found = [(step, p) for p in folder.iterdir() if p.is_file() and (step := checkpoint_step(p, name_prefix)) is not None]
    return [p for _, p in sorted(found)]


def latest_checkpoint(directory: str | os.PathLike, name_prefix: str | None = None) -> Path | None:
    """
    The newest checkpoint of ``directory`` that passes :func:`verify_checkpoint` (broken ones are skipped with a warning).

    :param directory: a folder written by :class:`~sb3_pnf.training.checkpoints.AtomicCheckpointCallback`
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
