"""Declarations: tensors, signals, constants, the predictor's input, and the `repair { }` options."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np

from sarpdsl.ir.layout import SignalInfo, TensorDecl
from sarpdsl.ir.span import Span
from sarpdsl.ir.spec import RepairOptions
from sarpdsl.language import ast as A
from sarpdsl.language.check_base import (
    MAX_TENSOR_SIZE,
    PER_CONSTRAINT_OPTIONS,
    _Sym,
)
from sarpdsl.language.check_exprs import ExprChecker
from sarpdsl.language.checked import (
    Axis,
    CheckedConstraint,
)
from sarpdsl.language.diagnostics import did_you_mean
from sarpdsl.language.printer import fmt_number
from sarpdsl.language.units import show_unit, unit_of


class DeclChecker(ExprChecker):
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
        too_big = f"declare the size the network has; a tensor has at most {MAX_TENSOR_SIZE} entries"
        for i, a in enumerate(s.axes):
            if names.index(names[i]) != i:
                raise self.err(
                    f"axis `{names[i]}` is declared twice", a.span, hint="give every axis its own name, e.g. `obs[t=10, ch=8]`"
                )
            if a.size < 1:
                example = f"{a.name}=4" if a.name is not None else f"{s.name}[4]"
                raise self.err(
                    f"axis `{names[i]}` has size {a.size}; sizes must be at least 1",
                    a.span,
                    hint=f"declare how many entries the axis has, e.g. `{example}`",
                )
            if a.size > MAX_TENSOR_SIZE:
                raise self.err(
                    f"axis `{names[i]}` has size {a.size}, more than the limit {MAX_TENSOR_SIZE}", a.span, hint=too_big
                )
        size = math.prod(a.size for a in s.axes)
        if size > MAX_TENSOR_SIZE:
            raise self.err(f"tensor `{s.name}` has {size} entries, more than the limit {MAX_TENSOR_SIZE}", s.span, hint=too_big)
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
                raise self.err(
                    f"`{s.source.name}` is a constant; a signal names part of a tensor",
                    s.source.span,
                    hint=f"name a constant with `const`, e.g. `const {s.name} = {s.source.name}`",
                )
            self.lookup(s.source.name, s.source.span)
        assert src is not None and src.info is not None
        info = src.info
        leaf_index, axes, time_pos = self.select(info, s.source, allow_vars=False)
        unit = info.unit
        if s.unit is not None and unit is not None and s.unit != unit:
            raise self.err(
                f"signal `{s.name}` is declared in `{s.unit}`, but `{info.name}` is in `{unit}`",
                s.span,
                hint=f"sarp does not convert units; drop the unit (the signal inherits `{unit}`)",
            )
        if s.unit is not None:
            unit = s.unit
        new_axes = list(axes)
        if s.head:
            nontime = [i for i in range(len(axes)) if i != time_pos]
            if len(s.head) != len(nontime):
                shown = ", ".join(str(axes[i]) for i in nontime) or "none"
                heads = ", ".join(f"{axes[i].name}={axes[i].base}..{axes[i].base + axes[i].size - 1}" for i in nontime)
                raise self.err(
                    f"signal `{s.name}` names {len(s.head)} axes, but `{self.text(s.source.span)}` has "
                    f"{len(nontime)} non-time axes ({shown})",
                    s.head[0].span,
                    hint=(
                        f"give one head entry per non-time axis, e.g. `{s.name}[{heads}]`"
                        if nontime
                        else f"`{self.text(s.source.span)}` has no axis to rename; drop the head `[...]`"
                    ),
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
                    raise self.err(
                        f"signal `{s.name}` has two axes named `{a.name}`", s.span, hint="give each axis its own name in the head"
                    )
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
                raise self.err(
                    f"`{r.name}` is a constant, not part of the state or action",
                    r.span,
                    hint="list the state, the action or signals of them",
                )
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
        defaults = {f.name: fmt_number(f.default) for f in fields(RepairOptions)}  # type: ignore[arg-type]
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
                raise self.err(
                    f"repair option `{o.name}` is set twice (first at {spans[o.name]})", o.span, hint="keep one of them"
                )
            v = self.number(o.value, o.span, f"`{o.name}`")
            if types[o.name] in (int, "int"):
                if v != int(v):
                    raise self.err(
                        f"`{o.name}` must be a whole number, got {v!r}",
                        o.span,
                        hint=f"write a whole number, e.g. `{o.name} = {defaults[o.name]}` (the default)",
                    )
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
                raise self.err(
                    f"repair option `{k}` must be {words}, got {v!r}",
                    spans[k],
                    hint=f"write a value {words}, e.g. `{k} = {defaults[k]}` (the default)",
                )
        opts = RepairOptions(**values)  # type: ignore[arg-type]
        if opts.mu_max < opts.mu0:
            raise self.err(
                f"`mu_max` ({opts.mu_max!r}) is below `mu0` ({opts.mu0!r})",
                s.span,
                hint="the penalty weight starts at `mu0` and is capped at `mu_max`: raise `mu_max` or lower `mu0`",
            )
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
                raise self.err(
                    f"`{o.target}` is a monitor: repair does not enforce it, so it has no {o.name}",
                    o.span,
                    hint=f"drop this option, or declare `{o.target}` with `constraint` to repair it",
                )
            key = (o.name, o.target)
            if key in seen:
                raise self.err(f"`{o.name} {o.target}` is set twice (first at {seen[key]})", o.span, hint="keep one of them")
            seen[key] = o.span
            v = self.number(o.value, o.span, f"`{o.name} {o.target}`")
            if o.name == "weight":
                if o.unit is not None:
                    raise self.err("a weight takes no unit", o.span, hint=f"write a bare number, e.g. `weight {o.target} = 2`")
                if v <= 0:
                    raise self.err(
                        f"`weight {o.target}` must be > 0, got {v!r}",
                        o.span,
                        hint=f"a weight is a number > 0 (default 1), e.g. `weight {o.target} = 2`; "
                        "to measure a constraint without repairing it, make it a `monitor`",
                    )
                if c.name in self.weighted:
                    raise self.err(
                        f"the weight of `{o.target}` is set twice (on the constraint at {c.span} and here)",
                        o.span,
                        hint="keep one of them",
                    )
                out[by_name[o.target]] = replace(c, weight=v)
            else:
                if v < 0:
                    raise self.err(
                        f"`margin {o.target}` must be >= 0, got {v!r}",
                        o.span,
                        hint=f"repair aims for residual <= -margin; write a value >= 0, e.g. `margin {o.target} = 0.1`",
                    )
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
