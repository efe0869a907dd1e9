"""
Where a study lives: a folder or an object-store URI that every node of the cluster reaches, through ``pyarrow.fs``.

``--storage`` takes what Ray Train and Tune take for ``storage_path``: a local path (a shared mount on a cluster: NFS,
a parallel file system) or a URI of a file system pyarrow knows (``s3://bucket/prefix``, ``gs://bucket/prefix``,
``hdfs://...``; an S3-compatible server is reached with ``?endpoint_override=HOST:PORT&scheme=http`` or the
``AWS_ENDPOINT_URL`` variable). Every path of a study folder is a *key* below it (``runs/TASK/...``,
``state/...``); jobs work in node-local scratch and sync what they make here, the driver reads only here.

Writes are atomic: a local file is written beside its name and renamed, an object is put whole. So a reader sees the
old or the new content, never a half-written one, and a job killed in the middle of an upload leaves no partial file
that looks complete. Reading an object is a metadata lookup and a ranged get, so ``read_bytes`` looks the metadata up
again after the read and reads again when the object was replaced in between.

``python -m sb3_pnf.study.storage pull URI DIR`` copies a study folder from an object store to a local folder (what
``report`` and TensorBoard read).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pyarrow.fs as pafs

from sb3_pnf.common.interrupts import interrupts_deferred
from sb3_pnf.study.spec import StudyError

#: Seconds the start-up check of a storage may take before it counts as unreachable.
CHECK_TIMEOUT_S = 15.0
#: Reads of an object-store key before one that is being rewritten counts as never settling (``read_bytes``).
TORN_READ_ATTEMPTS = 20
_T = TypeVar("_T")


class StorageError(StudyError):
    """A storage that cannot be used (unknown scheme, unreachable, unwritable); the message names it."""


def _with_timeout(what: str, call: Callable[[], _T], timeout_s: float) -> _T:
    """``call()`` in a daemon thread: an object store that does not answer must not hang the driver."""
    result: dict[str, Any] = {}

    def target() -> None:
        try:
            result["value"] = call()
        except BaseException as exc:
            result["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        raise StorageError(f"{what}: no answer within {timeout_s:g} s.")
    if "error" in result:
        raise result["error"]
    return result["value"]


#: The metadata an object store gives an object version (pyarrow's names: S3's and Google Cloud Storage's).
VERSION_METADATA = ("etag", "content-length", "last-modified", "versionid", "generation", "metageneration", "size", "updated")


def _version(metadata: Any) -> tuple[tuple[str, Any], ...]:
    """What identifies the version an object's metadata describes: the keys of ``VERSION_METADATA`` it has."""
    return tuple(sorted((str(k).lower(), v) for k, v in dict(metadata).items() if str(k).lower() in VERSION_METADATA))


