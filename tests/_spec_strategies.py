"""Hypothesis strategies for `.sarp` ASTs (shared by the printer and fuzz tests)."""

from __future__ import annotations

from hypothesis import strategies as st

from sarpdsl.language import ast as A
from sarpdsl.language.parser import KEYWORDS, UNITS

_RESERVED = set(KEYWORDS) | set(UNITS)

names = st.from_regex(r"[a-z_][a-z0-9_]{0,5}", fullmatch=True).filter(lambda s: s not in _RESERVED)
units = st.none() | st.sampled_from(UNITS)
# nonnegative literals (the parser never produces a negative Num: `-5` is Neg(Num(5)))
literals = st.floats(min_value=0.0, max_value=1e12, allow_nan=False, allow_infinity=False) | st.integers(0, 10**6).map(float)
signed = st.floats(min_value=-1e12, max_value=1e12, allow_nan=False, allow_infinity=False)
small_ints = st.integers(min_value=0, max_value=10**6)

iexprs: st.SearchStrategy[A.IExpr] = st.recursive(
    st.builds(A.IInt, small_ints) | st.builds(A.IName, names),
    lambda inner: st.builds(A.IBin, st.sampled_from(["+", "-"]), inner, inner),
    max_leaves=4,
)
selectors = st.builds(A.Selector, st.none() | names, iexprs, st.none() | iexprs)
refs = st.builds(A.Ref, names, st.lists(selectors, max_size=2).map(tuple), st.none() | iexprs)
nums = st.builds(A.Num, literals, units)


def _extend(inner: st.SearchStrategy[A.Expr]) -> st.SearchStrategy[A.Expr]:
    return (
        st.builds(A.Neg, inner)
        | st.builds(A.BinOp, st.sampled_from(["+", "-", "*", "/"]), inner, inner)
        | st.builds(A.AbsE, inner)
        | st.builds(A.ReduceE, st.sampled_from(["min", "max", "sum"]), inner)
    )


exprs: st.SearchStrategy[A.Expr] = st.recursive(nums | refs | st.builds(A.DeltaE, refs), _extend, max_leaves=6)


@st.composite
def comparisons(draw: st.DrawFn) -> A.Comparison:
    n = draw(st.integers(1, 3))
    operands = tuple(draw(exprs) for _ in range(n + 1))
    ops = tuple(draw(st.sampled_from(["<", "<=", ">", ">=", "=="])) for _ in range(n))
    return A.Comparison(operands, ops, draw(st.none() | nums), draw(st.none() | nums))


conjs = st.lists(comparisons(), min_size=1, max_size=2).map(lambda ps: A.Conj(tuple(ps)))
formulas: st.SearchStrategy[A.Formula] = st.recursive(
    conjs, lambda inner: st.builds(A.Forall, names, iexprs, iexprs, inner), max_leaves=3
)

axis_decls = st.builds(A.AxisDecl, st.none() | names, small_ints)
head_axes = st.builds(A.HeadAxis, st.none() | names, iexprs, iexprs)
over_clauses = st.builds(A.OverClause, refs, signed, signed, units)
eps_items = st.builds(A.EpsItem, st.none() | refs, signed, units)
around_clauses = st.builds(A.AroundClause, st.lists(eps_items, min_size=1, max_size=3).map(tuple))


@st.composite
def constraint_decls(draw: st.DrawFn) -> A.ConstraintDecl:
    kind = draw(st.sampled_from(["constraint", "monitor"]))
    weight = draw(st.none() | literals) if kind == "constraint" else None
    return A.ConstraintDecl(kind, draw(st.none() | names), draw(formulas), weight)


@st.composite
def certify_decls(draw: st.DrawFn) -> A.CertifyDecl:
    clauses = tuple(draw(st.lists(over_clauses | around_clauses, min_size=1, max_size=3)))
    ensure = tuple(draw(st.lists(names | formulas, min_size=1, max_size=3)))
    return A.CertifyDecl(draw(names), clauses, ensure)


statements: st.SearchStrategy[A.Stmt] = st.one_of(
    st.builds(A.ConstDecl, names, exprs),
    st.builds(
        A.TensorDeclS, st.sampled_from(["state", "action", "feature"]), names, st.lists(axis_decls, max_size=3).map(tuple), units
    ),
    st.builds(A.SignalDecl, names, st.lists(head_axes, max_size=2).map(tuple), refs, units),
    st.builds(A.PredictorDecl, st.lists(refs, min_size=1, max_size=3).map(tuple)),
    st.builds(A.StrictMarginDecl, literals),
    constraint_decls(),
    certify_decls(),
    st.builds(A.RepairBlock, st.lists(st.builds(A.RepairOption, names, signed), max_size=3).map(tuple)),
)
specs = st.lists(statements, max_size=6).map(lambda ss: A.Spec(tuple(ss)))
