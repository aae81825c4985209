"""Integer indices and selections: `x[i]`, `x[1..4]`, `x@t`, quantified variables -> position arrays."""

from __future__ import annotations

import math

import numpy as np

from sarpdsl.ir.layout import SignalInfo
from sarpdsl.language import ast as A
from sarpdsl.language.check_base import MAX_ELEMENTS, CheckerBase, _Affine, _ispan
from sarpdsl.language.checked import (
    Axis,
)
from sarpdsl.language.diagnostics import did_you_mean


class IndexChecker(CheckerBase):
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
                raise self.err(
                    f"`{e.name}` is a {sym.kind}, not an index",
                    e.span,
                    hint="an index is a number, a `forall` variable or a whole-number constant",
                )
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
            raise self.err(
                "this bound cannot depend on a quantified variable",
                _ispan(e),
                hint="bounds are numbers or whole-number constants, e.g. `1..29`",
            )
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

    def _range_hint(self, ref: A.Ref, sel: A.Selector, lo: int, hi: int, base: int, last: int) -> str:
        """``write e.g. `pressure[1..4]` `` for an out-of-bounds range: clipped to the axis, or the whole axis."""
        lo2, hi2 = max(lo, base), min(hi, last)
        if lo2 > hi2:
            lo2, hi2 = base, last
        new = f"{sel.axis + '=' if sel.axis else ''}{lo2}..{hi2}"
        r, s = ref.span, sel.span
        text = self.text(r)
        if r.line == r.end_line == s.line == s.end_line and text:
            a, b = s.column - r.column, s.end_column - r.column + 1
            new = text[:a] + new + text[b:]
        why = "indices are 1-based and ranges inclusive" if base == 1 else "ranges are inclusive"
        return f"{why}; write e.g. `{new}`"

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
                raise self.err(
                    f"{what} is a scalar and takes no index", positional[0].span, hint=f"write `{info.name}` without `[...]`"
                )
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
                raise self.err(
                    "the time axis is indexed twice (by name and with `@`)",
                    ref.span,
                    hint=f"index it once: `{info.name}[{info.time_axis}=...]` or `{info.name}@...`",
                )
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
                            f"range {lo}..{hi} is out of bounds: axis `{name}` of {what} has indices {base}..{last}",
                            span,
                            hint=self._range_hint(ref, c, lo, hi, base, last),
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
                    raise self.err(
                        "a signal declaration cannot use a quantified variable",
                        _ispan(e),
                        hint="select a fixed part here, e.g. `x[1..4]`, and quantify in the constraint",
                    )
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
