"""
A tiny launcher: ``python launch.py PARENT_PID PROGRAM ARGS...`` asks the kernel to SIGKILL it when its parent dies,
then becomes ``PROGRAM ARGS...`` (``exec``).

A study job's worker must not outlive the Ray worker that started it (a lost node, a cancelled task, a driver
killed with SIGKILL). Linux's ``PR_SET_PDEATHSIG`` does that, and survives ``exec``; but setting it from a
``preexec_fn`` runs Python code between ``fork`` and ``exec`` of a multithreaded process (a Ray worker), which Python
documents as unsafe. This launcher is its own single-threaded process, so the call is safe here. It is run by its
file path, so it imports nothing of the package (its start costs a bare interpreter's).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def main(argv: list[str]) -> None:
    if len(argv) < 2 or not argv[0].isdigit():
        raise SystemExit("usage: python launch.py PARENT_PID PROGRAM [ARGS...]")
    parent = int(argv[0])
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the call: nobody waits for us
            raise SystemExit(f"launch.py: parent {parent} is gone")
    os.execvp(argv[1], argv[1:])


if __name__ == "__main__":
    main(sys.argv[1:])
