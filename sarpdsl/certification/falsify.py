"""Falsification: search boxes for inputs that violate a constraint, and re-verify them.

The search (PGD with random restarts, plus box centres and random/vertex samples) runs on
the compiled float64 network, which is the same function as the plain models. A candidate
only counts after `verify_states` re-evaluates it through the *plain torch models* in the
covered dtype (`PlainModels.semantics`: float32 models on the float32-rounded state, or float64;
`Constraint.residual.evaluate` in float64 on the exact state and the model outputs) and finds a
residual > 0.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.compiler import CompiledNet
from sarpdsl.certification.fperror import covered_dtype, float32_joint_forward, residual_error
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Layout, Linear, Reduce
from sarpdsl.networks.compose import joint_forward

__all__ = ["PlainModels", "pgd_maximize", "verify_states"]


@dataclass
class PlainModels:
    """Copies of the user's models in the covered dtype plus the spec layout, for re-verification.

    ``semantics``: "float64" (float64 copies) or "float32" (float32 copies: the models that run
    on a float32 device; the certified network is compiled from these exact weights).
    """

    layout: Layout
    policy: nn.Module
    predictor: nn.Module | None
    semantics: str = "float64"

    @classmethod
    def of(cls, layout: Layout, policy: nn.Module, predictor: nn.Module | None, semantics: str = "float64") -> PlainModels:
        dtype = covered_dtype(semantics)
        p = copy.deepcopy(policy).to(dtype).eval()
        f = copy.deepcopy(predictor).to(dtype).eval() if predictor is not None else None
        return cls(layout, p, f, semantics)


def verify_states(models: PlainModels, constraint: Constraint, states: np.ndarray) -> np.ndarray:
    """states (M, Ds) -> residuals (M, K) of ``constraint`` through the plain models in their dtype.

    The residual (the spec's arithmetic on the exact state and the upcast model outputs) is
    evaluated in float64; where a value is within float64 rounding of 0 it is re-evaluated in
    exact rational arithmetic, so the sign (violated or not) is always exact.
    """
    s = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float64))
    with torch.no_grad():
        if models.semantics == "float32":
            x = float32_joint_forward(models.layout, models.policy, models.predictor, s)
        else:
            x = joint_forward(models.layout, models.policy, models.predictor, s)
        res = constraint.residual.evaluate(x).numpy().astype(np.float64)
    xs = x.numpy()
    # magnitude of the terms summed (sum |coef| |x|, as residual_error computes it) + the constants
    consts = 1.0 + abs(float(constraint.bound)) + abs(float(constraint.tolerance)) + abs(float(constraint.margin))
    scale = residual_error(constraint.residual, np.abs(xs)).reshape(res.shape) + consts
    finite = np.all(np.isfinite(xs), axis=1)
    close = np.flatnonzero(np.any(np.abs(res) <= 1e-9 * scale, axis=1) & finite)
    # an overflow (inf / NaN inside the models): a NaN residual compares false, so the constraint does not hold
    res = np.where(np.isnan(res), math.inf, res)
    for m in close.tolist():
        exact = _exact(constraint.residual, xs[m]).reshape(-1)
        res[m] = [_sign_safe_float(v) for v in exact]
    return res


def _sign_safe_float(v: Fraction) -> float:
    """Nearest float to v, never 0 (or of the other sign) when v is not 0."""
    f = float(v)
    if v > 0 and f <= 0.0:
        return math.ulp(0.0)
    if v < 0 and f >= 0.0:
        return -math.ulp(0.0)
    return f


def _exact(e: Expr, x: np.ndarray) -> np.ndarray:
    """The IR expression at one joint vector x (D,) in exact rationals: object array of shape e.shape."""
    if isinstance(e, Gather):
        return np.array([Fraction(float(x[i])) for i in e.index.reshape(-1)], dtype=object).reshape(e.shape)
    if isinstance(e, Const):
        return np.array(Fraction(float(e.value)), dtype=object)
    if isinstance(e, Linear):
        out = np.full(e.shape, Fraction(float(e.offset)), dtype=object)
        for c, t in e.terms:
            out = out + Fraction(float(c)) * np.broadcast_to(_exact(t, x), e.shape)
        return out
    if isinstance(e, Abs):
        return np.vectorize(abs, otypes=[object])(_exact(e.arg, x))
    if isinstance(e, Reduce):
        inner = _exact(e.arg, x)
        if e.op == "sum":
            return np.sum(inner, axis=-1)
        return np.max(inner, axis=-1) if e.op == "max" else np.min(inner, axis=-1)
    raise CertificationError(f"no exact evaluation rule for IR node {type(e).__name__}")


def pgd_maximize(
    net: CompiledNet,
    rows: list[np.ndarray],
    lower: np.ndarray,
    upper: np.ndarray,
    seeds: list[int],
    *,
    restarts: int = 8,
    steps: int = 30,
    samples: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """Maximise ``max_{r in rows[i]} residual_r(s)`` over box i, for every i at once.

    lower, upper: (N, Ds); rows[i]: int array of residual rows of item i; seeds[i]: int.
    -> (best states (N, Ds), best compiled residual values (N,)).
    Starts: the centre, ``samples`` random points biased to vertices, ``restarts`` PGD runs.
    """
    n, ds = lower.shape
    lo = torch.from_numpy(np.ascontiguousarray(lower, dtype=np.float64))
    hi = torch.from_numpy(np.ascontiguousarray(upper, dtype=np.float64))
    width = hi - lo
    starts = [((lo + hi) / 2)[:, None, :]]
    rand = []
    for i in range(n):
        g = torch.Generator().manual_seed(int(seeds[i]) & 0x7FFFFFFFFFFFFFFF)
        u = torch.rand((samples + restarts, ds), generator=g, dtype=torch.float64)
        # half of the samples are box vertices (piecewise-linear maxima often sit there)
        vert = (torch.rand((samples // 2, ds), generator=g, dtype=torch.float64) < 0.5).to(torch.float64)
        u[: samples // 2] = vert
        rand.append(u)
    starts.append(lo[:, None, :] + width[:, None, :] * torch.stack(rand, 0))
    pts = torch.cat(starts, 1)  # (N, P, Ds)
    p = pts.shape[1]
    max_k = max(int(r.size) for r in rows)
    # padded row index matrix (N, max_k); padding repeats the first row (same max)
    row_idx = torch.from_numpy(np.stack([np.pad(r, (0, max_k - r.size), mode="edge") for r in rows]).astype(np.int64))

    def objective(x: torch.Tensor) -> torch.Tensor:  # x (N, P, Ds) -> (N, P)
        res = net.residuals(x.reshape(-1, ds)).reshape(n, x.shape[1], -1)
        picked = torch.gather(res, 2, row_idx[:, None, :].expand(n, x.shape[1], max_k))
        return picked.amax(dim=2)

    with torch.no_grad():
        vals = objective(pts)
    # PGD from the best `restarts` points of the initial set
    k = min(restarts, p)
    top = vals.topk(k, dim=1).indices
    x = torch.gather(pts, 1, top[:, :, None].expand(n, k, ds)).clone()
    step = width[:, None, :] / 4
    best_x = x.detach().clone()
    with torch.no_grad():
        best_v = objective(x)
    for _ in range(steps):
        x.requires_grad_(True)
        v = objective(x)
        grad = torch.autograd.grad(v.sum(), x)[0]
        with torch.no_grad():
            x = x + step * torch.sign(grad)
            x = torch.maximum(torch.minimum(x, hi[:, None, :]), lo[:, None, :])
            v2 = objective(x)
            better = v2 > best_v
            best_v = torch.where(better, v2, best_v)
            best_x = torch.where(better[:, :, None], x, best_x)
        step = step * 0.85
    all_x = torch.cat([pts, best_x], 1)
    all_v = torch.cat([vals, best_v], 1)
    j = all_v.argmax(dim=1)
    bx = all_x[torch.arange(n), j].detach().numpy().copy()
    bv = all_v[torch.arange(n), j].detach().numpy().copy()
    return bx, bv
