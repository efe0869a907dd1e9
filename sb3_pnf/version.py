"""The package version, and which code exactly is running (for the records a run or a study keeps)."""

from __future__ import annotations

import subprocess
from pathlib import Path

__version__ = "0.1.0"

#: The paths whose edits change what a run trains (the package, the zoo's per-task hyperparameters, the entry point).
CODE_PATHS = ("sb3_pnf", "zoo_configs", "train.py")


def code_version() -> dict[str, str | bool | None]:
    """
    The code that runs: the package version and, when the package is imported from a git checkout, its commit and
    whether :data:`CODE_PATHS` have uncommitted edits (``dirty``: the commit alone does not say what ran).

    Read afresh at each call (git asked with a timeout, a few milliseconds): a long-lived process, e.g. a Ray worker
    reused for many jobs, records the code on disk when each job starts. Outside a git checkout (an installed wheel),
    without git, or when git does not answer, ``commit`` and ``dirty`` are None.

    :return: ``{"version": ..., "commit": ... | None, "dirty": bool | None}``
    """
    root = Path(__file__).resolve().parent.parent
    version: dict[str, str | bool | None] = {"version": __version__, "commit": None, "dirty": None}

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()  # fmt: skip

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root:  # inside another repository: not its commit
            return version
        commit = git("rev-parse", "HEAD")
        status = git("status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS)
    except (OSError, subprocess.SubprocessError):  # no git, not a checkout, or git did not answer
        return version
    version.update(commit=commit, dirty=bool(status.strip()))
    return version
