"""Values inside a formula: signal references, Δ, constants, sums and scalings, with unit and axis checks."""

from __future__ import annotations

import numpy as np

from sarpdsl.ir.span import Span
from sarpdsl.language import ast as A
from sarpdsl.language.check_index import IndexChecker
from sarpdsl.language.checked import (
    AbsAtom,
    Atom,
    Axis,
    Leaf,
    Lin,
    RedAtom,
    Val,
)
from sarpdsl.language.parser import UNITS
from sarpdsl.language.units import Unit, is_known_unit, show_unit, unit_mul, unit_name, unit_of


class ExprChecker(IndexChecker):
    # -- expressions
    def expr(self, e: A.Expr) -> Val:
        if isinstance(e, A.Num):
            return Val(None, self.number(e.value, e.span), unit_of(e.unit), e.span)
        if isinstance(e, A.Ref):
            sym = self.lookup(e.name, e.span)
            if sym.kind == "const":
                if e.selectors or e.time is not None:
                    raise self.err(
                        f"constant `{e.name}` cannot be indexed", e.span, hint=f"write `{e.name}` without `[...]` or `@`"
                    )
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
