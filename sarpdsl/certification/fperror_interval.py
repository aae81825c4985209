"""Rigorous float64 interval arithmetic for the float32 error budget (`sarpdsl.certification.fperror`, part 1).

The plain models as steps (affine maps and activations), interval forward passes widened by their own
float64 error, the forward-error recursion |W| e + gamma_{n+1} (|W||x| + |b|) + (n+1) eta per affine
map, and the error of the spec's residual expression. Shapes: intervals are (B, n) float64.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU, ACT_SIGMOID, ACT_TANH
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Linear, Reduce

U32 = 2.0**-24
U64 = 2.0**-53
# Absolute underflow error, counted once per term of a sum ((n + 1) eta for an n-term dot product). Twice the
# smallest normal number: with gradual underflow an operation errs by at most half a subnormal ulp, but under
# flush-to-zero both a product and the addition after it can flush a result below the smallest normal (2^-126,
# 2^-1022) to zero, so an n-term sum may lose up to 2n of those: (n + 1) 2^-125 covers that.
ETA32 = 2.0**-125
ETA64 = 2.0**-1021
ACT_ULPS = 16  # assumed accuracy of float32 tanh / sigmoid / exp (ulp)
FLOAT32_SAFE_MAX = 3.0e38  # below float32's 3.4e38: a computed float32 value above it may overflow

# activation codes of plain-model steps (beyond the compiler's codes)
_ACT_SOFTMAX2 = 100


def underflow_eta(u: float) -> float:
    """The absolute underflow error per operation for arithmetic of unit roundoff ``u``: float32's for anything
    coarser than 2^-40 (the larger, so the safe choice in between), float64's below."""
    return ETA32 if u > 2.0**-40 else ETA64


def gamma(n: int, u: float) -> float:
    """gamma_n = n u / (1 - n u): the relative error bound of an n-term sum of products."""
    nu = n * u
    if nu >= 0.5:
        return math.inf
    return nu / (1.0 - nu)


# ---- rigorous float64 interval arithmetic -------------------------------------------------


def _mm(a: np.ndarray, bt: torch.Tensor) -> np.ndarray:
    """a (B, n) @ bt (n, m) in float64 through torch (respects torch's thread setting)."""
    return (torch.from_numpy(np.ascontiguousarray(a)) @ bt).numpy()


@dataclass(frozen=True)
class _Affine:
    """An affine map ``W x + b`` (W (m, n)) with the transposed float64 tensors the products need."""

    wt: torch.Tensor  # W.T (n, m)
    wabst: torch.Tensor  # |W|.T (n, m)
    babs: np.ndarray  # |b| (m,)
    bias: np.ndarray

    @staticmethod
    def of(w: np.ndarray, b: np.ndarray) -> _Affine:
        wt = torch.from_numpy(np.ascontiguousarray(w.T, dtype=np.float64))
        return _Affine(wt, wt.abs(), np.abs(b), np.asarray(b, dtype=np.float64))

    @property
    def n(self) -> int:
        return int(self.wt.shape[0])


@dataclass
class _Channel:
    """One error bound being propagated: err (B, n) for arithmetic with unit roundoff u."""

    err: np.ndarray
    u: float
    eta: float
    act_ulps: float


def _affine_step(lo: np.ndarray, hi: np.ndarray, aff: _Affine, chans: list[_Channel]) -> tuple[np.ndarray, np.ndarray]:
    """Propagate the exact-value interval and every error channel through ``W x + b``.

    Channel update: |fl(W x' + b) - (W x + b)| <= |W| e + gamma_{n+1} (|W| |x'| + |b|) + (n+1) eta
    with |x'| <= mag + e, computed as one product (e + gamma mag') @ |W|. The interval is widened by
    its own float64 error, bounded through the first channel's product (which dominates
    gamma_k * mag @ |W|).
    """
    n = aff.n
    mag = np.maximum(np.abs(lo), np.abs(hi))
    slack_src = None
    for ch in chans:
        g = gamma(n + 1, ch.u)
        prod = _mm(ch.err + g * (mag + ch.err), aff.wabst)
        if slack_src is None and g > 0:
            slack_src = prod / g  # >= mag @ |W|
        ch.err = prod + g * aff.babs + (n + 1) * ch.eta
    c = 0.5 * (lo + hi)
    r = 0.5 * (hi - lo) + 4.0 * U64 * mag  # the rounded centre/radius still enclose [lo, hi]
    yc = _mm(c, aff.wt) + aff.bias
    yr = _mm(r, aff.wabst)
    if slack_src is None:
        slack_src = _mm(mag, aff.wabst)
    slack = 2.0 * gamma(n + 3, U64) * (slack_src + yr + aff.babs) + (n + 3) * ETA64
    return yc - yr - slack, yc + yr + slack


