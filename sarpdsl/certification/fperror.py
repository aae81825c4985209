"""Rigorous floating-point error budgets that turn exact-arithmetic bounds into sound verdicts.

Two error sources separate a certified bound from the model that runs:

1. **float32 inference** (``semantics="float32"``, the default). The deployed policy and
   predictor run in float32 (their parameters cast to float32, the state rounded to float32).
   For every affine map ``y = W x + b`` with n inputs, any summation order (blocked, parallel,
   FMA or not) gives the standard forward error bound

       |fl(W x' + b) - (W x' + b)| <= gamma_{n+1} (|W| |x'| + |b|) + (n+1) eta,
       gamma_k = k u / (1 - k u),  u = 2^-24,  eta = 2^-126 (underflow, also flush-to-zero),

   and an input error |x' - x| <= e propagates as |W| e. ReLU is exact in floating point and
   1-Lipschitz (errors pass through unchanged); tanh is 1-Lipschitz, sigmoid 1/4-Lipschitz, a
   2-class softmax is ``sigmoid(l_k - l_other)`` (plus one rounding of the subtraction).
   For tanh, sigmoid and softmax we *assume* the float32 library result is within
   ``ACT_ULPS`` = 16 ulp of the exact function value (torch's vectorised float32 kernels are
   specified at 1-4 ulp); ReLU-only models need no such assumption. ``|x'|`` is bounded by the
   interval magnitude of the exact value plus its error, the interval coming from a rigorous
   float64 IBP (below). The errors of the action and feature vectors then pass through the
   spec's residual expression (gathers, constants, linear combinations, abs, max/min/sum, all
   Lipschitz with known constants) to a per-row bound on |residual(float32 models) -
   residual(exact models)|. The residual itself is a mathematical function of the model
   outputs (it is evaluated exactly, not in float32). Weight rounding: the certified network
   is compiled from the float32 weights (upcasting to float64 is exact), so the stored
   weights carry no rounding error; a float64 user model is covered *as its float32 cast*.

1b. **symbolic float32 budget** (ReLU / affine models; `ErrorModel.symbolic_inference`). The
   interval budget of 1. forgets which error is which: a guard layer's ``d_t = a_{t+1} - a_t``
   followed by ``b = b_1 + cumsum(d)`` returns ``b = a`` exactly, yet |W| e adds the errors of all
   earlier steps; and the float64 IBP magnitudes blow up through deep nets (a policy output 100x
   wider than the sampled range). The symbolic budget carries every neuron's error as

       e = E @ eps + r,   eps in [-1, 1]^K,  |r| <= re,

   where each symbol eps_k is one fixed number per input point: a float32 rounding divided by its
   bound (the state's rounding u|s|, a layer's rounding rho), or a concretised error. Rules, each
   exact or an over-approximation of the set of possible errors:
   * affine ``y = W x + b`` in float32: ``y' - y = W e + delta`` with |delta| <= rho =
     gamma_{n+1} (|W| (mag + |e|) + |b|) + (n+1) eta (the bound of 1.). So E <- W E (computed in
     float64: its error gamma_n(2^-53) |W| |E| 1 goes to the remainder), and delta + W r becomes one
     fresh symbol per output neuron (radius rho + |W| re). Cancelling rows of W cancel in W E:
     the running sum of differences of the guard gives back the error of a itself.
   * ReLU (exact in float32): with [lo, hi] bounds of the exact pre-activation x and |e| <= eb:
     lo >= eb: x and x + e are both >= 0, the error passes; hi + eb <= 0: both <= 0, the error
     is 0; otherwise relu(x + e) - relu(x) = lam e with some lam in [0, 1] (each of the four sign
     cases gives lam = 1, 0, -x/e or (x+e)/e), and lam e = e/2 + (lam - 1/2) e with
     |(lam - 1/2) e| <= eb/2: the row keeps E/2 and the remainder grows by |E| 1 / 2 (never
     worse than concretising the row to eb, and the half that stays keeps its cancellations).
   * symbol budget: at most SYM_MAX_COLUMNS symbols per neuron; beyond it, each neuron's error is
     concretised into one fresh symbol (or, for layers wider than that, into the remainder):
     always sound, only less tight. The predictor reads the state (the same state symbols) and
     the action (the policy's symbols); the joint error over [s, a, z] aligns the symbols.
   * residual: where the residual (or the argument of an outer |.|) is structurally affine in the
     joint vector (gathers, constants, linear combinations, sums: Jacobian J, exact) its error is
     |J E| 1 + |J| re (so a rate residual a_{t+1} - a_t through the guard keeps its cancellation);
     other atoms use the rules of 1. on the concretised bound |E| 1 + re.
   * magnitudes: the exact values are bounded by a zonotope ``c + G zeta + r`` over the box's own
     symbols zeta (DeepZ: an unstable ReLU becomes lam x + mu + nu with a fresh symbol, |nu| <= mu,
     mu = max(-lam lo, (1 - lam) hi) / 2, valid for any lam in [0, 1]), intersected with the IBP of
     the intersected bounds. Every float64 product of the zonotope adds its forward error
     (gamma_{n+2}(2^-53) of |W| |c|, |W| |G| 1, |b|) to r; sums of nonnegative terms are rounded up
     by a relative 1e-10 (>> K 2^-53 for the K <= 10^4 terms summed).
   Both budgets are sound, so `ErrorModel` uses the smaller, row by row: never looser than 1.
   Models with tanh, sigmoid or softmax keep the interval budget alone. ``SYMBOLIC = False``
   switches the symbolic pass off (benchmarks/bench_fperror.py's "before" runs).

2. **float64 bound computation** (both semantics). The compiler fuses affine maps (e.g.
   the policy's last layer into the predictor's first, the residual coefficients into the
   output layer) in float64, and CROWN / IBP run in float64 with no directed rounding. Each of
   these is a sum of products whose error obeys the same analysis with u = 2^-53:
   a CROWN backward step computes ``lam' = (lam * slope) W`` and the bound stays valid for the
   computed lam' (the relaxation inequalities hold for any multiplier) up to ``|lam' -
   exact| |h|``; with |lam| <= products of |W| (relaxation slopes lie in [0, 1]) these terms
   sum to the forward-error propagation ``e_L`` of the compiled network at u = 2^-53. The
   constants (biases, relaxation intercepts), the slope divisions, the concretisation and the
   intermediate bounds each add terms of the same form; an intermediate bound that is off by
   its own error violates the relaxation of its neuron by at most that error, which gives the
   recursion C_L = 8 + sum_{j<L} C_j, i.e. a total of at most 8 * 2^L * e_L. The compile-time
   fusions add at most twice the forward-error propagation of the plain models at u = 2^-53.
   The float64 IBP used for the magnitudes is widened outward by its own forward error bound.
   This covers the native CROWN and IBP exactly as implemented; for bound_propagation's
   tanh/sigmoid relaxations and alpha-CROWN the same argument is applied to the same
   relaxations (their tangent lines are evaluated in float64), which we argue but have not
   audited line by line. The exact MILP relies on HiGHS's tolerances (1e-9) as before; its
   big-M bounds are widened by this budget.

`ErrorModel.residual_upper` adds both budgets to upper bounds on the compiled network's raw
outputs. `decision_margin` adds room for the one rounding of residual + threshold, so that the
certificate's oriented bound (rounded up) still satisfies upper_bound <= threshold - margin.
Shapes: boxes are (B, Ds) float64; bounds and budgets are (B, R) with R residual rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU, ACT_SIGMOID, ACT_TANH, POST_NONE, CompiledNet
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Layout, Linear, Reduce
from sarpdsl.ir.affine import affine_in_action

__all__ = [
    "SEMANTICS",
    "U32",
    "U64",
    "ACT_ULPS",
    "gamma",
    "ErrorModel",
    "covered_dtype",
    "decision_margin",
    "error_model_info",
    "float32_joint_forward",
    "residual_error",
]

SEMANTICS = ("float32", "float64")
U32 = 2.0**-24
U64 = 2.0**-53
ETA32 = 2.0**-126  # absolute error per operation from underflow (also covers flush-to-zero)
ETA64 = 2.0**-1022
ACT_ULPS = 16  # assumed accuracy of float32 tanh / sigmoid / exp (ulp)
_F32_MAX = 3.0e38  # below float32's 3.4e38: magnitudes above it may overflow
SYMBOLIC = True  # ErrorModel also runs the symbolic propagation (False: the interval budget alone, for comparisons)

# activation codes of plain-model steps (beyond the compiler's codes)
_ACT_SOFTMAX2 = 100


def gamma(n: int, u: float) -> float:
    """gamma_n = n u / (1 - n u): the relative error bound of an n-term sum of products."""
    nu = n * u
    if nu >= 0.5:
        return math.inf
    return nu / (1.0 - nu)


def decision_margin(margin: float, thresholds: list[float]) -> float:
    """The residual margin the procedure decides HOLDS with: ``margin`` plus 8 ulp of the oriented values."""
    scale = max([abs(float(t)) for t in thresholds] + [0.0]) + abs(float(margin)) + 1.0
    return float(margin) + 8.0 * U64 * scale


def error_model_info(semantics: str) -> dict[str, object]:
    """What the error budget covers, for the certificate's ``error_model`` block."""
    covered_dtype(semantics)
    info: dict[str, object] = {
        "semantics": semantics,
        "bound_arithmetic": "float64 CROWN/IBP/compiler fusions: forward-error budget at u = 2^-53, "
        "times 8 * 2^L for CROWN's backward pass and intermediate bounds; MILP leaves rest on HiGHS tolerances (1e-9)",
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
    }
    if semantics == "float32":
        info.update(
            {
                "inference": "float32 models (parameters cast to float32, state rounded to float32), any summation "
                "order: |fl(Wx+b) - (Wx+b)| <= gamma_{n+1} (|W||x| + |b|) + (n+1) 2^-126, u = 2^-24, propagated "
                "through |W|, ReLU (exact, 1-Lipschitz) and the residual expression (evaluated exactly)",
                "unit_roundoff": U32,
                "symbolic_refinement": (f"ReLU models: errors as linear forms in rounding symbols (<= {SYM_MAX_COLUMNS} "
                                        "per neuron), magnitudes from a float64 zonotope of the exact values; the "
                                        "smaller of this and the interval bound is used") if SYMBOLIC else "off",
                "activation_ulps_assumed": ACT_ULPS,
                "activation_assumption": "tanh, sigmoid and exp in float32 within 16 ulp (not needed for ReLU models)",
                "accumulation": "float32 (torch float32_matmul_precision 'highest', onnxruntime float32); "
                "no bfloat16/TF32 reduced-precision accumulation",
            }
        )
    else:
        info["inference"] = "float64 models on float64 inputs: only the bound arithmetic budget applies"
    return info


