"""Const: a scalar constant, broadcast to any shape.

Penalty: none. Bounds: [c, c]. Units: those of the literal (or dimensionless, which
adopts the other side's unit). Prints as the number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from sarpdsl.ir.base import Expr

__all__ = ["Const"]


@dataclass(frozen=True)
class Const(Expr):
    value: float
    shape: tuple[int, ...] = field(default=(), init=False)

    def __post_init__(self) -> None:
        if not math.isfinite(self.value):
            raise ValueError(f"non-finite constant {self.value!r}")  # the checker rejects these first

    def evaluate(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0],), float(self.value), dtype=x.dtype, device=x.device)

    def interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v = self.evaluate(lo)
        return v, v

    def children(self) -> tuple[Expr, ...]:
        return ()

    def __str__(self) -> str:
        return repr(float(self.value))
