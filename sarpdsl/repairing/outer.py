"""The augmented-Lagrangian outer loop behind `sarpdsl.repairing.sarp.repair` (the paper's Algorithm 1).

For a repair set of states ``s_i`` (N, Ds), the repaired policy π_θ is trained on minibatches
B with the loss

    L_B(θ) + Σ_j λ_j · v̄_j + (μ/2) · mean_{i∈B} Σ_j w_j² v_ij²

* ``j`` runs over the C_total *scalar constraint instances* (constraint c expanded to K_c
  scalars, e.g. 4 sensors × 30 steps); one multiplier λ_j per instance (not per sample:
  per-sample multipliers cannot generalise to unseen states);
* ``v_ij = w_j · relu(r_j(x_i) + margin)`` with ``x_i = [s_i, π_θ(s_i), f(s_i, π_θ(s_i))]``, r the
  IR residual (holds iff <= 0), w_j the constraint's weight; ``v̄_j = mean_{i∈B} v_ij``;
* ``L_B = mean_{i∈B} ||π_θ(s_i) - π_orig(s_i)||²`` (+ ``bc_weight`` · mean ||π_θ(s_i) - a*_i||²
  when expert actions a* are given; + ``smooth_weight`` · mean ||Δ_t π_θ(s_i) - Δ_t π_orig(s_i)||²,
  Δ_t the step-to-step difference along the action's declared time axis, which keeps a repaired
  plan as smooth as the original instead of letting it turn jagged to satisfy the constraints).

Two optional terms are scaled by μ like the penalty, so that they keep their weight as μ grows:
``rate_excess_weight`` · (μ/2) · mean Σ_t relu(|Δ_t a_i| - max(|Δ_t a0_i|, rate_excess_floor))²
(a the policy's own plan, before any guard layer; a0 the original policy's: no step may grow
beyond the original's step or the floor, i.e. no more jagged than the original), and, with a
guard layer, ``pre_guard_weight`` · (μ/2) · mean Σ_j (w_j relu(r_j(a_i) + margin_j))² over the
guard's constraints j evaluated on the plan *before* the layer: where the layer's clips saturate
the guarded plan has no gradient, and this term pulls the policy's own plan back inside.

After each outer iteration (``epochs`` passes over the shuffled repair set) the SafetyCheck
evaluates every residual on the whole repair set, then the standard dual ascent
``λ_j ← max(0, λ_j + η · v̄_j)`` (v̄_j now the mean over the whole set) and ``μ ← min(β μ, μ_max)``.
The paper prints the λ update with the opposite sign (and its reference code follows it, which
*lowers* λ while a constraint is violated); this module implements the standard method.
``method="penalty"`` keeps λ ≡ 0 (SARP_penalty).

Generalisation aids (all optional): ``margin`` (train on residual + margin; stop early only when
every repair sample satisfies residual <= tolerance - stop_fraction · margin: a quadratic
penalty converges to its target from outside, so the full margin is approached but rarely met
exactly; the achieved margin is reported), and ``augment="random"|"pgd"``: also
penalise violations at perturbed states s + δ, |δ| <= eps (uniform samples or a few signed-
gradient (PGD) steps towards the worst residual), eps per state dim, by default the spec's
``around samples`` certify domain.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sarpdsl.errors import RepairError
from sarpdsl.interrupts import held_interrupts
from sarpdsl.ir import RepairOptions, SpecIR, TensorDecl
from sarpdsl.networks.compose import joint_forward
from sarpdsl.repairing.checkpoint import load_checkpoint, save_checkpoint
from sarpdsl.repairing.metrics import evaluate, safe_mask
from sarpdsl.repairing.penalty import CompiledPenalty
from sarpdsl.repairing.result import RepairResult, _jsonable, _per_constraint_report
from sarpdsl.repairing.run_state import _config_key, _rng_state

_CHUNK = 8192


def _time_diff_axis(decl: TensorDecl, what: str = "smooth_weight > 0") -> int:
    """The position (0-based, without the batch dim) of ``decl``'s time axis, for Δ_t."""
    if decl.time_axis is None:
        raise RepairError(f"{what} needs a time axis on {decl.role} `{decl.name}`{decl.shape_str()}, "
                          "which declares none")
    ax = decl.axes.index(decl.time_axis)
    if decl.sizes[ax] < 2:
        raise RepairError(f"{what} needs at least 2 steps on {decl.role} `{decl.name}`{decl.shape_str()}")
    return ax


