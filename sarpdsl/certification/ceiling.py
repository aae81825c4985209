"""The feasibility ceiling: per state, is there ANY admissible action that satisfies the spec?

`feasibility(spec, predictor, states, ...)` searches directly over actions, state by state,
for a *witness*: an action ``a`` with every residual of ``x = [s, a, f(g(s, a))]`` <= tolerance.
No policy can be safe at a state through this predictor where no admissible action is, so
the share of states with a witness bounds what any repair can reach (on those states).

Search: projected gradient (Adam on ``sum_j w_j relu(r_j + aim)`` over the constraints that
are not projected), from ``restarts`` starting points per state: π(s) (when a policy is given),
the expert action (when given) and random admissible actions. Action-only constraints that
are polyhedral -- boxes ``lo <= a <= hi``, rate limits ``|a_{t+1} - a_t| <= r``, any affine
``g·a <= h`` or ``|g·a + c| <= h`` -- are not penalised but enforced by the Euclidean
projection onto their intersection ``P = {a : G a <= h}``, computed by projected gradient
ascent on the dual (FISTA; warm-started during the search, run to a KKT check at the end).
Every reported witness is re-checked on the real models and the spec's own residuals;
a state without one is "no witness found after R restarts", which is an *upper bound* on
what repair can reach there, not a proof. A state is "proven_infeasible" only when a sound
bound (the certification compiler + CROWN backend) shows that some residual is > tolerance
for every action in the box hull of ``P`` (a superset of the admissible actions), bisected
into at most ``proof_boxes`` boxes (a residual may differ from box to box).
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import DataError, RepairError, check_seed
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Layout, Linear, Reduce, SpecIR, TensorDecl
from sarpdsl.repairing.guard_layer import constraint_rows
from sarpdsl.repairing.metrics import as_tensor
from sarpdsl.repairing.penalty import compile_penalty, per_constraint_values

__all__ = ["ActionPolytope", "FeasibilityResult", "action_polytope", "feasibility"]

_SHRINK = 1e-6  # project onto {G a <= h - shrink}: a converged projection is then strictly admissible
# a proof needs lower bound > tolerance + slack·(1 + |bound|): the bounds are float64 maths on the
# models' weights, the models run in float32 (rounding of order 1e-7 relative per layer)
_PROOF_SLACK = 1e-4


# ----------------------------------------------------------------------------- action polytope


@dataclass(frozen=True, eq=False)
class ActionPolytope:
    """``P = {a : G a <= h}``, a (Da,) the flat action; G (M, Da), h (M,) float64.

    ``names``: the constraints P encodes exactly; ``lower``/``upper`` (Da,): the box hull of the
    single-entry rows (±inf where a coordinate has none).
    """

    G: torch.Tensor
    h: torch.Tensor
    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray

    @property
    def rows(self) -> int:
        return int(self.G.shape[0])

    @property
    def bounded(self) -> bool:
        return bool(np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper)))

    def violation(self, a: torch.Tensor) -> torch.Tensor:
        """a (B, Da) -> (B,) max_i (G a - h)_i (<= 0 iff a is in P; -inf without rows)."""
        if self.rows == 0:
            return torch.full((a.shape[0],), -math.inf, dtype=a.dtype)
        return (a.to(self.G.dtype) @ self.G.T - self.h).amax(dim=1).to(a.dtype)

    def project(self, y: torch.Tensor, lam: torch.Tensor | None = None, *, iterations: int = 2000,
                tol: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Euclidean projection of each row of y (B, Da) onto ``{G a <= h - shrink}``.

        Dual: maximise ``-½||Gᵀλ||² + λᵀ(G y - h')`` over λ >= 0 (FISTA, warm start ``lam`` (B, M));
        the primal point is ``a = y - Gᵀλ``. Stops when every row passes the KKT check (primal
        violation <= tol, complementary slackness |λ_i (G a - h')_i| <= tol·(1 + |h'_i|)).
        -> (a (B, Da) in y's dtype, λ (B, M), converged (B,) bool).
        """
        if self.rows == 0:
            return y.clone(), torch.zeros((y.shape[0], 0), dtype=torch.float64), torch.ones(y.shape[0], dtype=torch.bool)
        G, h = self.G, self.h - _SHRINK * (1.0 + self.h.abs())
        yy = y.detach().to(torch.float64)
        step = 1.0 / self._lipschitz
        lam = torch.zeros((y.shape[0], self.rows), dtype=torch.float64) if lam is None else lam.clone()
        z, t = lam.clone(), 1.0
        gy = yy @ G.T - h
        converged = torch.zeros(y.shape[0], dtype=torch.bool)
        for it in range(iterations):
            grad = gy - (z @ G) @ G.T  # = G a(z) - h'
            lam_next = torch.clamp(z + step * grad, min=0.0)
            t_next = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            z = lam_next + ((t - 1.0) / t_next) * (lam_next - lam)
            lam, t = lam_next, t_next
            if it % 25 == 24 or it == iterations - 1:
                slack = gy - (lam @ G) @ G.T
                converged = (slack.amax(dim=1) <= tol) & ((lam * slack).abs() <= tol * (1.0 + h.abs())).all(dim=1)
                if bool(converged.all()):
                    break
        a = yy - lam @ G
        return a.to(y.dtype), lam, converged

    @cached_property
    def _lipschitz(self) -> float:
        gg = self.G @ self.G.T
        return float(torch.linalg.eigvalsh(gg).max().clamp(min=1e-12))


