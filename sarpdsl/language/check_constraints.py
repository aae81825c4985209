"""Constraints: formulas (`forall`, `and`), comparisons and their margins, and `certify` domains."""

from __future__ import annotations

import math

import numpy as np

from sarpdsl.ir.span import Span
from sarpdsl.language import ast as A
from sarpdsl.language.check_base import MAX_INSTANCES, _Var
from sarpdsl.language.check_exprs import ExprChecker
from sarpdsl.language.checked import (
    CheckedAtom,
    CheckedConstraint,
    CheckedDomain,
)
from sarpdsl.language.diagnostics import did_you_mean
from sarpdsl.language.parser import WEIGHT_HINT
from sarpdsl.language.printer import fmt_number
from sarpdsl.language.units import Unit, show_unit, unit_of


class ConstraintChecker(ExprChecker):
    # -- formulas
    def constraint(self, s: A.ConstraintDecl, name: str, role: str | None = None) -> CheckedConstraint:
        weight = 1.0
        if s.weight is not None:
            weight = self.number(s.weight, s.span, "weight")
            if weight <= 0:
                raise self.err(f"weight must be > 0, got {weight!r}", s.span, hint=WEIGHT_HINT)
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
                raise self.err(f"`{f.var}` is already bound by an enclosing forall", f.span, hint="choose another variable name")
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
                    raise self.err(
                        "`margin` applies to inequalities; `==` takes a `tolerance`",
                        c.margin.span,
                        hint=f"write `tolerance {self.text(c.margin.span)}`",
                    )
                if c.tolerance is None:
                    raise self.err(
                        "`==` needs a tolerance",
                        link_span,
                        hint=f"write e.g. `{self.text(link_span)} tolerance 0.01`; repair cannot hit a value exactly",
                    )
                tol = self.option_value(c.tolerance, unit, "tolerance")
            else:
                if c.tolerance is not None and "==" not in c.ops:
                    raise self.err(
                        "`tolerance` applies to `==`; use `margin` for inequalities",
                        c.tolerance.span,
                        hint=f"write `margin {self.text(c.tolerance.span)}`",
                    )
                if c.margin is not None:
                    margin = self.option_value(c.margin, unit, "margin")
                    if op in ("<", ">") and margin <= 0:
                        raise self.err(
                            f"a strict `{op}` needs a margin > 0",
                            c.margin.span,
                            hint=f"`{op}` is enforced with a margin: give one > 0, e.g. `margin 0.01`, or write `{op}=`",
                        )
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
            raise self.err(f"{what} must be >= 0", n.span, hint=f"write a number >= 0, e.g. `{what} 0.1`")
        if n.unit is not None and unit_of(n.unit) != unit:
            raise self.err(
                f"{what} is in `{n.unit}`, but the comparison is in {show_unit(unit)}",
                n.span,
                hint="sarp does not convert units; write it in the comparison's unit (or give a bare number)",
            )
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
                    raise self.err(f"constraint `{item}` is listed twice", sp, hint="list it once")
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
                    raise self.err(
                        f"empty box [{lo!r}, {hi!r}]: the lower bound exceeds the upper",
                        c.span,
                        hint=f"write the lower bound first: `[{fmt_number(hi)}, {fmt_number(lo)}]`",
                    )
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
                target = f"{self.text(eps_item.target.span)} " if eps_item.target is not None else ""
                raise self.err(
                    f"eps must be >= 0, got {v!r}",
                    eps_item.span,
                    hint=f"eps is the half-width of the box around each sample, e.g. `eps {target}{fmt_number(-v)}`",
                )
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
                        f"eps for {self.state_label(p)} is given twice (also on line {set_by[p].span.line})",
                        eps_item.span,
                        hint="give each state entry one eps; select disjoint parts of the state",
                    )
                set_by[p] = eps_item
            eps[pos] = v
        return CheckedDomain(s.name, "around_samples", s.span, tuple(names), tuple(inline), eps=eps)

    def state_positions(self, r: A.Ref, what: str) -> np.ndarray:
        sym = self.lookup(r.name, r.span)
        if sym.info is None:
            raise self.err(
                f"`{r.name}` is a constant, not part of the state",
                r.span,
                hint=f"`{what}` takes signals of the state `{self.layout.state.name}`",
            )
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