class Storage:
    """
    A study folder's storage: keys (``/``-separated paths) below a root, on any ``pyarrow.fs`` file system.

    :param location: a local path (made absolute) or a URI (``s3://bucket/prefix``, ``file:///abs/path``)
    :raises StorageError: a URI scheme pyarrow does not know, or an invalid URI
    """

    def __init__(self, location: str | os.PathLike) -> None:
        text = os.fspath(location)
        if "://" not in text:
            text = str(Path(text).expanduser().absolute())
        self.location = text
        try:
            if "://" in text:
                self.fs, base = pafs.FileSystem.from_uri(text)
            else:
                self.fs, base = pafs.LocalFileSystem(), text
        except (ValueError, OSError, TypeError) as exc:  # pyarrow.lib.ArrowInvalid is a ValueError
            raise StorageError(
                f"--storage {text!r}: {exc}. Use a local path or a URI pyarrow.fs knows (s3://, gs://, hdfs://, file://)."
            ) from None
        self.base = base.rstrip("/") or "/"

    def __repr__(self) -> str:
        return f"Storage({self.location!r})"

    def __reduce__(self) -> tuple[Any, ...]:  # pickled into Ray tasks as its location
        return (Storage, (self.location,))

    @property
    def is_local(self) -> bool:
        """A local file system (a shared mount on a cluster): its keys are ordinary paths."""
        return isinstance(self.fs, pafs.LocalFileSystem)

    def path(self, key: str = "") -> str:
        """The file system path of a key."""
        return f"{self.base}/{key.strip('/')}" if key.strip("/") else self.base

    def local_path(self, key: str = "") -> Path:
        """The path of a key on this machine (local storage only)."""
        if not self.is_local:
            raise StorageError(f"{self.location} is not a local folder: copy it first (python -m sb3_pnf.study.storage pull).")
        return Path(self.path(key))

    # ------------------------------------------------------------------ reading
    def exists(self, key: str) -> bool:
        return self.fs.get_file_info(self.path(key)).type != pafs.FileType.NotFound

    def is_file(self, key: str) -> bool:
        return self.fs.get_file_info(self.path(key)).type == pafs.FileType.File

    def read_bytes(self, key: str) -> bytes | None:
        """
        The content of a key, None when it does not exist.

        On an object store pyarrow reads an object as a metadata lookup (its size) and then a ranged get, so an object
        replaced between the two comes back as another version cut to the first one's size, or padded to it with
        whatever was in memory (a progress record rewritten while the driver samples it). So the object's metadata
        (``VERSION_METADATA``: ETag, size, time) is looked up again after the read, and the read is made again unless
        that metadata is unchanged and the bytes are as many as it says. A local file is renamed into place whole, so
        an open file is never torn.
        """
        path = self.path(key)
        failure: OSError | None = None
        for _ in range(1 if self.is_local else TORN_READ_ATTEMPTS):
            try:
                with self.fs.open_input_stream(path) as stream:
                    if self.is_local:
                        return stream.read()
                    before, data = stream.metadata(), stream.read()
                with self.fs.open_input_stream(path) as stream:  # opening looks the metadata up; it reads nothing
                    after = stream.metadata()
            except FileNotFoundError:
                return None
            except OSError as exc:  # a missing key on some file systems; on an object store, a shorter replacement too
                if not self.exists(key):
                    return None
                failure = exc
                continue
            failure = None
            size = before.get("Content-Length", before.get("size"))
            if _version(before) == _version(after) and (size is None or int(size) == len(data)):
                return data
        if failure is not None:  # the same error every time: not a rewrite (no permission, a folder, a lost server)
            raise failure
        raise StorageError(
            f"{self.location}: {key!r} changed during each of {TORN_READ_ATTEMPTS} reads in a row. "
            "Something rewrites it without pause; stop that writer or read the key again later."
        )

    def read_text(self, key: str) -> str | None:
        data = self.read_bytes(key)
        return None if data is None else data.decode()

    def read_json(self, key: str) -> Any:
        """A JSON key's value; None when it is missing or not valid JSON (e.g. written by an older version)."""
        data = self.read_bytes(key)
        if data is None:
            return None
        try:
            return json.loads(data.decode())
        except ValueError:  # UnicodeDecodeError included
            return None

    def list_files(self, prefix: str) -> dict[str, tuple[int, float]]:
        """Every file below ``prefix``: key relative to ``prefix`` -> (size, modification time)."""
        root = self.path(prefix)
        if self.fs.get_file_info(root).type != pafs.FileType.Directory:
            return {}
        found = {}
        for info in self.fs.get_file_info(pafs.FileSelector(root, recursive=True)):
            if info.type == pafs.FileType.File:
                mtime = info.mtime.timestamp() if info.mtime is not None else 0.0
                found[info.path[len(root) :].lstrip("/")] = (int(info.size or 0), mtime)
        return found

    # ------------------------------------------------------------------ writing
    def _parent(self, key: str) -> None:
        parent = self.path(key).rsplit("/", 1)[0]
        if self.is_local:  # object stores have no directories to make
            self.fs.create_dir(parent, recursive=True)

    def write_bytes(self, key: str, data: bytes) -> None:
        """Write a key atomically (beside it, then renamed, on a file system; one put on an object store)."""
        self._parent(key)
        target = self.path(key)
        temporary = f"{target}.part-{uuid.uuid4().hex[:8]}" if self.is_local else target
        # A state record: small, so an interrupt waits for it (sb3_pnf.common.interrupts)
        with interrupts_deferred(), self._removed_on_error(temporary, target):
            with self.fs.open_output_stream(temporary) as stream:
                stream.write(data)
            if temporary != target:
                self.fs.move(temporary, target)

    def write_text(self, key: str, text: str) -> None:
        self.write_bytes(key, text.encode())

    def write_json(self, key: str, value: Any) -> None:
        self.write_text(key, json.dumps(value, indent=1, default=str))

    def put_file(self, local: str | os.PathLike, key: str) -> None:
        """Upload a local file to a key, atomically."""
        self._parent(key)
        target = self.path(key)
        temporary = f"{target}.part-{uuid.uuid4().hex[:8]}" if self.is_local else target
        with self._removed_on_error(temporary, target):  # not deferred: a big upload must stay interruptible
            with open(local, "rb") as source, self.fs.open_output_stream(temporary) as stream:
                while chunk := source.read(1 << 22):
                    stream.write(chunk)
            if temporary != target:
                self.fs.move(temporary, target)

    @contextlib.contextmanager
    def _removed_on_error(self, temporary: str, target: str) -> Iterator[None]:
        """Delete a write's temporary file when the write fails (a disk error), so none is left beside the key."""
        try:
            yield
        except BaseException:
            if temporary != target:
                with contextlib.suppress(OSError):
                    self.fs.delete_file(temporary)
            raise

    def get_file(self, key: str, local: str | os.PathLike) -> Path:
        """
        Download a key to a local file (written beside it and renamed).

        From an object store the object is read whole, in one ranged get, by ``read_bytes`` (which checks it is one
        version): a read in chunks is a get per chunk, and an object replaced between two of them would come back as
        the old one's head and the new one's tail. The study's objects (checkpoints, models, fits) are megabytes.
        """
        local = Path(local)
        local.parent.mkdir(parents=True, exist_ok=True)
        temporary = local.with_name(f"{local.name}.part-{uuid.uuid4().hex[:8]}")
        try:
            if self.is_local:
                with self.fs.open_input_stream(self.path(key)) as stream, open(temporary, "wb") as out:
                    while chunk := stream.read(1 << 22):
                        out.write(chunk)
            else:
                data = self.read_bytes(key)
                if data is None:
                    raise FileNotFoundError(f"{self.location}: no key {key!r}.")
                temporary.write_bytes(data)
            os.replace(temporary, local)
        finally:
            temporary.unlink(missing_ok=True)
        return local

    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.delete_file(self.path(key))

    def move_tree(self, source: str, target: str) -> int:
        """Move every file below ``source`` to the same place below ``target`` (object stores: copy and delete)."""
        files = self.list_files(source)
        for relative in files:
            self._parent(f"{target}/{relative}")
            self.fs.move(self.path(f"{source}/{relative}"), self.path(f"{target}/{relative}"))
        if self.is_local and self.fs.get_file_info(self.path(source)).type == pafs.FileType.Directory:
            self.fs.delete_dir(self.path(source))
        return len(files)

    # ------------------------------------------------------------------ checks
    def check(self, timeout_s: float = CHECK_TIMEOUT_S, where: str = "") -> None:
        """
        Make sure this storage can be written, read back and cleaned up, within ``timeout_s``; nothing is left behind.

        :param where: who checks (e.g. a node's address), for the message
        :raises StorageError: unreachable, unwritable or not answering; the message names the storage
        """
        probe = f".probe-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        payload = uuid.uuid4().hex.encode()
        made_root = not self.is_local or not os.path.isdir(self.base)

        def round_trip() -> None:
            self.write_bytes(probe, payload)
            try:
                if self.read_bytes(probe) != payload:
                    raise OSError("a file written there reads back differently")
            finally:
                self.delete(probe)

        on = f" on {where}" if where else ""
        try:
            _with_timeout(f"Storage {self.location}{on} is unreachable", round_trip, timeout_s)
        except StorageError:
            raise
        except Exception as exc:  # OSError of any file system, pyarrow's errors
            if made_root and self.is_local:  # leave nothing behind: the folder the probe made
                with contextlib.suppress(OSError):
                    os.rmdir(self.base)
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise StorageError(
                f"Storage {self.location}{on} cannot be used: {first}. Every node must be able to write it "
                "(a shared mount, or an object store whose credentials the nodes have)."
            ) from None


