"""The error hierarchy. Every error sarpdsl raises on bad user input is a `SarpError`.

Never use ``assert`` on user input: raise one of these instead.
"""

from __future__ import annotations

__all__ = [
    "SarpError",
    "SpecError",
    "SpecSyntaxError",
    "SpecSemanticError",
    "ShapeError",
    "ModelFormatError",
    "DataError",
    "OutputError",
    "RepairError",
    "InfeasibleRepairError",
    "CertificationError",
    "BackendError",
    "check_seed",
]


class SarpError(Exception):
    """Root of every error sarpdsl raises on purpose."""


class SpecError(SarpError):
    """A `.sarp` spec is wrong. The message carries `path:line:col`, the source line, a caret and a hint.

    Attributes are optional so that programmatic callers can inspect the position.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | None = None,
        line: int | None = None,
        column: int | None = None,
        hint: str | None = None,
    ) -> None:
        super().__init__(message)
        self.path = path
        self.line = line
        self.column = column
        self.hint = hint


class SpecSyntaxError(SpecError):
    """The spec does not parse."""


class SpecSemanticError(SpecError):
    """The spec parses but means nothing sensible: unknown names, bad indices, unit or shape mismatch."""


class ShapeError(SarpError):
    """A tensor or model has the wrong shape. The message names both the expected and the actual shape."""


class ModelFormatError(SarpError):
    """A model file is unreadable, unsafe (needs pickled code) or describes an unsupported architecture."""


class DataError(SarpError):
    """A data file or array is missing, malformed, non-finite or has the wrong layout."""


class OutputError(SarpError):
    """An output path cannot be written as asked (a file where a directory is needed, or the reverse).

    The commands check their outputs before any work starts; a write that fails anyway raises it too.
    """


class RepairError(SarpError):
    """Repair could not run as configured."""


class InfeasibleRepairError(RepairError):
    """A provable (QP) repair problem has no solution. `report` says which samples and constraints conflict."""

    def __init__(self, message: str, report: object | None = None) -> None:
        super().__init__(message)
        self.report = report


class CertificationError(SarpError):
    """Certification could not run as configured (unsupported layer, bad domain, ...)."""


class BackendError(CertificationError):
    """A bound-propagation or solver backend failed or is not installed."""


def check_seed(seed: object, error: type[SarpError] = SarpError, what: str = "seed") -> int:
    """``seed`` as an int if it is an integer in [0, 2**63) (what torch and numpy both take); else ``error``."""
    import numbers

    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= int(seed) < 2**63:
        raise error(f"{what} must be an integer in [0, 2**63), got {seed!r}")
    return int(seed)