def action_polytope(spec: SpecIR, aims: Mapping[str, float] | None = None) -> tuple[ActionPolytope, tuple[Constraint, ...]]:
    """Split the spec's repair constraints: the polyhedral action-only ones -> `ActionPolytope`;
    the rest (reading the state or the feature, or not polyhedral) are returned to be penalised.

    ``aims`` ({full constraint name: value >= 0}, in the constraint's unit): move those
    constraints' rows inwards by the value (``G a <= h - aim``), e.g. ``{"ankle_rate": 3.5}``
    turns ``|Δankle| <= 8 deg`` into steps of at most 4.5 deg; names of other constraints are ignored.
    """
    lay = spec.layout
    g_rows: list[np.ndarray] = []
    h_rows: list[np.ndarray] = []
    names: list[str] = []
    rest: list[Constraint] = []
    for c in spec.constraints:
        rows = constraint_rows(c, lay)
        if rows is None:
            rest.append(c)
            continue
        g_rows.append(rows[0])
        h_rows.append(rows[1] - float((aims or {}).get(c.name, 0.0)))
        names.append(c.name)
    da = lay.action.size
    G = np.concatenate(g_rows, 0) if g_rows else np.zeros((0, da))
    h = np.concatenate(h_rows, 0) if h_rows else np.zeros(0)
    keep = np.any(G != 0, axis=1)
    if np.any(~keep & (h < 0)):
        raise RepairError("the spec's action constraints are contradictory (a row 0 <= h with h < 0)")
    G, h = G[keep], h[keep]
    lower, upper = np.full(da, -np.inf), np.full(da, np.inf)
    for gi, hi in zip(G, h):
        nz = np.flatnonzero(gi)
        if nz.size == 1:
            j = int(nz[0])
            if gi[j] > 0:
                upper[j] = min(upper[j], hi / gi[j])
            else:
                lower[j] = max(lower[j], hi / gi[j])
    if np.any(lower > upper):
        raise RepairError("the spec's action box is empty (a lower bound above an upper bound)" if not aims else
                          f"the aims {dict(aims)} leave the action box empty (a lower bound above an upper bound)")
    poly = ActionPolytope(torch.from_numpy(G.astype(np.float64)), torch.from_numpy(h.astype(np.float64)), tuple(names),
                          lower, upper)
    return poly, tuple(rest)


# ----------------------------------------------------------------------------- result


