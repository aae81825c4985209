"""Semantic checks: AST -> `CheckedSpec` (resolved names, index arrays, axes and units).

The checker resolves every name, evaluates every index (1-based, inclusive ranges)
into vectorised arrays of joint-vector positions, and checks units, axes and sizes.
It raises `SpecSemanticError` with a position and a hint for anything wrong:
undefined or duplicate names, indices out of range, empty ranges, unit mismatch,
shape/axis mismatch, non-finite or absurd numbers, too large expansions.

Values inside a formula (`Val`) are linear combinations of *atoms* (gathers, ``|.|``,
reductions) over named axes: first the quantified variables in scope (``forall``), then
the value's *free* axes (kept axes of the signals it reads). `sarpdsl.language.lower` turns
them into IR expressions of shape (K,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Literal

import numpy as np

from sarpdsl.errors import SpecSemanticError
from sarpdsl.ir.layout import Layout, Role, SignalInfo, TensorDecl
from sarpdsl.ir.span import Span
from sarpdsl.ir.spec import RepairOptions
from sarpdsl.language import ast as A
from sarpdsl.language.checked import (
    AbsAtom,
    Atom,
    Axis,
    CheckedAtom,
    CheckedConstraint,
    CheckedDomain,
    CheckedSpec,
    Leaf,
    Lin,
    RedAtom,
    Val,
)
from sarpdsl.language.diagnostics import did_you_mean, spec_error
from sarpdsl.language.parser import KEYWORDS, UNITS
from sarpdsl.language.units import Unit, is_known_unit, show_unit, unit_mul, unit_name, unit_of

__all__ = [
    "check",
    "CheckedSpec",
    "CheckedConstraint",
    "CheckedAtom",
    "CheckedDomain",
    "Axis",
    "Lin",
    "Leaf",
    "AbsAtom",
    "RedAtom",
    "Val",
    "unit_name",
    "MAX_TENSOR_SIZE",
    "MAX_INSTANCES",
    "MAX_ABS_NUMBER",
    "DEFAULT_STRICT_MARGIN",
]

MAX_TENSOR_SIZE = 10**7  # entries per declared tensor
MAX_INSTANCES = 10**6  # scalar constraint instances per spec (sum of K over all constraints)
MAX_ELEMENTS = 10**7  # gathered entries per constraint (K times reduction sizes)
MAX_ABS_NUMBER = 1e15  # larger literals are almost surely typos
PER_CONSTRAINT_OPTIONS = ("margin", "weight")  # repair options a `repair { }` block may set for one constraint
DEFAULT_STRICT_MARGIN = 1e-6  # margin of a strict < or > when neither the comparison nor the spec states one

# ---- the checker ---------------------------------------------------------------------------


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


class _Checker:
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
            raise self.err(f"{what} {value!r} is absurdly large (limit {MAX_ABS_NUMBER:g})", span)
        return value

    # -- names
    def declare(self, name: str, sym: _Sym) -> None:
        if name in self.syms:
            prev = self.syms[name]
            raise self.err(f"`{name}` is already declared (as a {prev.kind} at {prev.span})", sym.span)
        if name in UNITS:
            raise self.err(f"`{name}` is a unit and cannot name a {sym.kind}", sym.span, hint=f"rename it, e.g. `{name}_`")
        if name in KEYWORDS:
            raise self.err(f"`{name}` is a keyword and cannot name a {sym.kind}", sym.span)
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

    # -- pass over statements
    def run(self) -> CheckedSpec:
        stmts = self.spec.statements
        for s in stmts:
            if isinstance(s, A.TensorDeclS):
                self.tensor(s)
        for role in ("state", "action"):
            if role not in self.tensors:
                raise self.err(
                    f"the spec declares no {role} tensor",
                    Span(self.path, 1, 1, 1, 1) if self.source else None,
                    hint=f"add e.g. `{role} {'obs[14]' if role == 'state' else 'act[2]'}`",
                )
        feature = self.tensors.get("feature")
        self._tensor_infos()
        # names resolve in order of declaration, except tensors (declared first, above)
        strict_margin: float | None = None
        options: RepairOptions | None = None
        predictor: np.ndarray | None = None
        predictor_span: Span | None = None
        pending: list[A.Stmt] = []
        per_constraint: list[A.RepairOption] = []
        for s in stmts:
            if isinstance(s, A.ConstDecl):
                self.const(s)
            elif isinstance(s, A.SignalDecl):
                self.signal(s)
            elif isinstance(s, A.PredictorDecl):
                if predictor is not None:
                    raise self.err("the predictor input is declared twice", s.span)
                predictor, predictor_span = self.predictor(s), s.span
            elif isinstance(s, A.StrictMarginDecl):
                if strict_margin is not None:
                    raise self.err("`strict_margin` is set twice", s.span)
                strict_margin = self.number(s.value, s.span, "strict_margin")
                if strict_margin <= 0:
                    raise self.err("`strict_margin` must be > 0", s.span, hint="a strict `<` needs a positive margin")
            elif isinstance(s, A.RepairBlock):
                if options is not None:
                    raise self.err("the spec has two `repair { ... }` blocks", s.span, hint="merge them into one")
                options = self.repair(s)
                per_constraint = [o for o in s.options if o.target is not None]
            else:
                pending.append(s)
        if feature is not None and predictor is None:
            raise self.err(
                f"feature `{feature.name}` is declared, but not how the predictive model's input is built",
                feature.span,
                hint=f"add e.g. `predictor input = [{self.tensors['state'].name}, {self.tensors['action'].name}]`",
            )
        if feature is None and predictor is not None:
            raise self.err(
                "`predictor input` is declared, but no feature tensor (the predictive model's output)",
                predictor_span,
                hint="add e.g. `feature pred[t=30, ch=8]`, or remove the predictor input for an action-only spec",
            )
        self.layout = Layout(
            state=self.tensors["state"],
            action=self.tensors["action"],
            feature=feature,
            predictor_input=predictor,
            predictor_span=predictor_span,
        )
        self.strict_margin = DEFAULT_STRICT_MARGIN if strict_margin is None else strict_margin
        constraints: list[CheckedConstraint] = []
        cnames: dict[str, Span] = {}
        count = 0
        for s in pending:
            if isinstance(s, A.ConstraintDecl):
                count += 1
                name = s.name or (f"c{count}" if s.kind == "constraint" else f"m{count}")
                if name in cnames:
                    raise self.err(f"constraint `{name}` is already declared at {cnames[name]}", s.span)
                cnames[name] = s.span
                if s.weight is not None:
                    self.weighted.add(name)
                constraints.append(self.constraint(s, name))
        constraints = self.per_constraint_options(per_constraint, constraints)
        domains: list[CheckedDomain] = []
        dnames: dict[str, Span] = {}
        for s in pending:
            if isinstance(s, A.CertifyDecl):
                if s.name in dnames:
                    raise self.err(f"certify domain `{s.name}` is already declared at {dnames[s.name]}", s.span)
                dnames[s.name] = s.span
                domains.append(self.domain(s, cnames))
        return CheckedSpec(
            path=self.path,
            source=self.source,
            ast=self.spec,
            layout=self.layout,
            signals={n: s.info for n, s in self.syms.items() if s.info is not None},
            constants={n: s.value for n, s in self.syms.items() if s.kind == "const"},
            constraints=tuple(constraints),
            domains=tuple(domains),
            options=options or RepairOptions(),
            strict_margin=self.strict_margin,
        )

    # -- declarations
    def tensor(self, s: A.TensorDeclS) -> None:
        if s.role in self.tensors:
            prev = self.tensors[s.role]
            raise self.err(
                f"a second {s.role} tensor `{s.name}`; `{prev.name}` was declared at {prev.span}",
                s.span,
                hint="SARP has one state, one action and at most one feature tensor",
            )
        if len(s.axes) > 1 and any(a.name is None for a in s.axes):
            bad = next(a for a in s.axes if a.name is None)
            raise self.err("name every axis of a tensor with more than one axis", bad.span, hint="e.g. `obs[t=10, ch=8]`")
        names = [a.name or "i" for a in s.axes]
        for i, a in enumerate(s.axes):
            if names.index(names[i]) != i:
                raise self.err(f"axis `{names[i]}` is declared twice", a.span)
            if a.size < 1:
                raise self.err(f"axis `{names[i]}` has size {a.size}; sizes must be at least 1", a.span)
            if a.size > MAX_TENSOR_SIZE:
                raise self.err(f"axis `{names[i]}` has size {a.size}, more than the limit {MAX_TENSOR_SIZE}", a.span)
        size = math.prod(a.size for a in s.axes)
        if size > MAX_TENSOR_SIZE:
            raise self.err(f"tensor `{s.name}` has {size} entries, more than the limit {MAX_TENSOR_SIZE}", s.span)
        decl = TensorDecl(
            role=s.role,
            name=s.name,
            axes=tuple(names),
            sizes=tuple(a.size for a in s.axes),
            time_axis="t" if "t" in names else None,
            span=s.span,
        )
        self.tensors[s.role] = decl
        self.declare(s.name, _Sym("tensor", s.span, unit=unit_of(s.unit)))
        self.tensor_units[s.name] = s.unit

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

    def const(self, s: A.ConstDecl) -> None:
        v = self.expr(s.value)
        if not v.is_const:
            raise self.err(f"`{s.name}` must be a constant expression", v.span, hint="use `signal` to name a part of a tensor")
        self.declare(s.name, _Sym("const", s.span, value=self.number(v.const, v.span, "constant"), unit=v.unit))

    def signal(self, s: A.SignalDecl) -> None:
        self._tensor_infos()
        src = self.syms.get(s.source.name)
        if src is None or src.info is None:
            if src is not None:
                raise self.err(f"`{s.source.name}` is a constant; a signal names part of a tensor", s.source.span)
            self.lookup(s.source.name, s.source.span)
        assert src is not None and src.info is not None
        info = src.info
        leaf_index, axes, time_pos = self.select(info, s.source, allow_vars=False)
        unit = info.unit
        if s.unit is not None and unit is not None and s.unit != unit:
            raise self.err(f"signal `{s.name}` is declared in `{s.unit}`, but `{info.name}` is in `{unit}`", s.span)
        if s.unit is not None:
            unit = s.unit
        new_axes = list(axes)
        if s.head:
            nontime = [i for i in range(len(axes)) if i != time_pos]
            if len(s.head) != len(nontime):
                shown = ", ".join(str(axes[i]) for i in nontime) or "none"
                raise self.err(
                    f"signal `{s.name}` names {len(s.head)} axes, but `{self.text(s.source.span)}` has "
                    f"{len(nontime)} non-time axes ({shown})",
                    s.head[0].span,
                )
            for h, i in zip(s.head, nontime):
                lo, hi = self.static_int(h.lo), self.static_int(h.hi)
                n = hi - lo + 1
                if n != axes[i].size:
                    raise self.err(
                        f"`{self.text(h.span)}` has {max(n, 0)} entries, but axis `{axes[i]}` of "
                        f"`{self.text(s.source.span)}` has {axes[i].size}",
                        h.span,
                        hint=f"write `{(h.name + '=') if h.name else ''}{lo}..{lo + axes[i].size - 1}`",
                    )
                new_axes[i] = Axis(h.name or axes[i].name, n, lo)
            names = [a.name for a in new_axes]
            for i, a in enumerate(new_axes):
                if names.index(a.name) != i:
                    raise self.err(f"signal `{s.name}` has two axes named `{a.name}`", s.span)
        sig = SignalInfo(
            name=s.name,
            role=info.role,
            axes=tuple(a.name for a in new_axes),
            sizes=tuple(a.size for a in new_axes),
            base=tuple(a.base for a in new_axes),
            index=leaf_index,
            unit=unit,
            time_axis=new_axes[time_pos].name if time_pos is not None else None,
            span=s.span,
        )
        self.declare(s.name, _Sym("signal", s.span, info=sig, unit=unit_of(unit)))

    def predictor(self, s: A.PredictorDecl) -> np.ndarray:
        self._tensor_infos()
        parts = []
        for r in s.items:
            sym = self.lookup(r.name, r.span)
            if sym.info is None:
                raise self.err(f"`{r.name}` is a constant, not part of the state or action", r.span)
            if sym.info.role == "feature":
                raise self.err(
                    f"the predictive model's input cannot contain its own output `{r.name}`",
                    r.span,
                    hint="the predictor input is built from the state and the action",
                )
            idx, _axes, _t = self.select(sym.info, r, allow_vars=False)
            parts.append(idx.reshape(-1))
        return np.concatenate(parts).astype(np.int64)

    def repair(self, s: A.RepairBlock) -> RepairOptions:
        """The repair-wide options; per-constraint ones (``margin NAME = v``) are checked later."""
        types = {f.name: f.type for f in fields(RepairOptions)}
        values: dict[str, float | int] = {}
        spans: dict[str, Span] = {}
        for o in s.options:
            if o.target is not None:
                if o.name not in PER_CONSTRAINT_OPTIONS:
                    raise self.err(
                        f"`{o.name}` cannot be set per constraint",
                        o.span,
                        hint=f"per-constraint repair options are {' and '.join(PER_CONSTRAINT_OPTIONS)}, "
                        f"e.g. `margin {o.target} = 0.5`; write `{o.name} = ...` for the whole repair",
                    )
                continue
            if o.unit is not None:
                raise self.err(
                    f"repair option `{o.name}` takes no unit",
                    o.span,
                    hint="only a per-constraint margin (`margin NAME = 0.5 deg`) has a unit, the constraint's",
                )
            if o.name not in types:
                raise self.err(
                    f"unknown repair option `{o.name}`",
                    o.span,
                    hint=did_you_mean(o.name, types) or f"options are {', '.join(types)}",
                )
            if o.name in values:
                raise self.err(f"repair option `{o.name}` is set twice (first at {spans[o.name]})", o.span)
            v = self.number(o.value, o.span, f"`{o.name}`")
            if types[o.name] in (int, "int"):
                if v != int(v):
                    raise self.err(f"`{o.name}` must be a whole number, got {v!r}", o.span)
                values[o.name] = int(v)
            else:
                values[o.name] = float(v)
            spans[o.name] = o.span
        rules = {
            "mu0": (lambda x: x > 0, "> 0"),
            "beta": (lambda x: x >= 1, ">= 1"),
            "eta": (lambda x: x >= 0, ">= 0"),
            "mu_max": (lambda x: x > 0, "> 0"),
            "epochs": (lambda x: x >= 1, ">= 1"),
            "outer_iterations": (lambda x: x >= 1, ">= 1"),
            "lr": (lambda x: x > 0, "> 0"),
            "batch": (lambda x: x >= 1, ">= 1"),
            "tolerance": (lambda x: x >= 0, ">= 0"),
            "margin": (lambda x: x >= 0, ">= 0"),
            "time_budget": (lambda x: x >= 0, ">= 0"),
        }
        for k, v in values.items():
            ok, words = rules.get(k, (lambda x: True, ""))
            if not ok(v):
                raise self.err(f"repair option `{k}` must be {words}, got {v!r}", spans[k])
        opts = RepairOptions(**values)  # type: ignore[arg-type]
        if opts.mu_max < opts.mu0:
            raise self.err(f"`mu_max` ({opts.mu_max!r}) is below `mu0` ({opts.mu0!r})", s.span)
        return opts

    def per_constraint_options(
        self, options: list[A.RepairOption], constraints: list[CheckedConstraint]
    ) -> list[CheckedConstraint]:
        """Apply ``margin NAME = v [unit]`` and ``weight NAME = w`` to the named repair constraints."""
        by_name = {c.name: i for i, c in enumerate(constraints)}
        seen: dict[tuple[str, str], Span] = {}
        out = list(constraints)
        for o in options:
            assert o.target is not None
            if o.target not in by_name:
                repairable = [c.name for c in constraints if c.role == "repair"]
                raise self.err(
                    f"`{o.name} {o.target}`: no constraint named `{o.target}`",
                    o.span,
                    hint=did_you_mean(o.target, repairable)
                    or (f"constraints are {', '.join(repairable)}" if repairable else "the spec declares no constraint"),
                )
            c = out[by_name[o.target]]
            if c.role == "monitor":
                raise self.err(f"`{o.target}` is a monitor: repair does not enforce it, so it has no {o.name}", o.span)
            key = (o.name, o.target)
            if key in seen:
                raise self.err(f"`{o.name} {o.target}` is set twice (first at {seen[key]})", o.span)
            seen[key] = o.span
            v = self.number(o.value, o.span, f"`{o.name} {o.target}`")
            if o.name == "weight":
                if o.unit is not None:
                    raise self.err("a weight takes no unit", o.span)
                if v <= 0:
                    raise self.err(f"`weight {o.target}` must be > 0, got {v!r}", o.span)
                if c.name in self.weighted:
                    raise self.err(
                        f"the weight of `{o.target}` is set twice (on the constraint at {c.span} and here)", o.span
                    )
                out[by_name[o.target]] = replace(c, weight=v)
            else:
                if v < 0:
                    raise self.err(f"`margin {o.target}` must be >= 0, got {v!r}", o.span)
                if o.unit is not None:
                    units = {a.unit for a in c.atoms}
                    if units != {unit_of(o.unit)}:
                        shown = ", ".join(sorted(show_unit(u) for u in units))
                        raise self.err(
                            f"`margin {o.target}` is in `{o.unit}`, but `{o.target}` is in {shown}",
                            o.span,
                            hint="a per-constraint margin is in the constraint's unit (or give a bare number)",
                        )
                out[by_name[o.target]] = replace(c, repair_margin=v)
        return out

    # -- indices
    def affine(self, e: A.IExpr) -> _Affine:
        if isinstance(e, A.IInt):
            return _Affine(e.value)
        if isinstance(e, A.IName):
            for v in self.scope:
                if v.name == e.name:
                    v.used = True
                    return _Affine(0, {e.name: 1})
            sym = self.syms.get(e.name)
            if sym is not None and sym.kind == "const":
                if sym.unit or sym.value != int(sym.value):
                    raise self.err(f"constant `{e.name}` = {sym.value!r} is not a whole number without unit", e.span)
                return _Affine(int(sym.value))
            if sym is not None:
                raise self.err(f"`{e.name}` is a {sym.kind}, not an index", e.span)
            names = [v.name for v in self.scope] + [n for n, s in self.syms.items() if s.kind == "const"]
            raise self.err(
                f"unknown index variable `{e.name}`",
                e.span,
                hint=did_you_mean(e.name, names) or "bind it with `forall NAME in a..b:`",
            )
        assert isinstance(e, A.IBin)
        a, b = self.affine(e.left), self.affine(e.right)
        sign = 1 if e.op == "+" else -1
        coef = dict(a.coef)
        for k, c in b.coef.items():
            coef[k] = coef.get(k, 0) + sign * c
        return _Affine(a.offset + sign * b.offset, coef)

    def static_int(self, e: A.IExpr) -> int:
        a = self.affine(e)
        if not a.static:
            raise self.err("this bound cannot depend on a quantified variable", _ispan(e))
        if abs(a.offset) > 10**12:
            raise self.err(f"index {a.offset} is absurdly large", _ispan(e))
        return a.offset

    def _affine_range(self, a: _Affine) -> tuple[int, int, dict[str, int], dict[str, int]]:
        lo = hi = a.offset
        at_lo: dict[str, int] = {}
        at_hi: dict[str, int] = {}
        for v in self.scope:
            c = a.coef.get(v.name, 0)
            if c == 0:
                continue
            lo_v, hi_v = (v.lo, v.hi) if c > 0 else (v.hi, v.lo)
            lo += c * lo_v
            hi += c * hi_v
            at_lo[v.name], at_hi[v.name] = lo_v, hi_v
        return lo, hi, at_lo, at_hi

    def _affine_array(self, a: _Affine) -> np.ndarray:
        """Values over the scope variables, shape (*scope sizes) with 1 for unused variables."""
        nv = len(self.scope)
        out = np.full((1,) * nv, a.offset, dtype=np.int64)
        for v in self.scope:
            c = a.coef.get(v.name, 0)
            if c:
                shape = [1] * nv
                shape[v.pos] = v.hi - v.lo + 1
                out = out + c * np.arange(v.lo, v.hi + 1, dtype=np.int64).reshape(shape)
        return out

    def select(
        self, info: SignalInfo, ref: A.Ref, *, allow_vars: bool, time_shift: int = 0
    ) -> tuple[np.ndarray, tuple[Axis, ...], int | None]:
        """Apply ``ref``'s selectors to ``info``.

        -> (positions, free axes, position of the time axis among the free axes or None).
        positions has shape (*scope sizes, *free sizes) (scope only if ``allow_vars``).
        """
        naxes = len(info.axes)
        chosen: list[A.Selector | A.IExpr | None] = [None] * naxes
        what = f"`{info.name}`"
        shape_txt = "[" + ", ".join(f"{a}={b}..{b + n - 1}" for a, n, b in zip(info.axes, info.sizes, info.base)) + "]"
        nontime = [i for i in range(naxes) if info.axes[i] != info.time_axis]
        positional = [s for s in ref.selectors if s.axis is None]
        named = [s for s in ref.selectors if s.axis is not None]
        if positional and named:
            raise self.err("mix of named and positional indices", ref.span, hint="name every index, e.g. `obs[t=1, ch=2]`")
        if len(positional) > len(nontime):
            if naxes == 0:
                raise self.err(f"{what} is a scalar and takes no index", positional[0].span)
            raise self.err(
                f"{what}{shape_txt} has {len(nontime)} non-time axes, but {len(positional)} indices are given",
                ref.span,
                hint=f"index the time axis with `@`, e.g. `{info.name}@t`" if info.time_axis else None,
            )
        for s, i in zip(positional, nontime):
            chosen[i] = s
        for s in named:
            if s.axis not in info.axes:
                raise self.err(
                    f"{what} has no axis `{s.axis}`; its axes are {shape_txt}",
                    s.span,
                    hint=did_you_mean(s.axis or "", info.axes),
                )
            i = info.axes.index(s.axis)
            if chosen[i] is not None:
                raise self.err(f"axis `{s.axis}` is indexed twice", s.span)
            chosen[i] = s
        if ref.time is not None:
            if info.time_axis is None:
                raise self.err(
                    f"{what} has no time axis, so `@` cannot index it",
                    ref.span,
                    hint="the axis named `t` of a tensor is its time axis",
                )
            ti = info.axes.index(info.time_axis)
            if chosen[ti] is not None:
                raise self.err("the time axis is indexed twice (by name and with `@`)", ref.span)
            chosen[ti] = ref.time
        nv = len(self.scope) if allow_vars else 0
        arrays: list[np.ndarray] = []
        free: list[Axis] = []
        free_pos: list[int] = []
        time_free: int | None = None
        sel_list: list[tuple[str, np.ndarray | None, Axis | None]] = []
        for i in range(naxes):
            name, size, base = info.axes[i], info.sizes[i], info.base[i]
            last = base + size - 1
            c = chosen[i]
            shift = time_shift if name == info.time_axis else 0
            if c is None or (isinstance(c, A.Selector) and c.hi is not None):
                if c is None:
                    lo, hi = base, last
                    span = ref.span
                else:
                    assert c.hi is not None
                    lo, hi = self.static_int(c.lo), self.static_int(c.hi)
                    span = c.span
                    if hi < lo:
                        raise self.err(f"empty range {lo}..{hi}", span, hint="ranges are inclusive `lo..hi` with lo <= hi")
                    if lo < base or hi > last:
                        raise self.err(
                            f"range {lo}..{hi} is out of bounds: axis `{name}` of {what} has indices {base}..{last}", span
                        )
                if shift:
                    lo, hi = lo + shift, hi + shift
                sel_list.append((name, np.arange(lo - base, hi - base + 1, dtype=np.int64), Axis(name, hi - lo + 1, lo - shift)))
                if name == info.time_axis:
                    time_free = len(free)
                free.append(Axis(name, hi - lo + 1, lo - shift))
                free_pos.append(i)
            else:
                e = c.lo if isinstance(c, A.Selector) else c
                a = self.affine(e)
                if not a.static and not allow_vars:
                    raise self.err("a signal declaration cannot use a quantified variable", _ispan(e))
                a = _Affine(a.offset + shift, a.coef)
                lo, hi, at_lo, at_hi = self._affine_range(a)
                if lo < base or hi > last:
                    bad, at = (lo, at_lo) if lo < base else (hi, at_hi)
                    where = " when " + ", ".join(f"{k} = {v}" for k, v in at.items()) if at else ""
                    shifted = " (Δ reads the next step)" if shift else ""
                    raise self.err(
                        f"index {bad}{where} is out of range{shifted}: axis `{name}` of {what} has indices {base}..{last}",
                        _ispan(e),
                        hint="indices are 1-based and ranges inclusive" if bad == 0 or bad == last + 1 else None,
                    )
                sel_list.append((name, self._affine_array(a) - base if nv else np.array(a.offset - base), None))
        # assemble positions with shape (*scope, *free)
        nf = len(free)
        total = (math.prod(v.hi - v.lo + 1 for v in self.scope) if nv else 1) * math.prod(ax.size for ax in free)
        if total > MAX_ELEMENTS:
            raise self.err(f"`{self.text(ref.span)}` expands to {total} entries, more than the limit {MAX_ELEMENTS}", ref.span)
        k = 0
        for _name, arr, ax in sel_list:
            if ax is not None:
                assert arr is not None
                shape = [1] * (nv + nf)
                shape[nv + k] = arr.size
                arrays.append(arr.reshape(shape))
                k += 1
            else:
                assert arr is not None
                a2 = np.asarray(arr)
                arrays.append(a2.reshape(a2.shape + (1,) * nf) if nv else a2.reshape((1,) * nf) if nf else a2)
        if naxes == 0:
            pos = np.asarray(info.index).reshape((1,) * nv) if nv else np.asarray(info.index).reshape(())
        else:
            pos = np.asarray(info.index)[tuple(arrays)]
        full = tuple(v.hi - v.lo + 1 for v in self.scope)[:nv] + tuple(ax.size for ax in free)
        pos = np.array(np.broadcast_to(pos, full), dtype=np.int64)
        del free_pos
        return pos, tuple(free), time_free

    # -- expressions
    def expr(self, e: A.Expr) -> Val:
        if isinstance(e, A.Num):
            return Val(None, self.number(e.value, e.span), unit_of(e.unit), e.span)
        if isinstance(e, A.Ref):
            sym = self.lookup(e.name, e.span)
            if sym.kind == "const":
                if e.selectors or e.time is not None:
                    raise self.err(f"constant `{e.name}` cannot be indexed", e.span)
                return Val(None, sym.value, sym.unit, e.span)
            self._tensor_infos()
            assert sym.info is not None
            pos, free, _t = self.select(sym.info, e, allow_vars=True)
            leaf = Leaf(pos, self.text(e.span) or e.name, len(free))  # the label prints in residual forms
            return Val(Lin(((1.0, leaf),), 0.0, free), 0.0, unit_of(sym.info.unit), e.span)
        if isinstance(e, A.Neg):
            return self.scale(self.expr(e.arg), -1.0, (), e.span)
        if isinstance(e, A.BinOp) and e.op in "+-":
            # long sums are left-nested BinOps: walk the spine iteratively (no deep recursion)
            spine: list[A.BinOp] = []
            node: A.Expr = e
            while isinstance(node, A.BinOp) and node.op in "+-":
                spine.append(node)
                node = node.left
            return self._sum_spine(self.expr(node), spine)
        if isinstance(e, A.BinOp):
            a, b = self.expr(e.left), self.expr(e.right)
            if e.op == "*":
                if a.is_const and b.is_const:
                    return Val(None, self.number(a.const * b.const, e.span), unit_mul(a.unit, b.unit, 1), e.span)
                if not a.is_const and not b.is_const:
                    raise self.err(
                        "cannot multiply two signals",
                        e.span,
                        hint="only multiplication by constants is allowed (the constraint must stay piecewise linear)",
                    )
                c, v = (a, b) if a.is_const else (b, a)
                return self.scale(v, c.const, c.unit, e.span)
            if not b.is_const:
                raise self.err("cannot divide by a signal", e.span, hint="only division by constants is allowed")
            if b.const == 0:
                raise self.err("division by zero", b.span)
            if a.is_const:
                return Val(None, self.number(a.const / b.const, e.span), unit_mul(a.unit, b.unit, -1), e.span)
            return self.scale(a, 1.0 / b.const, tuple((k, -x) for k, x in b.unit), e.span)
        if isinstance(e, A.AbsE):
            v = self.expr(e.arg)
            if v.lin is None:
                return Val(None, abs(v.const), v.unit, e.span)
            return Val(Lin(((1.0, AbsAtom(v.lin, len(v.free))),), 0.0, v.free), 0.0, v.unit, e.span)
        if isinstance(e, A.ReduceE):
            v = self.expr(e.arg)
            if v.lin is None:
                raise self.err(f"`{e.op}` of a constant", e.span, hint=f"`{e.op}` reduces over an axis of a signal")
            if not v.free:
                hint = "the reduction runs over the last free axis; quantified variables are not reduced"
                raise self.err(f"nothing to reduce: `{self.text(v.span)}` has no free axis", e.span, hint=hint)
            free = v.free[:-1]
            return Val(Lin(((1.0, RedAtom(e.op, v.lin, len(free))),), 0.0, free), 0.0, v.unit, e.span)
        if isinstance(e, A.DeltaE):
            return self.delta(e)
        raise TypeError(f"unknown expression node {type(e).__name__}")  # pragma: no cover - internal

    def delta(self, e: A.DeltaE) -> Val:
        r = e.arg
        sym = self.lookup(r.name, r.span)
        if sym.info is None:
            raise self.err(f"Δ of the constant `{r.name}`", e.span, hint="Δ is a finite difference along a signal's time axis")
        self._tensor_infos()
        info = sym.info
        if info.time_axis is None:
            raise self.err(
                f"`{r.name}` has no time axis, so Δ is undefined",
                e.span,
                hint="Δx@t = x@(t+1) - x@t needs an axis named `t`",
            )
        unit = unit_of(info.unit)
        pos, free, tpos = self.select(info, r, allow_vars=True)
        if tpos is not None:  # time axis free: difference of neighbours along it
            ax = free[tpos]
            if ax.size < 2:
                raise self.err(f"Δ needs at least 2 time steps, but `{self.text(r.span)}` has {ax.size}", e.span)
            dim = len(self.scope) + tpos
            nxt = np.take(pos, np.arange(1, ax.size), axis=dim)
            cur = np.take(pos, np.arange(0, ax.size - 1), axis=dim)
            new_free = tuple(Axis(a.name, a.size - 1, a.base) if i == tpos else a for i, a in enumerate(free))
        else:  # Δx@τ = x@(τ+1) - x@τ
            nxt, new_free, _ = self.select(info, r, allow_vars=True, time_shift=1)
            cur = pos
        ref_text = self.text(r.span) or r.name
        nxt_label, cur_label = f"{ref_text}(next)", ref_text
        lin = Lin(
            (
                (1.0, Leaf(np.array(nxt, dtype=np.int64), nxt_label, len(new_free))),
                (-1.0, Leaf(np.array(cur, dtype=np.int64), cur_label, len(new_free))),
            ),
            0.0,
            new_free,
        )
        return Val(lin, 0.0, unit, e.span)

    def scale(self, v: Val, c: float, cunit: Unit, span: Span) -> Val:
        self.number(c, span, "coefficient")
        unit = unit_mul(v.unit, cunit, 1)
        self._known_unit(unit, span)
        if v.lin is None:
            return Val(None, self.number(v.const * c, span), unit, span)
        lin = Lin(tuple((k * c, t) for k, t in v.lin.terms), v.lin.offset * c, v.lin.free)
        return Val(lin, 0.0, unit, span)

    def _known_unit(self, u: Unit, span: Span) -> None:
        if u and not is_known_unit(u):
            raise self.err(f"the unit {unit_name(u)} is not one of the known units", span, hint=f"units are {', '.join(UNITS)}")

    def unify_units(self, a: Val, b: Val, span: Span, what: str) -> Unit:
        if a.unit == b.unit:
            return a.unit
        # a dimensionless constant adopts the other side's unit
        if a.is_const and not a.unit:
            return b.unit
        if b.is_const and not b.unit:
            return a.unit
        raise self.err(
            f"unit mismatch in {what}: `{self.text(a.span)}` has {show_unit(a.unit)} but `{self.text(b.span)}` has "
            f"{show_unit(b.unit)}",
            span,
            hint="sarp does not convert units; write both sides in the same unit",
        )

    def unify_axes(self, a: Val, b: Val, span: Span) -> tuple[Axis, ...]:
        if not a.free or a.free == b.free:
            return b.free
        if not b.free:
            return a.free

        def show(v: Val) -> str:
            return "[" + ", ".join(str(x) for x in v.free) + "]"

        raise self.err(
            f"axis mismatch: `{self.text(a.span)}` has axes {show(a)} but `{self.text(b.span)}` has axes {show(b)}",
            span,
            hint="both sides must have the same free axes (or one side none); select matching ranges",
        )

    def _sum_spine(self, first: Val, spine: list[A.BinOp]) -> Val:
        """Fold ``first (+|-) right_1 (+|-) right_2 ...`` (``spine`` innermost last) in linear time.

        Same checks and result as repeated `add`, but terms accumulate in one list: copying
        them at every step made a sum of n terms O(n^2).
        """
        terms: list[tuple[float, Atom]] = list(first.lin.terms) if first.lin is not None else []
        offset = first.lin.offset if first.lin is not None else 0.0
        const, unit, span, free = first.const, first.unit, first.span, first.free
        is_const = first.lin is None
        empty: tuple[tuple[float, Atom], ...] = ()
        for op_node in reversed(spine):
            b = self.expr(op_node.right)
            sign = 1.0 if op_node.op == "+" else -1.0
            new_span = span.to(op_node.span)
            view = Val(None if is_const else Lin(empty, offset, free), const, unit, span)  # for checks and messages
            unit = self.unify_units(view, b, new_span, "`+`" if sign > 0 else "`-`")
            if is_const and b.lin is None:
                const = self.number(const + sign * b.const, new_span)
            else:
                free = self.unify_axes(view, b, new_span)
                if is_const:
                    offset, const, is_const = const, 0.0, False
                if b.lin is None:
                    offset += sign * b.const
                else:
                    terms += [(sign * k, t) for k, t in b.lin.terms]
                    offset += sign * b.lin.offset
                offset = self.number(offset, new_span)
            span = new_span
        if is_const:
            return Val(None, const, unit, span)
        return Val(Lin(tuple(terms), offset, free), 0.0, unit, span)

    def add(self, a: Val, b: Val, sign: float, span: Span) -> Val:
        unit = self.unify_units(a, b, span, "`+`" if sign > 0 else "`-`")
        if a.lin is None and b.lin is None:
            return Val(None, self.number(a.const + sign * b.const, span), unit, span)
        free = self.unify_axes(a, b, span)
        terms: list[tuple[float, Atom]] = []
        offset = 0.0
        for v, s in ((a, 1.0), (b, sign)):
            if v.lin is None:
                offset += s * v.const
            else:
                terms += [(s * k, t) for k, t in v.lin.terms]
                offset += s * v.lin.offset
        return Val(Lin(tuple(terms), self.number(offset, span), free), 0.0, unit, span)

    # -- formulas
    def constraint(self, s: A.ConstraintDecl, name: str, role: str | None = None) -> CheckedConstraint:
        weight = 1.0
        if s.weight is not None:
            weight = self.number(s.weight, s.span, "weight")
            if weight <= 0:
                raise self.err(f"weight must be > 0, got {weight!r}", s.span)
        atoms: list[CheckedAtom] = []
        self.scope = []
        self.formula(s.formula, atoms)
        self.scope = []
        return CheckedConstraint(
            name=name,
            role="monitor" if (role or s.kind) == "monitor" else "repair",
            weight=weight,
            atoms=tuple(atoms),
            span=s.span,
            source=self.text(s.span),
        )

    def formula(self, f: A.Formula, out: list[CheckedAtom]) -> None:
        if isinstance(f, A.Forall):
            if any(v.name == f.var for v in self.scope):
                raise self.err(f"`{f.var}` is already bound by an enclosing forall", f.span)
            if f.var in self.syms:
                raise self.err(
                    f"forall variable `{f.var}` hides the {self.syms[f.var].kind} `{f.var}`",
                    f.span,
                    hint="choose another variable name",
                )
            lo, hi = self.static_int(f.lo), self.static_int(f.hi)
            if hi < lo:
                raise self.err(f"empty range {lo}..{hi} in forall", f.span, hint="ranges are inclusive `lo..hi` with lo <= hi")
            if hi - lo + 1 > MAX_INSTANCES:
                raise self.err(f"forall over {hi - lo + 1} values, more than the limit {MAX_INSTANCES}", f.span)
            var = _Var(f.var, lo, hi, len(self.scope))
            self.scope.append(var)
            self.formula(f.body, out)
            self.scope.pop()
            if not var.used:
                raise self.err(
                    f"forall variable `{f.var}` is never used",
                    f.span,
                    hint=f"index a signal with it, e.g. `x@{f.var}`, or drop the forall",
                )
            return
        if isinstance(f, A.Conj):
            for p in f.parts:
                self.comparison(p, out)
            return
        assert isinstance(f, A.Comparison)
        self.comparison(f, out)

    def comparison(self, c: A.Comparison, out: list[CheckedAtom]) -> None:
        vals = [self.expr(o) for o in c.operands]
        scope = tuple(v.axis for v in self.scope)
        margin = tol = None
        for i, op in enumerate(c.ops):
            left, right = vals[i], vals[i + 1]
            link_span = left.span.to(right.span)
            if left.is_const and right.is_const:
                raise self.err(
                    "this comparison has only constants",
                    link_span,
                    hint="a constraint must mention a signal of the state, action or feature",
                )
            unit = self.unify_units(left, right, link_span, "a comparison")
            self.unify_axes(left, right, link_span)
            if op == "==":
                if c.margin is not None:
                    raise self.err("`margin` applies to inequalities; `==` takes a `tolerance`", c.margin.span)
                if c.tolerance is None:
                    raise self.err(
                        "`==` needs a tolerance",
                        link_span,
                        hint=f"write e.g. `{self.text(link_span)} tolerance 0.01`; repair cannot hit a value exactly",
                    )
                tol = self.option_value(c.tolerance, unit, "tolerance")
            else:
                if c.tolerance is not None and "==" not in c.ops:
                    raise self.err("`tolerance` applies to `==`; use `margin` for inequalities", c.tolerance.span)
                if c.margin is not None:
                    margin = self.option_value(c.margin, unit, "margin")
                    if op in ("<", ">") and margin <= 0:
                        raise self.err(f"a strict `{op}` needs a margin > 0", c.margin.span)
            k = math.prod(a.size for a in scope) * math.prod(a.size for a in (left.free or right.free))
            self.total_instances += k
            if self.total_instances > MAX_INSTANCES:
                raise self.err(
                    f"the spec expands to more than {MAX_INSTANCES} scalar constraints (this comparison: {k})",
                    link_span,
                    hint="constrain fewer steps or channels",
                )
            out.append(
                CheckedAtom(left, op, right, margin if op != "==" else None, tol if op == "==" else None, link_span, scope, unit)
            )

    def option_value(self, n: A.Num, unit: Unit, what: str) -> float:
        v = self.number(n.value, n.span, what)
        if v < 0:
            raise self.err(f"{what} must be >= 0", n.span)
        if n.unit is not None and unit_of(n.unit) != unit:
            raise self.err(f"{what} is in `{n.unit}`, but the comparison is in {show_unit(unit)}", n.span)
        return v

    # -- certification domains
    def domain(self, s: A.CertifyDecl, cnames: dict[str, Span]) -> CheckedDomain:
        self._tensor_infos()
        st = self.layout.state
        ds = st.size
        overs = [c for c in s.clauses if isinstance(c, A.OverClause)]
        arounds = [c for c in s.clauses if isinstance(c, A.AroundClause)]
        if overs and arounds:
            raise self.err(
                f"certify `{s.name}` mixes `over` boxes and `around samples`",
                arounds[0].span,
                hint="declare two certify domains, one of each kind",
            )
        if len(arounds) > 1:
            raise self.err("`around samples` is given twice", arounds[1].span, hint="list every eps in one clause")
        names: list[str] = []
        inline: list[CheckedConstraint] = []
        for k, (item, sp) in enumerate(zip(s.ensure, s.ensure_spans or (s.span,) * len(s.ensure))):
            if isinstance(item, str):
                if item not in cnames:
                    raise self.err(
                        f"unknown constraint `{item}`",
                        sp,
                        hint=did_you_mean(item, cnames) or "`ensure` lists constraint names or inline formulas",
                    )
                if item in names:
                    raise self.err(f"constraint `{item}` is listed twice", sp)
                names.append(item)
            else:
                decl = A.ConstraintDecl("constraint", None, item, None, span=sp)
                inline.append(self.constraint(decl, f"{s.name}.ensure{k + 1}"))
        if overs:
            lower = np.full(ds, np.nan)
            upper = np.full(ds, np.nan)
            owner: dict[int, A.OverClause] = {}
            for c in overs:
                pos = self.state_positions(c.target, "over")
                lo = self.number(c.lo, c.span, "lower bound")
                hi = self.number(c.hi, c.span, "upper bound")
                if lo > hi:
                    raise self.err(f"empty box [{lo!r}, {hi!r}]: the lower bound exceeds the upper", c.span)
                self.domain_unit(c.target, c.unit, c.span)
                for p in pos.tolist():
                    if p in owner:
                        raise self.err(
                            f"`{self.text(c.target.span)}` overlaps `{self.text(owner[p].target.span)}` "
                            f"(from line {owner[p].span.line}) at {self.state_label(p)}",
                            c.target.span,
                            hint="each state entry must be bounded exactly once",
                        )
                    owner[p] = c
                lower[pos] = lo
                upper[pos] = hi
            missing = np.flatnonzero(np.isnan(lower))
            if missing.size:
                shown = ", ".join(self.state_label(int(p)) for p in missing[:8])
                more = f" and {missing.size - 8} more" if missing.size > 8 else ""
                raise self.err(
                    f"certify `{s.name}` leaves {missing.size} state entries unbounded: {shown}{more}",
                    s.span,
                    hint=f"add `over ... in [lo, hi]` for them, or bound the whole state with `over {st.name} in [lo, hi]`",
                )
            return CheckedDomain(s.name, "box", s.span, tuple(names), tuple(inline), lower=lower, upper=upper)
        eps = np.zeros(ds)
        set_by: dict[int, A.EpsItem] = {}
        for eps_item in arounds[0].items:
            v = self.number(eps_item.value, eps_item.span, "eps")
            if v < 0:
                raise self.err(f"eps must be >= 0, got {v!r}", eps_item.span)
            if eps_item.target is None:
                pos = np.arange(ds)
                if eps_item.unit is not None:
                    units = {self.tensor_units.get(st.name)}
                    if units != {eps_item.unit}:
                        raise self.err(
                            f"eps is in `{eps_item.unit}`, but `{st.name}` has {show_unit(unit_of(units.pop()))}",
                            eps_item.span,
                            hint="give per-signal eps values, e.g. `eps force 2 kPa, limbs 0.05`",
                        )
            else:
                pos = self.state_positions(eps_item.target, "eps")
                self.domain_unit(eps_item.target, eps_item.unit, eps_item.span)
            for p in pos.tolist():
                if p in set_by:
                    raise self.err(
                        f"eps for {self.state_label(p)} is given twice (also on line {set_by[p].span.line})", eps_item.span
                    )
                set_by[p] = eps_item
            eps[pos] = v
        return CheckedDomain(s.name, "around_samples", s.span, tuple(names), tuple(inline), eps=eps)

    def state_positions(self, r: A.Ref, what: str) -> np.ndarray:
        sym = self.lookup(r.name, r.span)
        if sym.info is None:
            raise self.err(f"`{r.name}` is a constant, not part of the state", r.span)
        if sym.info.role != "state":
            raise self.err(
                f"`{r.name}` is part of the {sym.info.role}, but certification domains range over the state",
                r.span,
                hint=f"`{what}` takes signals of the state `{self.layout.state.name}`",
            )
        saved, self.scope = self.scope, []
        try:
            pos, _, _ = self.select(sym.info, r, allow_vars=False)
        finally:
            self.scope = saved
        return pos.reshape(-1)

    def domain_unit(self, r: A.Ref, unit: str | None, span: Span) -> None:
        sym = self.syms[r.name]
        assert sym.info is not None
        if unit is not None and sym.info.unit != unit:
            have = f"`{sym.info.unit}`" if sym.info.unit else "no unit"
            raise self.err(
                f"bounds are in `{unit}`, but `{r.name}` has {have}",
                span,
                hint="sarp does not convert units" if sym.info.unit else f"declare the unit on `{r.name}`",
            )

    def state_label(self, p: int) -> str:
        st = self.layout.state
        idx = np.unravel_index(p, st.sizes) if st.sizes else ()
        inner = ", ".join(f"{a}={int(i) + 1}" for a, i in zip(st.axes, idx))
        return f"{st.name}[{inner}]"


def _ispan(e: A.IExpr) -> Span:
    return getattr(e, "span", A.NO_SPAN)  # type: ignore[no-any-return]


def check(spec: A.Spec) -> CheckedSpec:
    """Check a parsed spec. Raises `SpecSemanticError` with position and hint."""
    c = _Checker(spec)
    return c.run()