def _act_interval(code: int, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if code == ACT_IDENTITY:
        return lo, hi
    if code == ACT_RELU:
        return np.maximum(lo, 0.0), np.maximum(hi, 0.0)
    pad = 8.0 * U64  # float64 tanh/sigmoid are accurate to a few ulp; outputs are bounded by 1
    if code == ACT_TANH:
        return np.maximum(np.tanh(lo) - pad, -1.0), np.minimum(np.tanh(hi) + pad, 1.0)
    if code == ACT_SIGMOID:
        return np.maximum(_sigmoid(lo) - pad, 0.0), np.minimum(_sigmoid(hi) + pad, 1.0)
    raise CertificationError(f"internal: unknown activation code {code}")


def _sigmoid(v: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-v))


# ---- plain-model steps ------------------------------------------------------------------------


@dataclass(frozen=True)
class _Step:
    """One plain-model operation: an affine map or an activation (``affine`` None)."""

    code: int
    affine: _Affine | None = None


def _plain_steps(model: nn.Module, what: str) -> list[_Step]:
    """An nn.Sequential MLP as the operations it runs (consecutive Linears stay separate roundings)."""
    if not isinstance(model, nn.Sequential):
        raise CertificationError(f"the {what} must be an nn.Sequential MLP, got {type(model).__name__}")
    steps: list[_Step] = []
    for i, layer in enumerate(model):
        if isinstance(layer, nn.Identity):
            continue
        if isinstance(layer, nn.Linear):
            w = layer.weight.detach().cpu().to(torch.float64).numpy().copy()
            b = layer.bias.detach().cpu().to(torch.float64).numpy().copy() if layer.bias is not None else np.zeros(w.shape[0])
            steps.append(_Step(ACT_IDENTITY, _Affine.of(w, b)))
        elif isinstance(layer, nn.ReLU):
            steps.append(_Step(ACT_RELU))
        elif isinstance(layer, nn.Tanh):
            steps.append(_Step(ACT_TANH))
        elif isinstance(layer, nn.Sigmoid):
            steps.append(_Step(ACT_SIGMOID))
        elif isinstance(layer, nn.Softmax):
            steps.append(_Step(_ACT_SOFTMAX2))
        else:
            raise CertificationError(f"{what} layer {i}: unsupported layer type {type(layer).__name__} for certification")
    return steps


