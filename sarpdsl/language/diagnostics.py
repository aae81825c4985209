"""Error formatting for specs: ``path:line:col: error: message``, the source line, a caret, a hint.

Example::

    specs/nav.sarp:7:24: error: unknown signal `scn`
        constraint clear: min(scn) >= 0.3 m
                              ^^^
    hint: did you mean `scan`?
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

from sarpdsl.errors import SpecError
from sarpdsl.ir.span import Span

__all__ = ["render", "spec_error", "did_you_mean", "source_line"]

_WINDOW = 100  # characters of a long source line shown around the error column


def source_line(source: str, line: int) -> str | None:
    """The 1-based ``line`` of ``source`` without its newline (None if out of range)."""
    if line < 1:
        return None
    start = 0
    for _ in range(line - 1):
        nxt = source.find("\n", start)
        if nxt < 0:
            return None
        start = nxt + 1
    end = source.find("\n", start)
    text = source[start:] if end < 0 else source[start:end]
    return text.rstrip("\r")


def _printable(text: str) -> str:
    # One output character per input character keeps the caret aligned.
    return "".join(ch if ch.isprintable() else " " for ch in text)


def render(
    message: str,
    *,
    path: str,
    line: int | None,
    column: int | None,
    source: str | None = None,
    end_column: int | None = None,
    hint: str | None = None,
) -> str:
    """The full multi-line error text. Columns are 1-based; ``end_column`` is inclusive."""
    head = f"{path}:{line}:{column}: error: {message}" if line else f"{path}: error: {message}"
    out = [head]
    text = source_line(source, line) if (source is not None and line) else None
    if text is not None and column is not None and column >= 1:
        width = 1 if end_column is None or end_column < column else end_column - column + 1
        col0 = column - 1
        lo = 0
        if len(text) > _WINDOW:
            lo = max(0, min(col0 - _WINDOW // 2, len(text) - _WINDOW))
        shown = text[lo : lo + _WINDOW]
        prefix = "..." if lo > 0 else ""
        suffix = "..." if lo + _WINDOW < len(text) else ""
        width = max(1, min(width, len(shown) - (col0 - lo))) if col0 - lo < len(shown) else 1
        out.append("    " + prefix + _printable(shown) + suffix)
        out.append("    " + " " * (len(prefix) + col0 - lo) + "^" * width)
    if hint:
        out.append(f"hint: {hint}")
    return "\n".join(out)


def spec_error(
    cls: type[SpecError],
    message: str,
    span: Span | None,
    source: str | None,
    *,
    path: str | None = None,
    hint: str | None = None,
) -> SpecError:
    """Build a `SpecError` whose text is ``render(...)``; attributes keep the parts.

    Besides ``path``/``line``/``column``/``hint`` the error has ``summary`` (the bare
    message) and ``span``.
    """
    if span is not None and span.line > 0:
        p, line, col = span.path, span.line, span.column
        end = span.end_column if span.end_line == span.line else None
    else:
        p, line, col, end = (path or (span.path if span else "<string>")), None, None, None
    text = render(message, path=p, line=line, column=col, source=source, end_column=end, hint=hint)
    err = cls(text, path=p, line=line, column=col, hint=hint)
    err.summary = message  # type: ignore[attr-defined]
    err.span = span  # type: ignore[attr-defined]
    return err


def did_you_mean(name: str, candidates: Iterable[str]) -> str | None:
    """``"did you mean `scan`?"`` for the closest candidate, or None."""
    close = difflib.get_close_matches(name, sorted(set(candidates)), n=1, cutoff=0.6)
    return f"did you mean `{close[0]}`?" if close else None
