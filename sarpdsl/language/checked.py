"""The checked spec: what `checker.check` produces and `lower` consumes.

Values inside a formula (`Val`) are linear combinations of *atoms* (gathers, ``|.|``,
reductions) over named axes; `CheckedSpec` holds the resolved layout, signals, constraints,
domains and repair options.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from sarpdsl.ir.layout import Layout, SignalInfo
from sarpdsl.ir.span import Span
from sarpdsl.ir.spec import RepairOptions
from sarpdsl.language import ast as A
from sarpdsl.language.units import Unit

__all__ = ["Axis", "Leaf", "AbsAtom", "RedAtom", "Atom", "Lin", "Val", "CheckedAtom", "CheckedConstraint",
           "CheckedDomain", "CheckedSpec"]

# ---- values --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """An axis of a value: ``name`` with user-facing indices ``base .. base+size-1``."""

    name: str
    size: int
    base: int

    def __str__(self) -> str:
        return f"{self.name}={self.base}..{self.base + self.size - 1}"


@dataclass(frozen=True, eq=False)
class Leaf:
    """Gathered joint-vector positions; ``index`` has shape (*scope var sizes, *free sizes)."""

    index: np.ndarray
    label: str
    nfree: int


@dataclass(frozen=True, eq=False)
class AbsAtom:
    arg: Lin
    nfree: int


@dataclass(frozen=True, eq=False)
class RedAtom:
    """Reduction over the last free axis of ``arg`` (``arg`` has nfree + 1 free axes)."""

    op: Literal["min", "max", "sum"]
    arg: Lin
    nfree: int


Atom = Leaf | AbsAtom | RedAtom


@dataclass(frozen=True, eq=False)
class Lin:
    """``offset + sum coef * atom``; every atom has free axes equal to ``free`` or none."""

    terms: tuple[tuple[float, Atom], ...]
    offset: float
    free: tuple[Axis, ...]


@dataclass(frozen=True, eq=False)
class Val:
    """A checked expression value: a constant (``lin is None``) or a linear form, with a unit."""

    lin: Lin | None
    const: float
    unit: Unit
    span: Span

    @property
    def free(self) -> tuple[Axis, ...]:
        return () if self.lin is None else self.lin.free

    @property
    def is_const(self) -> bool:
        return self.lin is None


# ---- checked spec ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CheckedAtom:
    """One link ``left op right`` of a comparison chain, under the quantified variables ``scope``."""

    left: Val
    op: str
    right: Val
    margin: float | None
    tolerance: float | None
    span: Span
    scope: tuple[Axis, ...]
    unit: Unit


@dataclass(frozen=True, eq=False)
class CheckedConstraint:
    name: str
    role: Literal["repair", "monitor"]
    weight: float
    atoms: tuple[CheckedAtom, ...]
    span: Span
    source: str
    repair_margin: float | None = None  # from `margin NAME = ...` in the repair block


@dataclass(frozen=True, eq=False)
class CheckedDomain:
    name: str
    kind: Literal["box", "around_samples"]
    span: Span
    ensure_names: tuple[str, ...]
    inline: tuple[CheckedConstraint, ...]
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    eps: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class CheckedSpec:
    path: str
    source: str
    ast: A.Spec
    layout: Layout
    signals: dict[str, SignalInfo]
    constants: dict[str, float]
    constraints: tuple[CheckedConstraint, ...]
    domains: tuple[CheckedDomain, ...]
    options: RepairOptions
    strict_margin: float
