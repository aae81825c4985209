"""Base class of residual expressions ("atoms").

An IR expression is evaluated on the *joint vector* of a batch,

    x = concat(state_flat, action_flat, feature_flat)     shape (N, D)

where the offsets of the three parts are given by `Layout`. Every expression has a
static ``shape`` (the shape of one sample's value); evaluating it on ``x`` of shape
(N, D) gives a tensor of shape (N, *shape). Constraint residuals have shape (K,):
one scalar residual per expanded index (time step, sensor, ...).

Every atom keeps one contract, in its own module:
  * ``evaluate``   - vectorised torch value (used by the penalty compiler and falsifiers);
  * ``interval``   - sound interval bounds given elementwise bounds on x (used as a
                     cheap reference by the certifier and in soundness tests);
  * ``__str__``    - how it prints (the normalized residual form shown by ``sarp check``);
  * units rule     - stated in the atom's docstring, enforced by the checker.
All atoms are piecewise linear in x, so the certifier can express them with
Linear and ReLU layers.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator

import torch

__all__ = ["Expr"]


class Expr(ABC):
    """A piecewise-linear function of the joint vector x, of static per-sample ``shape``."""

    shape: tuple[int, ...]

    @abstractmethod
    def evaluate(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, D) joint vector -> (N, *self.shape)."""

    @abstractmethod
    def interval(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sound elementwise bounds. lo, hi: (N, D) with lo <= hi -> two tensors (N, *self.shape)."""

    @abstractmethod
    def children(self) -> tuple[Expr, ...]:
        """Direct sub-expressions."""

    @abstractmethod
    def __str__(self) -> str: ...

    def walk(self) -> Iterator[Expr]:
        """Pre-order traversal of this expression and all sub-expressions."""
        yield self
        for child in self.children():
            yield from child.walk()
