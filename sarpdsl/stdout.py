"""Keep stdout for our results: solver libraries write banners to file descriptor 1.

HiGHS (the MILP and a QP fallback solver, via cvxpy) prints ``Running HiGHS ...`` straight to
fd 1 from C++, past ``sys.stdout``, whatever its log options say. `stdout_to_stderr` points fd 1
at fd 2 for the duration of a solver call and flushes the C buffers before restoring it, so
the banner lands on stderr. Process-wide while active: another thread's stdout output in that
window also goes to stderr (never the reverse).
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["stdout_to_stderr"]


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)  # fflush(NULL): every C stdio output stream
    except (OSError, AttributeError):  # no C library handle (unusual platforms): nothing buffered we can reach
        pass


@contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Within the block, anything written to fd 1 (Python or C) goes to fd 2."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (AttributeError, ValueError):  # replaced or closed streams
        pass
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 at all (a daemon): nothing to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        _flush_c_stdio()
        os.dup2(saved, 1)
        os.close(saved)
