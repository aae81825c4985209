"""Exact MILP for ReLU networks over a box, via cvxpy with the HiGHS solver.

Big-M (triangle-free) encoding with binaries only for *unstable* ReLUs, using sound
pre-activation bounds l <= z <= u from CROWN ∩ IBP (`backend.preactivation_bounds`):

    stable active  (l >= 0):  h = z            stable inactive (u <= 0):  h = 0
    unstable:  h >= 0,  h >= z,  h <= u * d,  h <= z - l * (1 - d),   d in {0, 1}

Identity neurons are h = z exactly. The objective maximises one raw output row; the
post-map is monotone, so the row's residual bound is post(max raw).

Soundness: the upper bound reported is HiGHS's MIP *dual* bound (not the incumbent), with
the solver's feasibility/integrality tolerances set to 1e-9, plus a slack of
1e-9 * (1 + |value|). It is exact up to those solver tolerances, which the certification
margin (default 1e-6) absorbs. A time-limited solve returns its dual bound and incumbent;
the incumbent is only a candidate until re-verified through the plain models.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU, CompiledNet
from sarpdsl.errors import BackendError, CertificationError
from sarpdsl.stdout import stdout_to_stderr

__all__ = ["MilpResult", "milp_max_rows", "count_unstable"]

_TOL = 1e-9


@dataclass
class MilpResult:
    """Max of raw output rows over one box.

    ``upper``: sound upper bound on max_r raw_r (inf if unknown); ``exact``: solved to optimality
    for every row considered; ``state``/``value``/``row``: best incumbent found (None if none).
    """

    upper: np.ndarray  # (len(rows),) per-row raw upper bounds (inf where not solved)
    exact: bool
    state: np.ndarray | None
    value: float
    row: int
    time_s: float
    binaries: int
    build_s: float = 0.0  # wall seconds to build the cvxpy model (part of time_s, not interruptible)


def count_unstable(pre: list[tuple[np.ndarray, np.ndarray]], net: CompiledNet) -> np.ndarray:
    """pre: per-layer (lb, ub) each (B, n_l) -> (B,) number of unstable ReLUs per box."""
    total = np.zeros(pre[0][0].shape[0], dtype=np.int64)
    for (lb, ub), lay in zip(pre[:-1], net.layers[:-1]):
        relu = lay.act == ACT_RELU
        total += np.sum((lb < 0) & (ub > 0) & relu[None, :], axis=1)
    return total


def milp_max_rows(
    net: CompiledNet,
    rows: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    pre: list[tuple[np.ndarray, np.ndarray]],
    *,
    time_limit: float = 30.0,
    stop_above: float | None = None,
    cutoff: np.ndarray | None = None,
    solver_options: dict[str, object] | None = None,
) -> MilpResult:
    """Maximise raw output ``rows`` (int (k,)) over the box [lower, upper] (each (Ds,)).

    ``pre``: per-layer (lb, ub), each (n_l,), sound bounds for this box. Rows are solved one
    by one; with ``stop_above`` the loop stops once a row's incumbent exceeds it (a candidate
    violation). Requires a ReLU-only network (`CompiledNet.relu_only`).
    ``cutoff`` (k,): only decide whether row i can reach cutoff[i]. The constraint
    ``out_i >= cutoff[i]`` lets the solver prune every branch whose LP bound is below it (much
    faster than the exact maximum); if it is infeasible, the row's upper bound is
    ``cutoff[i] + 1e-9 (1 + |cutoff[i]|)`` (the slack covers the solver's feasibility tolerance).
    """
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover
        raise BackendError("cvxpy is not installed: pip install 'sarpdsl[certify]'") from exc
    if not net.relu_only:
        raise CertificationError("the exact MILP needs a ReLU-only network (tanh/sigmoid layers present)")
    t0 = time.perf_counter()
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    x = cp.Variable(net.in_dim)
    cons = [x >= lower, x <= upper]
    h: object = x
    n_bin = 0
    for li, lay in enumerate(net.layers[:-1]):
        lb, ub = pre[li]
        lb = np.asarray(lb, dtype=np.float64).reshape(-1)
        ub = np.asarray(ub, dtype=np.float64).reshape(-1)
        if not (np.all(np.isfinite(lb)) and np.all(np.isfinite(ub))):
            raise CertificationError("non-finite pre-activation bounds; cannot build the MILP")
        z = lay.weight @ h + lay.bias  # type: ignore[operator]
        relu = lay.act == ACT_RELU
        ident = lay.act == ACT_IDENTITY
        active = relu & (lb >= 0)
        unstable = relu & (lb < 0) & (ub > 0)
        pass_mask = (ident | active).astype(np.float64)
        n_u = int(unstable.sum())
        if n_u:
            idx = np.flatnonzero(unstable)
            y = cp.Variable(n_u)
            d = cp.Variable(n_u, boolean=True)
            n_bin += n_u
            zu = z[idx]
            lu, uu = lb[idx], ub[idx]
            cons += [y >= 0, y >= zu, y <= cp.multiply(uu, d), y <= zu - cp.multiply(lu, 1 - d)]
            place = np.zeros((lay.out_dim, n_u))
            place[idx, np.arange(n_u)] = 1.0
            h = cp.multiply(pass_mask, z) + place @ y
        else:
            h = cp.multiply(pass_mask, z)
        # the sound bounds also hold for z itself: adding them tightens the LP relaxation
        cons += [z >= lb - _TOL, z <= ub + _TOL]
    last = net.layers[-1]
    out = last.weight @ h + last.bias  # type: ignore[operator]
    coef = cp.Parameter(last.out_dim)
    t = cp.Variable()
    cons.append(t == coef @ out)
    cut = cp.Parameter()
    if cutoff is not None:
        cutoff = np.asarray(cutoff, dtype=np.float64).reshape(-1)
        if cutoff.shape != rows.shape or not np.all(np.isfinite(cutoff)):
            raise CertificationError(f"cutoff needs one finite value per row ({rows.size}), got shape {cutoff.shape}")
        cons.append(t >= cut)
    prob = cp.Problem(cp.Maximize(t), cons)
    build_s = time.perf_counter() - t0
    uppers = np.full(rows.size, np.inf)
    best_state: np.ndarray | None = None
    best_value = -math.inf
    best_row = int(rows[0]) if rows.size else -1
    exact = True
    opts = {
        "mip_rel_gap": 0.0,
        "mip_abs_gap": _TOL,
        "mip_feasibility_tolerance": _TOL,
        "primal_feasibility_tolerance": _TOL,
        "dual_feasibility_tolerance": _TOL,
        **(solver_options or {}),
    }
    for i, r in enumerate(rows.tolist()):
        remaining = time_limit - (time.perf_counter() - t0)
        if remaining <= 0:
            exact = False
            break
        c = np.zeros(last.out_dim)
        c[r] = 1.0
        coef.value = c
        if cutoff is not None:
            cut.value = float(cutoff[i])
        try:
            with stdout_to_stderr():  # HiGHS prints its banner to fd 1; stdout carries only results
                prob.solve(solver=cp.HIGHS, time_limit=float(remaining), **opts)
        except cp.error.SolverError as exc:
            raise BackendError(f"HiGHS failed on the MILP: {exc}") from exc
        status = prob.status
        value = prob.value
        stats = prob.solver_stats.extra_stats if prob.solver_stats is not None else None
        ubr = math.inf
        if value is not None and status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE, cp.USER_LIMIT):
            value = float(value)
            gap = 0.0
            dual = getattr(stats, "mip_dual_bound", None) if stats is not None else None
            obj = getattr(stats, "objective_function_value", None) if stats is not None else None
            if n_bin and dual is not None and obj is not None and math.isfinite(dual) and math.isfinite(obj):
                # HiGHS minimises -t: its dual bound is a lower bound on -t
                gap = max(0.0, float(obj) - float(dual))
            elif n_bin:
                gap = math.inf
            no_incumbent = n_bin > 0 and obj is not None and not math.isfinite(float(obj))
            if status == cp.OPTIMAL or math.isfinite(gap):
                ubr = value + gap + _TOL * (1.0 + abs(value))
            elif no_incumbent and dual is not None and math.isfinite(float(dual)):
                # stopped before any feasible point: -dual still bounds the (restricted) maximum;
                # with a cutoff constraint t >= c the true maximum is at most max(c, -dual)
                top = -float(dual) if cutoff is None else max(float(cutoff[i]), -float(dual))
                ubr = top + _TOL * (1.0 + abs(top))
            if status != cp.OPTIMAL:
                exact = False
            if x.value is not None and value > best_value and not no_incumbent:
                best_value = value
                best_state = np.clip(np.asarray(x.value, dtype=np.float64).reshape(-1), lower, upper)
                best_row = int(r)
        elif cutoff is not None and status == cp.INFEASIBLE:
            ubr = float(cutoff[i]) + _TOL * (1.0 + abs(float(cutoff[i])))  # no input in the box reaches the cutoff
        else:
            exact = False
        uppers[i] = ubr
        if stop_above is not None and best_value > stop_above:
            if i < rows.size - 1:
                exact = False
            break
    return MilpResult(uppers, exact, best_state, best_value, best_row, time.perf_counter() - t0, n_bin, build_s)
