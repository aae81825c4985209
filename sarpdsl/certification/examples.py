"""Small hand-built specs (IR objects, no parser needed) for tests, benchmarks and examples.

They follow the layouts in docs/ARCHITECTURE.md. ``navigation_spec`` mirrors
``specs/nav_collision.sarp``: state obs[14] = [x_g, y_g, d_g, phi_g, r_1..r_10] (docs/navigation.md),
action act[2] (v, w), feature p[2] = softmax(no-collision, collision) of a predictor on
concat(state, action).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from sarpdsl.ir import Abs, CertifyDomain, Constraint, Gather, Layout, Linear, Reduce, Span, SpecIR, TensorDecl
from sarpdsl.ir.constraint import Sense
from sarpdsl.networks.models import mlp

__all__ = ["box_samples", "toy_layout", "toy_spec", "navigation_spec", "constraint", "composed_example"]

_SPAN = Span.unknown("<example>")


def box_samples(lo: np.ndarray, hi: np.ndarray, n: int, rng: np.random.Generator) -> torch.Tensor:
    """n float64 points (n, Ds) in the box lo, hi (Ds,): 1/3 vertices, 1/6 near vertices, the rest uniform.

    Vertices and their neighbourhoods are where ReLU relaxations are loosest, so soundness tests that
    compare bounds against sampled maxima sample them on purpose.
    """
    d = lo.size
    n_v, n_near = n // 3, n // 6
    u = rng.random((n, d))
    u[:n_v] = rng.random((n_v, d)) < 0.5
    near = (rng.random((n_near, d)) < 0.5).astype(float)
    u[n_v : n_v + n_near] = np.abs(near - 0.05 * rng.random((n_near, d)))
    return torch.from_numpy(lo + (hi - lo) * u)


def toy_layout(ds: int, da: int, dz: int = 0, predictor_input: np.ndarray | None = None) -> Layout:
    """Flat 1-axis tensors ``s[ds]``, ``a[da]`` and (if dz > 0) ``z[dz]`` read from concat(s, a)."""
    state = TensorDecl("state", "s", ("i",), (ds,), None, _SPAN)
    action = TensorDecl("action", "a", ("t",), (da,), "t", _SPAN)
    if dz == 0:
        return Layout(state, action)
    feature = TensorDecl("feature", "z", ("j",), (dz,), None, _SPAN)
    pin = np.arange(ds + da) if predictor_input is None else np.asarray(predictor_input)
    return Layout(state, action, feature, pin, _SPAN)


def constraint(name: str, quantity: object, sense: Sense, bound: float, **kw: object) -> Constraint:
    """A Constraint with a generated span and default labels ``k=0..K-1``."""
    return Constraint(name, quantity, sense, bound, _SPAN, **kw)  # type: ignore[arg-type]


def toy_spec(
    layout: Layout,
    constraints: list[Constraint],
    *,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    eps: float | np.ndarray | None = None,
) -> SpecIR:
    """A SpecIR with one ``box`` domain (if lower/upper) and/or one ``around_samples`` domain (if eps)."""
    domains = []
    if lower is not None and upper is not None:
        domains.append(
            CertifyDomain("box", "box", tuple(constraints), _SPAN, lower=np.asarray(lower, float), upper=np.asarray(upper, float))
        )
    if eps is not None:
        e = np.broadcast_to(np.asarray(eps, dtype=float), (layout.state.size,)).copy()
        domains.append(CertifyDomain("local", "around_samples", tuple(constraints), _SPAN, eps=e))
    return SpecIR("<example>", "", layout, {}, {}, tuple(constraints), (), tuple(domains))


def navigation_spec(p_max: float = 0.1, *, lower: np.ndarray | None = None, upper: np.ndarray | None = None) -> SpecIR:
    """Navigation: ``p[collision] <= p_max`` over a global box (goal features, then rays in [0.12, 3.5] m)."""
    layout = toy_layout(14, 2, 2)
    if lower is None or upper is None:  # the workspace box of specs/nav_collision.sarp
        lower = np.array([-12.0, -12.0, 0.0, -3.1416] + [0.12] * 10)
        upper = np.array([12.0, 12.0, 12.0, 3.1416] + [3.5] * 10)
    collision = Gather(np.array([layout.feature_offset + 1]), "p_collision")
    c = constraint("collision", collision, "<=", p_max, labels=("p[collision]",))
    return toy_spec(layout, [c], lower=lower, upper=upper)


def composed_example(seed: int, act: str, pred_out: str) -> tuple[Layout, nn.Sequential, nn.Sequential, list[Constraint]]:
    """Policy 6->24->24->4 + predictor 10->16->dz with residuals using every IR atom.

    act: hidden activation ("relu" | "tanh"); pred_out: "softmax" (dz = 2) or "sigmoid" (dz = 3).
    -> (layout, policy, predictor, constraints); weights from ``torch.manual_seed(seed)``.
    """
    torch.manual_seed(seed)
    ds, da, dz = 6, 4, 2 if pred_out == "softmax" else 3
    layout = toy_layout(ds, da, dz)
    policy = mlp(ds, [24, 24], da, activation=act, out_activation="tanh" if seed % 2 else None)
    predictor = mlp(ds + da, [16], dz, activation=act, out_activation=pred_out)
    ao, zo = layout.action_offset, layout.feature_offset
    a = Gather(np.arange(ao, ao + da), "a")
    z = Gather(np.arange(zo, zo + dz), "z")
    s2 = Gather(np.arange(ds).reshape(2, 3), "s")
    delta_a = Linear(((1.0, Gather(np.arange(ao + 1, ao + da))), (-1.0, Gather(np.arange(ao, ao + da - 1)))))
    cons = [
        constraint("z_hi", z, "<=", 0.7),
        constraint("z_lo", z, ">=", 0.2),
        constraint("rate", Abs(delta_a), "<=", 0.3),
        constraint("eq", Linear(((1.0, a), (0.5, Gather(np.arange(0, da))))), "==", 0.1, tolerance=0.2),
        constraint(
            "spread",
            Linear(((1.0, Reduce("max", s2)), (-1.0, Reduce("min", s2)), (0.3, Reduce("sum", s2)))),
            "<=",
            1.0,
        ),
        constraint("mix", Linear(((1.0, Reduce("max", Abs(z))), (2.0, Gather(np.array([ao])))), 0.1), "<=", 1.0),
        constraint(
            "min_a",
            Reduce("min", Linear(((1.0, Gather(np.arange(ao, ao + da).reshape(2, 2))), (-1.0, Reduce("sum", z))))),
            ">=",
            -2.0,
        ),
        constraint("neg_p", Linear(((-2.0, Gather(np.array([zo + 1]))),), 0.3), "<=", 0.0),
    ]
    return layout, policy, predictor, cons
