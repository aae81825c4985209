"""An exact guard layer: fixed ReLU + Linear layers that make a policy's actions satisfy the spec's
action-only box and rate constraints *by construction*.

For every time series ``a[1..T]`` of the action (its declared time axis; one series per index of
the other axes) with box bounds ``lo <= a_t <= hi`` (the same along the series) and step limits
``-down_t <= a_{t+1} - a_t <= up_t``, the layer computes, in real arithmetic exactly,

    b_1 = clip(a_1, lo, hi),  d_t = clip(a_{t+1} - a_t, -down_t, up_t),
    b_{t+1} = b_1 + d_1 + ... + d_t,  a'_t = clip(b_t, lo, hi).

``clip`` is monotone and 1-Lipschitz, so the final box clip keeps every step inside its limits
(b's steps are), and ``a' = a`` whenever ``a`` already satisfies the guards (every clip is then the
identity). Each clip is two ReLU layers: ``clip(x, l, h) = h - relu((h - l) - relu(x - l))``
(with one bound: ``l + relu(x - l)`` or ``h - relu(h - x)``; with none: ``relu(x) - relu(-x)``),
which rounds only at the scale of the bounds, not of ``x``: a huge policy output gives exactly
``h``. The layers are appended to the policy's ``nn.Sequential``: the guarded policy is an
ordinary MLP, so certification (CROWN / alpha / MILP, the float32 budget), saving and ONNX export
treat it like any other (the model that runs is the model certified). Without any box bound the
final clip is left out, so that a rate property depends only on the step clips.

Which constraints it covers: the repair constraints that read only the action and whose every
row is a box bound on one entry or a bound on one step ``a_{t+1} - a_t`` along the time axis
(``lo <= a <= hi``, ``|Δa| <= r``, ``Δa <= r``); a rate-limited series must have the same box
bounds at every step (else the final clip could break the rate). Other action constraints (sums,
non-consecutive entries, ...) stay with the repair penalty (`ActionGuard.not_covered`).

``slack``: every bound is moved inwards by ``slack · (1 + |bound|)`` so that float32 rounding
(of order 1e-7 of the bounds' scale per layer) cannot push a guarded action out of the spec. That
scale is the bounds' only where the series has a box bound: without one, the chain head is the raw
plan value and the running sums round at *its* scale, so a huge policy output can break the rate in
float32 (a toy in tests/test_guard_proof.py does at inputs of 1e4). `certification.guard_proof` proves
such a layer only on boxes whose values it bounds (``guard-tail-box``).

**Adaptive step limit** (``rate_floor``): every rate-limited series s whose steps share one symmetric
limit ``|a_{t+1} - a_t| <= R`` gets a state-dependent limit ``r_s = f + clip(h_s, 0, R - f)`` instead,
between the floor f and R, read from one extra policy output h_s per series (the policy returns
(N, Da + S); `add_rate_heads` appends those outputs with weight 0, so a policy starts at r_s just
below f). The steps are clipped twice: ``c_t = clip(a_{t+1} - a_t, -R, R)``, then
``d_t = c_t - relu(c_t - r_s) + relu(-c_t - r_s)``, one more ReLU layer whose pre-activations are
differences of stage-two units, so again it rounds at the scale of the bounds. The spec's limit R
still holds by construction for every input; how far above f a plan steps is the policy's choice
(repair raises h wherever that lowers its penalty, which can be far more states than need it), so
"no step above f" is not guaranteed.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import RepairError
from sarpdsl.ir import Abs, Constraint, Layout, SpecIR
from sarpdsl.ir.affine import affine_in_action as _affine_in_action
from sarpdsl.ir.affine import reads as _reads

__all__ = ["ActionGuard", "DEFAULT_GUARD_SLACK", "action_guard", "add_rate_heads", "constraint_rows", "guard_layers",
           "with_guard", "guarded_copy", "frozen_linear", "GUARD_LINEAR_LAYERS", "RATE_HEAD_LINEAR_LAYERS"]

DEFAULT_GUARD_SLACK = 1e-3
GUARD_LINEAR_LAYERS = (3, 5)  # Linear layers the guard appends: without / with a box bound
RATE_HEAD_LINEAR_LAYERS = (4, 6)  # the same with an adaptive step limit (``rate_floor``)


def constraint_rows(c: Constraint, layout: Layout) -> tuple[np.ndarray, np.ndarray] | None:
    """A repair constraint as polyhedral rows on the flat action, ``G a <= h`` (G (M, Da), h (M,)),
    if it reads only the action and is affine (``r = c0 + G a <= 0``), an absolute value of an
    affine term (``|u| <= bound - margin``) or an equality (``|q - bound| <= tolerance``); else None."""
    lo_a, hi_a = layout.action_offset, layout.action_offset + layout.action.size
    reads = _reads(c.residual)
    if reads.size == 0 or reads.min() < lo_a or reads.max() >= hi_a:
        return None
    aff = _affine_in_action(c.residual, layout)
    if aff is not None:
        return aff[1], -aff[0]
    inner = None
    lim = 0.0
    if c.sense == "<=" and isinstance(c.quantity, Abs):
        inner, lim = _affine_in_action(c.quantity.arg, layout), c.bound - c.margin
    elif c.sense == "==":
        q = _affine_in_action(c.quantity, layout)
        inner = None if q is None else (q[0] - c.bound, q[1])
        lim = c.tolerance
    if inner is None:
        return None
    u0, um = inner
    return np.concatenate([um, -um], 0), np.concatenate([lim - u0, lim + u0], 0)


@dataclass(frozen=True, eq=False)
class ActionGuard:
    """What the guard layer enforces on the flat action (Da,), bounds already moved inwards by the slack.

    ``lower``/``upper`` (Da,): box bounds (±inf where none); ``chains`` (S, T): flat action indices
    of each time series, oldest first (empty (0, 0) without a time axis); ``step_down``/``step_up``
    (S, T-1): ``-step_down <= a_{t+1} - a_t <= step_up`` (inf where none); ``names``: the constraints
    it guarantees; ``not_covered``: the action-only constraints it cannot enforce exactly (left to
    the repair penalty); ``slack``: the inward slack factor; ``spec_bounds``: (lower, upper,
    step_down, step_up) as the spec states them (before the slack and any margins); ``margins``:
    the per-constraint margins the layer enforces inside the spec's bounds (None: none);
    ``rate_floor``: with an adaptive step limit, the floor f (moved inwards by the slack) of every
    rate-limited series' limit, whose own limit R is then ``step_up[s, 0]`` (None: fixed limits);
    ``rate_floor_spec``: f as given.
    """

    lower: np.ndarray
    upper: np.ndarray
    chains: np.ndarray
    step_down: np.ndarray
    step_up: np.ndarray
    names: tuple[str, ...]
    not_covered: tuple[str, ...]
    slack: float
    spec_bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    margins: dict[str, float] | None = None
    rate_floor: float | None = None
    rate_floor_spec: float | None = None

    @property
    def size(self) -> int:
        return int(self.lower.shape[0])

    @property
    def rated_chains(self) -> np.ndarray:
        """(S,) bool: which time series have a step limit."""
        return np.array([bool(np.any(np.isfinite(self.step_down[s])) or np.any(np.isfinite(self.step_up[s])))
                         for s in range(self.chains.shape[0])], dtype=bool)

    @property
    def allowance_max(self) -> np.ndarray:
        """(S_rated,): each rate-limited series' largest allowance above the floor, ``R_s - f``."""
        assert self.rate_floor is not None
        return self.step_up[self.rated_chains, 0] - self.rate_floor

    @property
    def n_heads(self) -> int:
        """Extra policy outputs the layer reads (one step allowance per rate-limited series; 0 with fixed limits)."""
        return 0 if self.rate_floor is None else int(self.rated_chains.sum())

    def head_init(self) -> float:
        """The allowance outputs' initial bias: just above 0, so that they carry a gradient, with every
        limit ``f + head_init() < rate_floor_spec`` (a fresh policy steps no further than the floor)."""
        assert self.rate_floor is not None and self.rate_floor_spec is not None
        return 0.5 * (self.rate_floor_spec - self.rate_floor)

    @property
    def has_box(self) -> bool:
        return bool(np.any(np.isfinite(self.lower)) or np.any(np.isfinite(self.upper)))

    @property
    def has_rate(self) -> bool:
        return bool(np.any(np.isfinite(self.step_down)) or np.any(np.isfinite(self.step_up)))

    @property
    def empty(self) -> bool:
        return not (self.has_box or self.has_rate)

    def inside(self, a: np.ndarray | torch.Tensor, tol: float = 0.0, *, spec: bool = True) -> np.ndarray:
        """a (N, Da) -> (N,) bool: every box bound and step limit holds within ``tol``, as the spec
        states them (``spec=False``: the layer's bounds, moved inwards by the slack)."""
        lo, hi, dn, up = self.spec_bounds if spec else (self.lower, self.upper, self.step_down, self.step_up)
        x = np.asarray(a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else a, dtype=np.float64)
        ok = np.all((x >= lo - tol) & (x <= hi + tol), axis=1)
        if self.chains.size:
            d = np.diff(x[:, self.chains], axis=2)  # (N, S, T-1)
            ok &= np.all((d >= -dn - tol) & (d <= up + tol), axis=(1, 2))
        return ok

    def to_json(self) -> dict[str, Any]:
        def fin(v: np.ndarray) -> list[float | None]:
            return [float(x) if math.isfinite(x) else None for x in np.asarray(v, dtype=np.float64).reshape(-1)]

        out_margins = {"margins": dict(self.margins)} if self.margins else {}  # only when set (checkpoint keys)
        if self.rate_floor is not None:
            out_margins["adaptive_rate"] = {"floor": float(self.rate_floor_spec or 0.0), "floor_in_layer": self.rate_floor,
                                            "allowance_outputs": self.n_heads}
        return out_margins | {"constraints": list(self.names), "not_covered": list(self.not_covered), "slack": self.slack,
                "lower": fin(self.lower), "upper": fin(self.upper), "step_down": fin(self.step_down),
                "step_up": fin(self.step_up),
                "linear_layers_added": (GUARD_LINEAR_LAYERS if self.rate_floor is None else RATE_HEAD_LINEAR_LAYERS)[
                    int(self.has_box)]}


