"""The spec front end in one call: text or file -> checked `SpecIR`.

    spec = load_spec("specs/prosthesis_pressure_full.sarp")
    spec = parse_spec(text, path="<string>")
    spec = as_spec(spec_or_path_or_text)   # what every public function taking a spec calls

Pipeline: `sarpdsl.language.parser` (text -> AST) -> `sarpdsl.language.checker` (names, indices, units,
axes) -> `sarpdsl.language.lower` (normalized residual constraints). Every failure on user input
is a `SpecSyntaxError` or `SpecSemanticError` whose message shows the position, the
source line with a caret, and a hint.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from sarpdsl.errors import SarpError, SpecError, SpecSemanticError, SpecSyntaxError
from sarpdsl.ir import SpecIR
from sarpdsl.ir.span import Span
from sarpdsl.language import ast as A
from sarpdsl.language.checker import CheckedSpec, check
from sarpdsl.language.diagnostics import spec_error
from sarpdsl.language.lower import lower
from sarpdsl.language.parser import parse

__all__ = ["as_spec", "load_spec", "parse_spec", "parse_ast", "check_text", "read_spec_text", "MAX_SPEC_BYTES"]

MAX_SPEC_BYTES = 16 * 2**20  # a spec larger than 16 MiB is surely not hand-written


def read_spec_text(path: str | os.PathLike[str]) -> str:
    """Read a spec file as UTF-8; invalid bytes and NUL bytes are errors with a position."""
    p = Path(path)
    shown = str(path)
    try:
        mode = p.stat().st_mode
        if stat.S_ISDIR(mode):
            raise spec_error(SpecSyntaxError, "cannot read spec file: it is a directory", None, None, path=shown)
        if not stat.S_ISREG(mode):  # opening a named pipe would block; a device may never end
            raise spec_error(SpecSyntaxError, "cannot read spec file: not a regular file", None, None, path=shown)
        with p.open("rb") as fh:
            data = fh.read(MAX_SPEC_BYTES + 1)  # bounded: /dev/zero or a pipe has no size to check first
    except OSError as exc:
        raise spec_error(SpecSyntaxError, f"cannot read spec file: {exc.strerror or exc}", None, None, path=shown) from None
    if len(data) > MAX_SPEC_BYTES:
        raise spec_error(SpecSyntaxError, f"spec file is larger than the limit of {MAX_SPEC_BYTES} bytes", None, None, path=shown)
    return decode_spec_bytes(data, shown)


def decode_spec_bytes(data: bytes, path: str = "<bytes>") -> str:
    """UTF-8 decode with errors naming line, column and byte offset."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise spec_error(
            SpecSyntaxError,
            f"invalid UTF-8 byte 0x{data[exc.start]:02x} at byte offset {exc.start}",
            Span(path, line, col, line, col),
            None,
            hint="save the spec as UTF-8 text",
        ) from None
    return _clean_text(text, path)


def _clean_text(text: str, path: str) -> str:
    if text.startswith("\ufeff"):
        text = text[1:]
    nul = text.find("\x00")
    if nul >= 0:
        line = text.count("\n", 0, nul) + 1
        col = nul - (text.rfind("\n", 0, nul) + 1) + 1
        raise spec_error(
            SpecSyntaxError,
            "NUL byte in spec",
            Span(path, line, col, line, col),
            text,
            hint="a spec is plain text; is this a binary file?",
        )
    return text


def parse_ast(text: str, path: str = "<string>") -> A.Spec:
    """Text -> AST (syntax only)."""
    return _guard(lambda: parse(_clean_text(text, path), path), text, path)


def check_text(text: str, path: str = "<string>") -> CheckedSpec:
    """Text -> checked spec (before lowering)."""
    return _guard(lambda: check(parse(_clean_text(text, path), path)), text, path)


def parse_spec(text: str, path: str = "<string>") -> SpecIR:
    """Parse, check and lower spec text. Raises `SpecError` subclasses only."""
    return _guard(lambda: lower(check(parse(_clean_text(text, path), path))), text, path)


def load_spec(path: str | os.PathLike[str]) -> SpecIR:
    """Read, parse, check and lower a `.sarp` file (``path``: a ``str`` or ``os.PathLike``)."""
    if not isinstance(path, str | os.PathLike) or isinstance(os.fspath(path), bytes):
        raise SpecError(f"load_spec takes the path of a .sarp file (a str or os.PathLike), got {type(path).__name__}; "
                        "for spec text use parse_spec")
    if not os.fspath(path).strip():
        raise SpecSyntaxError("the spec path is empty: pass the path of a .sarp file")
    text = read_spec_text(path)
    return parse_spec(text, str(path))


def as_spec(spec: SpecIR | str | os.PathLike[str]) -> SpecIR:
    """The spec any public function accepts: a `SpecIR` (returned as is), a path, or spec text.

    A ``PathLike`` is always a path. A ``str`` holding a line break is spec text (a spec needs at
    least a state and an action declaration, one per line); any other ``str`` is a path.
    """
    if isinstance(spec, SpecIR):
        return spec
    if isinstance(spec, os.PathLike):
        return load_spec(spec)
    if isinstance(spec, str):
        if "\n" in spec or "\r" in spec:
            return parse_spec(spec, "<string>")
        if not spec.strip():
            raise SpecSyntaxError("the spec is empty: pass a SpecIR, a path to a .sarp file, or the spec text")
        return load_spec(spec)
    raise SpecError(f"a spec must be a SpecIR, a path to a .sarp file or the spec text, got {type(spec).__name__}")


def _guard(fn, text: str, path: str):  # type: ignore[no-untyped-def]
    try:
        return fn()
    except SarpError:
        raise
    except RecursionError:
        raise spec_error(
            SpecSemanticError,
            "the spec is nested too deeply",
            None,
            text,
            path=path,
            hint="split deep expressions into named signals and constants",
        ) from None
    except MemoryError:
        raise spec_error(SpecSemanticError, "the spec is too large to expand in memory", None, text, path=path) from None


_ = SpecError
