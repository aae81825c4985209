"""Lowering: `CheckedSpec` -> `SpecIR` (normalized residual constraints).

Each link ``left op right`` of a comparison becomes one `Constraint` whose quantity has
shape (K,), K = product of the quantified-variable sizes and the free-axis sizes
(row-major: quantified variables first, in binding order, then free axes in signal
order). Normalization:

* ``<`` / ``>`` become ``<=`` / ``>=`` with ``strict=True`` and a margin > 0 (stated, or
  the spec's ``strict_margin``, or `DEFAULT_STRICT_MARGIN`);
* constants move to the right: if one side is constant, ``quantity`` is the other side
  (without its constant offset) and ``bound`` the constant (the sense flips if the
  constant was on the left); if both sides read signals, ``quantity = lhs - rhs`` and
  ``bound`` is minus its constant offset;
* ``==`` keeps its tolerance: residual ``|quantity - bound| - tolerance``.

A named declaration that yields several links (chains ``0 <= v <= 0.9``, ``and``)
produces constraints ``NAME.1``, ``NAME.2``, ... in source order.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from sarpdsl.ir import Abs, CertifyDomain, Constraint, Expr, Gather, Linear, Reduce, Sense, SpecIR
from sarpdsl.language.checked import AbsAtom, Atom, Axis, CheckedAtom, CheckedConstraint, CheckedSpec, Leaf, Lin, RedAtom
from sarpdsl.language.checker import DEFAULT_STRICT_MARGIN
from sarpdsl.language.units import unit_name

__all__ = ["lower", "DEFAULT_STRICT_MARGIN", "MAX_LABELS"]

MAX_LABELS = 10**6  # labels are generated for every instance up to this many per constraint

_FLIP: dict[str, str] = {"<=": ">=", ">=": "<=", "<": ">", ">": "<", "==": "=="}


def _materialize_atom(atom: Atom, nvar: int, target: tuple[int, ...], nred: int) -> Expr:
    """IR of ``atom`` broadcast to (*scope, *target), flattened to (K, *last nred dims of target)."""
    if isinstance(atom, Leaf):
        idx = atom.index
        nf = atom.nfree
        var_shape = idx.shape[:nvar]
        node_free = idx.shape[nvar:]
        assert len(node_free) == nf and len(target) >= nf
        shaped = idx.reshape(var_shape + (1,) * (len(target) - nf) + node_free)
        full = np.broadcast_to(shaped, var_shape + target)
        red = target[len(target) - nred :] if nred else ()
        flat = np.ascontiguousarray(full).reshape((-1, *red))
        return Gather(flat, label=atom.label)
    if isinstance(atom, AbsAtom):
        return Abs(_materialize_lin(atom.arg, nvar, target, nred))
    assert isinstance(atom, RedAtom)
    size = _red_size(atom)
    return Reduce(atom.op, _materialize_lin(atom.arg, nvar, (*target, size), nred + 1))


def _red_size(atom: RedAtom) -> int:
    return atom.arg.free[-1].size


def _materialize_lin(lin: Lin, nvar: int, target: tuple[int, ...], nred: int) -> Expr:
    terms = tuple((float(c), _materialize_atom(t, nvar, target, nred)) for c, t in lin.terms if c != 0.0)
    if not terms:  # every coefficient cancelled, e.g. `x - x`
        terms = ((0.0, _materialize_atom(lin.terms[0][1], nvar, target, nred)),)
    if len(terms) == 1 and terms[0][0] == 1.0 and lin.offset == 0.0:
        return terms[0][1]
    return Linear(terms, float(lin.offset))


def _strip_offset(lin: Lin) -> tuple[Lin, float]:
    return Lin(lin.terms, 0.0, lin.free), lin.offset


def _labels(axes: tuple[Axis, ...]) -> tuple[str, ...]:
    if not axes:
        return ("",)
    k = math.prod(a.size for a in axes)
    if k > MAX_LABELS:
        return ()
    # row-major (last axis fastest), as the residual entries; one string per axis value, joined per instance
    parts = [[f"{a.name}={v}" for v in range(a.base, a.base + a.size)] for a in axes]
    if len(parts) == 1:
        return tuple(parts[0])
    return tuple(", ".join(p) for p in itertools.product(*parts))


def _lower_atom(spec: CheckedSpec, cc: CheckedConstraint, atom: CheckedAtom, name: str) -> Constraint:
    left, right, op = atom.left, atom.right, atom.op
    # normalize so that the constant (if any) is on the right
    if left.lin is None:
        left, right, op = right, left, _FLIP[op]
    assert left.lin is not None
    if right.lin is None:
        q_lin, off = _strip_offset(left.lin)
        bound = right.const - off
    else:
        diff = Lin(
            left.lin.terms + tuple((-c, t) for c, t in right.lin.terms),
            left.lin.offset - right.lin.offset,
            left.lin.free or right.lin.free,
        )
        q_lin, off = _strip_offset(diff)
        bound = -off
    free = left.free or right.free
    nvar = len(atom.scope)
    target = tuple(a.size for a in free)
    quantity = _materialize_lin(Lin(q_lin.terms, 0.0, free), nvar, target, 0)
    strict = op in ("<", ">")
    sense: Sense = {"<": "<=", "<=": "<=", ">": ">=", ">=": ">=", "==": "=="}[op]  # type: ignore[assignment]
    margin = atom.margin if atom.margin is not None else (spec.strict_margin if strict else 0.0)
    axes = (*atom.scope, *free)
    return Constraint(
        name=name,
        quantity=quantity,
        sense=sense,
        bound=float(bound),
        span=atom.span,
        margin=float(margin),
        tolerance=float(atom.tolerance or 0.0),
        strict=strict,
        weight=cc.weight,
        repair_margin=cc.repair_margin,
        unit=unit_name(atom.unit),
        axes=tuple(a.name for a in axes),
        axis_sizes=tuple(a.size for a in axes),
        labels=_labels(axes),
        role=cc.role,
        source=cc.source,
    )


def _lower_constraint(spec: CheckedSpec, cc: CheckedConstraint) -> list[Constraint]:
    if len(cc.atoms) == 1:
        return [_lower_atom(spec, cc, cc.atoms[0], cc.name)]
    return [_lower_atom(spec, cc, a, f"{cc.name}.{i + 1}") for i, a in enumerate(cc.atoms)]


def lower(spec: CheckedSpec) -> SpecIR:
    """Build the IR. Pure: the checker has already rejected everything invalid."""
    by_decl: dict[str, list[Constraint]] = {}
    repair: list[Constraint] = []
    monitors: list[Constraint] = []
    for cc in spec.constraints:
        cs = _lower_constraint(spec, cc)
        by_decl[cc.name] = cs
        (monitors if cc.role == "monitor" else repair).extend(cs)
    domains = []
    for d in spec.domains:
        ensure: list[Constraint] = []
        for n in d.ensure_names:
            ensure.extend(by_decl[n])
        for cc in d.inline:
            ensure.extend(_lower_constraint(spec, cc))
        domains.append(
            CertifyDomain(
                name=d.name,
                kind=d.kind,
                constraints=tuple(ensure),
                span=d.span,
                lower=None if d.lower is None else d.lower.astype(np.float64),
                upper=None if d.upper is None else d.upper.astype(np.float64),
                eps=None if d.eps is None else d.eps.astype(np.float64),
            )
        )
    return SpecIR(
        path=spec.path,
        source=spec.source,
        layout=spec.layout,
        signals=dict(spec.signals),
        constants=dict(spec.constants),
        constraints=tuple(repair),
        monitors=tuple(monitors),
        domains=tuple(domains),
        options=spec.options,
    )