def _chains(layout: Layout) -> np.ndarray:
    decl = layout.action
    if decl.time_axis is None:
        return np.zeros((0, 0), dtype=np.int64)
    ax = decl.axes.index(decl.time_axis)
    idx = np.moveaxis(np.arange(decl.size).reshape(decl.sizes), ax, -1)
    return idx.reshape(-1, decl.sizes[ax])


def _inward(v: np.ndarray, slack: float, sign: float) -> np.ndarray:
    """Move finite bounds inwards: sign +1 raises (a lower bound), -1 lowers (an upper bound)."""
    out = v.astype(np.float64).copy()
    fin = np.isfinite(out)
    out[fin] = out[fin] + sign * slack * (1.0 + np.abs(out[fin]))
    return out


def action_guard(spec: SpecIR, slack: float = DEFAULT_GUARD_SLACK, *, names: Any = None,
                 margins: Any = None, rate_floor: float | None = None) -> ActionGuard:
    """The `ActionGuard` of ``spec``'s exactly projectable action constraints (see the module docstring).

    ``names``: only these constraints (declaration or full names; default: every projectable one).
    ``margins``: {full constraint name: margin >= 0, in the constraint's unit}: the layer enforces
    that constraint with its residual ``<= -margin`` (e.g. ``|Δa| <= 8`` with margin 3: steps of at
    most 5) instead of at the spec's bound; ``spec_bounds`` stay the spec's.
    ``rate_floor`` (> 0, in the action's unit): the adaptive step limit (module docstring) with this
    floor; every rate-limited series needs one symmetric limit R > floor at all its steps.
    Raises `RepairError` if a named constraint is not projectable, or no constraint is.
    """
    if not (math.isfinite(slack) and 0.0 <= slack < 0.1):
        raise RepairError(f"guard slack must be in [0, 0.1), got {slack!r}")
    lay = spec.layout
    da = lay.action.size
    chains = _chains(lay)
    nxt = np.full(da, -1, dtype=np.int64)
    step_of: dict[int, tuple[int, int]] = {}
    for s_i, ch in enumerate(chains):
        for t in range(ch.size - 1):
            nxt[ch[t]] = ch[t + 1]
            step_of[int(ch[t])] = (s_i, t)
    n_steps = max(chains.shape[1] - 1, 0)
    # [0]: the spec's bounds; [1]: the bounds the layer enforces (each constraint's margin inside)
    lowers, uppers = [np.full(da, -np.inf) for _ in range(2)], [np.full(da, np.inf) for _ in range(2)]
    downs, ups = ([np.full((chains.shape[0], n_steps), np.inf) for _ in range(2)] for _ in range(2))
    margin_of = {str(k): float(v) for k, v in (margins or {}).items()}
    for k, v in margin_of.items():
        if not (math.isfinite(v) and v >= 0):
            raise RepairError(f"guard margin for {k!r} must be finite and >= 0, got {v!r}")
    wanted = None if names is None else {str(n) for n in ([names] if isinstance(names, str) else names)}
    covered: list[str] = []
    not_covered: list[str] = []
    for c in spec.constraints:
        base = c.name.split(".", 1)[0]
        if wanted is not None and c.name not in wanted and base not in wanted:
            continue
        rows = constraint_rows(c, lay)
        if rows is None:
            if wanted is not None:
                raise RepairError(f"guard layer: constraint {c.name!r} does not read only the action, or is not "
                                  "polyhedral; it cannot be projected exactly")
            continue
        plan: list[tuple[str, int, float, float]] = []  # (kind, index, limit, limit with the margin)
        m_c = margin_of.get(c.name, 0.0)
        ok = True
        for gi, hi in zip(*rows):
            nz = np.flatnonzero(np.abs(gi) > 1e-12)
            if nz.size == 0:
                if hi < 0:
                    raise RepairError(f"constraint {c.name!r} can never hold (a row 0 <= {hi:g})")
                continue
            if nz.size == 1:
                j = int(nz[0])
                plan.append(("upper" if gi[j] > 0 else "lower", j, hi / gi[j], (hi - m_c) / gi[j]))
                continue
            if nz.size == 2 and math.isclose(gi[nz[0]], -gi[nz[1]], rel_tol=1e-9):
                p, q = int(nz[0]), int(nz[1])
                if nxt[q] == p:
                    p, q = q, p
                if nxt[p] == q:  # g_q (a_q - a_p) <= h
                    g = gi[q]
                    plan.append(("up" if g > 0 else "down", p, hi / abs(g), (hi - m_c) / abs(g)))
                    continue
            ok = False
            break
        if not ok:
            if wanted is not None:
                raise RepairError(f"guard layer: constraint {c.name!r} is not a box bound or a limit on consecutive "
                                  "steps along the action's time axis; it cannot be projected exactly")
            not_covered.append(c.name)
            continue
        for kind, j, *lims in plan:
            for v, lim in enumerate(lims):
                if kind == "upper":
                    uppers[v][j] = min(uppers[v][j], lim)
                elif kind == "lower":
                    lowers[v][j] = max(lowers[v][j], lim)
                else:
                    s_i, t = step_of[j]
                    arr = ups[v] if kind == "up" else downs[v]
                    arr[s_i, t] = min(arr[s_i, t], lim)
        covered.append(c.name)
    unknown = sorted(set(margin_of) - set(covered))
    if unknown:
        raise RepairError(f"guard margins for constraints the layer does not cover: {', '.join(unknown)} "
                          f"(it covers {', '.join(covered) or 'none'})")
    lower, upper, down, up = lowers[1], uppers[1], downs[1], ups[1]
    if not covered:
        raise RepairError("guard layer: the spec has no action-only box or rate constraint to enforce exactly")
    what = "the spec's" if not margin_of else "the spec's (with the guard margins)"
    if np.any(lower > upper):
        raise RepairError(f"guard layer: {what} action box is empty (a lower bound above an upper bound)")
    if np.any(-down > up):
        raise RepairError(f"guard layer: {what} step limits are contradictory (-down > up)")
    for s_i, ch in enumerate(chains):
        rated = bool(np.any(np.isfinite(down[s_i])) or np.any(np.isfinite(up[s_i])))
        if rated and (np.unique(lower[ch]).size > 1 or np.unique(upper[ch]).size > 1):
            raise RepairError("guard layer: a rate-limited action series has box bounds that change along the time "
                              "axis; the guard layer needs the same bounds at every step")
    lo_s, hi_s = _shrink(lower, upper, slack)
    dn_s, up_s = _shrink(-down, up, slack)  # steps: -down <= d <= up
    floor_s = None
    if rate_floor is not None:
        floor_s = _rate_floor(float(rate_floor), slack, chains, -dn_s, up_s)
    return ActionGuard(lower=lo_s, upper=hi_s, chains=chains, step_down=-dn_s, step_up=up_s, names=tuple(covered),
                       not_covered=tuple(not_covered), slack=float(slack),
                       spec_bounds=(lowers[0], uppers[0], downs[0], ups[0]),
                       margins={k: margin_of[k] for k in covered if k in margin_of},
                       rate_floor=floor_s, rate_floor_spec=None if rate_floor is None else float(rate_floor))


