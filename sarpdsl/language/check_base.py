"""The spec checker's shared state: names in scope, source text, error construction, limits.

`sarpdsl.language.checker` assembles the checker from one class per concern, each a subclass
of the one it calls: `CheckerBase` (this module) -> `check_index.IndexChecker` (integer
indices and selections) -> `check_exprs.ExprChecker` (values, units, axes) ->
`check_decls.DeclChecker` (tensors, signals, constants, the predictor, `repair { }`) and
`check_constraints.ConstraintChecker` (formulas, comparisons, `certify` domains).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sarpdsl.errors import SpecSemanticError
from sarpdsl.ir.layout import Layout, Role, SignalInfo, TensorDecl
from sarpdsl.ir.span import Span
from sarpdsl.language import ast as A
from sarpdsl.language.checked import (
    Axis,
)
from sarpdsl.language.diagnostics import did_you_mean, spec_error
from sarpdsl.language.parser import KEYWORDS, UNITS
from sarpdsl.language.units import Unit

MAX_TENSOR_SIZE = 10**7  # entries per declared tensor
MAX_INSTANCES = 10**6  # scalar constraint instances per spec (sum of K over all constraints)
MAX_ELEMENTS = 10**7  # gathered entries per constraint (K times reduction sizes)
MAX_ABS_NUMBER = 1e15  # larger literals are almost surely typos
_LIMIT_TEXT = f"{MAX_ABS_NUMBER:.0e}".replace("e+", "e")  # 1e15, as the docs write it
PER_CONSTRAINT_OPTIONS = ("margin", "weight")  # repair options a `repair { }` block may set for one constraint
DEFAULT_STRICT_MARGIN = 1e-6  # margin of a strict < or > when neither the comparison nor the spec states one


@dataclass
class _Sym:
    """A name in scope: a tensor or signal (info) or a constant."""

    kind: Literal["tensor", "signal", "const"]
    span: Span
    info: SignalInfo | None = None
    value: float = 0.0
    unit: Unit = ()


@dataclass
class _Var:
    name: str
    lo: int
    hi: int
    pos: int
    used: bool = False

    @property
    def axis(self) -> Axis:
        return Axis(self.name, self.hi - self.lo + 1, self.lo)


@dataclass
class _Affine:
    """An integer index: ``offset + sum coef[var] * var``."""

    offset: int
    coef: dict[str, int] = field(default_factory=dict)

    @property
    def static(self) -> bool:
        return not any(self.coef.values())


def _ispan(e: A.IExpr) -> Span:
    return getattr(e, "span", A.NO_SPAN)  # type: ignore[no-any-return]


class CheckerBase:
    layout: Layout  # set by `_Checker.run` once the tensors are known; domains read it

    def __init__(self, spec: A.Spec) -> None:
        self.spec = spec
        self.path = spec.path
        self.source = spec.source
        self.syms: dict[str, _Sym] = {}
        self.tensors: dict[Role, TensorDecl] = {}
        self.tensor_units: dict[str, str | None] = {}
        self.scope: list[_Var] = []
        self.total_instances = 0
        self.weighted: set[str] = set()  # constraints that state `weight W` on their own line
        self._source_lines: list[str] | None = None

    # -- errors
    def err(self, message: str, span: Span | None, hint: str | None = None) -> SpecSemanticError:
        e = spec_error(SpecSemanticError, message, span, self.source, path=self.path, hint=hint)
        assert isinstance(e, SpecSemanticError)
        return e

    def text(self, span: Span) -> str:
        """The source text of a span (first line only for multi-line spans)."""
        if span.line <= 0:
            return ""
        lines = self._lines()
        if span.line > len(lines):
            return ""
        if span.end_line == span.line:
            return lines[span.line - 1][span.column - 1 : span.end_column]
        return "\n".join(
            [
                lines[span.line - 1][span.column - 1 :],
                *lines[span.line : span.end_line - 1],
                lines[span.end_line - 1][: span.end_column] if span.end_line <= len(lines) else "",
            ]
        )

    def _lines(self) -> list[str]:
        if self._source_lines is None:  # split once: `text` runs for every signal reference
            self._source_lines = self.source.split("\n")
        return self._source_lines

    def number(self, value: float, span: Span, what: str = "number") -> float:
        if not math.isfinite(value):
            raise self.err(f"{what} is not finite", span, hint="numbers must be finite; 1e999 overflows to infinity")
        if abs(value) > MAX_ABS_NUMBER:
            raise self.err(
                f"{what} {value!r} is absurdly large (limit {MAX_ABS_NUMBER:g})",
                span,
                hint=f"numbers are at most {_LIMIT_TEXT} in magnitude; check for a typo in the digits or the exponent",
            )
        return value

    # -- names
    def declare(self, name: str, sym: _Sym) -> None:
        if name in self.syms:
            prev = self.syms[name]
            raise self.err(
                f"`{name}` is already declared (as a {prev.kind} at {prev.span})",
                sym.span,
                hint=f"names are unique across tensors, signals and constants; rename this one, e.g. `{name}_2`",
            )
        if name in UNITS:
            raise self.err(f"`{name}` is a unit and cannot name a {sym.kind}", sym.span, hint=f"rename it, e.g. `{name}_`")
        if name in KEYWORDS:
            raise self.err(f"`{name}` is a keyword and cannot name a {sym.kind}", sym.span, hint=f"rename it, e.g. `{name}_`")
        self.syms[name] = sym

    def lookup(self, name: str, span: Span) -> _Sym:
        if name in self.syms:
            return self.syms[name]
        for v in self.scope:
            if v.name == name:
                raise self.err(
                    f"`{name}` is an index variable and has no value",
                    span,
                    hint=f"use it as an index, e.g. `x@{name}` or `x[{name}]`",
                )
        kinds = "signal" if not any(s.kind == "const" for s in self.syms.values()) else "name"
        hint = did_you_mean(name, list(self.syms))
        if hint is None and self.syms:
            known = sorted(self.syms)
            hint = "declared names: " + ", ".join(f"`{n}`" for n in known[:12]) + (", ..." if len(known) > 12 else "")
        raise self.err(f"unknown {kinds} `{name}`", span, hint=hint)

    def _tensor_infos(self) -> None:
        st, ac = self.tensors.get("state"), self.tensors.get("action")
        offsets: dict[str, int] = {}
        if st is not None:
            offsets["state"] = 0
        if st is not None and ac is not None:
            offsets["action"] = st.size
            offsets["feature"] = st.size + ac.size
        for role, decl in self.tensors.items():
            sym = self.syms[decl.name]
            if sym.info is None and role in offsets:
                idx = (offsets[role] + np.arange(decl.size, dtype=np.int64)).reshape(decl.sizes)
                sym.info = SignalInfo(
                    name=decl.name,
                    role=role,
                    axes=decl.axes,
                    sizes=decl.sizes,
                    base=(1,) * len(decl.axes),
                    index=idx,
                    unit=self.tensor_units[decl.name],
                    time_axis=decl.time_axis,
                    span=decl.span,
                )
