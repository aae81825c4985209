"""Solving the repair QPs with cvxpy: the solver fallback chain, the working set of active rows
(with a row basis so that duplicate rows do not make the KKT system singular) and the elastic
LP behind the infeasibility report."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from sarpdsl.errors import RepairError
from sarpdsl.stdout import stdout_to_stderr

__all__ = ["DEFAULT_SOLVERS", "solver_chain", "solver_kwargs", "Solve", "run_chain", "Working", "row_basis",
           "build_working", "solve_working", "elastic"]

DEFAULT_SOLVERS = ("CLARABEL", "OSQP", "SCS")



def solver_chain(solver: str | Sequence[str] | None) -> list[str]:
    import cvxpy as cp

    installed = set(cp.installed_solvers())
    if solver is None:
        first: list[str] = []
    elif isinstance(solver, str):
        first = [solver.upper()]
    else:
        first = [str(x).upper() for x in solver]
    for name in first:
        if name not in installed:
            raise RepairError(f"QP solver {name!r} is not installed; installed solvers: {sorted(installed)}")
    chain = first + [x for x in DEFAULT_SOLVERS if x not in first and x in installed]
    if not chain:
        raise RepairError(f"no QP solver available (need one of {DEFAULT_SOLVERS}); install clarabel")
    return chain


def solver_kwargs(name: str, time_left: float | None) -> dict[str, Any]:
    if name == "CLARABEL":
        # qdldl: on these KKT systems (diagonal P, rows dense in y) it beats the "auto" choice (faer) by 3-4x.
        kw: dict[str, Any] = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 300,
                              "direct_solve_method": "qdldl"}
        if time_left is not None:
            kw["time_limit"] = max(time_left, 1.0)
        return kw
    if name == "OSQP":
        kw = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 200_000, "polishing": True}
        if time_left is not None:
            kw["time_limit"] = max(time_left, 1.0)
        return kw
    if name == "SCS":
        kw = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200_000}
        if time_left is not None:
            kw["time_limit_secs"] = max(time_left, 1.0)
        return kw
    return {}


@dataclass
class Solve:
    y: np.ndarray | None
    status: str  # "optimal" | "infeasible"
    solver: str
    attempts: list[dict[str, Any]]
    seconds: float


def run_chain(build: Any, chain: list[str], time_left: float | None) -> Solve:
    """Solve the cvxpy problem ``build()`` (-> (problem, variable)) with each solver in turn."""
    import cvxpy as cp

    attempts: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    infeasible_by: str | None = None
    for name in chain:
        prob, var = build()
        t1 = time.perf_counter()
        try:
            with stdout_to_stderr():  # solver banners (HiGHS) must not reach stdout
                prob.solve(solver=name, **solver_kwargs(name, time_left))
            status = str(prob.status)
            err = None
        except (cp.error.SolverError, ValueError, ArithmeticError) as exc:
            status, err = "error", f"{type(exc).__name__}: {exc}"
        stats = getattr(prob, "solver_stats", None)
        attempts.append({
            "solver": name, "status": status, "seconds": time.perf_counter() - t1, "error": err,
            "solver_seconds": getattr(stats, "solve_time", None) if stats is not None else None,
            "solver_iterations": getattr(stats, "num_iters", None) if stats is not None else None,
        })
        if status in ("optimal", "optimal_inaccurate") and var.value is not None and np.all(np.isfinite(var.value)):
            return Solve(np.asarray(var.value, dtype=np.float64), "optimal", name, attempts, time.perf_counter() - t0)
        if status == "infeasible":
            infeasible_by = name
            break  # a certificate of infeasibility; no other solver can do better
    if infeasible_by is not None:
        return Solve(None, "infeasible", infeasible_by, attempts, time.perf_counter() - t0)
    if any(a["status"] == "infeasible_inaccurate" for a in attempts):
        return Solve(None, "infeasible", attempts[-1]["solver"], attempts, time.perf_counter() - t0)
    detail = "; ".join(f"{a['solver']}: {a['status']}" + (f" ({a['error']})" if a["error"] else "") for a in attempts)
    raise RepairError(f"every QP solver failed on the repair problem: {detail}")


@dataclass
class Working:
    """The QP over the working rows, in the coordinates of the working samples' feature span."""

    matrix: sp.csr_matrix  # (A, Da * w)
    rhs: np.ndarray  # (A,)
    basis: np.ndarray  # (r, w): Z = Y basisᵀ
    da: int
    w: int