def _rate_floor(floor: float, slack: float, chains: np.ndarray, down: np.ndarray, up: np.ndarray) -> float:
    """The adaptive limit's floor moved inwards by the slack, after checking that every rate-limited
    series has one symmetric limit above it (down / up (S, T-1) as the layer enforces them)."""
    if not (math.isfinite(floor) and floor > 0):
        raise RepairError(f"rate_floor must be finite and > 0, got {floor!r}")
    if slack <= 0:  # the allowance outputs start inside the slack, just above their ReLU's kink
        raise RepairError("rate_floor needs a guard slack > 0")
    rated = [s for s in range(chains.shape[0]) if np.any(np.isfinite(down[s])) or np.any(np.isfinite(up[s]))]
    if not rated:
        raise RepairError("rate_floor needs a step limit on the action's time axis (|Δa| <= r); the spec has none")
    for s in rated:
        lim = np.concatenate([down[s], up[s]])
        if not (np.all(np.isfinite(lim)) and np.ptp(lim) <= 1e-12 * (1.0 + abs(float(lim[0])))):
            raise RepairError("rate_floor needs one symmetric step limit |Δa| <= r at every step of a series; "
                              f"the layer's limits range over {float(lim.min()):g} .. {float(lim.max()):g}")
    floor_s = float(_inward(np.array([floor]), slack, -1.0)[0])
    top = min(float(up[s][0]) for s in rated)  # every series' own limit must lie above the floor
    if not floor_s < top:
        raise RepairError(f"rate_floor {floor:g} must be below the layer's step limit {top:g} (the spec's limit "
                          "less its guard margin and the slack)")
    return floor_s


