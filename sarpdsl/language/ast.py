"""The typed AST of a `.sarp` spec: frozen dataclasses, each with a source `Span`.

Equality ignores spans (``field(compare=False)``), so ``parse(print(ast)) == ast``
compares meaning, not layout. The AST records *what was written*, not what it means:
names are unresolved, indices are user-facing (1-based, inclusive ranges), numbers are
the literal values (a literal is never negative: ``-5`` is ``Neg(Num(5))``, except in
the signed bounds of domains and repair options, which store the signed value).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from sarpdsl.ir.span import Span

__all__ = [
    "Node",
    "IExpr",
    "IInt",
    "IName",
    "IBin",
    "Selector",
    "Ref",
    "Expr",
    "Num",
    "Neg",
    "BinOp",
    "AbsE",
    "ReduceE",
    "DeltaE",
    "Formula",
    "Comparison",
    "Conj",
    "Forall",
    "Stmt",
    "ConstDecl",
    "AxisDecl",
    "TensorDeclS",
    "HeadAxis",
    "SignalDecl",
    "PredictorDecl",
    "StrictMarginDecl",
    "ConstraintDecl",
    "OverClause",
    "EpsItem",
    "AroundClause",
    "CertifyDecl",
    "RepairOption",
    "RepairBlock",
    "Spec",
    "NO_SPAN",
]

NO_SPAN = Span.unknown()


@dataclass(frozen=True)
class Node:
    """Base of every AST node."""


# ---- integer index expressions (indices, ranges, forall bounds) --------------------------


@dataclass(frozen=True)
class IExpr(Node):
    """An integer index expression: literals, names (forall variables or integer consts), + and -."""


@dataclass(frozen=True)
class IInt(IExpr):
    value: int
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class IName(IExpr):
    name: str
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class IBin(IExpr):
    op: Literal["+", "-"]
    left: IExpr
    right: IExpr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class Selector(Node):
    """One entry of ``x[...]``: ``axis=lo`` (single index) or ``axis=lo..hi`` (inclusive range).

    ``axis`` is None for positional selectors.
    """

    axis: str | None
    lo: IExpr
    hi: IExpr | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


# ---- real-valued expressions ---------------------------------------------------------------


@dataclass(frozen=True)
class Expr(Node):
    """A real-valued expression over signals and constants."""


@dataclass(frozen=True)
class Ref(Expr):
    """``name[selectors]@time``: a signal, tensor or constant reference."""

    name: str
    selectors: tuple[Selector, ...] = ()
    time: IExpr | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class Num(Expr):
    """A nonnegative literal with an optional unit, e.g. ``50 kPa``."""

    value: float
    unit: str | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class Neg(Expr):
    arg: Expr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class BinOp(Expr):
    op: Literal["+", "-", "*", "/"]
    left: Expr
    right: Expr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class AbsE(Expr):
    """``|e|`` or ``abs(e)``."""

    arg: Expr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class ReduceE(Expr):
    """``min(e)``, ``max(e)``, ``sum(e)``: reduce over the last free axis of ``e``."""

    op: Literal["min", "max", "sum"]
    arg: Expr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class DeltaE(Expr):
    """``Δx`` / ``delta x``: forward difference along x's time axis, ``Δx@t = x@(t+1) - x@t``."""

    arg: Ref
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


# ---- formulas --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Formula(Node):
    """A boolean formula: comparisons joined by ``and``, optionally under ``forall``."""


@dataclass(frozen=True)
class Comparison(Formula):
    """``e0 op0 e1 op1 e2 ...`` (a chain of ``len(ops)`` comparisons), with options.

    ``ops`` are ASCII (``≤`` is stored as ``<=``). ``margin``/``tolerance`` apply to every link.
    """

    operands: tuple[Expr, ...]
    ops: tuple[str, ...]
    margin: Num | None = None
    tolerance: Num | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class Conj(Formula):
    parts: tuple[Comparison, ...]
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class Forall(Formula):
    var: str
    lo: IExpr
    hi: IExpr
    body: Formula
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


# ---- statements ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stmt(Node):
    """A top-level statement."""


@dataclass(frozen=True)
class ConstDecl(Stmt):
    name: str
    value: Expr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class AxisDecl(Node):
    """``t=10`` or ``10`` (a single unnamed axis is called ``i``)."""

    name: str | None
    size: int
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class TensorDeclS(Stmt):
    """``state obs[t=10, ch=8] unit``."""

    role: Literal["state", "action", "feature"]
    name: str
    axes: tuple[AxisDecl, ...]
    unit: str | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class HeadAxis(Node):
    """One axis in a signal's head, ``sensor=1..4`` or ``1..4``."""

    name: str | None
    lo: IExpr
    hi: IExpr
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class SignalDecl(Stmt):
    """``signal pressure[sensor=1..4] := pred[ch=5..8] kPa``."""

    name: str
    head: tuple[HeadAxis, ...]
    source: Ref
    unit: str | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class PredictorDecl(Stmt):
    """``predictor input = [obs, ankle]``: concatenated in order, each flattened row-major."""

    items: tuple[Ref, ...]
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class StrictMarginDecl(Stmt):
    """``strict_margin = 0.01``: the margin of a strict ``<``/``>`` that states none."""

    value: float
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class ConstraintDecl(Stmt):
    """``constraint NAME: formula weight W`` or ``monitor NAME: formula``."""

    kind: Literal["constraint", "monitor"]
    name: str | None
    formula: Formula
    weight: float | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class OverClause(Node):
    """``over target in [lo, hi] unit``."""

    target: Ref
    lo: float
    hi: float
    unit: str | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class EpsItem(Node):
    """``target eps unit`` inside ``around samples eps ...`` (target None: every state entry)."""

    target: Ref | None
    value: float
    unit: str | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class AroundClause(Node):
    items: tuple[EpsItem, ...]
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class CertifyDecl(Stmt):
    """``certify NAME: (over ... | around samples eps ...)+ ensure item, ...``.

    ``ensure`` items are constraint names (str) or inline formulas.
    """

    name: str
    clauses: tuple[OverClause | AroundClause, ...]
    ensure: tuple[str | Formula, ...]
    ensure_spans: tuple[Span, ...] = field(default=(), compare=False, repr=False)
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class RepairOption(Node):
    """``name = value`` (a repair-wide option) or ``name target = value unit`` (per constraint).

    ``target`` is the constraint a per-constraint option (``margin``, ``weight``) applies to,
    e.g. ``margin ankle_rate = 0.5 deg``; None for a repair-wide option such as ``mu0 = 5``.
    """

    name: str
    value: float
    target: str | None = None
    unit: str | None = None
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class RepairBlock(Stmt):
    options: tuple[RepairOption, ...]
    span: Span = field(default=NO_SPAN, compare=False, repr=False)


@dataclass(frozen=True)
class Spec(Node):
    statements: tuple[Stmt, ...]
    path: str = field(default="<string>", compare=False)
    source: str = field(default="", compare=False, repr=False)
