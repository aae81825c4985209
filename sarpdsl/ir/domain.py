"""Certification domains over the policy's input (state) space."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from sarpdsl.ir.constraint import Constraint
from sarpdsl.ir.span import Span

__all__ = ["CertifyDomain"]


@dataclass(frozen=True, eq=False)
class CertifyDomain:
    """``certify NAME: ... ensure ...``.

    kind ``"box"``:            one global box ``lower <= s_flat <= upper`` (both shape (Ds,)).
    kind ``"around_samples"``: one box ``[s_i - eps, s_i + eps]`` per data sample s_i supplied at
                               certification time; ``eps`` has shape (Ds,) (0 for unperturbed dims).
    ``constraints`` are the constraints to prove on the domain (IR, role "repair" or inline).
    """

    name: str
    kind: Literal["box", "around_samples"]
    constraints: tuple[Constraint, ...]
    span: Span
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    eps: np.ndarray | None = None

    def boxes(self, samples: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """-> (lower, upper), each (B, Ds) float64: the boxes this domain covers."""
        if self.kind == "box":
            assert self.lower is not None and self.upper is not None  # internal invariant, set by the checker
            return self.lower[None, :].astype(np.float64), self.upper[None, :].astype(np.float64)
        if samples is None:
            raise ValueError(f"domain `{self.name}` is `around samples` and needs data samples")
        assert self.eps is not None
        s = np.asarray(samples, dtype=np.float64)
        return s - self.eps[None, :], s + self.eps[None, :]
