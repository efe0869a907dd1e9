"""
Atomic file writes, fsync and checksums: the one implementation every writer of the package uses.

A file is written under a temporary name in its destination folder (``.NAME.PID.RANDOM.tmp``), flushed to disk
and moved into place with ``os.replace``. The final name therefore only ever holds a complete file: a kill or a
disk error at any point leaves the previous file (or none) and no partial one under the final name. Ctrl-C or
SIGTERM during a write (through the package's handlers, :mod:`sb3_pnf.common.interrupts`) is raised once it is done.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from sb3_pnf.common.interrupts import interrupts_deferred

# Temporary names: '.' + final name + '.' + pid + '.' + 8 hex digits + '.tmp' (see :func:`temporary_path`).
TMP_PATTERN = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$")


def temporary_path(final: str | os.PathLike, suffix: str = "") -> Path:
    """
    A fresh temporary name next to ``final`` (same folder, so ``os.replace`` is atomic).

    :param final: the file that will be written
    :param suffix: appended after ``.tmp`` for writers that insist on an extension (``numpy.savez`` adds ``.npz``)
    """
    final = Path(final)
    return final.with_name(f".{final.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp{suffix}")


def fsync_path(path: str | os.PathLike, directory: bool = False) -> None:
    """Flush a file (or a folder's entry table) to disk; folders that cannot be opened are skipped (some filesystems)."""
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        if directory:
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not directory:
            raise
    finally:
        os.close(fd)


def commit_file(tmp: str | os.PathLike, final: str | os.PathLike) -> Path:
    """fsync ``tmp``, move it onto ``final`` and fsync the folder. Used after a writer filled ``tmp`` itself."""
    final = Path(final)
    fsync_path(tmp)
    os.replace(tmp, final)
    fsync_path(final.parent, directory=True)
    return final


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """
    Yield a temporary path to write ``final``'s content to; on success it is moved into place, on error removed.

    For writers that take a path (``torch.save``, ``zipfile``, ``h5py``, ``model.save``)::

        with atomic_path("model.zip") as tmp:
            model.save(tmp)

    :param final: destination file (its folder is created)
    :param suffix: see :func:`temporary_path`
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(final, suffix)
    # An interrupt during the write waits for its end: raised mid-write (inside torch.save) it would be replaced by
    # the writer's own clean-up error, and whoever saves the run on an interrupt would see a crash instead
    with interrupts_deferred():
        try:
            yield tmp
            commit_file(tmp, final)
        finally:
            tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_open(final: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """``open`` for writing whose content appears under ``final`` only once complete (see :func:`atomic_path`)."""
    if not mode.startswith("w"):
        raise ValueError(f"atomic_open writes whole files: mode must start with 'w', got {mode!r}.")
    with atomic_path(final) as tmp, open(tmp, mode, **kwargs) as handle:
        yield handle


def write_text_atomic(final: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically (UTF-8)."""
    with atomic_open(final, "w", encoding="utf-8") as handle:
        handle.write(text)
    return Path(final)


def sha256_stream(stream: IO[bytes], chunk: int = 1 << 20) -> tuple[str, int]:
    """SHA-256 hex digest and byte count of a binary stream, read in ``chunk``-byte pieces."""
    digest, size = hashlib.sha256(), 0
    while True:
        block = stream.read(chunk)
        if not block:
            return digest.hexdigest(), size
        digest.update(block)
        size += len(block)


def sha256_file(path: str | os.PathLike) -> tuple[str, int]:
    """SHA-256 hex digest and size of a file."""
    with open(path, "rb") as stream:
        return sha256_stream(stream)


def remove_stale_temporaries(directory: str | os.PathLike, only_dead: bool = True) -> list[Path]:
    """
    Delete the temporary files that interrupted writers left in ``directory``.

    :param directory: folder to clean (missing folders are fine)
    :param only_dead: keep files whose writer process is still alive (another writer may be mid-way)
    :return: the removed paths
    """
    folder, removed = Path(directory), []
    if not folder.is_dir():
        return removed
    for candidate in folder.iterdir():
        match = TMP_PATTERN.match(candidate.name.removesuffix(".npz"))
        if match is None or not candidate.is_file():
            continue
        if only_dead and process_alive(int(match["pid"])):
            continue
        candidate.unlink(missing_ok=True)
        removed.append(candidate)
    return removed


def process_alive(pid: int) -> bool:
    """Whether a process of this host with that pid exists (this process counts as alive)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def quiet_when_output_closes() -> Iterator[None]:
    """
    For a command's entry point: when the command it is piped into stops reading (``status DIR | head``), end with
    the shell's status for it (141) instead of a ``BrokenPipeError`` traceback (the recipe of Python's ``signal``
    documentation: stdout is pointed at ``/dev/null`` so the interpreter's last flush cannot fail again).
    """
    try:
        try:
            yield
        finally:  # the last output, flushed here (on SystemExit too) so that a failing write is caught below
            sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(141) from None
