"""Hand-built specs and models for the QP repair tests (no spec front end needed)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from sarpdsl.ir import Abs, Constraint, Expr, Gather, Layout, Linear, Reduce, Span, SpecIR, TensorDecl
from sarpdsl.networks.compose import joint_forward
from sarpdsl.networks.models import mlp

SPAN = Span("<qp-toy>", 3, 5, 3, 30)


def _labels(k: int, axis: str = "i") -> tuple[str, ...]:
    return tuple(f"{axis}={j + 1}" for j in range(k))


def layout(ds: int, da: int, dz: int = 0) -> Layout:
    state = TensorDecl("state", "x", ("i",), (ds,), None, SPAN)
    action = TensorDecl("action", "a", ("t",), (da,), "t", SPAN)
    if dz:
        feature = TensorDecl("feature", "z", ("i",), (dz,), None, SPAN)
        return Layout(state, action, feature, np.arange(ds + da), SPAN)
    return Layout(state, action)


def spec_of(lay: Layout, *constraints: Constraint) -> SpecIR:
    return SpecIR(path="<qp-toy>", source="", layout=lay, signals={}, constants={}, constraints=tuple(constraints))


def action(lay: Layout) -> Gather:
    return Gather(np.arange(lay.action_offset, lay.action_offset + lay.action.size), "a")


def feature(lay: Layout) -> Gather:
    return Gather(np.arange(lay.feature_offset, lay.joint_dim), "z")


def rate(lay: Layout) -> Expr:
    """Δa over the time axis: a[t+1] - a[t], shape (Da - 1,)."""
    idx = np.arange(lay.action_offset, lay.action_offset + lay.action.size)
    return Linear(((1.0, Gather(idx[1:], "a")), (-1.0, Gather(idx[:-1], "a"))))


def rate_constraint(lay: Layout, bound: float) -> Constraint:
    q = Abs(rate(lay))
    return Constraint("rate", q, "<=", bound, SPAN, axes=("t",), axis_sizes=q.shape, labels=_labels(q.shape[0], "t"))


def bound_constraint(name: str, expr: Expr, sense: str, bound: float, **kw: object) -> Constraint:
    k = expr.shape[0] if expr.shape else 1
    return Constraint(name, expr, sense, bound, SPAN, labels=_labels(k), **kw)  # type: ignore[arg-type]


def lin(model: nn.Module, k: int) -> nn.Linear:
    """The k-th layer of an nn.Sequential, which must be nn.Linear (typed for mypy)."""
    assert isinstance(model, nn.Sequential)
    layer = model[k]
    assert isinstance(layer, nn.Linear)
    return layer


def scaled_policy(ds: int, da: int, hidden: int, gain: float, seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    pol = mlp(ds, [hidden, hidden], da)
    with torch.no_grad():
        lin(pol, -1).weight.mul_(gain)
    return pol


def states(n: int, ds: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, ds, generator=torch.Generator().manual_seed(seed))


def residuals(spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, s: torch.Tensor) -> torch.Tensor:
    """(N, sum K_c) IR residuals of the real models, computed independently of sarpdsl.repairing.qp."""
    with torch.no_grad():
        x = joint_forward(spec.layout, policy, predictor, s)
        return torch.cat([c.residual.evaluate(x) for c in spec.constraints], dim=1)


__all__ = [
    "SPAN", "Reduce", "action", "lin", "bound_constraint", "feature", "layout", "rate", "rate_constraint", "residuals",
    "scaled_policy", "spec_of", "states",
]
