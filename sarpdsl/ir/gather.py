"""Gather: read entries of the joint vector.

Penalty: none (a leaf). Bounds: the input box itself. Units: those of the signal it
reads. Prints as ``x[i]`` for a single scalar or ``x[i0, i1, ...]`` (first entries) with
its shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from sarpdsl.ir.base import Expr

__all__ = ["Gather"]


@dataclass(frozen=True, eq=False)
class Gather(Expr):
    """``x[:, index]``: index is an int array of any shape; the result has shape ``index.shape``.

    ``label`` is a human name for printing, e.g. ``"pressure"``.
    """

    index: np.ndarray
    label: str = "x"
    shape: tuple[int, ...] = field(init=False)
    _flat: torch.Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        idx = np.asarray(self.index, dtype=np.int64)
        idx.setflags(write=False)
        object.__setattr__(self, "index", idx)
        object.__setattr__(self, "shape", tuple(int(n) for n in idx.shape))
        object.__setattr__(self, "_flat", torch.from_numpy(idx.reshape(-1).copy()))

    def _take(self, x: torch.Tensor) -> torch.Tensor:
        flat = self._flat if self._flat.device == x.device else self._flat.to(x.device)
        return x.index_select(1, flat).reshape((x.shape[0], *self.shape))

    def evaluate(self, x: torch.Tensor) -> torch.Tensor:
        return self._take(x)

    def interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._take(lo), self._take(hi)

    def children(self) -> tuple[Expr, ...]:
        return ()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Gather) and self.label == other.label and np.array_equal(self.index, other.index)

    def __hash__(self) -> int:
        return hash((self.label, self.index.shape, self.index.tobytes()))

    def __str__(self) -> str:
        if self.index.size == 1:
            return f"x[{int(self.index.reshape(-1)[0])}]"
        return f"{self.label}{list(self.shape)}"
