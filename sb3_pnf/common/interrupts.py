"""
Interrupts that never cut a file write in half.

A signal handler that raises (Ctrl-C's ``KeyboardInterrupt``, or SIGTERM handled as Ctrl-C by ``train.py`` and the
study driver) can fire anywhere, including inside ``torch.save``: the zip writer's clean-up then fails with its own
error ("unexpected pos ..."), which replaces the interrupt, so the caller that would have saved the run on an
interrupt sees a crash instead. The package's handlers therefore go through :func:`raise_unless_deferred`, and every
atomic write (:func:`sb3_pnf.common.io.atomic_path`) runs inside :func:`interrupts_deferred`: an interrupt that
arrives during a write is raised as soon as the write is complete.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

# Writes in progress on the main thread (signal handlers run there only) and the interrupts they held back
_depth = 0
_pending: list[BaseException] = []


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a batch scheduler's stop before its SIGKILL), handled as Ctrl-C is."""

    def __init__(self, signum: int = signal.SIGTERM) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def raise_unless_deferred(exception: BaseException) -> None:
    """
    For signal handlers: raise ``exception`` now, or, inside :func:`interrupts_deferred`, when the block ends.

    :param exception: what the signal means (``KeyboardInterrupt`` or a subclass)
    """
    if _depth > 0:
        _pending.append(exception)
        return
    # Raised now, it stands for any held back that a block's end had not raised yet (a signal arriving just as the
    # block ends): none is left to fire, stale, at the end of a later write
    _pending.clear()
    raise exception


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """
    Hold back the interrupts that handlers raise through :func:`raise_unless_deferred` until the block is done; the
    first one held back is raised then (before the block's own exception, if any, which it carries as context).
    Blocks nest; only the outermost one raises. On other threads this does nothing: signal handlers run on the main
    thread only.
    """
    global _depth
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0 and _pending:
            held = _pending[0]
            _pending.clear()
            raise held


@contextlib.contextmanager
def signals_raise(handlers: dict[int, Callable[[int], BaseException]]) -> Iterator[None]:
    """
    Install handlers that raise ``handlers[signum](signum)`` (deferred during writes) for the block's duration, then
    restore the previous handlers. Off the main thread (where Python cannot install handlers) it does nothing.

    :param handlers: signal number -> the exception it raises, e.g. ``{signal.SIGTERM: Terminated}``
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(signum: int, frame: Any) -> None:
        raise_unless_deferred(handlers[signum](signum))

    previous = {signum: signal.signal(signum, handle) for signum in handlers}
    try:
        yield
    finally:
        for signum, before in previous.items():
            signal.signal(signum, before if before is not None else signal.SIG_DFL)


def keyboard_interrupt(signum: int) -> BaseException:
    """Ctrl-C's exception, for :func:`signals_raise` (``{signal.SIGINT: keyboard_interrupt}``)."""
    return KeyboardInterrupt()
