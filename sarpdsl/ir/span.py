"""Source positions, shared by the AST, the IR and error messages."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Span"]


@dataclass(frozen=True, slots=True)
class Span:
    """A region of a spec file. Lines and columns are 1-based; ``end_*`` is exclusive of nothing (inclusive end).

    ``path`` is the file name as the user gave it (``"<string>"`` for text parsed from memory).
    """

    path: str
    line: int
    column: int
    end_line: int
    end_column: int

    def __str__(self) -> str:
        return f"{self.path}:{self.line}:{self.column}"

    @staticmethod
    def unknown(path: str = "<generated>") -> Span:
        return Span(path, 0, 0, 0, 0)

    def to(self, other: Span) -> Span:
        """The span from the start of ``self`` to the end of ``other``; an unknown side yields the other."""
        if self.line == 0:
            return other
        if other.line == 0:
            return self
        return Span(self.path, self.line, self.column, other.end_line, other.end_column)
