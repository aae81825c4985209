"""Normalized constraints: ``quantity (<=|>=|==) bound`` over K expanded scalar instances.

The residual form is the single semantic source of truth for both the penalty compiler
and the certifier:

    sense '<=' :  r = quantity - (bound - margin)          holds iff r <= 0
    sense '>=' :  r = (bound + margin) - quantity          holds iff r <= 0
    sense '==' :  r = |quantity - bound| - tolerance       holds iff r <= 0

A strict ``<`` (``>``) is stored as ``<=`` (``>=``) with ``strict=True`` and its stated
``margin`` (> 0, so the strict inequality really holds when r <= 0).
Violation (penalty) is ``relu(r)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import torch

from sarpdsl.ir.abs import Abs
from sarpdsl.ir.base import Expr
from sarpdsl.ir.linear import Linear
from sarpdsl.ir.span import Span

__all__ = ["Constraint", "Sense"]

Sense = Literal["<=", ">=", "=="]


@dataclass(frozen=True, eq=False)
class Constraint:
    """One named constraint, expanded to ``count`` scalar residuals.

    ``quantity`` has shape (K,). ``axes``/``axis_sizes`` describe how the K instances were
    expanded (e.g. ``("t", "sensor")`` with sizes ``(30, 4)``, row-major); ``labels[k]``
    names instance k for reports, e.g. ``"t=3, sensor=2"``.
    ``role`` is ``"repair"`` for constraints repair enforces and the certifier proves, and
    ``"monitor"`` for evaluation-only predicates (e.g. ``min(scan) >= 0.3``).
    ``weight`` scales the constraint's penalty in repair; ``repair_margin`` (in the constraint's
    unit, set by ``margin NAME = ...`` in the spec's ``repair { }`` block) is the margin repair
    aims for on this constraint only. Neither changes the residual, so neither changes what is
    checked or certified.
    """

    name: str
    quantity: Expr
    sense: Sense
    bound: float
    span: Span
    margin: float = 0.0
    tolerance: float = 0.0
    strict: bool = False
    weight: float = 1.0
    repair_margin: float | None = None  # repair aims for residual <= -repair_margin; None: the repair-wide margin
    unit: str | None = None
    axes: tuple[str, ...] = ()
    axis_sizes: tuple[int, ...] = ()
    labels: tuple[str, ...] = ()
    role: Literal["repair", "monitor"] = "repair"
    source: str = ""
    _residual: Expr | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if len(self.quantity.shape) != 1:
            raise ValueError(f"constraint quantity must have shape (K,), got {self.quantity.shape}")

    @property
    def count(self) -> int:
        return self.quantity.shape[0]

    @cached_property
    def residual(self) -> Expr:
        """The residual expression, shape (K,): the constraint holds iff every entry is <= 0."""
        q = self.quantity
        if self.sense == "<=":
            return Linear(((1.0, q),), -(self.bound - self.margin))
        if self.sense == ">=":
            return Linear(((-1.0, q),), self.bound + self.margin)
        return Linear(((1.0, Abs(Linear(((1.0, q),), -self.bound))),), -self.tolerance)

    def violation(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, D) joint vector -> (N, K) nonnegative violations relu(residual)."""
        return torch.relu(self.residual.evaluate(x))

    def threshold_text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        op = {"<=": "<" if self.strict else "<=", ">=": ">" if self.strict else ">=", "==": "=="}[self.sense]
        return f"{op} {self.bound!r}{unit}"

    def __str__(self) -> str:
        return f"{self.name}: {self.residual} <= 0   [{self.count} scalar]"