def _shrink(lo: np.ndarray, hi: np.ndarray, slack: float) -> tuple[np.ndarray, np.ndarray]:
    """Both bounds moved inwards by the slack; an interval narrower than that becomes its midpoint."""
    lo_s, hi_s = _inward(lo, slack, 1.0), _inward(hi, slack, -1.0)
    narrow = lo_s > hi_s  # only where both are finite
    if np.any(narrow):
        m = 0.5 * (lo[narrow] + hi[narrow])
        lo_s[narrow], hi_s[narrow] = m, m
    return lo_s, hi_s


# ----------------------------------------------------------------------------- the layers


class _Clips:
    """Builds a clip gadget per scalar: two ReLU layers and a linear read-out (float64 matrices).

    Stage-1 units are rows of ``W1 x + b1``; stage-2 units are ``W2 s1 + b2`` (after ReLU); the
    clipped value of gadget k is ``c_k + R_k · s2``.
    """

    def __init__(self, n_in: int) -> None:
        self.n_in = n_in
        self.w1: list[np.ndarray] = []
        self.b1: list[float] = []
        self.s2: list[tuple[dict[int, float], float]] = []  # stage-2 unit: ({stage-1 unit: coeff}, bias)
        self.out: list[tuple[float, dict[int, float]]] = []  # read-out: (constant, {stage-2 unit: coeff})

    def add(self, w: np.ndarray, lo: float, hi: float) -> int:
        """A gadget clip(w · x, lo, hi); -> its index."""
        def s1(row: np.ndarray, bias: float) -> int:
            self.w1.append(row)
            self.b1.append(bias)
            return len(self.w1) - 1

        def s2(coef: dict[int, float], bias: float) -> int:
            self.s2.append((coef, bias))
            return len(self.s2) - 1

        if math.isfinite(lo) and math.isfinite(hi):
            u = s1(w, -lo)  # relu(x - lo)
            v = s2({u: -1.0}, hi - lo)  # relu(hi - lo - u)
            self.out.append((hi, {v: -1.0}))
        elif math.isfinite(lo):
            u = s1(w, -lo)
            self.out.append((lo, {s2({u: 1.0}, 0.0): 1.0}))
        elif math.isfinite(hi):
            u = s1(-w, hi)
            self.out.append((hi, {s2({u: 1.0}, 0.0): -1.0}))
        else:
            p, n = s1(w, 0.0), s1(-w, 0.0)
            self.out.append((0.0, {s2({p: 1.0}, 0.0): 1.0, s2({n: 1.0}, 0.0): -1.0}))
        return len(self.out) - 1

    def layers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> (W1, b1, W2, b2, R, c): x -> relu(W1 x + b1) -> relu(W2 . + b2) -> R . + c."""
        w1 = np.stack(self.w1) if self.w1 else np.zeros((0, self.n_in))
        b1 = np.asarray(self.b1, dtype=np.float64)
        w2 = np.zeros((len(self.s2), len(self.w1)))
        b2 = np.zeros(len(self.s2))
        for k, (coef, bias) in enumerate(self.s2):
            for j, v in coef.items():
                w2[k, j] = v
            b2[k] = bias
        r = np.zeros((len(self.out), len(self.s2)))
        c = np.zeros(len(self.out))
        for k, (const, coef) in enumerate(self.out):
            c[k] = const
            for j, v in coef.items():
                r[k, j] = v
        return w1, b1, w2, b2, r, c


def frozen_linear(w: np.ndarray, b: np.ndarray, dtype: torch.dtype) -> nn.Linear:
    """(out, in) weight and (out,) bias (float64) -> an ``nn.Linear`` of ``dtype`` with requires_grad False."""
    lin = nn.Linear(w.shape[1], w.shape[0], dtype=dtype)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(np.ascontiguousarray(w)))
        lin.bias.copy_(torch.from_numpy(np.ascontiguousarray(b)))
    for p in lin.parameters():
        p.requires_grad_(False)
    return lin


def guard_layers(guard: ActionGuard, dtype: torch.dtype = torch.float32) -> list[nn.Module]:
    """The guard as layers ``[Linear, ReLU, Linear, ReLU, Linear(, ReLU, Linear, ReLU, Linear)]``
    mapping actions (N, Da) -> guarded actions (N, Da); parameters frozen (requires_grad False).
    With an adaptive step limit: (N, Da + S) (actions, then one allowance per rate-limited series)
    -> (N, Da), one ReLU layer more."""
    if guard.rate_floor is not None:
        return _adaptive_layers(guard, dtype)
    da = guard.size
    eye = np.eye(da)
    stage_a = _Clips(da)
    in_rated = _rated_positions(guard)
    value_of = _value_gadgets(guard, stage_a, eye, in_rated)
    step_gadget: dict[tuple[int, int], int] = {}
    for s_i in np.flatnonzero(guard.rated_chains):
        ch = guard.chains[s_i]
        for t in range(ch.size - 1):
            w = eye[ch[t + 1]] - eye[ch[t]]
            step_gadget[(int(s_i), t)] = stage_a.add(w, -float(guard.step_down[s_i, t]), float(guard.step_up[s_i, t]))
    w1, b1, w2, b2, r, c = stage_a.layers()
    # b (Da) = pick · gadget values: heads/plain entries take their own clip, later steps add the clipped steps
    pick = _readout(guard, in_rated, value_of, step_gadget, r.shape[0])
    w3, b3 = pick @ r, pick @ c  # b = w3 s2 + b3
    return [frozen_linear(w1, b1, dtype), nn.ReLU(), frozen_linear(w2, b2, dtype), nn.ReLU(), *_final_box(guard, w3, b3, dtype)]


def _rated_positions(guard: ActionGuard) -> dict[int, tuple[int, int]]:
    """Flat action index -> (series, step) for every entry of a rate-limited series."""
    rated = guard.rated_chains
    return {int(j): (s_i, t) for s_i, ch in enumerate(guard.chains) if rated[s_i] for t, j in enumerate(ch)}


def _value_gadgets(guard: ActionGuard, stage: _Clips, eye: np.ndarray,
                   in_rated: dict[int, tuple[int, int]]) -> dict[int, int]:
    """Box-clip gadgets for the chain heads and the entries outside any rate-limited series: action index -> gadget."""
    out: dict[int, int] = {}
    for j in range(guard.size):
        pos = in_rated.get(j)
        if pos is None or pos[1] == 0:
            out[j] = stage.add(eye[j], float(guard.lower[j]), float(guard.upper[j]))
    return out


def _readout(guard: ActionGuard, in_rated: dict[int, tuple[int, int]], value_of: dict[int, int],
             step_of: dict[tuple[int, int], int], n: int) -> np.ndarray:
    """(Da, n) 0/1: each action entry as a sum of gadget values, its own clip (heads, plain entries)
    or its chain head's clip plus the clipped steps before it, ``b_{t+1} = b_1 + d_1 + ... + d_t``."""
    pick = np.zeros((guard.size, n))
    for j in range(guard.size):
        pos = in_rated.get(j)
        if pos is None or pos[1] == 0:
            pick[j, value_of[j]] = 1.0
        else:
            s_i, t = pos
            pick[j, value_of[int(guard.chains[s_i, 0])]] = 1.0
            for tau in range(t):
                pick[j, step_of[(s_i, tau)]] = 1.0
    return pick


