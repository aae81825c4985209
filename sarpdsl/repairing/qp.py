"""Provable repair mode: last-layer repair as a convex QP (cvxpy + Clarabel).

Every policy layer but the last is frozen, so the last hidden activations ``h(s)`` (N, m)
are constants and the action ``a = W h + b`` is linear in the last layer's (W, b). With
``Θ = [ΔW, Δb]`` (Da, m+1) and ``h̃ = [h, 1]``, the repaired action is ``a_i = a0_i + Θ h̃_i``.

    minimise    ||ΔW||² + ||Δb||² + fidelity · Σ_i ||a_i − a0_i||²
    subject to  every repair constraint's residual <= −margin on every repair sample.

Constraints come from `sarpdsl.repairing.qp_encode`: each convex piecewise-linear residual becomes
linear rows ``C_s·s + C_a·a + C_z·z + c <= 0`` over the joint vector. Rows that read the
predictor output z are linearised: with the predictor's ReLU pattern fixed at each
sample's current action, ``z = z̄_i + J_i (a − ā_i)`` exactly inside that pattern's
region; after a solve the patterns are recomputed and the problem re-linearised until the
real models confirm the result (or ``max_relinearizations`` is used up).

Scale: variables and rows are kept small by

* the row space: the optimum has Θ in the span of the samples' features, so we work in
  the coordinates of a thin SVD ``H̃ = U S Vᵀ`` (the fidelity term is diagonal there);
* constraint generation (active set): solve with the rows that are violated so far,
  check *all* rows exactly with numpy, add the violated ones, repeat. Within one solve Θ
  lies in the span of the working samples' features, which shrinks the QP further. The
  final solution satisfies every row, so it is optimal for the full problem.

Every result is checked on the real float32 models (`sarpdsl.networks.compose.joint_forward` and
the IR's own residuals); ``info["post_check"]`` reports it, and ``QPRepairResult.safe``
is True only if that check passed. Infeasible problems raise `InfeasibleRepairError`
whose ``report`` (`ConflictReport`) lists the conflicting samples and constraints with
the slack each needs (from an elastic LP with nonnegative slacks).
"""

from __future__ import annotations

import contextlib
import copy
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import InfeasibleRepairError, RepairError, ShapeError
from sarpdsl.ir import SpecIR
from sarpdsl.networks.compose import check_models, joint_forward
from sarpdsl.networks.models import architecture
from sarpdsl.repairing.metrics import as_tensor
from sarpdsl.repairing.qp_encode import EncodedRows, encode_constraints
from sarpdsl.repairing.qp_solve import (
    DEFAULT_SOLVERS,
    Working,
    build_working,
    elastic,
    row_basis,
    solve_working,
    solver_chain,
)

__all__ = ["qp_repair", "QPRepairResult", "ConflictReport", "DEFAULT_SOLVERS"]

_EPS32 = float(np.finfo(np.float32).eps)
_MAX_ACTIVE_SET_ROUNDS = 200
_JAC_CHUNK = 128  # samples per predictor-Jacobian chunk (bounds memory: chunk x width x Da)


