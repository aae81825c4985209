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

3. **device-rounding bounds** (ReLU networks; `certify(device_bounds=True)`, the default) need neither
   budget: `backend.NativeCrown(device_rounding=u)` on a net compiled with ``device_rounding=True``
   carries the models' rounding (the bound of 1.) and its own float64 rounding as perturbations of
   every layer, weighted by CROWN's own coefficients (see `backend._DeviceRounding`). `certify` keeps
   the smaller of that bound and this module's; both are sound. The budgets here grow with depth
   (1b's remainders, 2.'s 8 * 2^L); the device bound does not.

`ErrorModel.residual_upper` adds both budgets to upper bounds on the compiled network's raw
outputs. `decision_margin` adds room for the one rounding of residual + threshold, so that the
certificate's oriented bound (rounded up) still satisfies upper_bound <= threshold - margin.
Shapes: boxes are (B, Ds) float64; bounds and budgets are (B, R) with R residual rows.

The interval arithmetic and the plain-model steps (part 1) are in `fperror_interval`, the symbolic
propagation (part 1b) in `fperror_symbolic`; this module holds the error model that combines them.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.compiler import ACT_RELU, ACT_SIGMOID, ACT_TANH, POST_NONE, CompiledNet
from sarpdsl.certification.fperror_interval import (
    ACT_ULPS,
    ETA32,
    ETA64,
    FLOAT32_SAFE_MAX,
    U32,
    U64,
    _act_interval,
    _Affine,
    _affine_step,
    _Channel,
    _mm,
    _plain_steps,
    _run_steps,
    _Step,
    gamma,
    residual_columns,
    residual_error,
)
from sarpdsl.certification.fperror_range import ValueBounds, action_affine_residuals, residual_value_upper
from sarpdsl.certification.fperror_symbolic import (
    SYM_CHUNK,
    SYM_MAX_COLUMNS,
    _align,
    _diag,
    _Ids,
    _NotSymbolic,
    _sym_residual_error,
    _sym_steps,
    _SymErr,
    _up,
    _Zono,
)
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Abs, Constraint, Layout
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
    "device_roundoff",
    "error_model_info",
    "float32_joint_forward",
    "residual_error",
]

SEMANTICS = ("float32", "float64")
SYMBOLIC = True  # ErrorModel also runs the symbolic propagation (False: the interval budget alone, for comparisons)
VALUE_BOUNDS = True  # residual_upper also bounds action-only rows by the computed plan's range (False: for comparisons)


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


def device_roundoff(semantics: str) -> float:
    """The unit roundoff of the models' arithmetic under ``semantics`` (`backend.NativeCrown(device_rounding=...)`)."""
    return U32 if covered_dtype(semantics) == torch.float32 else U64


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


# ---- the error model ------------------------------------------------------------------------