def _final_box(guard: ActionGuard, w: np.ndarray, b: np.ndarray, dtype: torch.dtype) -> list[nn.Module]:
    """The last stage: ``b = w s + b`` (Da,) read from the previous ReLU layer, then each entry's box
    clip (folded into the first Linear); without a box bound just the read-out."""
    if not guard.has_box:
        return [frozen_linear(w, b, dtype)]
    da = guard.size
    eye = np.eye(da)
    stage_b = _Clips(da)
    for j in range(da):
        stage_b.add(eye[j], float(guard.lower[j]), float(guard.upper[j]))
    v1, e1, v2, e2, r2, c2 = stage_b.layers()
    return [frozen_linear(v1 @ w, v1 @ b + e1, dtype), nn.ReLU(), frozen_linear(v2, e2, dtype), nn.ReLU(),
            frozen_linear(r2, c2, dtype)]


def _adaptive_layers(guard: ActionGuard, dtype: torch.dtype) -> list[nn.Module]:
    """`guard_layers` with the adaptive step limit: (N, Da + S) -> (N, Da)."""
    assert guard.rate_floor is not None
    da, f = guard.size, float(guard.rate_floor)
    rated = [int(s_i) for s_i in np.flatnonzero(guard.rated_chains)]
    n_in = da + len(rated)
    eye = np.eye(n_in)
    stage_a = _Clips(n_in)
    in_rated = _rated_positions(guard)
    value_of = _value_gadgets(guard, stage_a, eye, in_rated)
    step_of: dict[tuple[int, int], int] = {}
    allow_of: dict[int, int] = {}
    for h, s_i in enumerate(rated):
        top = float(guard.step_up[s_i, 0])
        ch = guard.chains[s_i]
        for t in range(ch.size - 1):  # c_t = clip(step, -R, R)
            step_of[(s_i, t)] = stage_a.add(eye[ch[t + 1]] - eye[ch[t]], -top, top)
        allow_of[s_i] = stage_a.add(eye[da + h], 0.0, float(guard.allowance_max[h]))  # rho_s = clip(h_s, 0, R - f)
    w1, b1, w2, b2, r, c = stage_a.layers()
    # stage three reads the stage-two units u: value k = c[k] + r[k] . u. Its units carry each value
    # through a ReLU (shifted by a bound it cannot cross) and form relu(+-c_t - r_s) for the variable clip.
    rows: list[np.ndarray] = []
    bias: list[float] = []
    out: dict[int, tuple[float, dict[int, float]]] = {}  # gadget -> (constant, {stage-3 unit: coeff}) of its value

    def unit(row: np.ndarray, b: float) -> int:
        rows.append(row)
        bias.append(b)
        return len(rows) - 1

    def carry(k: int, lo: float, hi: float) -> None:
        if math.isfinite(lo):
            out[k] = (lo, {unit(r[k], c[k] - lo): 1.0})
        elif math.isfinite(hi):
            out[k] = (hi, {unit(-r[k], hi - c[k]): -1.0})
        else:
            out[k] = (0.0, {unit(r[k], c[k]): 1.0, unit(-r[k], -c[k]): -1.0})

    for j, k in value_of.items():
        carry(k, float(guard.lower[j]), float(guard.upper[j]))
    for (s_i, _t), k in step_of.items():
        top, a = float(guard.step_up[s_i, 0]), allow_of[s_i]
        coef = {unit(r[k], c[k] + top): 1.0}  # c_t = relu(c_t + R) - R
        lim_r, lim_c = r[a], c[a] + f  # r_s = f + rho_s
        coef[unit(r[k] - lim_r, c[k] - lim_c)] = -1.0  # - relu(c_t - r_s)
        coef[unit(-r[k] - lim_r, -c[k] - lim_c)] = 1.0  # + relu(-c_t - r_s)
        out[k] = (-top, coef)
    w3, b3 = np.stack(rows), np.asarray(bias, dtype=np.float64)
    # each gadget's value read from the stage-3 units, then the same read-out as the fixed layer
    vals = np.zeros((r.shape[0], len(rows)))
    consts = np.zeros(r.shape[0])
    for k, (const_k, coef) in out.items():
        consts[k] = const_k
        for u, v in coef.items():
            vals[k, u] = v
    pick = _readout(guard, in_rated, value_of, step_of, r.shape[0])
    layers: list[nn.Module] = [frozen_linear(w1, b1, dtype), nn.ReLU(), frozen_linear(w2, b2, dtype), nn.ReLU(),
                               frozen_linear(w3, b3, dtype), nn.ReLU()]
    # the constants summed head first, then step by step (as the running sum adds them)
    b4 = np.array([sum(float(consts[k]) for k in np.flatnonzero(row)) for row in pick])
    return layers + _final_box(guard, pick @ vals, b4, dtype)