@dataclass
class ConflictReport:
    """Why a QP repair is infeasible: the rows an elastic LP had to relax, and by how much.

    ``rows``: dicts ``{sample, constraint, instance, piece, slack, residual_original}``, largest
    slack first (``sample`` indexes the repair states). ``by_constraint``: per constraint name,
    ``{rows, samples, total_slack, max_slack}``. ``total_slack`` is the minimum total
    relaxation (sum over rows, in the residual's units) that makes the rows considered
    feasible. ``linearised`` is True if predictor rows were linearised (then infeasibility
    holds for the linearisation at the current ReLU patterns, not necessarily for the real
    predictor). ``unchangeable`` counts violated rows that the last layer cannot affect at all.
    """

    rows: list[dict[str, Any]]
    by_constraint: dict[str, dict[str, Any]]
    total_slack: float
    rows_considered: int
    samples_considered: int
    linearised: bool
    unchangeable: int = 0
    round: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "rows": self.rows,
            "by_constraint": self.by_constraint,
            "total_slack": self.total_slack,
            "rows_considered": self.rows_considered,
            "samples_considered": self.samples_considered,
            "linearised": self.linearised,
            "unchangeable": self.unchangeable,
            "round": self.round,
        }

    def __str__(self) -> str:
        lines = [
            f"QP repair is infeasible: {len(self.rows)} of {self.rows_considered} constraint rows "
            f"(over {self.samples_considered} samples) need slack; minimum total slack {self.total_slack:.6g}",
        ]
        if self.linearised:
            lines.append(
                f"(predictor rows are linearised at the ReLU patterns of round {self.round}; the real predictor "
                "may still admit a solution outside those patterns)"
            )
        for name, d in self.by_constraint.items():
            lines.append(
                f"  {name}: {d['rows']} rows on {d['samples']} samples, total slack {d['total_slack']:.6g}, "
                f"max {d['max_slack']:.6g}"
            )
        for row in self.rows[:10]:
            lines.append(
                f"  sample {row['sample']}: {row['constraint']}[{row['instance']}] needs slack {row['slack']:.6g}"
            )
        if len(self.rows) > 10:
            lines.append(f"  ... and {len(self.rows) - 10} more rows")
        return "\n".join(lines)


@dataclass
class QPRepairResult:
    """``policy``: repaired copy (nn.Sequential; only the last Linear changed). ``info``: see `qp_repair`."""

    policy: nn.Sequential
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def safe(self) -> bool:
        """True iff the real-model post-check passed (every residual <= -margin + tolerance)."""
        return bool(self.info.get("post_check", {}).get("passed", False))


# ----------------------------------------------------------------------------------------------
# models and data


def _split_policy(policy: nn.Module) -> tuple[nn.Sequential, nn.Sequential, nn.Linear]:
    """-> (the policy as nn.Sequential, the frozen body, the last Linear)."""
    architecture(policy)  # ModelFormatError for anything but a supported nn.Sequential MLP
    if not isinstance(policy, nn.Sequential) or len(policy) == 0:
        raise RepairError("QP repair needs the policy as a non-empty nn.Sequential MLP")
    last = policy[-1]
    if not isinstance(last, nn.Linear):
        raise RepairError(
            f"QP repair needs a policy whose last layer is nn.Linear, but it ends in {type(last).__name__}: "
            "with an output activation the action is not linear in the last layer's weights. "
            "Remove the output activation (and express its range as a constraint) or use method='sarp'"
        )
    return policy, nn.Sequential(*list(policy.children())[:-1]), last


def _states(spec: SpecIR, states: Any, dtype: torch.dtype) -> torch.Tensor:
    s = as_tensor("repair states", states, dtype)  # the one rule for the numbers (files.real_array)
    spec.layout.check_batch("repair states", s, spec.layout.state)
    return s


