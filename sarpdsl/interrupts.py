"""SIGTERM handled like Ctrl-C: `sigterm_as_interrupt` makes it raise `Terminated`, a `KeyboardInterrupt`.

Every clean-up written for Ctrl-C (stop the worker processes, keep the last checkpoint, write the
best result so far, say how to resume) then also runs when a job scheduler, ``timeout`` or ``kill``
ends the run. `held_interrupts` defers both signals over a short stretch that must not be cut.
Base layer: imports only the standard library.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["Terminated", "sigterm_as_interrupt", "terminated", "held_interrupts", "ignore_sigint"]

_received: list[int] = []  # SIGTERMs seen while `sigterm_as_interrupt` was active


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM while `sigterm_as_interrupt` is active."""


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    _received.append(signum)
    if len(_received) == 1:  # later ones must not cut the clean-up the first one started
        raise Terminated("terminated (SIGTERM)")


def _is_ours(handler: object) -> bool:
    return handler is _on_sigterm


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While active, SIGTERM raises `Terminated` (once) in the main thread; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received.clear()
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def terminated() -> bool:
    """True once a SIGTERM arrived under `sigterm_as_interrupt` (raised or held by `held_interrupts`)."""
    return bool(_received)


@contextmanager
def held_interrupts() -> Iterator[list[int]]:
    """Hold Ctrl-C (and SIGTERM, while `sigterm_as_interrupt` converts it) over the block.

    Yields a list that records the signals held; the caller reports them as an interruption.
    Only the main thread can install signal handlers; elsewhere this holds nothing.
    """
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def hold(signum: int, frame: FrameType | None) -> None:
        got.append(signum)
        if signum == signal.SIGTERM:
            _received.append(signum)

    old_int = signal.signal(signal.SIGINT, hold)
    old_term = signal.getsignal(signal.SIGTERM)
    if _is_ours(old_term):
        signal.signal(signal.SIGTERM, hold)
    try:
        yield got
    finally:
        signal.signal(signal.SIGINT, old_int)
        if _is_ours(old_term):
            signal.signal(signal.SIGTERM, old_term)


def ignore_sigint() -> None:
    """Worker-process initialiser: Ctrl-C goes to the main process, which stops the workers. SIGTERM
    stays at its default, so the main process's ``Process.terminate`` ends a worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
