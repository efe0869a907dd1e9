"""Optuna storages for the zoo's ``--storage``: local journal / SQLite files, or RDB URLs checked to be reachable."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

from sb3_pnf.common.errors import ConfigurationError


def redact(url: str) -> str:
    """A storage URL with its password hidden, for messages."""
    try:
        from sqlalchemy.engine import make_url  # optuna's dependency, needed only for RDB URLs

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # a URL sqlalchemy cannot parse is reported as given, minus anything after '@'
        return url.split("@")[-1]


def check_rdb_storage(url: str, timeout: float = 10.0) -> None:
    """
    Connect once to an Optuna RDB storage URL (SQLite, PostgreSQL, MySQL) and raise a clear error if it fails.

    :param url: SQLAlchemy URL, e.g. ``postgresql://user:password@host:5432/optuna``
    :param timeout: connection timeout in seconds (PostgreSQL / MySQL)
    :raises ConfigurationError: saying what to change
    """
    import sqlalchemy  # optuna's dependency, needed only for RDB URLs

    local_hint = (
        "Or use a local storage: --storage logs/optuna.log (journal file, safe for several processes on one machine) "
        "or --storage logs/optuna.db (SQLite)."
    )
    connect_args: dict[str, Any] = {}
    if url.startswith(("postgresql", "mysql")):
        connect_args["connect_timeout"] = int(timeout)
    try:
        engine = sqlalchemy.create_engine(url, connect_args=connect_args)
    except ModuleNotFoundError as e:
        raise ConfigurationError(
            f"The database driver {e.name!r} for the Optuna storage {redact(url)} is not installed: install it "
            "(PostgreSQL: `pip install 'psycopg[binary]'` for postgresql:// URLs, or psycopg2-binary with "
            "postgresql+psycopg2://; MySQL: `pip install pymysql` with mysql+pymysql://). "
            f"{local_hint}"
        ) from e
    except Exception as e:
        raise ConfigurationError(
            f"Invalid Optuna storage URL {redact(url)}: {e}. Use dialect+driver://user:password@host:port/database "
            f"(e.g. postgresql://user:password@db-host:5432/optuna). {local_hint}"
        ) from e
    try:
        with engine.connect():
            pass
    except Exception as e:
        reason = str(getattr(e, "orig", e)).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        what = (
            "Check that its folder exists and is writable."
            if url.startswith("sqlite")
            else "Check the host, port, user, password, that the database exists and that this machine may connect to it."
        )
        raise ConfigurationError(f"Cannot reach the Optuna storage {redact(url)}: {reason}. {what} {local_hint}") from e
    finally:
        engine.dispose()


def resolve_storage(storage: str | None, log_folder: str, algo: str, check: bool = True) -> str:
    """
    The Optuna storage the zoo should use.

    * None: a journal file ``LOG_FOLDER/ALGO/optuna.log`` (local, resumable, several processes may share it);
    * ``*.log``: a journal file (the zoo's convention);
    * ``*.db`` / ``*.sqlite`` / ``*.sqlite3`` or ``sqlite:///...``: SQLite;
    * any other SQLAlchemy URL (``postgresql://...``, ``mysql+pymysql://...``): an RDB shared by several machines,
      checked to be reachable.

    :param storage: the ``--storage`` argument
    :param log_folder: the ``-f`` argument
    :param algo: the algorithm
    :param check: connect once to RDB storages to fail early with a clear message
    """
    if storage is None:
        path = Path(log_folder, algo, "optuna.log")
        path.parent.mkdir(parents=True, exist_ok=True)
        return str(path)
    if "://" not in storage:
        path = Path(storage)
        if path.suffix == ".log":
            path.parent.mkdir(parents=True, exist_ok=True)
            return storage
        if path.suffix in (".db", ".sqlite", ".sqlite3"):
            path.parent.mkdir(parents=True, exist_ok=True)
            url = f"sqlite:///{path.resolve()}"
            if check:
                check_rdb_storage(url)
            return url
        raise ConfigurationError(
            f"--storage {storage!r} is neither a file nor a URL Optuna knows: use a journal file (logs/optuna.log), an "
            "SQLite file (logs/optuna.db or sqlite:///logs/optuna.db) or an RDB URL (postgresql://user:password@host/db)."
        )
    if storage.startswith("sqlite:///"):
        db_path = storage[len("sqlite:///") :]
        if db_path and db_path != ":memory:":
            with contextlib.suppress(OSError):
                Path(db_path).parent.mkdir(parents=True, exist_ok=True)
    if check:
        check_rdb_storage(storage)
    return storage


__all__ = ["check_rdb_storage", "redact", "resolve_storage"]