def _predictor_linearisation(
    spec: SpecIR, predictor: nn.Module, s: torch.Tensor, a: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], bool]:
    """Linearise z = f(concat(s, a)[idx]) in a at the points ``a`` (N, Da), in float64.

    -> (z (N, Dz), J (N, Dz, Da), ReLU patterns (list of bool (N, width)), exact).
    ``exact``: the predictor is piecewise linear (Linear/ReLU only), so z = z̄ + J(a − ā)
    holds exactly while every ReLU keeps its pattern.
    """
    layout = spec.layout
    assert layout.predictor_input is not None
    ds, da = layout.state.size, layout.action.size
    idx = layout.predictor_input
    # d(predictor input)/da: a selector matrix (P, Da).
    sel = np.zeros((idx.size, da))
    from_a = np.nonzero(idx >= ds)[0]
    sel[from_a, idx[from_a] - ds] = 1.0
    layers = list(predictor.children())
    exact = all(isinstance(m, (nn.Linear, nn.ReLU)) for m in layers)
    s64 = s.to(torch.float64)
    a64 = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))
    idx_t = torch.from_numpy(idx.astype(np.int64))
    z_parts: list[np.ndarray] = []
    j_parts: list[np.ndarray] = []
    pattern_parts: list[list[np.ndarray]] = []
    with torch.no_grad():
        for lo in range(0, s.shape[0], _JAC_CHUNK):
            y = torch.cat([s64[lo : lo + _JAC_CHUNK], a64[lo : lo + _JAC_CHUNK]], dim=1).index_select(1, idx_t)
            jac = torch.from_numpy(sel).expand(y.shape[0], -1, -1)
            pats: list[np.ndarray] = []
            for m in layers:
                if isinstance(m, nn.Linear):
                    w = m.weight.detach().to(torch.float64)
                    y = y @ w.T + (m.bias.detach().to(torch.float64) if m.bias is not None else 0.0)
                    jac = torch.einsum("op,npa->noa", w, jac)
                elif isinstance(m, nn.ReLU):
                    mask = y > 0
                    pats.append(mask.numpy())
                    y = torch.where(mask, y, torch.zeros_like(y))
                    jac = jac * mask.unsqueeze(-1)
                elif isinstance(m, nn.Tanh):
                    y = torch.tanh(y)
                    jac = jac * (1 - y * y).unsqueeze(-1)
                elif isinstance(m, nn.Sigmoid):
                    y = torch.sigmoid(y)
                    jac = jac * (y * (1 - y)).unsqueeze(-1)
                elif isinstance(m, nn.Softmax):
                    y = torch.softmax(y, dim=-1)
                    jac = y.unsqueeze(-1) * (jac - torch.einsum("no,noa->na", y, jac).unsqueeze(1))
                else:  # architecture() already rejected anything else
                    raise RepairError(f"unsupported predictor layer {type(m).__name__}")
            z_parts.append(y.numpy())
            j_parts.append(jac.contiguous().numpy())
            pattern_parts.append(pats)
    patterns = [np.concatenate([p[k] for p in pattern_parts]) for k in range(len(pattern_parts[0]))]
    return np.concatenate(z_parts), np.concatenate(j_parts), patterns, exact


# ----------------------------------------------------------------------------------------------
# the repair


def _residual_rows(enc: EncodedRows, x: np.ndarray) -> np.ndarray:
    """x: (N, D) joint vectors -> (N, R) row residuals."""
    return x @ enc.coef.T + enc.offset[None, :]


def _post_check(
    spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, s: torch.Tensor, margin: float, tolerance: float
) -> tuple[dict[str, Any], np.ndarray]:
    """The real models, float32, the IR's own residuals. -> (report, joint vectors (N, D) float64)."""
    with torch.no_grad():
        x = joint_forward(spec.layout, policy, predictor, s)
    per: dict[str, float] = {}
    worst = -np.inf
    bad = torch.zeros(s.shape[0], dtype=torch.bool)
    bad_margin = torch.zeros(s.shape[0], dtype=torch.bool)
    for con in spec.constraints:
        r = con.residual.evaluate(x)
        per[con.name] = float(r.max())
        worst = max(worst, per[con.name])
        bad |= (r > tolerance).any(dim=1)
        bad_margin |= (r > -margin + tolerance).any(dim=1)
    report = {
        "passed": bool(not bad_margin.any()),
        "holds": bool(not bad.any()),
        "max_residual": float(worst),
        "max_residual_by_constraint": per,
        "violating_samples": int(bad.sum()),
        "samples_short_of_margin": int(bad_margin.sum()),
        "n_samples": int(s.shape[0]),
        "margin": margin,
        "tolerance": tolerance,
        "criterion": "every IR residual <= -margin + tolerance on every repair sample (real float32 models)",
    }
    return report, x.detach().to(torch.float64).numpy()