@dataclass
class FeasibilityResult:
    """The outcome of `feasibility` over N states.

    Per state (arrays of length N): ``status`` in {"witness", "no_witness", "proven_infeasible"};
    ``best_residual``: the lowest max-over-all-constraint-residuals found (<= tolerance iff a
    witness was found); ``best_action`` (N, Da): the action attaining it; ``witness`` (N, Da):
    the same where it is a witness, NaN rows elsewhere; ``violated[i]``: constraints with
    residual > tolerance at ``best_action[i]``; ``binding[i]``: constraints within
    ``binding_tol`` of their limit there. ``projected``: constraints enforced by projection;
    ``penalised``: the others. ``info``: restarts, steps, seed, timing, projection and proof details.
    """

    status: np.ndarray
    best_residual: np.ndarray
    best_action: np.ndarray
    witness: np.ndarray
    violated: list[list[str]]
    binding: list[list[str]]
    projected: tuple[str, ...]
    penalised: tuple[str, ...]
    tolerance: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.status.shape[0])

    @property
    def witnessed(self) -> np.ndarray:
        """(N,) bool: a witness was found."""
        return self.status == "witness"

    @property
    def witnessed_pct(self) -> float:
        return 100.0 * float(self.witnessed.mean()) if self.n else 0.0

    def no_witness(self) -> np.ndarray:
        """Indices of the states without a witness (including the proven infeasible ones)."""
        return np.flatnonzero(~self.witnessed)

    def proven_infeasible(self) -> np.ndarray:
        return np.flatnonzero(self.status == "proven_infeasible")

    def repair_targets(self, mask: Any = None) -> np.ndarray:
        """(N, Da) witnesses as `repair(..., targets=)`: NaN rows where there is none or ``mask`` (N,) is False."""
        t = self.witness.copy()
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            if m.shape != (self.n,):
                raise DataError(f"mask has shape {m.shape}, expected ({self.n},)")
            t[~m] = np.nan
        return t

    def summary(self) -> dict[str, Any]:
        n_pi = int((self.status == "proven_infeasible").sum())
        return {
            "n": self.n,
            "witnessed": int(self.witnessed.sum()),
            "witnessed_pct": self.witnessed_pct,
            "no_witness": int(self.n - self.witnessed.sum()),
            "proven_infeasible": n_pi,
            "tolerance": self.tolerance,
            "statement": self.statement(),
        }

    def statement(self) -> str:
        """The plain-words verdict, saying what each count means."""
        nw = int(self.n - self.witnessed.sum())
        n_pi = int((self.status == "proven_infeasible").sum())
        r = self.info.get("restarts")
        text = (f"{int(self.witnessed.sum())} of {self.n} states ({self.witnessed_pct:.1f}%) have an admissible action "
                f"that satisfies every constraint according to the predictor (a witness)")
        if nw:
            text += (f"; {nw} have no witness after {r} restarts: at those states no policy is known to be safe "
                     "through this predictor, which bounds what repair can reach (not a proof of infeasibility")
            text += f"), {n_pi} of them proven infeasible" if n_pi else ")"
        return text

    def to_json(self) -> dict[str, Any]:
        def fin(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            "summary": self.summary(),
            "projected_constraints": list(self.projected),
            "penalised_constraints": list(self.penalised),
            "states": [
                {
                    "index": i,
                    "status": str(self.status[i]),
                    "best_residual": fin(float(self.best_residual[i])),
                    "violated": self.violated[i],
                    "binding": self.binding[i],
                    "witness": None if not self.witnessed[i] else [float(v) for v in self.witness[i]],
                }
                for i in range(self.n)
            ],
            "info": self.info,
        }


# ----------------------------------------------------------------------------- search