def _action_affine_rows(layout: Layout, constraints: tuple[Constraint, ...], policy_steps: list[_Step],
                        affine_rows: list[tuple[int, np.ndarray, np.ndarray]]) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """Residuals that are an affine map of the action, u = c0 + G a, or |u| plus a constant:
    their error is at most |G δa|, and with a = W h + b the policy's last affine map,
    |G δa| <= |G| rnd + |G W| δh (rnd: that map's own rounding; δh: its input's error). This is
    tighter than |G| (|W| δh + rnd) when G's rows cancel W's rows, e.g. a difference of actions
    that both sum the same inputs (a guard layer's running sums).
    ``affine_rows``: `fperror_range.action_affine_residuals` of the same constraints (the plain affine ones).
    -> [(first residual column, |G|.T (Da, K), |G W|.T (n, K))]."""
    if not policy_steps or policy_steps[-1].affine is None:
        return []
    w = policy_steps[-1].affine.wt.numpy().T  # (Da, n)
    if w.shape[0] != layout.action.size:
        return []
    out: list[tuple[int, torch.Tensor, torch.Tensor]] = []
    fitted = {col: gm for col, _, gm in affine_rows}
    for (col, k), c in zip(residual_columns(constraints), constraints):
        gm = fitted.get(col)
        if gm is None and isinstance(c.quantity, Abs):
            arg = affine_in_action(c.quantity.arg, layout)
            if arg is not None and arg[0].shape[0] == k and _is_abs_plus_const(c, arg, layout):
                gm = arg[1]
        if gm is not None and gm.shape[0] == k:
            out.append((col, torch.from_numpy(np.ascontiguousarray(np.abs(gm).T)),
                        torch.from_numpy(np.ascontiguousarray(np.abs(gm @ w).T))))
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
        affine_rows = action_affine_residuals(layout, self.constraints)
        self.action_affine = _action_affine_rows(layout, self.constraints, self.policy_steps, affine_rows)
        # residuals affine in the action alone also get a bound from the computed plan's own range
        # (`fperror_range`): a guard layer's box clip bounds it whatever the error budget says
        self.value_rows = affine_rows if VALUE_BOUNDS else []
        self.value_bounds = (ValueBounds.of(self.policy_steps, float32=semantics == "float32")
                             if self.value_rows else None)
        self.symbolic = SYMBOLIC and semantics == "float32"
        self.refine_above = refine_above
        self._cache: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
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
        if not all(math.isfinite(v) and v <= FLOAT32_SAFE_MAX for v in over) or not np.all(np.isfinite(rows)):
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
        inf32[hit[2]] = math.inf  # float32 may overflow in the models on these boxes: no bound is sound there
        return inf32, hit[1].copy()

    def _interval(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> (interval float32-inference budget, compile-fusion budget), each (B, R), residual space, and
        (B,) bool: boxes where a computed float32 value (the state, any hidden layer, any output) may pass
        float32's range (their inference budget is inf: an overflow turns values into inf or NaN).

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
        peak = (mag_s + U32 * mag_s).max(axis=1, initial=0.0)  # (B,): every computed value's magnitude so far
        fused = None
        if self.action_affine:  # keep the input of the policy's last affine map for the fused rows below
            h_lo, h_hi = _run_steps(self.policy_steps[:-1], lower, upper, chans, peak)
            fused = (np.maximum(np.abs(h_lo), np.abs(h_hi)), [ch.err.copy() for ch in chans])
            a_lo, a_hi = _run_steps(self.policy_steps[-1:], h_lo, h_hi, chans, peak)
        else:
            a_lo, a_hi = _run_steps(self.policy_steps, lower, upper, chans, peak)
        parts = [[np.zeros_like(lower), ch.err] for ch in chans]
        if self.predictor_steps is not None:
            assert lay.predictor_input is not None
            idx = lay.predictor_input
            p_lo = np.concatenate([lower, a_lo], 1)[:, idx]
            p_hi = np.concatenate([upper, a_hi], 1)[:, idx]
            for ch, e_s in zip(chans, s_errs):
                ch.err = np.concatenate([e_s, ch.err], 1)[:, idx]
            _run_steps(self.predictor_steps, p_lo, p_hi, chans, peak)
            for part, ch in zip(parts, chans):
                part.append(ch.err)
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
            return np.zeros_like(fuse), fuse, np.zeros(nb, dtype=bool)
        return out[1], fuse, ~(peak <= FLOAT32_SAFE_MAX)  # float32 may overflow (NaN counts as overflow); see _plain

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
        value_ub = self.value_upper(lower, upper)

        def total(inf32_: np.ndarray) -> np.ndarray:
            out = post_wide + self.post_round[None, :] + fuse + inf32_
            out = np.where(np.isnan(out), math.inf, out)
            return out if value_ub is None else np.minimum(out, value_ub)  # both sound: keep the smaller

        res = total(inf32)
        if first is not None and self.refine_above is not None:
            refine = np.any(res > self.refine_above, axis=1)
            if refine.any():
                inf32 = self._plain(lower, upper, refine)[0]
                res = total(inf32)
        return res, inf32, arith

    def value_upper(self, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
        """(B, R) upper bounds on the action-only residual rows from the range of the plan the covered
        model computes on the boxes (`fperror_range`; +inf in the other rows), or None when no row is
        action-only or the policy has a step without a value rule."""
        if self.value_bounds is None:
            return None
        bounds = self.value_bounds(lower, upper)
        if bounds is None:
            return None
        return residual_value_upper(self.value_rows, bounds[0], bounds[1], self.net.out_dim)
