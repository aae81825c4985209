"""Checks on the files a user names, so that each mistake gets one line that says what is wrong.

Input files: `check_input_file` tells "no such file" from "is a directory" from "not a regular
file"; `load_array` reads ``.npy`` / ``.npz`` without pickle and says "not a NumPy .npy file"
for anything else; `real_array` is the one rule for the numbers in them. Output paths:
`check_output_dir` and `check_output_file` run *before* any work starts (a finished
certification must not be lost to a typo in ``--out``).
Base layer: imports only the standard library, numpy and `sarpdsl.errors`.
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from sarpdsl.errors import DataError, OutputError

__all__ = ["plain_message", "check_input_file", "load_array", "real_array", "check_output_dir", "check_output_file"]

_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_NPY_MAGIC = b"\x93NUMPY"


def plain_message(exc: BaseException) -> str:
    """The first line of an exception's text, without ANSI escape codes (torch colours some of its errors)."""
    text = _ANSI.sub("", str(exc)).strip()
    return text.splitlines()[0].strip() if text else type(exc).__name__


def check_input_file(path: str | os.PathLike[str], what: str, error: type[Exception] = DataError) -> Path:
    """``path`` as a Path if it is a regular file; else ``error`` saying "no such", "is a directory" or
    "not a regular file" (a named pipe or a device would block or never end)."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        raise error(f"{p}: no such {what}") from None
    except OSError as exc:
        raise error(f"{p}: cannot read {what}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(mode):
        raise error(f"{p}: is a directory, expected a {what}")
    if not stat.S_ISREG(mode):
        raise error(f"{p}: not a regular file, expected a {what}")
    return p


def _head(p: Path, n: int = 8) -> bytes:
    try:
        with p.open("rb") as fh:
            return fh.read(n)
    except OSError as exc:
        raise DataError(f"{p}: cannot read: {exc.strerror or exc}") from None


def load_array(path: str | os.PathLike[str], what: str = "data file") -> np.ndarray | np.lib.npyio.NpzFile:
    """Read a ``.npy`` array or an ``.npz`` archive (by content, never unpickling).

    -> ndarray for ``.npy``; an open ``NpzFile`` for ``.npz`` (use it as a context manager).
    Anything else is a one-line `DataError`: not a NumPy file, object arrays, truncated data.
    """
    p = check_input_file(path, what)
    head = _head(p)
    if not head.startswith(_NPY_MAGIC) and not zipfile.is_zipfile(p):
        kind = "an .npz archive" if p.suffix.lower() == ".npz" else "a NumPy .npy file"
        shown = head[:6].decode("ascii", "replace") if head else ""
        detail = "it is empty" if not head else f"it starts with {shown!r}, not the .npy header"
        raise DataError(f"{p}: not {kind} ({detail}); save arrays with numpy.save or numpy.savez")
    try:
        return np.load(p, allow_pickle=False)
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise DataError(f"{p}: holds Python objects (an object array), which need pickle and are refused; "
                            "save a numeric array") from None
        raise DataError(f"{p}: cannot read the {what}: {plain_message(exc)}") from None
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise DataError(f"{p}: cannot read the {what}: {plain_message(exc)}") from None


def _first_row(bad: np.ndarray) -> int:
    return int(np.argmax(bad.reshape(bad.shape[0], -1).any(axis=1))) if bad.ndim else 0


def real_array(value: object, what: str, fits: type[np.floating] = np.float32) -> np.ndarray:
    """Array-like of real numbers (any shape) -> float64 ndarray (native byte order), or a one-line `DataError`.

    The one rule for states, samples and labels: integers or floats of any byte order; not bool,
    complex, strings or objects; every value finite and within the range of ``fits``, the dtype
    the models run in (float32 unless told otherwise: 1e300 is finite in float64 but inf there).
    """
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{what}: cannot convert to a numeric array: {plain_message(exc)}") from None
    if arr.dtype.kind not in "iuf":
        raise DataError(f"{what} have dtype {arr.dtype}, expected real numbers (integers or floats)")
    out = arr.astype(np.float64)
    finite = np.isfinite(out)
    if not finite.all():
        raise DataError(f"{what} contain non-finite values: NaN or infinite (first at row {_first_row(~finite)})")
    limit = float(np.finfo(fits).max)
    big = np.abs(out) > limit
    if big.any():
        name = np.dtype(fits).name
        raise DataError(f"{what} hold values beyond {name}'s range (|value| <= {limit:.4g}; first at row {_first_row(big)}, "
                        f"{float(out[np.unravel_index(int(np.argmax(big)), big.shape)]):.4g}): the models run in {name}")
    return out


def _nearest_existing(p: Path) -> Path:
    q = p.absolute()
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _probe_writable(directory: Path) -> str | None:
    """None if a file can be created in ``directory`` (tried, then removed); else the OS's reason.

    ``os.access`` is not enough: root passes it for /proc and for read-only mounts' permission bits.
    """
    try:
        fd, name = tempfile.mkstemp(prefix=".sarp-probe-", suffix=".tmp", dir=directory)
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    os.close(fd)
    try:
        os.unlink(name)
    except OSError:
        pass
    return None


def _check_creatable(p: Path, what: str) -> None:
    """A path that does not exist yet: its nearest existing ancestor must be a writable directory."""
    anc = _nearest_existing(p)
    if not anc.is_dir():
        raise OutputError(f"{what} {p}: cannot be created, {anc} is a file, not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: cannot be created, directory {anc} is not writable")
    reason = _probe_writable(anc)
    if reason is not None:
        raise OutputError(f"{what} {p}: cannot be created in {anc} ({reason})")


def check_output_dir(path: str | os.PathLike[str], files: Iterable[str] = (), what: str = "--out") -> Path:
    """``path`` is (or can become) a writable directory, and each of ``files`` inside it can be replaced.

    Raises `OutputError` in one line; leaves nothing behind (a probe file is created and removed).
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputError(f"{what} {p}: is a file, expected a directory (its outputs are written into it)")
        reason = _probe_writable(p) if os.access(p, os.W_OK | os.X_OK) else "permission denied"
        if reason is not None:
            raise OutputError(f"{what} {p}: the directory is not writable ({reason})")
        for name in files:
            target = p / name
            if target.is_dir():
                raise OutputError(f"{what} {p}: {target} is a directory; it must be a file or absent")
    else:
        _check_creatable(p, what)
    return p


def check_output_file(path: str | os.PathLike[str], what: str = "--out", hint: str = "") -> Path:
    """``path`` names a file that can be written (absent, or an existing regular file); `OutputError` otherwise.

    ``hint`` is appended to the "is a directory" message (e.g. "pass --out FILE.html").
    """
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a directory, expected a file name" + (f"; {hint}" if hint else ""))
    if p.exists():
        if not p.is_file():
            raise OutputError(f"{what} {p}: not a regular file")
        parent = p.absolute().parent
        reason = _probe_writable(parent) if os.access(parent, os.W_OK | os.X_OK) else "permission denied"
        if reason is not None:
            raise OutputError(f"{what} {p}: directory {parent} is not writable ({reason})")
    else:
        _check_creatable(p, what)
    return p