def _residuals_of(spec: SpecIR, pen: Any, predictor: nn.Module | None, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    lay = spec.layout
    z = predictor(lay.predictor_inputs(s, a)) if lay.has_predictor and predictor is not None else None
    return pen.residuals(lay.joint(s, a, z))


def feasibility(
    spec: SpecIR | str,
    predictor: nn.Module | None,
    states: Any,
    *,
    policy: nn.Module | None = None,
    expert_actions: Any = None,
    restarts: int = 8,
    steps: int = 200,
    lr: float | None = None,
    aim: float = 1e-3,
    aims: Mapping[str, float] | None = None,
    seed: int = 0,
    time_budget: float | None = None,
    progress: bool = False,
    tolerance: float = 0.0,
    binding_tol: float = 1e-3,
    prove: bool = True,
    proof_boxes: int = 64,
    proof_time: float = 30.0,
    weights: Mapping[str, float] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
) -> FeasibilityResult:
    """Search, for each state, an admissible action satisfying the spec through ``predictor``.

    spec: a `SpecIR` or ``.sarp`` path; predictor: (N, P) -> (N, Dz) or None for action-only
    specs; states (N, Ds); policy: (N, Ds) -> (N, Da), its π(s) is one starting point;
    expert_actions (N, Da): another. ``restarts`` starting points per state in all (π(s),
    the expert action, then random admissible actions: uniform in the action box hull, then
    projected; without a box, Gaussian around the other starts); ``steps`` Adam steps each,
    learning rate ``lr`` (default 2% of the box width, else 0.05). ``aim`` (>= 0): the search
    minimises ``sum_j w_j relu(r_j + aim_j)`` so that it ends slightly inside; ``aims``
    ({constraint or declaration name: value >= 0}, in the constraint's unit) sets it per
    constraint, e.g. ``aims={"pressure_limit": 1.0}`` for witnesses with room to spare (a
    witness still only needs residual <= tolerance); on a projected constraint the aim shrinks
    the admissible set itself (``{"ankle_rate": 3.5}``: steps of at most 4.5 deg under an 8 deg
    limit), so every witness found keeps it. A state's search
    stops at its first witness. ``time_budget`` (s): stop starting new restarts after it.
    ``prove``: try to prove the remaining states infeasible (needs the certify extra): CROWN
    bounds over the box hull of the admissible actions, bisected into at most ``proof_boxes``
    boxes per state; a state is proven when some residual is > tolerance on each box. The
    bisection stops after ``proof_time`` seconds (the states still open are then not proven).
    ``checkpoint``: a file written atomically after every restart; ``resume=True`` continues
    after the last completed restart (a checkpoint of another search is refused).
    Returns a `FeasibilityResult`; its ``witness`` rows are verified with the real models.
    """
    t_wall0, t_cpu0 = time.perf_counter(), time.process_time()
    from sarpdsl.language.spec import as_spec

    spec = as_spec(spec)  # a SpecIR, a path or the spec text
    seed = check_seed(seed, RepairError)
    lay = spec.layout
    if not spec.constraints:
        raise RepairError(f"{spec.path}: the spec has no repair constraints, nothing to be feasible for")
    if lay.has_predictor and predictor is None:
        raise RepairError(f"the spec declares a predictive model at {lay.predictor_span}; pass predictor=")
    if not lay.has_predictor and predictor is not None:
        raise RepairError("a predictive model was given, but the spec declares no feature tensor or predictor input")
    for name, v, ok in (("restarts", restarts, restarts >= 1), ("steps", steps, steps >= 0),
                        ("aim", aim, aim >= 0), ("tolerance", tolerance, tolerance >= 0),
                        ("binding_tol", binding_tol, binding_tol >= 0)):
        if not ok or not math.isfinite(float(v)):
            raise RepairError(f"{name} = {v!r} is invalid")
    if lr is not None and not (lr > 0 and math.isfinite(lr)):
        raise RepairError(f"lr must be finite and > 0, got {lr!r}")
    s = as_tensor("states", states, torch.float32)
    lay.check_batch("states", s, lay.state)
    n, da = s.shape[0], lay.action.size
    starts_fixed: list[torch.Tensor] = []
    if policy is not None:
        from sarpdsl.networks.compose import check_models

        check_models(lay, policy, predictor)
        with torch.no_grad():
            starts_fixed.append(policy(s).detach().float())
    if expert_actions is not None:
        ea = as_tensor("expert actions", expert_actions, torch.float32)
        lay.check_batch("expert actions", ea, lay.action)
        if ea.shape[0] != n:
            raise DataError(f"expert actions have {ea.shape[0]} rows, but the states have {n}")
        starts_fixed.append(ea)

    aim_of = per_constraint_values(spec.constraints, aims, "aims", positive=False)  # full names; unknown ones raise
    poly, rest = action_polytope(spec, aim_of)
    rest_names = {c.name for c in rest}
    pen_all = compile_penalty(spec, weights=weights)
    pen_rest = (compile_penalty(spec, names=[c.name for c in rest], weights=weights, default_margin=float(aim),
                                margins={k: v for k, v in aim_of.items() if k in rest_names}) if rest else None)
    w_rest = None if pen_rest is None else pen_rest.weights.float()
    aim_vec = None if pen_rest is None or pen_rest.margins is None else pen_rest.margins.float()
    box_w = poly.upper - poly.lower
    step_lr = float(lr) if lr is not None else (float(0.02 * np.mean(box_w)) if poly.bounded else 0.05)
    g = torch.Generator().manual_seed(int(seed))
    pred_flags = [p.requires_grad for p in predictor.parameters()] if predictor is not None else []
    if predictor is not None:
        predictor.requires_grad_(False)

    best_r = torch.full((n,), math.inf, dtype=torch.float64)
    best_a = torch.zeros((n, da), dtype=torch.float32)
    done = torch.zeros(n, dtype=torch.bool)
    restarts_run = 0
    out_of_time = False
    conv_fail = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=restarts, desc="feasibility", unit="restart", file=sys.stderr, dynamic_ncols=True)

    def evaluate(idx: torch.Tensor, a: torch.Tensor) -> None:
        """Record a candidate a (B, Da) for states idx if it beats their best (real residuals)."""
        with torch.no_grad():
            r = _residuals_of(spec, pen_all, predictor, s[idx], a).double().amax(dim=1)
        better = r < best_r[idx]
        best_r[idx[better]] = r[better]
        best_a[idx[better]] = a[better].float()

    key = _search_key(spec, predictor, s, starts_fixed, [restarts, steps, step_lr, aim, sorted((aims or {}).items()),
                                                       seed, tolerance, sorted((weights or {}).items())])
    k0 = 0
    if resume and checkpoint is None:
        raise RepairError("resume=True needs a checkpoint path")
    if resume and checkpoint is not None and os.path.isfile(checkpoint):
        from sarpdsl.repairing.checkpoint import load_checkpoint

        body = load_checkpoint(checkpoint, "feasibility checkpoint")
        if body.get("search_key") != key:
            raise RepairError(f"{checkpoint}: the checkpoint belongs to a different feasibility search "
                              "(spec, predictor, states or options changed); delete it or run without resume")
        k0, conv_fail = int(body["restart"]), int(body["final_not_converged"])
        best_r, best_a = body["best_r"], body["best_a"]
        g.set_state(body["rng"])
        done = best_r <= tolerance
        restarts_run = k0
        if bar is not None:
            bar.update(k0)

    def save(k_done: int) -> None:
        if checkpoint is None:
            return
        from sarpdsl.repairing.checkpoint import save_checkpoint

        save_checkpoint(checkpoint, {"search_key": key, "restart": k_done, "best_r": best_r.clone(),
                                     "best_a": best_a.clone(), "rng": g.get_state(), "final_not_converged": conv_fail})

    try:
        for k in range(k0, restarts):
            if time_budget is not None and time.perf_counter() - t_wall0 > time_budget:
                out_of_time = True
                break
            idx = torch.nonzero(~done).flatten()
            if idx.numel() == 0:
                break
            if k < len(starts_fixed):
                a0 = starts_fixed[k][idx].clone()
            elif poly.bounded:
                lo = torch.from_numpy(poly.lower).float()
                a0 = lo + torch.from_numpy(box_w).float() * torch.rand((idx.numel(), da), generator=g)
            else:
                base = starts_fixed[k % len(starts_fixed)][idx] if starts_fixed else torch.zeros((idx.numel(), da))
                a0 = base + torch.randn((idx.numel(), da), generator=g)
            a, lam, _ = poly.project(a0, iterations=300)
            evaluate(idx, a.float())
            if pen_rest is not None and aim_vec is not None:  # a start that already meets the aim needs no search
                with torch.no_grad():
                    rr = _residuals_of(spec, pen_rest, predictor, s[idx], a.float())
                open_ = ((rr + aim_vec) > 0).any(dim=1) | (best_r[idx] > tolerance)
            else:
                open_ = best_r[idx] > tolerance
            idx, a, lam = idx[open_], a[open_], lam[open_]
            if idx.numel() == 0:
                done = best_r <= tolerance
                restarts_run = k + 1
                save(k + 1)
                if bar is not None:
                    bar.update(1)
                continue
            a = a.float().requires_grad_(True)
            opt = torch.optim.Adam([a], lr=step_lr)
            assert pen_rest is None or w_rest is not None
            for _ in range(steps if pen_rest is not None else 0):
                r = _residuals_of(spec, pen_rest, predictor, s[idx], a)
                loss = (torch.relu(r + aim_vec) * w_rest).sum()  # type: ignore[operator]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                with torch.no_grad():
                    proj, lam, _ = poly.project(a.detach(), lam, iterations=10)
                    a.copy_(proj)
                if bool((torch.relu(r.detach() + aim_vec).amax(dim=1) == 0).all()):  # type: ignore[operator]
                    break
            with torch.no_grad():
                final, _, conv = poly.project(a.detach(), lam, iterations=3000)
                conv_fail += int((~conv).sum())
                evaluate(idx, final.float())
            done = best_r <= tolerance
            restarts_run = k + 1
            save(k + 1)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(witnessed=f"{100.0 * float(done.double().mean()):.1f}%")
    finally:
        if bar is not None:
            bar.close()
        if predictor is not None:
            for p, flag in zip(predictor.parameters(), pred_flags):
                p.requires_grad_(flag)

    # the verdicts, re-checked once more on the stored float32 actions
    with torch.no_grad():
        r_all = _residuals_of(spec, pen_all, predictor, s, best_a).double()
    best = r_all.amax(dim=1)
    witnessed = best <= tolerance
    status = np.where(witnessed.numpy(), "witness", "no_witness").astype(object)
    violated, binding = [], []
    for i in range(n):
        viol = [nm for nm, sl in pen_all.slices.items() if float(r_all[i, sl].max()) > tolerance]
        bind = [nm for nm, sl in pen_all.slices.items() if float(r_all[i, sl].max()) >= -binding_tol]
        violated.append(viol)
        binding.append(bind)
    proof_info: dict[str, Any] = {"attempted": False}
    if prove and not bool(witnessed.all()):
        proof_info = _prove(spec, predictor, s, ~witnessed, poly, tolerance, status, max(1, int(proof_boxes)),
                            float(proof_time))
    witness = best_a.double().numpy().copy()
    witness[~witnessed.numpy()] = np.nan
    # the aims searched: the penalised constraints' (with the default aim), then the projected ones'
    rest_aims = {} if pen_rest is None or not aims else pen_rest.by_constraint(pen_rest.margins)  # type: ignore[arg-type]
    info = {
        "restarts": int(restarts), "restarts_run": int(restarts_run), "steps": int(steps), "lr": step_lr, "aim": float(aim),
        "aims": None if not aims else rest_aims | {k: v for k, v in aim_of.items() if k in poly.names},
        "seed": int(seed), "time_budget": time_budget, "stopped_by_time_budget": out_of_time,
        "starts": (["policy"] if policy is not None else []) + (["expert"] if expert_actions is not None else [])
        + ["random"] * max(0, restarts - len(starts_fixed)),
        "projection": {"rows": poly.rows, "box_lower": _finite_list(poly.lower), "box_upper": _finite_list(poly.upper),
                       "final_not_converged": int(conv_fail)},
        "proof": proof_info, "wall_s": time.perf_counter() - t_wall0, "cpu_s": time.process_time() - t_cpu0,
        "spec": spec.path,
    }
    return FeasibilityResult(
        status=np.asarray(status, dtype=str), best_residual=best.numpy(), best_action=best_a.double().numpy(),
        witness=witness, violated=violated, binding=binding, projected=poly.names,
        penalised=tuple(c.name for c in rest), tolerance=float(tolerance), info=info,
    )