def qp_repair(
    spec: SpecIR | str | os.PathLike[str],
    policy: nn.Module,
    predictor: nn.Module | None,
    states: Any,
    *,
    fidelity: float = 0.0,
    margin: float = 0.0,
    tolerance: float = 1e-6,
    max_relinearizations: int = 10,
    solver: str | Sequence[str] | None = None,
    time_limit: float | None = None,
    seed: int = 0,
    blas_threads: int | None = 1,
) -> QPRepairResult:
    """Repair the policy's last layer by a convex QP so that every repair sample satisfies the spec.

    ``states``: (N, Ds) repair states (array or tensor). ``fidelity`` >= 0 weights
    Σ_i ||a_i − a0_i||² in the objective. ``margin`` >= 0: require residual <= −margin.
    ``tolerance``: the post-check accepts residual <= −margin + tolerance; the solver aims at
    residual <= −margin − guard (guard >= tolerance/2 plus a float32 rounding allowance that
    grows on rows the real models reject). ``max_relinearizations``: outer rounds of
    (re-linearise, solve, check on the real models). ``solver``: a cvxpy solver name (or list)
    tried first, then the defaults ``CLARABEL, OSQP, SCS``. ``time_limit``: seconds (wall).
    ``seed`` is recorded only: the method is deterministic. ``blas_threads``: BLAS threads
    during the repair (default 1: on a shared machine multi-threaded BLAS spins and runs up to
    8x slower on these matrix sizes; None leaves the setting alone; needs threadpoolctl).

    Returns `QPRepairResult`; ``info`` keys: ``status`` ("optimal", "already_safe" or
    "unverified"), ``solver``, ``solver_attempts``, ``objective``, ``dW_norm``, ``db_norm``,
    ``dtheta_norm``, ``fidelity_term``, ``iterations`` (QP solves), ``relinearizations``,
    ``active_set_sizes`` / ``working_samples`` / ``basis_dims`` (per solve), ``rows_total``,
    ``pattern_changes`` (per round), ``exact_linearisation``, ``guard_max``, ``timings``
    (seconds: features, encode, linearise, build, solve, check, total), ``cpu_seconds``,
    ``post_check`` (see `QPRepairResult.safe`), ``config``.

    Raises `RepairError` for non-convex constraints, unsupported models, solver failure or
    the time limit, and `InfeasibleRepairError` (with a `ConflictReport`) if no last-layer
    change satisfies the constraints.
    """
    from sarpdsl.language.spec import as_spec
    from sarpdsl.networks.tracing import as_mlp

    spec = as_spec(spec)
    policy = as_mlp(policy, "policy")
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    if blas_threads is not None and (not isinstance(blas_threads, int) or blas_threads < 1):
        raise RepairError(f"blas_threads must be a positive integer or None, got {blas_threads!r}")
    limiter: Any = contextlib.nullcontext()
    if blas_threads is not None:
        try:
            from threadpoolctl import threadpool_limits

            limiter = threadpool_limits(limits=blas_threads, user_api="blas")
        except ImportError:  # optional dependency (the `certify` extra); run with the default threads
            pass
    with limiter:
        out = _qp_repair(
            spec, policy, predictor, states, fidelity=fidelity, margin=margin, tolerance=tolerance,
            max_relinearizations=max_relinearizations, solver=solver, time_limit=time_limit, seed=seed,
        )
    out.info["config"]["blas_threads"] = blas_threads
    out.info["blas_threads_limited"] = not isinstance(limiter, contextlib.nullcontext)
    return out