# ---------------------------------------------------------------------------------------------------- syncing
def upload_tree(
    storage: Storage,
    local: str | os.PathLike,
    prefix: str,
    seen: dict[str, tuple[int, int]],
    hold: Callable[[str], bool] | None = None,
) -> int:
    """
    Upload the files of ``local`` that changed since the last call (by size and modification time) to ``prefix``,
    and delete from it those that this mirror uploaded and that are gone locally (old checkpoints the zoo removed).

    :param seen: relative path -> (size, mtime_ns) as last uploaded; updated in place (start with what
        :func:`download_tree` fetched so that nothing is uploaded twice)
    :param hold: files (relative paths) not to upload yet (they are uploaded by a later call)
    :return: files uploaded
    """
    local = Path(local)
    uploaded = 0
    present = set()
    if local.is_dir():
        for path in sorted(local.rglob("*")):
            # Files being written (atomic writers' temporaries, partial downloads) are not uploaded.
            if not path.is_file() or ".part-" in path.name or (path.name.startswith(".") and ".tmp" in path.name):
                continue
            relative = path.relative_to(local).as_posix()
            present.add(relative)
            stat = path.stat()
            signature = (stat.st_size, stat.st_mtime_ns)
            if seen.get(relative) == signature or (hold is not None and hold(relative)):
                continue
            storage.put_file(path, f"{prefix}/{relative}")
            seen[relative] = signature
            uploaded += 1
    for relative in [r for r in seen if r not in present]:
        storage.delete(f"{prefix}/{relative}")
        del seen[relative]
    return uploaded