def add_rate_heads(policy: nn.Sequential, guard: ActionGuard, init: float | None = None) -> nn.Sequential:
    """``policy`` (N, Ds) -> (N, Da) with `ActionGuard.n_heads` more outputs appended to its last
    Linear (weight 0, bias ``init``, default `ActionGuard.head_init`): the step allowances an adaptive
    guard layer reads. The other layers are shared; returns ``policy`` itself when the guard reads none."""
    if guard.n_heads == 0:
        return policy
    if not isinstance(policy, nn.Sequential):
        raise RepairError(f"the guard layer needs an nn.Sequential policy, got {type(policy).__name__}")
    idx = [i for i, m in enumerate(policy) if isinstance(m, nn.Linear)]
    if not idx:
        raise RepairError("the policy has no Linear layer to add the step-allowance outputs to")
    last = policy[idx[-1]]
    assert isinstance(last, nn.Linear)
    if last.out_features != guard.size:
        raise RepairError(f"the policy returns shape (N, {last.out_features}), but the guard is for actions of "
                          f"shape (N, {guard.size})")
    ext = nn.Linear(last.in_features, guard.size + guard.n_heads, bias=True, dtype=last.weight.dtype)
    with torch.no_grad():
        ext.weight.zero_()
        ext.weight[: guard.size] = last.weight
        ext.bias.fill_(guard.head_init() if init is None else float(init))
        ext.bias[: guard.size] = last.bias if last.bias is not None else 0.0
    ext.weight.requires_grad_(last.weight.requires_grad)
    ext.bias.requires_grad_(last.weight.requires_grad)
    mods = list(policy)
    mods[idx[-1]] = ext
    out = nn.Sequential(*mods)
    out.train(policy.training)
    return out


