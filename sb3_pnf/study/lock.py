"""
One driver per study folder: a lock in the storage that names its holder (host, pid, start time).

Two drivers on one folder would both submit the pending runs and could fit the same dynamics file twice. The driver
takes the lock before it reads or writes anything else and gives it back when it ends.

* On a local or mounted folder the lock is an OS file lock (``filelock``) on ``DIR/driver.lock``: the kernel releases
  it when the holder dies, so a lock whose holder is gone is always recognised. ``DIR/driver.json`` names the
  holder; one left behind by a driver that did not end cleanly is reported when the next driver takes over.
* On an object store, which has no locks, ``driver.json`` is the lock: its holder renews its ``updated`` time while
  it runs; a record older than ``stale_after_s`` (or whose process is gone, on the same host) is stale and taken over.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any

import filelock

from sb3_pnf.common.io import process_alive
from sb3_pnf.study.spec import StudyError
from sb3_pnf.study.storage import Storage

LOCK_KEY = "driver.lock"
HOLDER_KEY = "driver.json"
#: Seconds without renewal after which an object-store lock counts as abandoned.
STALE_AFTER_S = 120.0


class LockHeld(StudyError):
    """Another driver holds the study folder."""


def _describe(holder: dict[str, Any]) -> str:
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return f"host {holder.get('host', '?')}, pid {holder.get('pid', '?')}, started {when}"


class DriverLock:
    """
    The driver lock of one study folder.

    :param storage: the study folder's storage
    :param stale_after_s: seconds without renewal after which an object-store lock is abandoned
    :param scope: what the driver runs, recorded with its holder (``tasks`` and ``variants`` of ``--tasks`` /
        ``--variants``, empty lists for all), so ``status`` can say which lost jobs it has queued again
    """

    def __init__(self, storage: Storage, stale_after_s: float = STALE_AFTER_S, scope: dict[str, Any] | None = None) -> None:
        self.storage = storage
        self.stale_after_s = stale_after_s
        self._file_lock: filelock.BaseFileLock | None = None
        self.holder = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(), **(scope or {})}

    def acquire(self) -> str | None:
        """
        Take the lock.

        :return: a message when a stale lock was taken over, else None
        :raises LockHeld: another driver holds it; the message names it
        """
        previous = self.storage.read_json(HOLDER_KEY)
        if self.storage.is_local:
            path = self.storage.local_path(LOCK_KEY)
            path.parent.mkdir(parents=True, exist_ok=True)
            lock = filelock.FileLock(str(path), timeout=0)
            try:
                lock.acquire()
            except filelock.Timeout:
                raise LockHeld(self._refusal(self.storage.read_json(HOLDER_KEY) or {})) from None
            self._file_lock = lock
        elif isinstance(previous, dict) and not self._stale(previous):
            raise LockHeld(self._refusal(previous))
        self.renew()
        if isinstance(previous, dict):
            return f"Took over the stale driver lock of {self.storage.location} ({_describe(previous)}): that driver is gone."
        return None

    def _refusal(self, holder: dict[str, Any]) -> str:
        return (
            f"Another driver is running on {self.storage.location} ({_describe(holder)}). One driver per study folder: "
            "wait for it (python -m sb3_pnf.study status shows its progress) or stop it first."
        )

    def _stale(self, holder: dict[str, Any]) -> bool:
        pid = holder.get("pid")
        if holder.get("host") == socket.gethostname() and isinstance(pid, int) and not process_alive(pid):
            return True
        updated = holder.get("updated", holder.get("started", 0))
        return not isinstance(updated, (int, float)) or time.time() - updated > self.stale_after_s

    def renew(self) -> None:
        """Record the holder with a fresh time (an object-store lock must be renewed within ``stale_after_s``)."""
        self.storage.write_json(HOLDER_KEY, {**self.holder, "updated": time.time()})

    def release(self) -> None:
        """Give the lock back (its holder record removed)."""
        self.storage.delete(HOLDER_KEY)
        if self._file_lock is not None:
            self._file_lock.release()
            self._file_lock = None

    def __enter__(self) -> DriverLock:
        message = self.acquire()
        if message:
            print(message)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()