def download_tree(storage: Storage, prefix: str, local: str | os.PathLike) -> dict[str, tuple[int, int]]:
    """
    Download every file below ``prefix`` into ``local``; returns what :func:`upload_tree` takes as ``seen``.

    A file listed but gone when its turn comes (a running job's sync removed an old checkpoint) is skipped: the copy is
    of the folder as it is, and a ``pull`` beside a running study does not stop on it.
    """
    local = Path(local)
    seen = {}
    for relative in storage.list_files(prefix):
        if ".part-" in relative:
            continue
        try:
            path = storage.get_file(f"{prefix}/{relative}", local / relative)
        except FileNotFoundError:
            continue
        stat = path.stat()
        seen[relative] = (stat.st_size, stat.st_mtime_ns)
    return seen


def fingerprint(path: str | os.PathLike, exclude: tuple[str, ...] = ()) -> str:
    """
    SHA-256 of a file, or of a folder's files (relative names and contents, in sorted order).

    :param exclude: file names left out of a folder's fingerprint (a dataset card records when and where the data was
        made, which differs between two copies of the same data)
    """
    path = Path(path)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file() and p.name not in exclude)
    for file in files:
        if file != path:
            digest.update(file.relative_to(path).as_posix().encode() + b"\0")
        with open(file, "rb") as handle:
            while chunk := handle.read(1 << 22):
                digest.update(chunk)
    return digest.hexdigest()


def pull(location: str, target: str | os.PathLike) -> int:
    """Copy a study folder (every key) from a storage to a local folder; returns the files copied."""
    storage = Storage(location)
    start = time.time()
    count = len(download_tree(storage, "", target))
    print(f"Copied {count} files from {location} to {target} in {time.time() - start:.0f} s.")
    return count


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] != "pull":
        raise SystemExit("usage: python -m sb3_pnf.study.storage pull STORAGE_URI LOCAL_DIR")
    pull(sys.argv[2], sys.argv[3])
