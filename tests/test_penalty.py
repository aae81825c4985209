"""Penalty compiler: zero iff the constraint holds, vectorised, differentiable w.r.t. the policy."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch
from _repair_toys import SPAN, toy_models, toy_spec, toy_states
from hypothesis import given, settings
from hypothesis import strategies as st

from sarpdsl.errors import RepairError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Layout, Linear, Reduce, SpecIR, TensorDecl
from sarpdsl.networks.compose import joint_forward
from sarpdsl.repairing.penalty import compile_penalty

D = 6  # joint vector width of the random problems


def _layout() -> Layout:
    return Layout(TensorDecl("state", "x", ("i",), (4,), None, SPAN), TensorDecl("action", "a", ("i",), (2,), None, SPAN))


@st.composite
def vector_exprs(draw: st.DrawFn, depth: int = 0) -> Expr:
    """Random IR expressions of shape (K,) over a D-wide joint vector."""
    k = draw(st.integers(1, 4))
    kinds = ["gather"] if depth >= 2 else ["gather", "linear", "abs", "reduce"]
    kind = draw(st.sampled_from(kinds))
    if kind == "gather":
        idx = draw(st.lists(st.integers(0, D - 1), min_size=k, max_size=k))
        return Gather(np.array(idx), "x")
    if kind == "abs":
        return Abs(draw(vector_exprs(depth + 1)))
    if kind == "reduce":
        idx = draw(st.lists(st.integers(0, D - 1), min_size=3 * k, max_size=3 * k))
        return Reduce(draw(st.sampled_from(["min", "max", "sum"])), Gather(np.array(idx).reshape(k, 3), "x"))
    a = draw(vector_exprs(depth + 1))
    coef = st.floats(-3, 3, allow_nan=False).filter(lambda c: abs(c) > 1e-3)
    terms: list[tuple[float, Expr]] = [(draw(coef), a)]
    if draw(st.booleans()):
        b = Gather(np.array(draw(st.lists(st.integers(0, D - 1), min_size=a.shape[0], max_size=a.shape[0]))), "x")
        terms.append((draw(coef), b))
    if draw(st.booleans()):
        terms.append((draw(coef), Const(draw(st.floats(-2, 2, allow_nan=False)))))
    return Linear(tuple(terms), draw(st.floats(-2, 2, allow_nan=False)))


@st.composite
def constraints(draw: st.DrawFn) -> Constraint:
    sense = draw(st.sampled_from(["<=", ">=", "=="]))
    return Constraint(
        name=f"c{draw(st.integers(0, 10**6))}",
        quantity=draw(vector_exprs()),
        sense=sense,
        bound=draw(st.floats(-2, 2, allow_nan=False)),
        span=SPAN,
        margin=draw(st.sampled_from([0.0, 0.1, 0.5])) if sense != "==" else 0.0,
        tolerance=draw(st.sampled_from([0.0, 0.05, 0.5])) if sense == "==" else 0.0,
    )


def _holds_reference(c: Constraint, x: torch.Tensor) -> torch.Tensor:
    """(N, K) bool: the constraint read directly from quantity/sense/bound (not via the residual)."""
    q = c.quantity.evaluate(x)
    if c.sense == "<=":
        return q <= c.bound - c.margin
    if c.sense == ">=":
        return q >= c.bound + c.margin
    return (q - c.bound).abs() <= c.tolerance


@settings(max_examples=150, deadline=None)
@given(cons=st.lists(constraints(), min_size=1, max_size=3, unique_by=lambda c: c.name),
       seed=st.integers(0, 2**31 - 1), snap=st.booleans())
def test_penalty_zero_iff_constraint_holds(cons: list[Constraint], seed: int, snap: bool) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(16, D, generator=g, dtype=torch.float64) * 2
    if snap:  # put many values exactly on the boundary (ties are where sign slips hide)
        x = torch.round(x * 2) / 2
    spec = SpecIR("<t>", "", _layout(), {}, {}, tuple(cons))
    pen = compile_penalty(spec)
    v = pen.violations(x)
    assert v.shape == (16, sum(c.count for c in cons))
    assert bool((v >= 0).all())
    for c in cons:
        vc = pen.split(v)[c.name]
        holds = _holds_reference(c, x)
        assert torch.equal(vc == 0, holds), c
        # the compiled function agrees with the IR's own per-constraint violation
        assert torch.equal(vc, c.violation(x))


def test_weights_labels_and_selection() -> None:
    spec = toy_spec(predictor=True, rate=True)
    pen = compile_penalty(spec)
    assert pen.names == ("a_max", "z_max", "a_rate")
    assert pen.total == 4
    assert pen.labels[0] == "a_max[i=1]"
    only = compile_penalty(spec, names=["z_max"])
    assert only.total == 1
    with pytest.raises(RepairError, match="unknown constraint"):
        compile_penalty(spec, names=["nope"])


def test_penalty_gradient_reaches_policy_not_predictor() -> None:
    spec = toy_spec(predictor=True)
    policy, predictor = toy_models(predictor=True)
    assert predictor is not None
    for p in predictor.parameters():
        p.requires_grad_(False)
    pen = compile_penalty(spec)
    s = toy_states(64)
    v = pen.violations(joint_forward(spec.layout, policy, predictor, s))
    assert float(v.detach().sum()) > 0
    v.sum().backward()
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in policy.parameters())
    assert all(p.grad is None for p in predictor.parameters())


def test_penalty_is_vectorised_over_samples() -> None:
    # same values for a batch and for its rows one at a time (no per-sample state)
    spec = toy_spec(predictor=True, rate=True)
    policy, predictor = toy_models(predictor=True)
    pen = compile_penalty(spec)
    s = toy_states(8)
    with torch.no_grad():
        x = joint_forward(spec.layout, policy, predictor, s)
        full = pen.residuals(x)
        rows = torch.cat([pen.residuals(x[i : i + 1]) for i in range(8)])
    torch.testing.assert_close(full, rows)


# ---- the same property through the real front end: spec text -> parser -> checker -> IR -> penalty

# (spec expression over `action a[t=5]`, numpy reference on the (N, 5) actions -> (N, K))
_TEMPLATES: list[tuple[str, Callable[[np.ndarray], np.ndarray]]] = [
    ("a", lambda a: a),
    ("2 * a + 1", lambda a: 2 * a + 1),
    ("|a|", np.abs),
    ("Δa", lambda a: a[:, 1:] - a[:, :-1]),
    ("|Δa|", lambda a: np.abs(a[:, 1:] - a[:, :-1])),
    ("forall t in 1..4: a@(t+1) - a@t", lambda a: a[:, 1:] - a[:, :-1]),
    ("max(a)", lambda a: a.max(axis=1, keepdims=True)),
    ("min(a)", lambda a: a.min(axis=1, keepdims=True)),
    ("sum(a)", lambda a: a.sum(axis=1, keepdims=True)),
    ("max(|Δa|)", lambda a: np.abs(a[:, 1:] - a[:, :-1]).max(axis=1, keepdims=True)),
]


@settings(max_examples=120, deadline=None)
@given(
    template=st.sampled_from(range(len(_TEMPLATES))),
    op=st.sampled_from(["<=", ">=", "==", "<"]),
    bound=st.integers(-6, 6).map(lambda k: k / 2),
    extra=st.sampled_from([0.0, 0.5, 1.0]),
    seed=st.integers(0, 2**31 - 1),
)
def test_spec_text_penalty_zero_iff_constraint_holds(template: int, op: str, bound: float, extra: float, seed: int) -> None:
    from sarpdsl.language.spec import parse_spec
    expr, ref = _TEMPLATES[template]
    opt = {"==": f" tolerance {extra}", "<": f" margin {extra}"}.get(op, f" margin {extra}" if extra else "")
    if op == "<" and extra == 0.0:
        opt = ""  # strict with the default strict_margin
    text = f"state x[4]\naction a[t=5]\nconstraint c: {expr} {op} {bound}{opt}\n"
    spec = parse_spec(text, "<prop>")
    rng = np.random.default_rng(seed)
    # values on a 0.5 grid, so many samples sit exactly on the boundary (ties are where sign slips hide)
    acts = np.round(rng.uniform(-3, 3, size=(32, 5)) * 2) / 2
    x = torch.from_numpy(np.concatenate([rng.normal(size=(32, 4)), acts], axis=1))
    v = compile_penalty(spec).violations(x)
    q = ref(acts)
    c = spec.constraints[0]
    if op == "<=":
        holds = q <= bound - extra
    elif op == ">=":
        holds = q >= bound + extra
    elif op == "==":
        holds = np.abs(q - bound) <= extra
    else:
        assert c.margin > 0  # a strict comparison never accepts equality
        holds = q <= bound - c.margin
    assert v.shape == q.shape
    assert np.array_equal((v == 0).numpy(), holds), (text, q, v)