def with_guard(policy: nn.Module, guard: ActionGuard) -> nn.Sequential:
    """``policy`` (an nn.Sequential MLP (N, Ds) -> (N, Da)) followed by the guard layers, as one
    ``nn.Sequential`` in the policy's dtype. The policy's own layers are shared, not copied."""
    if not isinstance(policy, nn.Sequential):
        raise RepairError(f"the guard layer needs an nn.Sequential policy, got {type(policy).__name__}")
    params = list(policy.parameters())
    dtype = params[0].dtype if params else torch.float32
    lin = [m for m in policy.modules() if isinstance(m, nn.Linear)]
    want = guard.size + guard.n_heads
    if lin and lin[-1].out_features != want:
        what = f"(N, {guard.size})" if not guard.n_heads else (
            f"(N, {want}): {guard.size} actions and {guard.n_heads} step allowance(s) (see add_rate_heads)")
        raise RepairError(f"the policy returns shape (N, {lin[-1].out_features}), but the guard is for actions of "
                          f"shape {what}")
    out = nn.Sequential(*list(policy), *guard_layers(guard, dtype))
    out.train(policy.training)
    return out


def guarded_copy(policy: nn.Module, guard: ActionGuard) -> nn.Sequential:
    """A deep copy of ``policy`` with the guard layers appended (and, for an adaptive layer, the
    step-allowance outputs when ``policy`` returns only the actions)."""
    work = copy.deepcopy(policy)
    lin = [m for m in work.modules() if isinstance(m, nn.Linear)]
    if guard.n_heads and isinstance(work, nn.Sequential) and lin and lin[-1].out_features == guard.size:
        work = add_rate_heads(work, guard)
    return with_guard(work, guard)
