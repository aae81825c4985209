"""Abs: elementwise ``|e|``.

Penalty: none by itself (it is part of a residual). Bounds: if the interval straddles 0
the lower bound is 0. Certification lowering: ``relu(e) + relu(-e)``. Units: unchanged.
Prints as ``|e|``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from sarpdsl.ir.base import Expr

__all__ = ["Abs"]


@dataclass(frozen=True)
class Abs(Expr):
    arg: Expr
    shape: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", self.arg.shape)

    def evaluate(self, x: torch.Tensor) -> torch.Tensor:
        return self.arg.evaluate(x).abs()

    def interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        al, ah = self.arg.interval(lo, hi)
        out_hi = torch.maximum(al.abs(), ah.abs())
        out_lo = torch.where((al <= 0) & (ah >= 0), torch.zeros_like(al), torch.minimum(al.abs(), ah.abs()))
        return out_lo, out_hi

    def children(self) -> tuple[Expr, ...]:
        return (self.arg,)

    def __str__(self) -> str:
        return f"|{self.arg}|"