def row_basis(mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An orthonormal basis of the row space of ``mat`` (n, c): -> (basis (c, w), mat @ basis (n, w)).

    Via the eigendecomposition of the smaller Gram matrix (much faster than an SVD here);
    directions with singular value below 1e-6 of the largest are dropped (they cannot move
    any sample's action appreciably). The columns of ``mat @ basis`` are orthogonal.
    """
    n, c = mat.shape
    if n == 0 or not np.any(mat):
        return np.zeros((c, 0)), np.zeros((n, 0))
    if n >= c:
        lam, vec = np.linalg.eigh(mat.T @ mat)
        keep = lam > lam[-1] * 1e-12
        basis = vec[:, keep]
    else:
        lam, vec = np.linalg.eigh(mat @ mat.T)
        keep = lam > lam[-1] * 1e-12
        basis = (mat.T @ vec[:, keep]) / np.sqrt(lam[keep])[None, :]
    return basis, mat @ basis


def build_working(
    rows_i: np.ndarray, rows_r: np.ndarray, g: np.ndarray, rhs: np.ndarray, phi: np.ndarray
) -> Working:
    """Rows (i, r): ``g[i, r] · (Y ψ_i) <= rhs``, with ψ_i the coordinates of φ_i in the working span."""
    samples, inv = np.unique(rows_i, return_inverse=True)
    basis, psi = row_basis(phi[samples])  # (r, w), (n_w, w)
    w = int(basis.shape[1])
    da = int(g.shape[-1])
    gw = g[rows_i, rows_r]  # (A, Da)
    nz_a, nz_j = np.nonzero(gw)
    if w == 0 or nz_a.size == 0:
        matrix = sp.csr_matrix((rows_i.size, max(da * w, 1)))
        return Working(matrix, rhs, basis, da, w)
    rows = np.repeat(nz_a, w)
    cols = (nz_j[:, None] * w + np.arange(w)[None, :]).reshape(-1)
    vals = (gw[nz_a, nz_j][:, None] * psi[inv[nz_a]]).reshape(-1)
    matrix = sp.csr_matrix((vals, (rows, cols)), shape=(rows_i.size, da * w))
    return Working(matrix, rhs, basis, da, w)


def solve_working(work: Working, chain: list[str], time_left: float | None) -> Solve:
    import cvxpy as cp

    def build() -> tuple[Any, Any]:
        y = cp.Variable(work.matrix.shape[1])
        return cp.Problem(cp.Minimize(cp.sum_squares(y)), [work.matrix @ y <= work.rhs]), y

    return run_chain(build, chain, time_left)


def elastic(work: Working, chain: list[str], time_left: float | None) -> np.ndarray:
    """Minimum total slack t >= 0 with ``M y <= rhs + t``; -> t (A,)."""
    import cvxpy as cp

    holder: dict[str, Any] = {}

    def build() -> tuple[Any, Any]:
        y = cp.Variable(work.matrix.shape[1])
        t = cp.Variable(work.rhs.size, nonneg=True)
        holder["t"] = t
        return cp.Problem(cp.Minimize(cp.sum(t)), [work.matrix @ y - t <= work.rhs]), y

    out = run_chain(build, chain, time_left)
    if out.status != "optimal" or holder["t"].value is None:
        raise RepairError("the elastic (slack) problem for the infeasibility report could not be solved")
    return np.maximum(np.asarray(holder["t"].value, dtype=np.float64), 0.0)
