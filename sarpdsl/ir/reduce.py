"""Reduce: ``min``, ``max`` or ``sum`` over the *last* axis of its argument.

Penalty: none by itself. Bounds: min/max/sum of the elementwise bounds (sound because
each is monotone in every argument). Certification lowering: ``sum`` is linear;
``max(a, b) = b + relu(a - b)`` and ``min(a, b) = a - relu(a - b)`` folded pairwise.
Units: unchanged. Prints as ``max(e)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch

from sarpdsl.ir.base import Expr

__all__ = ["Reduce"]

ReduceOp = Literal["min", "max", "sum"]


@dataclass(frozen=True)
class Reduce(Expr):
    op: ReduceOp
    arg: Expr
    shape: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        if self.op not in ("min", "max", "sum"):
            raise ValueError(f"unknown reduction {self.op!r}")
        if not self.arg.shape:
            raise ValueError("cannot reduce a scalar expression")
        object.__setattr__(self, "shape", self.arg.shape[:-1])

    def _apply(self, v: torch.Tensor) -> torch.Tensor:
        if self.op == "sum":
            return v.sum(dim=-1)
        if self.op == "max":
            return v.amax(dim=-1)
        return v.amin(dim=-1)

    def evaluate(self, x: torch.Tensor) -> torch.Tensor:
        return self._apply(self.arg.evaluate(x))

    def interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        al, ah = self.arg.interval(lo, hi)
        return self._apply(al), self._apply(ah)

    def children(self) -> tuple[Expr, ...]:
        return (self.arg,)

    def __str__(self) -> str:
        return f"{self.op}({self.arg})"
