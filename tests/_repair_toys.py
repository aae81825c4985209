"""Hand-built SpecIR objects and tiny models for the repair tests (no spec front end needed)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from sarpdsl.ir import Constraint, Gather, Layout, Linear, SignalInfo, Span, SpecIR, TensorDecl
from sarpdsl.networks.models import mlp

SPAN = Span.unknown("<toy>")


def toy_spec(*, bound: float = 1.0, predictor: bool = False, rate: bool = False) -> SpecIR:
    """state x[4], action a[2] (and with ``predictor`` a feature z[2] = f(x, a)).

    Constraints: ``a <= bound`` (2 scalars); with ``predictor`` also ``z[1] <= bound``;
    with ``rate`` also ``|a[2] - a[1]| <= 0.5`` (an == style |.| residual via Abs).
    """
    state = TensorDecl("state", "x", ("i",), (4,), None, SPAN)
    action = TensorDecl("action", "a", ("i",), (2,), None, SPAN)
    feature = TensorDecl("feature", "z", ("i",), (2,), None, SPAN) if predictor else None
    pin = np.arange(6) if predictor else None
    layout = Layout(state, action, feature, pin, SPAN if predictor else None)
    a_idx = np.array([4, 5])
    signals = {"a": SignalInfo("a", "action", ("i",), (2,), (1,), a_idx, None, None, SPAN)}
    cons = [Constraint("a_max", Gather(a_idx, "a"), "<=", bound, SPAN, axes=("i",), axis_sizes=(2,),
                       labels=("i=1", "i=2"))]
    if predictor:
        signals["z"] = SignalInfo("z", "feature", ("i",), (2,), (1,), np.array([6, 7]), None, None, SPAN)
        cons.append(Constraint("z_max", Gather(np.array([7]), "z"), "<=", bound, SPAN, labels=("i=2",)))
    if rate:
        from sarpdsl.ir import Abs

        diff = Linear(((1.0, Gather(np.array([5]), "a")), (-1.0, Gather(np.array([4]), "a"))))
        cons.append(Constraint("a_rate", Abs(diff), "<=", 0.5, SPAN))
    return SpecIR(path="<toy>", source="", layout=layout, signals=signals, constants={}, constraints=tuple(cons))


def toy_models(seed: int = 0, *, predictor: bool = False, hidden: int = 16) -> tuple[nn.Sequential, nn.Sequential | None]:
    """A policy whose outputs exceed 1 on part of the state space, and a small predictor."""
    torch.manual_seed(seed)
    policy = mlp(4, [hidden, hidden], 2)
    with torch.no_grad():
        policy[-1].bias.add_(0.3)  # push outputs up so that about a third of the samples violate a <= 1
        policy[-1].weight.mul_(3.0)
    pred = None
    if predictor:
        pred = mlp(6, [hidden], 2)
        with torch.no_grad():
            pred[0].weight[:, 4:].mul_(2.0)  # make z depend strongly on the action
    return policy, pred


def toy_states(n: int = 512, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 4, generator=g)