def _search_key(spec: SpecIR, predictor: nn.Module | None, s: torch.Tensor, starts: list[torch.Tensor],
                options: list[Any]) -> str:
    """A hash of everything a feasibility search depends on (the checkpoint's identity)."""
    from sarpdsl.networks.models import model_hash

    h = hashlib.sha256(spec.source.encode())
    h.update((model_hash(predictor) if predictor is not None else "none").encode())  # type: ignore[arg-type]
    for t in (s, *starts):
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(repr(options).encode())
    return h.hexdigest()


def _finite_list(v: np.ndarray) -> list[float | None]:
    return [float(x) if math.isfinite(float(x)) else None for x in v]


# ----------------------------------------------------------------------------- proofs


def _remap(e: Expr, shift_from: int, by: int) -> Expr:
    """The same expression with every joint index >= shift_from moved up by ``by``."""
    if isinstance(e, Gather):
        idx = np.where(e.index >= shift_from, e.index + by, e.index)
        return Gather(idx, e.label)
    if isinstance(e, Linear):
        return Linear(tuple((c, _remap(t, shift_from, by)) for c, t in e.terms), e.offset)
    if isinstance(e, Abs):
        return Abs(_remap(e.arg, shift_from, by))
    if isinstance(e, Reduce):
        return Reduce(e.op, _remap(e.arg, shift_from, by))
    if isinstance(e, Const):
        return e
    raise RepairError(f"internal: cannot re-index IR atom {type(e).__name__}")