def covered_dtype(semantics: str) -> torch.dtype:
    if semantics not in SEMANTICS:
        raise CertificationError(f"semantics must be float32 or float64, got {semantics!r}")
    return torch.float32 if semantics == "float32" else torch.float64


def float32_joint_forward(layout: Layout, policy: nn.Module, predictor: nn.Module | None, s: torch.Tensor) -> torch.Tensor:
    """The joint vector x = [s, a, z] (N, D) float64 with a, z from float32 inference.

    ``policy``/``predictor`` must be float32 modules; s (N, Ds) float64 is rounded to float32
    for the models, but x carries the exact s (the residual reads the true state).
    """
    s64 = s.to(torch.float64)
    s32 = s64.to(torch.float32)
    a32 = policy(s32)
    z32 = predictor(layout.predictor_inputs(s32, a32)) if layout.feature is not None and predictor is not None else None
    return layout.joint(s64, a32.to(torch.float64), None if z32 is None else z32.to(torch.float64))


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


def _run_steps(steps: list[_Step], lo: np.ndarray, hi: np.ndarray, chans: list[_Channel]) -> tuple[np.ndarray, np.ndarray]:
    """Propagate the exact-value interval lo, hi (B, n) and the error channels through plain-model steps.

    Each channel's ``err`` bounds |computed - exact| for arithmetic with its unit roundoff ``u``,
    underflow term ``eta`` and assumed accuracy ``act_ulps`` of tanh/sigmoid/exp; updated in place.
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
    return lo, hi


# ---- error through the residual expression ----------------------------------------------------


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


# ---- symbolic (linear) float32 error propagation ----------------------------------------------
#
# The error of every neuron is carried as ``e = E @ eps + r``: eps are error symbols, each a fixed
# (unknown) number in [-1, 1] per input point (a rounding of one float32 operation divided by its
# bound, or a concretised error), E (B, n, K) their coefficients and |r| <= re (B, n). Affine maps
# act on E exactly (so a difference followed by a running sum cancels), ReLUs whose exact and
# computed pre-activations are both known to be on one side pass or zero the row, and an unstable
# ReLU keeps half its row: relu(x + e) - relu(x) = lam e with lam in [0, 1], = e/2 + (lam - 1/2) e,
# |(lam - 1/2) e| <= |e|/2 goes to the remainder. The magnitudes come from a zonotope of the exact
# values (c + G zeta + r over the box's own symbols zeta), intersected with the float64 IBP.

_ZONO_MAX_COLUMNS = 1024  # value-zonotope symbols (box + one per unstable ReLU); beyond, unstable ReLUs go to the remainder
SYM_MAX_COLUMNS = 640  # error symbols kept per neuron; wider layers concretise into the remainder
SYM_CHUNK = 4  # boxes per symbolic pass (unstable-ReLU symbols are shared by a chunk's boxes)
_REL = 1e-10  # relative inflation covering the float64 rounding of the budget's own sums (K u64 << 1e-10)


def _lmul(wt: torch.Tensor, x: np.ndarray) -> np.ndarray:
    """W @ x for every box: wt = W.T (n, m), x (B, n, K) -> (B, m, K) in float64 (through torch's BLAS)."""
    xt = torch.from_numpy(np.ascontiguousarray(x)).transpose(1, 2)  # (B, K, n)
    return (xt @ wt).transpose(1, 2).numpy()


def _up(v: np.ndarray) -> np.ndarray:
    """v >= 0 rounded up past the float64 rounding of the sums that produced it."""
    return v * (1.0 + _REL) + 1e-300


@dataclass
class _SymErr:
    """e = E @ eps + r, E (B, n, K) over the symbols ``ids`` (K,), |r| <= re (B, n)."""

    coef: np.ndarray
    ids: np.ndarray
    re: np.ndarray

    def bound(self) -> np.ndarray:
        return _up(np.abs(self.coef).sum(2) + self.re) if self.coef.shape[2] else self.re


class _Ids:
    def __init__(self) -> None:
        self.next = 0

    def fresh(self, k: int) -> np.ndarray:
        out = np.arange(self.next, self.next + k)
        self.next += k
        return out


def _align(parts: list[_SymErr]) -> _SymErr:
    """Row-concatenate error vectors over the union of their symbols."""
    ids = np.unique(np.concatenate([p.ids for p in parts])) if parts else np.zeros(0, dtype=np.int64)
    pos = {int(i): k for k, i in enumerate(ids)}
    nb = parts[0].re.shape[0]
    rows = []
    for p in parts:
        m = np.zeros((nb, p.re.shape[1], ids.size))
        if p.ids.size:
            m[:, :, [pos[int(i)] for i in p.ids]] = p.coef
        rows.append(m)
    return _SymErr(np.concatenate(rows, 1), ids, np.concatenate([p.re for p in parts], 1))


def _diag(v: np.ndarray) -> np.ndarray:
    """(B, n) -> (B, n, n) with v on the diagonals."""
    out = np.zeros((*v.shape, v.shape[1]))
    i = np.arange(v.shape[1])
    out[:, i, i] = v
    return out


def _compress(err: _SymErr, ids: _Ids) -> _SymErr:
    """Keep at most SYM_MAX_COLUMNS symbols: one fresh symbol per neuron (or the remainder alone)."""
    if err.coef.shape[2] <= SYM_MAX_COLUMNS:
        return err
    tot = err.bound()
    n = tot.shape[1]
    if n <= SYM_MAX_COLUMNS:
        return _SymErr(_diag(tot), ids.fresh(n), np.zeros_like(tot))
    return _SymErr(np.zeros((*tot.shape, 0)), ids.fresh(0), tot)


@dataclass
class _Zono:
    """Exact values x = c + G zeta + r, zeta in [-1, 1]^Ds the box, |r| <= rv; lo/hi: enclosing bounds."""

    c: np.ndarray
    g: np.ndarray
    rv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def mag(self) -> np.ndarray:
        return np.maximum(np.abs(self.lo), np.abs(self.hi))


def _zono_bounds(c: np.ndarray, g: np.ndarray, rv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rad = _up(np.abs(g).sum(2) + rv + 2.0 * U64 * np.abs(c))
    return c - rad, c + rad


def _zono_affine(z: _Zono, aff: _Affine, ibp: tuple[np.ndarray, np.ndarray]) -> _Zono:
    """W x + b on the zonotope; the float64 products' errors (gamma_{n+2} of |W| |c|, |W| |G| 1, |b|) go to r."""
    n = aff.n
    g64 = gamma(n + 2, U64)
    c = _mm(z.c, aff.wt) + aff.bias
    g = _lmul(aff.wt, z.g)
    rv = _up(_mm(z.rv + g64 * (np.abs(z.c) + np.abs(z.g).sum(2)), aff.wabst) + g64 * aff.babs + (n + 2) * ETA64)
    lo, hi = _zono_bounds(c, g, rv)
    return _Zono(c, g, rv, np.maximum(lo, ibp[0]), np.minimum(hi, ibp[1]))


def _zono_relu(z: _Zono) -> _Zono:
    """relu on the zonotope: relu(x) - lam x lies in [0, max(-lam lo, (1 - lam) hi)] on [lo, hi] for any lam in [0, 1]."""
    lo, hi = z.lo, z.hi
    act = lo >= 0.0
    dead = hi <= 0.0
    unst = ~(act | dead)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(unst, hi / (hi - lo), np.where(act, 1.0, 0.0))
    lam = np.clip(np.nan_to_num(lam, nan=0.0), 0.0, 1.0)
    mu = np.where(unst, 0.5 * np.maximum(-lam * lo, (1.0 - lam) * hi), 0.0)
    c = lam * z.c + mu
    g = lam[:, :, None] * z.g
    rv = _up(lam * z.rv + 2.0 * U64 * (np.abs(c) + np.abs(g).sum(2) + mu))
    cols = np.flatnonzero(unst.any(0))
    if cols.size and g.shape[2] + cols.size <= _ZONO_MAX_COLUMNS:  # DeepZ: one fresh symbol per unstable neuron
        new = np.zeros((*g.shape[:2], cols.size))
        new[:, cols, np.arange(cols.size)] = mu[:, cols]
        g = np.concatenate([g, new], 2)
    else:
        rv = _up(rv + mu)
    rv = np.where(act, z.rv, rv)
    c = np.where(act, z.c, c)
    nlo, nhi = _zono_bounds(c, g, rv)
    return _Zono(c, g, rv, np.maximum(np.maximum(nlo, z.lo), 0.0), np.minimum(nhi, np.maximum(z.hi, 0.0)))


def _relu_error(err: _SymErr, z: _Zono) -> _SymErr:
    """The error of relu(x + e) - relu(x) given the pre-activation's exact bounds z.lo/z.hi and e = err."""
    eb = err.bound()
    live = ~(z.hi + eb <= 0.0)  # else exact and computed pre-activations are both <= 0: outputs 0
    sure = z.lo >= eb  # exact and computed both >= 0: the error passes
    half = live & ~sure  # lam e, lam in [0, 1]: e/2 kept, |e|/2 to the remainder
    scale = np.where(sure, 1.0, np.where(half, 0.5, 0.0))
    extra = np.where(half, 0.5 * np.abs(err.coef).sum(2) if err.coef.shape[2] else 0.0, 0.0)
    return _SymErr(err.coef * scale[:, :, None], err.ids, _up(np.where(live, err.re + extra, 0.0)))


def _sym_steps(steps: list[_Step], z: _Zono, err: _SymErr, ids: _Ids) -> tuple[_Zono, _SymErr]:
    """Float32 inference error through ReLU / affine steps (raises _NotSymbolic on other activations)."""
    for st in steps:
        if st.affine is not None:
            aff = st.affine
            n = aff.n
            e_in = err.bound()
            ibp = _affine_step(z.lo, z.hi, aff, [])
            z_new = _zono_affine(z, aff, ibp)
            rho = gamma(n + 1, U32) * (_mm(z.mag() + e_in, aff.wabst) + aff.babs) + (n + 1) * ETA32
            g64 = gamma(n + 1, U64)
            if err.coef.shape[2]:
                coef = _lmul(aff.wt, err.coef)
                rest = _mm(err.re + g64 * np.abs(err.coef).sum(2), aff.wabst)
            else:
                coef, rest = np.zeros((e_in.shape[0], aff.bias.shape[0], 0)), _mm(err.re, aff.wabst)
            fresh = _up(rest + rho)
            m = fresh.shape[1]
            if m <= SYM_MAX_COLUMNS:  # this layer's roundings (and the remainder) as symbols of their own
                err = _SymErr(np.concatenate([coef, _diag(fresh)], 2), np.concatenate([err.ids, ids.fresh(m)]),
                              np.zeros_like(fresh))
            else:
                err = _SymErr(coef, err.ids, fresh)
            err = _compress(err, ids)
            z = z_new
        elif st.code == ACT_RELU:
            err = _relu_error(err, z)
            z = _zono_relu(z)
        elif st.code == ACT_IDENTITY:
            continue
        else:
            raise _NotSymbolic
    return z, err


class _NotSymbolic(Exception):
    """A step the symbolic propagation has no rule for (the interval budget alone applies)."""


def _sym_affine_expr(e: Expr, dim: int) -> np.ndarray | None:
    """If ``e`` is structurally affine in the joint x (Gather, Const, Linear, sum): its Jacobian
    (*e.shape, dim) (exact: entries are sums of the expression's coefficients), else None."""
    if isinstance(e, Gather):
        out = np.zeros((*e.shape, dim))
        idx = e.index.reshape(-1)
        flat = out.reshape(-1, dim)
        flat[np.arange(idx.size), idx] = 1.0
        return out
    if isinstance(e, Const):
        return np.zeros((dim,))
    if isinstance(e, Linear):
        acc = np.zeros((*e.shape, dim))
        for c, t in e.terms:
            j = _sym_affine_expr(t, dim)
            if j is None:
                return None
            acc = acc + float(c) * j.reshape((1,) * (len(e.shape) - (j.ndim - 1)) + j.shape)
        return acc
    if isinstance(e, Reduce) and e.op == "sum":
        j = _sym_affine_expr(e.arg, dim)
        return None if j is None else j.sum(-2)
    return None


def _sym_residual_error(e: Expr, err_x: _SymErr, flat_bound: np.ndarray) -> np.ndarray:
    """|e(x') - e(x)| bound (B, *e.shape) with the joint error x' - x = E eps + r: affine parts
    use |J E| 1 + |J| re (cancellation kept), |.| keeps its argument's bound, the rest as `residual_error`."""
    nb, dim = flat_bound.shape
    j = _sym_affine_expr(e, dim)
    if j is not None:
        jm = np.broadcast_to(j.reshape((1,) * (len(e.shape) - (j.ndim - 1)) + j.shape), (*e.shape, dim)).reshape(-1, dim)
        out = _mm(err_x.re, torch.from_numpy(np.ascontiguousarray(np.abs(jm).T)))
        if err_x.coef.shape[2]:
            out = out + np.abs(_lmul(torch.from_numpy(np.array(jm.T, order="C")), err_x.coef)).sum(2)
        rows = _up(out)
        return rows.reshape((nb, *e.shape))
    if isinstance(e, Abs):
        return _sym_residual_error(e.arg, err_x, flat_bound)
    if isinstance(e, Linear):
        out = np.zeros((nb, *e.shape))
        for c, t in e.terms:
            out = out + abs(float(c)) * _bcast(_sym_residual_error(t, err_x, flat_bound), e.shape)
        return _up(out)
    if isinstance(e, Reduce):
        inner = _sym_residual_error(e.arg, err_x, flat_bound)
        return _up(inner.sum(-1)) if e.op == "sum" else inner.max(-1)
    return residual_error(e, flat_bound)


# ---- the error model ------------------------------------------------------------------------


def _action_affine_rows(layout: Layout, constraints: tuple[Constraint, ...],
                        policy_steps: list[_Step]) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """Residuals that are an affine map of the action, u = c0 + G a, or |u| plus a constant:
    their error is at most |G δa|, and with a = W h + b the policy's last affine map,
    |G δa| <= |G| rnd + |G W| δh (rnd: that map's own rounding; δh: its input's error). This is
    tighter than |G| (|W| δh + rnd) when G's rows cancel W's rows, e.g. a difference of actions
    that both sum the same inputs (a guard layer's running sums).
    -> [(first residual column, |G|.T (Da, K), |G W|.T (n, K))]."""
    if not policy_steps or policy_steps[-1].affine is None:
        return []
    w = policy_steps[-1].affine.wt.numpy().T  # (Da, n)
    if w.shape[0] != layout.action.size:
        return []
    out: list[tuple[int, torch.Tensor, torch.Tensor]] = []
    col = 0
    for c in constraints:
        k = int(np.prod(c.residual.shape)) if c.residual.shape else 1
        inner = affine_in_action(c.residual, layout)
        if inner is None and isinstance(c.quantity, Abs):
            arg = affine_in_action(c.quantity.arg, layout)
            if arg is not None and arg[0].shape[0] == k and _is_abs_plus_const(c, arg, layout):
                inner = arg
        if inner is not None and inner[1].shape[0] == k:
            gm = inner[1]
            out.append((col, torch.from_numpy(np.ascontiguousarray(np.abs(gm).T)),
                        torch.from_numpy(np.ascontiguousarray(np.abs(gm @ w).T))))
        col += k
    return out


def _is_abs_plus_const(c: Constraint, arg: tuple[np.ndarray, np.ndarray], layout: Layout) -> bool:
    """residual(x) - |c0 + G a| is the same constant at 8 random actions (so |δ residual| = |δ|u||)."""
    off, da = layout.action_offset, layout.action.size
    g = torch.Generator().manual_seed(99)
    x = torch.zeros((8, layout.joint_dim), dtype=torch.float64)
    x[:, off : off + da] = torch.randn((8, da), generator=g, dtype=torch.float64) * 10.0
    r = c.residual.evaluate(x).reshape(8, -1).numpy()
    u = np.abs(arg[0] + x[:, off : off + da].numpy() @ arg[1].T)
    d = r - u
    return bool(np.allclose(d, d[0], rtol=0.0, atol=1e-9 * (1.0 + float(np.abs(r).max()))))


class ErrorModel:
    """Error budgets for one compiled network and its plain (covered-dtype) models.

    ``semantics``: "float32" (the models run in float32) or "float64" (they run in float64;
    only the bound computation's own error is added). ``policy``/``predictor`` are the covered
    models (float32 copies for float32 semantics); the compiled net must have been built from them.
    ``refine_above`` (the procedure passes -decision margin): `residual_upper` runs the symbolic
    budget only on boxes where a bound with the interval budget is above it (None: on every box).
    """

    def __init__(
        self,
        net: CompiledNet,
        layout: Layout,
        policy: nn.Module,
        predictor: nn.Module | None,
        constraints: tuple[Constraint, ...] | list[Constraint],
        semantics: str = "float32",
        refine_above: float | None = None,
    ) -> None:
        covered_dtype(semantics)
        self.net = net
        self.layout = layout
        self.semantics = semantics
        self.constraints = tuple(constraints)
        self.policy_steps = _plain_steps(policy, "policy")
        self.predictor_steps = _plain_steps(predictor, "predictor") if predictor is not None else None
        widths = [net.in_dim] + [lay.in_dim for lay in net.layers] + [lay.out_dim for lay in net.layers]
        self.n_max = max(widths)
        self.compiled = [(_Affine.of(lay.weight, lay.bias), lay.act) for lay in net.layers]
        self.crown_factor = 8.0 * 2.0 ** len(net.layers)
        post = net.post_kind != POST_NONE
        self.post_round = np.where(post, 8.0 * U64 * (np.abs(net.post_scale) + np.abs(net.post_offset)), 0.0)
        self.action_affine = _action_affine_rows(layout, self.constraints, self.policy_steps)
        self.symbolic = SYMBOLIC and semantics == "float32"
        self.refine_above = refine_above
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._sym_cache: dict[bytes, np.ndarray] = {}

    def _sym_rows(self, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """(B, R) symbolic budget (inf where it has no rule), cached per box."""
        keys = [lo.tobytes() + hi.tobytes() for lo, hi in zip(lower, upper)]
        todo = [i for i, k in enumerate(keys) if k not in self._sym_cache]
        if todo:
            sym = self.symbolic_inference(lower[todo], upper[todo])
            if len(self._sym_cache) + len(todo) > 4096:
                self._sym_cache.clear()
            for j, i in enumerate(todo):
                self._sym_cache[keys[i]] = np.full(self.net.out_dim, math.inf) if sym is None else sym[j]
        return np.stack([self._sym_cache[k] for k in keys])

    # -- symbolic float32 inference budget -----------------------------------------------
    def symbolic_inference(self, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
        """(B, R) float32-inference budget by symbolic error propagation (module docstring, part 1b),
        or None where a model has a step without a symbolic rule (tanh, sigmoid, softmax).
        Boxes go in chunks of `SYM_CHUNK` (a chunk shares its symbol columns)."""
        if lower.shape[0] > SYM_CHUNK:
            chunks = [self.symbolic_inference(lower[i : i + SYM_CHUNK], upper[i : i + SYM_CHUNK])
                      for i in range(0, lower.shape[0], SYM_CHUNK)]
            done = [c for c in chunks if c is not None]
            return np.concatenate(done, 0) if len(done) == len(chunks) else None
        lay = self.layout
        nb, ds = lower.shape
        ids = _Ids()
        mag_s = np.maximum(np.abs(lower), np.abs(upper))
        err_s = _SymErr(_diag(U32 * mag_s + ETA32), ids.fresh(ds), np.zeros_like(lower))
        zs = _Zono(0.5 * (lower + upper), _diag(0.5 * (upper - lower)), _up(2.0 * U64 * mag_s), lower, upper)
        try:
            za, err_a = _sym_steps(self.policy_steps, zs, err_s, ids)
            over = [float((za.mag() + err_a.bound()).max(initial=0.0))]
            parts = [_SymErr(np.zeros((nb, ds, 0)), ids.fresh(0), np.zeros_like(lower)), err_a]
            if self.predictor_steps is not None:
                assert lay.predictor_input is not None
                idx = lay.predictor_input
                both = _align([err_s, err_a])
                err_p = _SymErr(both.coef[:, idx], both.ids, both.re[:, idx])
                gs = np.concatenate([zs.g, np.zeros((nb, ds, za.g.shape[2] - ds))], 2)  # the state's symbols are a prefix
                zp = _Zono(np.concatenate([zs.c, za.c], 1)[:, idx],
                           np.concatenate([gs, za.g], 1)[:, idx], np.concatenate([zs.rv, za.rv], 1)[:, idx],
                           np.concatenate([zs.lo, za.lo], 1)[:, idx], np.concatenate([zs.hi, za.hi], 1)[:, idx])
                zz, err_z = _sym_steps(self.predictor_steps, zp, err_p, ids)
                over.append(float((zz.mag() + err_z.bound()).max(initial=0.0)))
                parts.append(err_z)
        except _NotSymbolic:
            return None
        err_x = _align(parts)
        flat = err_x.bound()
        rows = np.concatenate([_sym_residual_error(c.residual, err_x, flat).reshape(nb, -1) for c in self.constraints], 1)
        if not all(math.isfinite(v) and v <= _F32_MAX for v in over) or not np.all(np.isfinite(rows)):
            return np.full_like(rows, math.inf)
        return rows

    # -- plain models ---------------------------------------------------------------------
    def _plain(self, lower: np.ndarray, upper: np.ndarray,
               refine: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """-> (float32-inference budget, compile-fusion budget), each (B, R), residual space (cached per boxes).

        The inference budget is the interval one, lowered to the symbolic one on the boxes where
        ``refine`` (B,) bool is set (default: all); both are sound, so either is."""
        key = lower.tobytes() + upper.tobytes() + str(lower.shape).encode()
        hit = self._cache.get(key)
        if hit is None:
            if len(self._cache) >= 8:
                self._cache.clear()
            hit = self._cache[key] = self._interval(lower, upper)
        inf32 = hit[0].copy()
        if self.symbolic:
            mask = np.ones(lower.shape[0], dtype=bool) if refine is None else np.asarray(refine, dtype=bool)
            if mask.any():  # both bounds are sound: keep the smaller, row by row
                inf32[mask] = np.minimum(inf32[mask], self._sym_rows(lower[mask], upper[mask]))
        return inf32, hit[1].copy()

    def _interval(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (interval float32-inference budget, compile-fusion budget), each (B, R), residual space.

        One interval pass through the plain models carries two error channels: float32
        inference (u = 2^-24, the state rounded to float32, activations within ACT_ULPS) and the
        float64 fusions of the compiler (inner sums of up to n_max terms: unit roundoff n_max * 2^-53).
        """
        lay = self.layout
        nb = lower.shape[0]
        mag_s = np.maximum(np.abs(lower), np.abs(upper))
        f32 = self.semantics == "float32"
        chans = [_Channel(np.zeros_like(lower), U64 * self.n_max, ETA64, 8.0)]
        if f32:
            chans.append(_Channel(U32 * mag_s + ETA32, U32, ETA32, ACT_ULPS))
        s_errs = [ch.err.copy() for ch in chans]
        fused = None
        if self.action_affine:  # keep the input of the policy's last affine map for the fused rows below
            h_lo, h_hi = _run_steps(self.policy_steps[:-1], lower, upper, chans)
            fused = (np.maximum(np.abs(h_lo), np.abs(h_hi)), [ch.err.copy() for ch in chans])
            a_lo, a_hi = _run_steps(self.policy_steps[-1:], h_lo, h_hi, chans)
        else:
            a_lo, a_hi = _run_steps(self.policy_steps, lower, upper, chans)
        parts = [[np.zeros_like(lower), ch.err] for ch in chans]
        mags = [mag_s, a_lo, a_hi]
        if self.predictor_steps is not None:
            assert lay.predictor_input is not None
            idx = lay.predictor_input
            p_lo = np.concatenate([lower, a_lo], 1)[:, idx]
            p_hi = np.concatenate([upper, a_hi], 1)[:, idx]
            for ch, e_s in zip(chans, s_errs):
                ch.err = np.concatenate([e_s, ch.err], 1)[:, idx]
            z_lo, z_hi = _run_steps(self.predictor_steps, p_lo, p_hi, chans)
            for part, ch in zip(parts, chans):
                part.append(ch.err)
            mags += [z_lo, z_hi]
        out = []
        for k, part in enumerate(parts):
            err_x = np.concatenate(part, 1)
            rows = np.concatenate([residual_error(c.residual, err_x).reshape(nb, -1) for c in self.constraints], 1)
            if fused is not None and f32 and k == 1:  # float32 inference (the fusion channel keeps its argued bound)
                last = self.policy_steps[-1].affine
                assert last is not None
                mag_h, err_h = fused
                ch = chans[k]
                g = gamma(last.n + 1, ch.u)
                # rounding of the last map's outputs alone (the propagated part |W| e is fused below)
                rnd = g * (_mm(mag_h + err_h[k], last.wabst) + last.babs) + (last.n + 1) * ch.eta
                for col, gabs, gw_abs in self.action_affine:
                    alt = _mm(rnd, gabs) + _mm(err_h[k], gw_abs)
                    sl = slice(col, col + alt.shape[1])
                    rows[:, sl] = np.minimum(rows[:, sl], alt)
            out.append(np.where(np.isfinite(rows), rows, math.inf))
        # twice the channel: the compiler's fusions, and (float64 semantics) float64 inference itself,
        # whose error is the same propagation at u = 2^-53 <= n_max 2^-53
        fuse = 2.0 * out[0]
        if not f32:
            return np.zeros_like(fuse), fuse
        if max(float(np.abs(m).max(initial=0.0)) for m in mags) > _F32_MAX:  # float32 may overflow
            return np.full_like(fuse, math.inf), fuse
        return out[1], fuse

    def inference_error(self, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """(B, R) bound on |residual of float32 inference - exact residual| (zeros for float64 semantics)."""
        return self._plain(lower, upper)[0]

    # -- compiled network -----------------------------------------------------------------
    def _compiled_forward(self, lower: np.ndarray, upper: np.ndarray) -> list[np.ndarray]:
        """Forward-error propagation e_l (B, n_l) of every compiled layer's pre-activations at u = 2^-53."""
        lo, hi = lower, upper
        ch = _Channel(np.zeros_like(lower), 3.0 * U64, 4.0 * ETA64, 8.0)  # gamma_{n+1}(3u) >= gamma_{n+4}(u), n >= 1
        out = []
        for aff, act in self.compiled:
            lo, hi = _affine_step(lo, hi, aff, [ch])
            out.append(ch.err)
            # relu/identity are 1-Lipschitz; tanh/sigmoid too (plus a few ulp of their float64 evaluation)
            new_lo, new_hi = lo.copy(), hi.copy()
            for code in (ACT_RELU, ACT_TANH, ACT_SIGMOID):
                sel = act == code
                if np.any(sel):
                    new_lo[:, sel], new_hi[:, sel] = _act_interval(code, lo[:, sel], hi[:, sel])
            smooth = (act == ACT_TANH) | (act == ACT_SIGMOID)
            ch.err = ch.err + np.where(smooth, 8.0 * U64, 0.0)
            lo, hi = new_lo, new_hi
        return out

    def bound_error(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (raw-space budget (B, R) of the float64 bound computation, residual-space compile-rounding budget (B, R))."""
        raw = self.crown_factor * self._compiled_forward(lower, upper)[-1]
        fuse = self._plain(lower, upper)[1]
        return np.where(np.isfinite(raw), raw, math.inf), fuse

    def widen_preactivations(
        self, pre: list[tuple[np.ndarray, np.ndarray]], lower: np.ndarray, upper: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Widen per-layer pre-activation bounds (the MILP's big-M constants) by their float64 error budget."""
        e = self._compiled_forward(lower, upper)
        return [(lb - self.crown_factor * ek, ub + self.crown_factor * ek) for (lb, ub), ek in zip(pre, e)]

    def _terms(self, lower: np.ndarray, upper: np.ndarray,
               refine: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> (raw-space bound-arithmetic term, float32-inference term, fused rounding term), each (B, R)."""
        raw_e = self.crown_factor * self._compiled_forward(lower, upper)[-1]
        raw_e = np.where(np.isfinite(raw_e), raw_e, math.inf)
        inf32, fuse = self._plain(lower, upper, refine)
        return raw_e, inf32, fuse

    def shift_terms(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box-only parts of `residual_upper`: -> (raw shift (B, R), residual shift (B, R)).

        For a raw-output upper bound ``raw_ub`` computed over (a subset of) the box,
        ``post(raw_ub + raw_shift) + residual_shift`` is the sound residual upper bound of
        `residual_upper`; both terms depend on the box only, so a bound refined inside the box (by
        ReLU-split branch and bound) is made sound with the same terms.
        """
        raw_e, inf32, fuse = self._terms(lower, upper)
        return raw_e, self.post_round[None, :] + fuse + inf32

    def residual_upper(
        self, raw_ub: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sound residual upper bounds for the covered semantics from raw-output upper bounds.

        raw_ub (B, R) bounds the compiled net's raw outputs in exact arithmetic *as computed in
        float64*; lower, upper (B, Ds) the boxes. -> (residual upper bounds (B, R),
        float32-inference term (B, R), bound-arithmetic term (B, R)) where the terms are the
        amounts added (the arithmetic term in residual space: post(raw + e) - post(raw) + rest).
        With ``refine_above`` set, the symbolic budget is computed only for the boxes where some
        row's bound with the interval budget exceeds it (the others are decided already).
        """
        first = None if self.refine_above is None or not self.symbolic else np.zeros(lower.shape[0], dtype=bool)
        raw_e, inf32, fuse = self._terms(lower, upper, first)
        post_plain = self.net.post_numpy(raw_ub)
        post_wide = self.net.post_numpy(raw_ub + raw_e)
        with np.errstate(invalid="ignore"):  # inf - inf where a bound is infinite: no finite term to report
            arith = (post_wide - post_plain) + self.post_round[None, :] + fuse
        arith = np.where(np.isnan(arith), math.inf, arith)
        res = post_wide + self.post_round[None, :] + fuse + inf32
        res = np.where(np.isnan(res), math.inf, res)
        if first is not None and self.refine_above is not None:
            refine = np.any(res > self.refine_above, axis=1)
            if refine.any():
                inf32 = self._plain(lower, upper, refine)[0]
                res = post_wide + self.post_round[None, :] + fuse + inf32
                res = np.where(np.isnan(res), math.inf, res)
        return res, inf32, arith