def _time_diff(a: torch.Tensor, decl: TensorDecl) -> torch.Tensor:
    """(N, Da) flat actions -> (N, Da - Da / T) step-to-step differences along the time axis (T steps)."""
    ax = _time_diff_axis(decl) + 1
    return torch.diff(a.reshape(a.shape[0], *decl.sizes), dim=ax).reshape(a.shape[0], -1)


# ----------------------------------------------------------------------------- core pieces


@torch.no_grad()
def _full(spec: SpecIR, pen: CompiledPenalty, policy: nn.Module, predictor: nn.Module | None,
          s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (residuals (N, C_total), actions (N, Da)) on the whole set, in chunks."""
    rs, acts = [], []
    lay = spec.layout
    for i in range(0, s.shape[0], _CHUNK):
        x = joint_forward(lay, policy, predictor, s[i : i + _CHUNK])
        rs.append(pen.residuals(x))
        acts.append(x[:, lay.action_offset : lay.action_offset + lay.action.size])
    return torch.cat(rs), torch.cat(acts)


def _perturb(spec: SpecIR, pen: CompiledPenalty, policy: nn.Module, predictor: nn.Module | None,
             sb: torch.Tensor, eps: torch.Tensor, copies: int, mode: str, steps: int, margin: float | torch.Tensor,
             g: torch.Generator) -> torch.Tensor:
    """Perturbed copies of a minibatch, (copies·B, Ds), every entry within ``sb ± eps``."""
    base = sb.repeat(copies, 1)
    delta = (torch.rand(base.shape, generator=g, dtype=base.dtype) * 2.0 - 1.0) * eps
    if mode == "random":
        return base + delta
    step = 2.5 * eps / steps
    for _ in range(steps):
        sp = (base + delta).requires_grad_(True)
        r = pen.residuals(joint_forward(spec.layout, policy, predictor, sp)) + margin
        (grad,) = torch.autograd.grad(r.amax(dim=1).sum(), sp)
        delta = torch.maximum(torch.minimum(delta + step * grad.sign(), eps), -eps).detach()
    return base + delta


def _run(spec: SpecIR, pen: CompiledPenalty, original: nn.Module, work: nn.Sequential,
         predictor: nn.Module | None, trainable: list[nn.Parameter], s: torch.Tensor,
         a_star: torch.Tensor | None, opts: RepairOptions, config: dict[str, Any], method: str, seed: int,
         bc_weight: float, augment: str, eps: torch.Tensor | None, copies: int, pgd_steps: int,
         progress: bool, ckpt: Path | None, resume: bool, callback: Callable[[dict[str, Any]], None] | None,
         t_wall0: float, t_cpu0: float, targets: torch.Tensor | None = None,
         reference: nn.Module | None = None,
         warm: tuple[dict[str, torch.Tensor], torch.Tensor | None, float | None] | None = None, *,
         n_head: int = 0, guard_cols: torch.Tensor | None = None,
         rate_excess: tuple[float, float] = (0.0, 0.0), rate_excess_target: bool = False,
         pre_guard_weight: float = 0.0, guard: Any = None, rate_weight: float = 0.0,
         rate_perturbed: bool = False) -> RepairResult:
    """``original``: the policy as given (violations_before, metrics); ``reference``: what the
    distance / smoothness terms and the already-safe check compare with (the guarded original
    with a guard layer; default ``original``)."""
    reference = original if reference is None else reference
    n = s.shape[0]
    lay = spec.layout
    weights = pen.weights.to(s.dtype)
    tol = float(opts.tolerance)
    assert pen.margins is not None
    margin = pen.margins.to(s.dtype)  # (C_total,): each column's repair margin, in its constraint's unit
    stop_margin = float(config["stop_fraction"]) * margin
    key = _config_key(config, original, predictor, s, a_star)
    with torch.no_grad():
        r0, a0 = _full(spec, pen, original, predictor, s)
        a_orig = a0  # the original policy's own plans: the rate-excess allowance reads them
        viol0 = int((~safe_mask(r0, tol)).sum())
        if reference is not original:  # r0 / a0: what the repair starts from and stays close to
            r0, a0 = _full(spec, pen, reference, predictor, s)
    if targets is not None:  # witnesses replace π_orig(s) in the distance terms where given
        a0 = torch.where(torch.isfinite(targets), targets, a0)
        if rate_excess_target:  # and the rate-excess allowance reads the plan repair aims at
            a_orig = torch.where(torch.isfinite(targets), targets, a_orig)
    smooth_weight = float(config.get("smooth_weight", 0.0))
    d0 = _time_diff(a0, lay.action) if smooth_weight > 0 else None
    off, da = lay.action_offset, lay.action.size
    head = work[:n_head] if 0 < n_head < len(work) else None  # the policy's own layers (before a guard layer)
    tail = work[n_head:] if head is not None else None
    re_weight, re_floor = rate_excess
    if re_weight > 0:  # each step's allowance: the original plan's |step| there, at least the floor
        allow0 = torch.clamp(_time_diff(a_orig, lay.action).abs(), min=re_floor)
    else:
        allow0 = None

    n_allow = 0 if guard is None else int(guard.n_heads)
    allow_top = None if not n_allow else torch.from_numpy(guard.allowance_max).to(s.dtype)  # (S,), per series

    def forward(sb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, Ds) -> (joint vector (B, D), the policy's own outputs (B, Da + step allowances), before
        any guard layer)."""
        if head is None or tail is None:
            x_ = joint_forward(lay, work, predictor, sb)
            return x_, x_[:, off : off + da]
        a_pre = head(sb)
        a_out = tail(a_pre)
        z = predictor(lay.predictor_inputs(sb, a_out)) if lay.feature is not None and predictor is not None else None
        return lay.joint(sb, a_out, z), a_pre

    def allowance(own: torch.Tensor) -> torch.Tensor:
        """(B, Da + S) -> (B, S): each series' step allowance above the adaptive layer's floor."""
        assert allow_top is not None
        return torch.minimum(torch.relu(own[:, da:]), allow_top)

    allow_need = allow_goal = None
    if rate_weight > 0 and targets is not None and allow_top is not None:  # what each target plan needs above the floor
        chains = torch.from_numpy(guard.chains[guard.rated_chains])  # (S, T)
        t_step = torch.nan_to_num(targets, nan=0.0)[:, chains].diff(dim=2).abs().amax(dim=2)  # (N, S)
        allow_need = torch.isfinite(targets[:, :1]) & (t_step > float(guard.rate_floor_spec))
        allow_goal = torch.minimum(t_step - float(guard.rate_floor), allow_top)
        config["guard_rate_weight_states"] = int(allow_need.any(dim=1).sum())
    kappa = 0.0 if guard is None or not n_allow else float(guard.head_init())

    def allowance_loss(own: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """The allowance supervision (a scalar) on a batch: pulled up to the target's need, else below 0."""
        assert allow_need is not None and allow_goal is not None
        h = own[:, da:]
        up, down = torch.relu(allow_goal[idx] - h) ** 2, torch.relu(h + kappa) ** 2
        return torch.where(allow_need[idx], up, down).sum(dim=1).mean()

    def extra_penalty(x_: torch.Tensor, a_pre: torch.Tensor, allow: torch.Tensor | None) -> torch.Tensor:
        """(B,) the μ-scaled rate-excess and pre-layer guard terms (before the factor μ/2)."""
        out = torch.zeros(x_.shape[0], dtype=x_.dtype)
        a_pre = a_pre[:, :da]
        if allow is not None:
            out = out + re_weight * (torch.relu(_time_diff(a_pre, lay.action).abs() - allow) ** 2).sum(dim=1)
        if guard_cols is not None:
            x_pre = torch.cat([x_[:, :off], a_pre, x_[:, off + da :]], dim=1)
            vg = torch.relu(pen.residuals(x_pre)[:, guard_cols] + margin[guard_cols]) * weights[guard_cols]
            out = out + pre_guard_weight * (vg**2).sum(dim=1)
        return out

    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(trainable, lr=opts.lr)
    lam = torch.zeros(pen.total, dtype=s.dtype)
    mu = float(opts.mu0)
    history: list[dict[str, Any]] = []
    start_iter = 0
    elapsed_before = 0.0
    best_state = {k: v.clone() for k, v in work.state_dict().items()}
    best_key: tuple[float, float, float] = (float((~safe_mask(r0, tol)).sum()),
                                            float((~safe_mask(r0 + stop_margin, tol)).sum()), 0.0)
    best_iter = 0
    stop_reason = ""
    finished = False
    if warm is not None and not (resume and ckpt is not None and ckpt.is_file()):
        try:
            work.load_state_dict(warm[0])
        except RuntimeError as exc:
            raise RepairError(f"warm_start: its policy does not fit the repaired network ({exc})") from exc
        if warm[1] is not None:
            lam = warm[1].to(s.dtype)
        if warm[2] is not None:
            mu = float(warm[2])
        with torch.no_grad():  # the warm start is iterate 0: the result is never worse than it
            rw, aw = _full(spec, pen, work, predictor, s)
        fid_w = float(((aw - a0) ** 2).sum(dim=1).mean())
        if bc_weight > 0 and a_star is not None:
            fid_w += bc_weight * float(((aw - a_star) ** 2).sum(dim=1).mean())
        if d0 is not None:
            fid_w += smooth_weight * float(((_time_diff(aw, lay.action) - d0) ** 2).sum(dim=1).mean())
        best_state = {k: v.clone() for k, v in work.state_dict().items()}
        best_key = (float((~safe_mask(rw, tol)).sum()), float((~safe_mask(rw + stop_margin, tol)).sum()), fid_w)

    if resume and ckpt is not None and ckpt.is_file():
        body = load_checkpoint(ckpt)
        if body.get("config_key") != key:
            raise RepairError(
                f"{ckpt}: the checkpoint belongs to a different repair (spec, models, data or options changed); "
                "delete it or run without resume"
            )
        work.load_state_dict(body["policy"])
        opt.load_state_dict(body["optimizer"])
        lam = body["lam"].to(s.dtype)
        mu = float(body["mu"])
        history = json.loads(body["history"])
        start_iter = int(body["iteration"])
        elapsed_before = float(body["elapsed"])
        g.set_state(body["rng"])
        best_state = body["best_state"]
        best_key = tuple(json.loads(body["best_key"]))  # type: ignore[assignment]
        best_iter = int(body["best_iteration"])
        stop_reason = str(body["stop_reason"])
        finished = bool(body["finished"])

    if not history and not finished and bool(safe_mask(r0 + stop_margin, tol).all()):
        stop_reason, finished = "already_safe", True  # nothing to repair: return the original weights

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - t_wall0

    def save(iteration: int) -> None:
        if ckpt is None:
            return
        save_checkpoint(ckpt, {
            "config_key": key, "iteration": iteration,
            "policy": {k: v.detach().clone() for k, v in work.state_dict().items()},
            "optimizer": opt.state_dict(), "lam": lam.clone(), "mu": mu,
            "history": json.dumps(_jsonable(history)), "rng": _rng_state(g), "best_state": best_state,
            "best_key": json.dumps(list(best_key)), "best_iteration": best_iter, "elapsed": elapsed(),
            "stop_reason": stop_reason, "finished": finished,
        })

    bar = None
    if progress and not finished:
        from tqdm import tqdm

        bar = tqdm(total=opts.outer_iterations, initial=start_iter, desc="repair", unit="outer", file=sys.stderr,
                   dynamic_ncols=True, leave=True)
        bar.set_postfix(viol=viol0 if not history else history[-1]["violations"], mu=f"{mu:.3g}")
    use_lambda = method == "sarp"
    interrupted = False
    try:
        k = start_iter
        while not finished and k < opts.outer_iterations:
            out_of_time = False
            work.train()
            if config["reset_optimizer"]:
                # Fresh Adam moments for the new μ: stale second moments from a 5x smaller μ would
                # make the first steps up to 5x too long (the cause of late oscillations).
                opt.state.clear()
            for _epoch in range(opts.epochs):
                perm = torch.randperm(n, generator=g)
                for b0 in range(0, n, opts.batch):
                    idx = perm[b0 : b0 + opts.batch]
                    sb = s[idx]
                    x, a_pre = forward(sb)
                    total_extra = torch.zeros((), dtype=s.dtype)
                    a = x[:, lay.action_offset : lay.action_offset + lay.action.size]
                    extra = extra_penalty(x, a_pre, None if allow0 is None else allow0[idx])
                    loss = ((a - a0[idx]) ** 2).sum(dim=1).mean()
                    if bc_weight > 0 and a_star is not None:
                        loss = loss + bc_weight * ((a - a_star[idx]) ** 2).sum(dim=1).mean()
                    if d0 is not None:
                        loss = loss + smooth_weight * ((_time_diff(a, lay.action) - d0[idx]) ** 2).sum(dim=1).mean()
                    v = torch.relu(pen.residuals(x) + margin) * weights
                    if eps is not None:
                        sp = _perturb(spec, pen, work, predictor, sb, eps, copies, augment, pgd_steps, margin, g)
                        xp, ap_pre = forward(sp)
                        vp = torch.relu(pen.residuals(xp) + margin) * weights
                        allow_p = None
                        if allow0 is not None:
                            with torch.no_grad():
                                allow_p = torch.clamp(_time_diff(original(sp), lay.action).abs(), min=re_floor)
                        extra = torch.cat([extra, extra_penalty(xp, ap_pre, allow_p)])
                        if d0 is not None:
                            # keep the plan smooth at the perturbed states too (they shape the policy there)
                            with torch.no_grad():
                                dp0 = _time_diff(reference(sp), lay.action)
                            ap = xp[:, lay.action_offset : lay.action_offset + lay.action.size]
                            loss = loss + smooth_weight * ((_time_diff(ap, lay.action) - dp0) ** 2).sum(dim=1).mean()
                        v = torch.cat([v, vp], dim=0)
                        if allow_need is not None and rate_perturbed:  # each copy inherits its source's need
                            total_extra = total_extra + 0.5 * mu * rate_weight * allowance_loss(ap_pre, idx.repeat(copies))
                    total = loss + 0.5 * mu * ((v**2).sum(dim=1).mean() + extra.mean())
                    if allow_need is not None:  # scaled by μ like a constraint: the pressure penalty cannot drown it
                        total = total + 0.5 * mu * rate_weight * allowance_loss(a_pre, idx) + total_extra
                    if use_lambda:
                        total = total + (lam * v.mean(dim=0)).sum()
                    opt.zero_grad(set_to_none=True)
                    total.backward()
                    opt.step()
                    if opts.time_budget > 0 and elapsed() > opts.time_budget:
                        out_of_time = True
                        break
                if out_of_time:
                    break
            work.eval()
            # SafetyCheck on the whole repair set, then the multiplier and penalty updates.
            r, a_full = _full(spec, pen, work, predictor, s)
            ok = safe_mask(r, tol)
            ok_margin = safe_mask(r + margin, tol)
            ok_stop = safe_mask(r + stop_margin, tol)
            vbar = torch.relu(r + margin) * weights
            fid = float(((a_full - a0) ** 2).sum(dim=1).mean())
            if bc_weight > 0 and a_star is not None:
                fid += bc_weight * float(((a_full - a_star) ** 2).sum(dim=1).mean())
            if d0 is not None:
                fid += smooth_weight * float(((_time_diff(a_full, lay.action) - d0) ** 2).sum(dim=1).mean())
            pen_val = float(0.5 * mu * (vbar**2).sum(dim=1).mean() + ((lam * vbar.mean(dim=0)).sum() if use_lambda else 0.0))
            k += 1
            entry: dict[str, Any] = {
                "iteration": k, "epochs": k * opts.epochs, "loss": fid, "penalty": pen_val,
                "violations": int((~ok).sum()), "violating_scalars": int((r > tol).sum()),
                "margin_violations": int((~ok_margin).sum()), "stop_violations": int((~ok_stop).sum()),
                "achieved_margin": float(tol - r.max()),
                "max_residual": float(r.max()), "lambda_max": float(lam.max()) if lam.numel() else 0.0,
                "lambda_mean": float(lam.mean()) if lam.numel() else 0.0, "mu": mu, "time": elapsed(),
                "safe": bool(ok.all()), "margin_reached": bool(ok_margin.all()),
                "margin_violations_by": {name: int((r[:, sl] + margin[sl] > tol).any(dim=1).sum())
                                         for name, sl in pen.slices.items()},
            }
            if head is not None or allow0 is not None:
                with torch.no_grad():
                    a_own = torch.cat([(head if head is not None else work)(s[i : i + _CHUNK]) for i in range(0, n, _CHUNK)])
                if guard is not None:  # where the layer clips, the guarded plan carries no gradient
                    entry["pre_guard_outside"] = int((~torch.from_numpy(guard.inside(a_own[:, :da], spec=False))).sum())
                if n_allow:
                    above = float(guard.rate_floor_spec - guard.rate_floor)  # a limit above the floor as given
                    entry["rate_allowance_states"] = int((allowance(a_own) > above).any(dim=1).sum())
                if allow0 is not None:
                    excess = torch.relu(_time_diff(a_own[:, :da], lay.action).abs() - allow0)
                    entry["rate_excess_states"] = int((excess > 1e-6).any(dim=1).sum())
                    entry["rate_excess_max"] = float(excess.max()) if excess.numel() else 0.0
            history.append(entry)
            cand = (float(entry["violations"]), float(entry["stop_violations"]), fid)
            if cand < best_key:
                best_key, best_iter = cand, k
                best_state = {kk: vv.detach().clone() for kk, vv in work.state_dict().items()}
            if use_lambda:
                lam = torch.clamp(lam + opts.eta * vbar.mean(dim=0), min=0.0)
            if entry["mu"] >= opts.mu_max and config["cap_lr_decay"] < 1.0:
                # μ is capped: only a smaller step stops boundary samples flipping back and forth.
                for group in opt.param_groups:
                    group["lr"] *= config["cap_lr_decay"]
            mu = min(opts.beta * mu, opts.mu_max)
            if bool(ok_stop.all()):
                stop_reason, finished = "safety_check_passed", True
            elif out_of_time or (opts.time_budget > 0 and elapsed() > opts.time_budget):
                stop_reason, finished = "time_budget", True
            elif k >= opts.outer_iterations:
                stop_reason, finished = "outer_iterations", True
            save(k)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(viol=entry["violations"], lam_max=f"{entry['lambda_max']:.3g}",
                                lam_mean=f"{entry['lambda_mean']:.3g}", mu=f"{mu:.3g}")
            if callback is not None:
                callback(dict(entry))
    except KeyboardInterrupt:
        interrupted = True
        stop_reason = "interrupted"
    finally:
        if bar is not None:
            bar.close()

    # A Ctrl-C from here on would lose the finished result: defer it and report interrupted.
    with held_interrupts() as late_sigint:  # Ctrl-C, or a SIGTERM the CLI turns into one
        work.load_state_dict(best_state)
        work.eval()
        for p in work.parameters():
            p.requires_grad_(False)
        r_best, _ = _full(spec, pen, work, predictor, s)
        ok_best = safe_mask(r_best, tol)
        metrics = evaluate(spec, original, work, predictor, s, expert_actions=a_star, tolerance=tol)
    interrupted = interrupted or bool(late_sigint)  # stop_reason still says how the loop ended
    lam_by = {name: lam[sl].tolist() for name, sl in pen.slices.items()}
    per_constraint = _per_constraint_report(pen, r_best, tol)
    return RepairResult(
        policy=work, original_policy=original, history=history, metrics=metrics, config=config,
        safe=bool(ok_best.all()), interrupted=interrupted, method=method, tolerance=tol, margin=float(opts.margin),
        margin_reached=bool(safe_mask(r_best + margin, tol).all()), stop_reason=stop_reason or "outer_iterations",
        best_iteration=best_iter, violations_before=viol0, violations_after=int((~ok_best).sum()),
        max_residual_after=float(r_best.max()) if r_best.numel() else None,
        achieved_margin=float(tol - r_best.max()) if r_best.numel() else None, lambdas=lam_by, mu=mu,
        elapsed=elapsed(), cpu_time=time.process_time() - t_cpu0,
        info={"constraint_columns": pen.total, "checkpoint": None if ckpt is None else str(ckpt),
              "resumed_from_iteration": start_iter if resume else None},
        per_constraint=per_constraint,
    )