def _prove(spec: SpecIR, predictor: nn.Module | None, s: torch.Tensor, todo: torch.Tensor, poly: ActionPolytope,
           tolerance: float, status: np.ndarray, max_boxes: int = 64, max_time: float = 30.0) -> dict[str, Any]:
    """Mark states "proven_infeasible" where a sound bound shows some residual > tolerance on the whole box.

    The action becomes an input: state' = concat(s, a) (Ds + Da), the "policy" copies a out of it,
    and the certification compiler bounds every negated residual over the box {s} x [lower, upper].
    """
    if not poly.bounded:
        return {"attempted": False, "reason": "the admissible actions have no bounded box hull (no box constraint)"}
    try:
        from sarpdsl.certification.backend import make_backend
        from sarpdsl.certification.compiler import compile_constraints
    except ImportError as exc:  # pragma: no cover - depends on the installation
        return {"attempted": False, "reason": f"certification is not available: {exc}"}
    lay = spec.layout
    ds, da = lay.state.size, lay.action.size
    wide = TensorDecl("state", f"{lay.state.name}+{lay.action.name}", ("i",), (ds + da,), None, lay.state.span)
    lay2 = Layout(wide, lay.action, lay.feature, lay.predictor_input, lay.predictor_span)
    lin = nn.Linear(ds + da, da)
    with torch.no_grad():
        lin.weight.zero_()
        lin.weight[:, ds:] = torch.eye(da)
        lin.bias.zero_()
    copy_a = nn.Sequential(lin)
    negated = [
        Constraint(f"not_{c.name}", Linear(((-1.0, _remap(c.residual, ds + da, da)),)), "<=", 0.0, c.span,
                   labels=c.labels)
        for c in spec.constraints
    ]
    t0 = time.perf_counter()
    method = (f"CROWN over the action box hull (a superset of the admissible actions), bisected up to "
              f"{max_boxes} boxes per state")
    idx = torch.nonzero(todo).numpy().flatten()
    try:
        net = compile_constraints(lay2, copy_a, predictor, negated)
        backend = make_backend("crown")
        sn = s[idx].double().numpy()
        # open boxes: (state row, action lower, action upper); a box is refuted when some residual
        # is > tolerance on all of it; a state is proven when every box of a cover is refuted
        owner = np.arange(idx.size)
        lo = np.broadcast_to(poly.lower, (idx.size, da)).copy()
        hi = np.broadcast_to(poly.upper, (idx.size, da)).copy()
        used = np.ones(idx.size, dtype=np.int64)
        failed = np.zeros(idx.size, dtype=bool)
        timed_out = False
        while owner.size:
            ub = backend.upper(net, np.concatenate([sn[owner], lo], 1), np.concatenate([sn[owner], hi], 1))
            refuted = (ub < -(tolerance + _PROOF_SLACK * (1.0 + np.abs(ub)))).any(axis=1)
            owner, lo, hi = owner[~refuted], lo[~refuted], hi[~refuted]
            over = used[owner] * 2 > max_boxes
            failed[owner[over]] = True
            keep = ~over & ~failed[owner]
            owner, lo, hi = owner[keep], lo[keep], hi[keep]
            if not owner.size:
                break
            if time.perf_counter() - t0 > max_time:  # out of time: what is still open stays unproven
                failed[owner] = True
                timed_out = True
                break
            dim = np.argmax(hi - lo, axis=1)  # bisect the widest action coordinate
            mid = 0.5 * (lo[np.arange(owner.size), dim] + hi[np.arange(owner.size), dim])
            lo2, hi1 = lo.copy(), hi.copy()
            hi1[np.arange(owner.size), dim] = mid
            lo2[np.arange(owner.size), dim] = mid
            np.add.at(used, owner, 1)
            owner, lo, hi = np.concatenate([owner, owner]), np.concatenate([lo, lo2]), np.concatenate([hi1, hi])
    except Exception as exc:  # a model the compiler cannot express: no proof, said so
        return {"attempted": True, "method": method, "error": str(exc)}
    proven = ~failed
    for i in idx[proven]:
        status[i] = "proven_infeasible"
    return {"attempted": True, "method": method, "states": int(idx.size), "proven": int(proven.sum()),
            "stopped_by_proof_time": timed_out, "time_s": time.perf_counter() - t0}