def _qp_repair(
    spec: SpecIR,
    policy: nn.Module,
    predictor: nn.Module | None,
    states: Any,
    *,
    fidelity: float,
    margin: float,
    tolerance: float,
    max_relinearizations: int,
    solver: str | Sequence[str] | None,
    time_limit: float | None,
    seed: int,
) -> QPRepairResult:
    t_wall0, t_cpu0 = time.perf_counter(), time.process_time()
    timings = {k: 0.0 for k in ("features", "encode", "linearise", "build", "solve", "check")}
    if not np.isfinite(fidelity) or fidelity < 0:
        raise RepairError(f"fidelity must be a finite number >= 0, got {fidelity!r}")
    if not np.isfinite(margin) or margin < 0:
        raise RepairError(f"margin must be a finite number >= 0, got {margin!r}")
    if not np.isfinite(tolerance) or tolerance < 0:
        raise RepairError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    if max_relinearizations < 0:
        raise RepairError(f"max_relinearizations must be >= 0, got {max_relinearizations!r}")
    if time_limit is not None and not time_limit > 0:
        raise RepairError(f"time_limit must be > 0 seconds, got {time_limit!r}")
    seq, body, last = _split_policy(policy)
    check_models(spec.layout, policy, predictor)
    if predictor is not None:
        architecture(predictor)
    chain = solver_chain(solver)
    dtype = last.weight.dtype
    s = _states(spec, states, dtype)
    n = int(s.shape[0])
    layout = spec.layout
    ds, da = layout.state.size, layout.action.size
    config = {
        "fidelity": fidelity, "margin": margin, "tolerance": tolerance, "max_relinearizations": max_relinearizations,
        "solver_chain": chain, "time_limit": time_limit, "seed": seed, "n_samples": n,
    }

    def time_left() -> float | None:
        if time_limit is None:
            return None
        left = time_limit - (time.perf_counter() - t_wall0)
        if left <= 0:
            raise RepairError(f"QP repair exceeded its time limit of {time_limit} s")
        return left

    # Frozen features h(s) and the original last layer, float64 for the algebra.
    t0 = time.perf_counter()
    with torch.no_grad():
        h32 = body(s) if len(body) else s
    h = h32.to(torch.float64).numpy()
    w0 = last.weight.detach().to(torch.float64).numpy()
    has_bias = last.bias is not None
    b0 = last.bias.detach().to(torch.float64).numpy() if last.bias is not None else np.zeros(da)
    ht = np.concatenate([h, np.ones((n, 1))], axis=1) if has_bias else h  # (N, m+1)
    theta0 = np.concatenate([w0, b0[:, None]], axis=1) if has_bias else w0  # (Da, m+1)
    a0 = ht @ theta0.T  # (N, Da)
    # Row space of H̃ and the fidelity weighting: δa_i = Θ h̃_i = Z φ_i, objective = ||Z||².
    v_h, hv = row_basis(ht)  # (m+1, r), (N, r) = H̃ V with orthogonal columns
    s_h = np.linalg.norm(hv, axis=0)  # singular values of H̃
    scale = np.sqrt(1.0 + fidelity * s_h**2)  # objective weight per direction
    phi = hv / scale[None, :]  # (N, r)
    timings["features"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    enc = encode_constraints(spec.constraints, layout.joint_dim)
    c_s = enc.coef[:, :ds]
    c_a = enc.coef[:, ds : ds + da]
    c_z = enc.coef[:, ds + da :]
    uses_z = bool(c_z.size and np.any(c_z != 0))
    if uses_z and predictor is None:
        raise ShapeError("the spec's constraints read the feature z, but no predictive model was given")
    s64 = s.to(torch.float64).numpy()
    state_part = s64 @ c_s.T + enc.offset[None, :]  # (N, R): the rows' constant part
    n_rows = enc.rows
    timings["encode"] = time.perf_counter() - t0

    working = np.zeros((n, n_rows), dtype=bool)
    guard = np.full((n, n_rows), tolerance / 2.0)
    delta_a = np.zeros((n, da))
    z_mat = np.zeros((da, phi.shape[1]))
    info_sizes: list[int] = []
    info_samples: list[int] = []
    info_basis: list[int] = []
    pattern_changes: list[int] = []
    attempts: list[dict[str, Any]] = []
    solver_used: str | None = None
    prev_patterns: list[np.ndarray] | None = None
    exact = True
    post: dict[str, Any] = {}
    repaired = copy.deepcopy(seq)
    status = "unverified"
    rounds = 0

    new_last = repaired[-1]
    assert isinstance(new_last, nn.Linear)  # checked by _split_policy

    def install(theta_delta: np.ndarray) -> None:
        with torch.no_grad():
            w_new = w0 + theta_delta[:, : w0.shape[1]]
            new_last.weight.copy_(torch.from_numpy(w_new).to(dtype))
            if new_last.bias is not None:
                new_last.bias.copy_(torch.from_numpy(b0 + theta_delta[:, -1]).to(dtype))

    def theta_from(z: np.ndarray) -> np.ndarray:
        return (z / scale[None, :]) @ v_h.T  # (Da, m+1)

    for rounds in range(max_relinearizations + 1):
        # Linearise every row in a at the current actions: res_i(a) = G_i a + d_i.
        t0 = time.perf_counter()
        a_cur = a0 + delta_a
        if uses_z:
            assert predictor is not None
            zbar, jac, patterns, exact = _predictor_linearisation(spec, predictor, s, a_cur)
            g = c_a[None, :, :] + np.einsum("rz,nza->nra", c_z, jac)
            d = state_part + (zbar - np.einsum("nza,na->nz", jac, a_cur)) @ c_z.T
            if prev_patterns is not None:
                changed = np.zeros(n, dtype=bool)
                for p_old, p_new in zip(prev_patterns, patterns):
                    changed |= (p_old != p_new).any(axis=1)
                pattern_changes.append(int(changed.sum()))
            prev_patterns = patterns
        else:
            g = np.broadcast_to(c_a[None, :, :], (n, n_rows, da))
            d = state_part
        g_a0 = np.einsum("nra,na->nr", g, a0)
        if rounds == 0:
            # float32 rounding allowance: the real policy evaluates W h in float32.
            abs_wh = np.abs(ht) @ np.abs(theta0).T  # (N, Da)
            guard += 4.0 * _EPS32 * np.einsum("nra,na->nr", np.abs(g), abs_wh)
        timings["linearise"] += time.perf_counter() - t0

        # Rows the last layer cannot move at all (g = 0): constants of the sample.
        fixed = ~np.any(g != 0, axis=2)
        res_lin = np.einsum("nra,na->nr", g, a_cur) + d
        if rounds == 0 and not np.any(res_lin > -margin - 0.5 * guard):
            # Nothing to repair in the (exact or linearised) model; still confirm on the real ones.
            post, _ = _post_check(spec, repaired, predictor, s, margin, tolerance)
            if post["passed"]:
                status = "already_safe"
                break
        working |= res_lin > -margin - 0.5 * guard
        if not working.any():
            # Only the real (float32) models fall short: take those rows, aiming further inside.
            res_real0 = _residual_rows(enc, _post_check(spec, repaired, predictor, s, margin, tolerance)[1])
            short0 = res_real0 > -margin
            guard = np.where(short0, guard + res_real0 + margin + tolerance / 2.0, guard)
            working |= short0

        # Constraint generation on the current linearisation.
        for _ in range(_MAX_ACTIVE_SET_ROUNDS):
            rows_i, rows_r = np.nonzero(working)
            impossible = fixed[rows_i, rows_r] & (res_lin[rows_i, rows_r] > -margin)
            t0 = time.perf_counter()
            rhs = -margin - guard[rows_i, rows_r] - d[rows_i, rows_r] - g_a0[rows_i, rows_r]
            work = build_working(rows_i, rows_r, g, rhs, phi)
            timings["build"] += time.perf_counter() - t0
            info_sizes.append(int(rows_i.size))
            info_samples.append(int(np.unique(rows_i).size))
            info_basis.append(work.w)
            t0 = time.perf_counter()
            out = solve_working(work, chain, time_left()) if not impossible.any() else None
            if out is not None:
                attempts.extend(out.attempts)
                solver_used = out.solver
            timings["solve"] += time.perf_counter() - t0
            if out is None or out.status == "infeasible":
                raise _infeasible(
                    enc, work, rows_i, rows_r, res_lin, g_a0 + d, margin, chain, time_left(), uses_z, impossible,
                    rounds,
                )
            assert out.y is not None
            y = out.y.reshape(work.da, work.w) if work.w else np.zeros((da, 0))
            z_mat = y @ work.basis.T
            delta_a = phi @ z_mat.T
            t0 = time.perf_counter()
            res_lin = np.einsum("nra,na->nr", g, a0 + delta_a) + d
            new = (~working) & (res_lin > -margin - 0.5 * guard)
            timings["check"] += time.perf_counter() - t0
            if not new.any():
                break
            working |= new
        else:
            raise RepairError(f"QP constraint generation did not converge in {_MAX_ACTIVE_SET_ROUNDS} rounds")

        # Install the solution and check it on the real models.
        t0 = time.perf_counter()
        install(theta_from(z_mat))
        post, x_real = _post_check(spec, repaired, predictor, s, margin, tolerance)
        res_real = _residual_rows(enc, x_real)
        timings["check"] += time.perf_counter() - t0
        short = res_real > -margin
        if not short.any():
            status = "optimal"
            break
        # Rows the real models reject: keep them, and aim further inside by the excess.
        excess = res_real + margin + guard
        guard = np.where(short, np.maximum(guard, excess) + tolerance / 2.0, guard)
        working |= short
        time_left()

    if status == "unverified" and post.get("passed"):
        status = "optimal"
    theta_d = theta_from(z_mat) if status != "already_safe" else np.zeros_like(theta0)
    dw = theta_d[:, : w0.shape[1]]
    db = theta_d[:, -1] if has_bias else np.zeros(da)
    fid_term = float(np.sum((ht @ theta_d.T) ** 2))
    if not post.get("passed", False):
        warnings.warn(
            f"QP repair: the real-model post-check failed after {rounds + 1} rounds "
            f"(max residual {post.get('max_residual')}); the result is NOT verified",
            RuntimeWarning,
            stacklevel=2,
        )
    info: dict[str, Any] = {
        "status": status,
        "solver": solver_used,
        "solver_attempts": attempts,
        "objective": float(np.sum(dw**2) + np.sum(db**2) + fidelity * fid_term),
        "dW_norm": float(np.linalg.norm(dw)),
        "db_norm": float(np.linalg.norm(db)),
        "dtheta_norm": float(np.sqrt(np.sum(dw**2) + np.sum(db**2))),
        "fidelity_term": fid_term,
        "iterations": len(info_sizes),
        "relinearizations": rounds,
        "active_set_sizes": info_sizes,
        "working_samples": info_samples,
        "basis_dims": info_basis,
        "rows_total": int(n * n_rows),
        "rows_per_sample": int(n_rows),
        "feature_rank": int(phi.shape[1]),
        "uses_predictor": uses_z,
        "exact_linearisation": bool(exact) if uses_z else None,
        "pattern_changes": pattern_changes,
        "guard_max": float(guard.max()) if guard.size else 0.0,
        "post_check": post,
        "timings": {**timings, "total": time.perf_counter() - t_wall0},
        "cpu_seconds": time.process_time() - t_cpu0,
        "torch_threads": torch.get_num_threads(),
        "config": config,
    }
    return QPRepairResult(policy=repaired, info=info)


def _infeasible(
    enc: EncodedRows,
    work: Working,
    rows_i: np.ndarray,
    rows_r: np.ndarray,
    res_lin: np.ndarray,
    res_orig: np.ndarray,
    margin: float,
    chain: list[str],
    time_left: float | None,
    linearised: bool,
    impossible: np.ndarray,
    round_: int,
) -> InfeasibleRepairError:
    if impossible.any():
        # Violated rows the last layer cannot change: their slack is just their violation.
        slack = np.where(impossible, res_lin[rows_i, rows_r] + margin, 0.0)
    else:
        slack = elastic(work, chain, time_left)
    tol = 1e-7 * max(1.0, float(np.abs(work.rhs).max()) if work.rhs.size else 1.0)
    pos = np.nonzero(slack > tol)[0]
    pos = pos[np.argsort(-slack[pos], kind="stable")]
    rows: list[dict[str, Any]] = []
    by: dict[str, dict[str, Any]] = {}
    samples_by: dict[str, set[int]] = {}
    for k in pos:
        i, r = int(rows_i[k]), int(rows_r[k])
        cname = enc.names[int(enc.constraint[r])]
        labels = enc.labels[int(enc.constraint[r])]
        kk = int(enc.instance[r])
        rows.append({
            "sample": i,
            "constraint": cname,
            "instance": labels[kk] if kk < len(labels) else f"k={kk}",
            "piece": int(enc.piece[r]),
            "slack": float(slack[k]),
            "residual_original": float(res_orig[i, r]),
        })
        d = by.setdefault(cname, {"rows": 0, "samples": 0, "total_slack": 0.0, "max_slack": 0.0})
        d["rows"] += 1
        d["total_slack"] += float(slack[k])
        d["max_slack"] = max(d["max_slack"], float(slack[k]))
        samples_by.setdefault(cname, set()).add(i)
    for cname, ss in samples_by.items():
        by[cname]["samples"] = len(ss)
    report = ConflictReport(
        rows=rows,
        by_constraint=by,
        total_slack=float(slack[pos].sum()),
        rows_considered=int(rows_i.size),
        samples_considered=int(np.unique(rows_i).size),
        linearised=linearised,
        unchangeable=int(impossible.sum()),
        round=round_,
    )
    return InfeasibleRepairError(f"{report}", report)
