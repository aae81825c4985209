"""Linear: ``offset + sum_i coef_i * term_i`` with constant coefficients (broadcasting shapes).

This is where ``+ - * /`` by constants and ``Δx`` (``x@(t+1) - x@t``) lower to.
Penalty: none. Bounds: interval arithmetic, sign of each coefficient picks lo/hi.
Units: all terms must share one unit (checked by the checker); scaling keeps it.
Prints as ``c1*t1 + c2*t2 + offset``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from sarpdsl.ir.base import Expr

__all__ = ["Linear"]


def _broadcast_value(v: torch.Tensor, n: int, shape: tuple[int, ...]) -> torch.Tensor:
    # Const evaluates to (N,); align its trailing dims with the target shape.
    if v.dim() == 1 and shape:
        v = v.reshape((n,) + (1,) * len(shape))
    return v.expand((n, *shape))


@dataclass(frozen=True)
class Linear(Expr):
    terms: tuple[tuple[float, Expr], ...]
    offset: float = 0.0
    shape: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        if not self.terms:
            raise ValueError("Linear needs at least one term")
        for c, _ in self.terms:
            if not math.isfinite(c):
                raise ValueError(f"non-finite coefficient {c!r}")
        shape = tuple(np.broadcast_shapes(*(t.shape for _, t in self.terms)))
        object.__setattr__(self, "shape", tuple(int(s) for s in shape))

    def evaluate(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[0]
        out = torch.full((n, *self.shape), float(self.offset), dtype=x.dtype, device=x.device)
        for c, t in self.terms:
            out = out + c * _broadcast_value(t.evaluate(x), n, self.shape)
        return out

    def interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = lo.shape[0]
        out_lo = torch.full((n, *self.shape), float(self.offset), dtype=lo.dtype, device=lo.device)
        out_hi = out_lo.clone()
        for c, t in self.terms:
            tl, th = t.interval(lo, hi)
            tl = _broadcast_value(tl, n, self.shape)
            th = _broadcast_value(th, n, self.shape)
            if c >= 0:
                out_lo = out_lo + c * tl
                out_hi = out_hi + c * th
            else:
                out_lo = out_lo + c * th
                out_hi = out_hi + c * tl
        return out_lo, out_hi

    def children(self) -> tuple[Expr, ...]:
        return tuple(t for _, t in self.terms)

    def __str__(self) -> str:
        parts: list[str] = []
        for c, t in self.terms:
            sign = "-" if c < 0 else "+"
            mag = abs(c)
            body = str(t) if mag == 1.0 else f"{mag!r}*{t}"
            parts.append(f"{sign} {body}")
        if self.offset != 0.0:
            parts.append(f"{'-' if self.offset < 0 else '+'} {abs(self.offset)!r}")
        text = " ".join(parts)
        return text[2:] if text.startswith("+ ") else "-" + text[2:]