def _run_steps(steps: list[_Step], lo: np.ndarray, hi: np.ndarray, chans: list[_Channel],
               peak: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Propagate the exact-value interval lo, hi (B, n) and the error channels through plain-model steps.

    Each channel's ``err`` bounds |computed - exact| for arithmetic with its unit roundoff ``u``,
    underflow term ``eta`` and assumed accuracy ``act_ulps`` of tanh/sigmoid/exp; updated in place.
    ``peak`` (B,), updated in place: the largest magnitude any *computed* value (every step's output, hidden
    layers included) can reach, ``max |exact| + err``, per box: where it passes float32's range, float32
    inference may overflow inside the model although its outputs look moderate.
    -> (lo, hi) of the output.
    """
    for st in steps:
        if st.affine is not None:
            lo, hi = _affine_step(lo, hi, st.affine, chans)
        elif st.code == ACT_RELU:
            # relu is exact and 1-Lipschitz: errors pass unchanged, except where both the exact and
            # the computed pre-activation are <= 0 (hi + err <= 0): both outputs are exactly 0 there
            for ch in chans:
                ch.err = np.where(hi + ch.err <= 0.0, 0.0, ch.err)
            lo, hi = _act_interval(ACT_RELU, lo, hi)
        elif st.code in (ACT_TANH, ACT_SIGMOID):
            lo, hi = _act_interval(st.code, lo, hi)
            lip = 1.0 if st.code == ACT_TANH else 0.25
            base = np.maximum(np.abs(lo), np.abs(hi))
            for ch in chans:
                # the library rounds the value at the *computed* input: within lip * err of the exact one
                ch.err = lip * ch.err + 2.0 * ch.act_ulps * ch.u * (base + lip * ch.err) + ch.eta
        elif st.code == _ACT_SOFTMAX2:
            if lo.shape[1] != 2:
                raise CertificationError(f"softmax over {lo.shape[1]} classes: only the 2-class softmax is supported")
            mag = np.maximum(np.abs(lo), np.abs(hi))
            new_lo = _sigmoid(lo - hi[:, ::-1]) - 8.0 * U64
            new_hi = _sigmoid(hi - lo[:, ::-1]) + 8.0 * U64
            for ch in chans:
                # p_k = sigmoid(l_k - l_other): 1/4-Lipschitz in the difference; one rounding of l_k - max
                diff_err = ch.err.sum(1, keepdims=True) + ch.u * (mag + ch.err).sum(1, keepdims=True)
                ch.err = np.broadcast_to(0.25 * diff_err, lo.shape) + 4.0 * ch.act_ulps * ch.u + ch.eta
            lo, hi = np.maximum(new_lo, 0.0), np.minimum(new_hi, 1.0)
        else:
            raise CertificationError(f"internal: unknown step code {st.code}")
        if peak is not None:
            err = np.max([ch.err for ch in chans], axis=0) if chans else 0.0  # every channel's err is >= 0
            top = np.maximum(np.abs(lo), np.abs(hi)) + err
            np.maximum(peak, np.where(np.isnan(top), math.inf, top).max(axis=1, initial=0.0), out=peak)
    return lo, hi


# ---- error through the residual expression ----------------------------------------------------


def residual_columns(constraints: Sequence[Constraint]) -> list[tuple[int, int]]:
    """(first column, number of rows) of each constraint's residual in the stacked residual vector."""
    out: list[tuple[int, int]] = []
    col = 0
    for c in constraints:
        k = int(np.prod(c.residual.shape)) if c.residual.shape else 1
        out.append((col, k))
        col += k
    return out


def _bcast(v: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(B, *s) -> (B, *shape), aligning trailing dims (a Const is (B,))."""
    if v.ndim == 1 and shape:
        v = v.reshape((v.shape[0],) + (1,) * len(shape))
    return np.broadcast_to(v, (v.shape[0], *shape))


def residual_error(e: Expr, err_x: np.ndarray) -> np.ndarray:
    """Bound on |e(x') - e(x)| given |x' - x| <= err_x (B, D), elementwise: (B, *e.shape).

    Every IR atom is Lipschitz: gathers pick errors, constants have none, a linear combination
    sums |coef| * error, |.| is 1-Lipschitz, max/min take the largest error, sum adds them.
    """
    if isinstance(e, Gather):
        return err_x[:, e.index.reshape(-1)].reshape((err_x.shape[0], *e.shape))
    if isinstance(e, Const):
        return np.zeros(err_x.shape[0])
    if isinstance(e, Linear):
        out = np.zeros((err_x.shape[0], *e.shape))
        for c, t in e.terms:
            out = out + abs(float(c)) * _bcast(residual_error(t, err_x), e.shape)
        return out
    if isinstance(e, Abs):
        return residual_error(e.arg, err_x)
    if isinstance(e, Reduce):
        inner = residual_error(e.arg, err_x)
        return inner.sum(-1) if e.op == "sum" else inner.max(-1)
    raise CertificationError(f"no floating-point error rule for IR node {type(e).__name__} ({e})")
