"""`repair`: SARP (the paper's Algorithm 1) with an augmented Lagrangian, a penalty-only mode and the
provable QP mode; this module checks the options, builds the configuration, the working copy of the
policy (with any guard layer) and the reference, and hands the training to
`sarpdsl.repairing.outer` (the loss, the outer loop and its SafetyCheck are described there).
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import RepairError, check_seed
from sarpdsl.ir import RepairOptions, SpecIR
from sarpdsl.networks.compose import check_models
from sarpdsl.networks.models import model_dtype
from sarpdsl.networks.tracing import as_mlp
from sarpdsl.repairing.guard_layer import DEFAULT_GUARD_SLACK, action_guard, add_rate_heads, guarded_copy, with_guard
from sarpdsl.repairing.inputs import (
    eps_vector,
    linear_layers,
    load_data,
    merged_options,
    repair_tensors,
    select_layers,
    target_tensor,
)
from sarpdsl.repairing.metrics import as_tensor, evaluate, safe_mask
from sarpdsl.repairing.outer import _full, _run, _time_diff_axis
from sarpdsl.repairing.penalty import compile_penalty
from sarpdsl.repairing.result import RepairResult, _jsonable, _per_constraint_report
from sarpdsl.repairing.run_state import _hash_state, _hash_tensor, _warm_state

__all__ = ["RepairResult", "repair", "safety_check", "load_data"]

Method = Literal["sarp", "penalty", "qp"]
_METHODS = ("sarp", "penalty", "qp")
_AUGMENT = ("none", "random", "pgd")


# ----------------------------------------------------------------------------- inputs


def _as_spec(spec: SpecIR | str | os.PathLike[str]) -> SpecIR:
    from sarpdsl.language.spec import as_spec  # the front end; imported lazily (it pulls in lark)

    return as_spec(spec)


def safety_check(
    spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, states: Any, *, tolerance: float = 0.0
) -> dict[str, Any]:
    """SafetyCheck on a set of states (N, Ds): does every sample satisfy every constraint within tolerance?

    -> {"passed", "violations" (samples), "violating_scalars", "max_residual", "n", "tolerance"}.
    """
    spec = _as_spec(spec)
    policy = as_mlp(policy, "policy")
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    check_models(spec.layout, policy, predictor)
    if predictor is not None and model_dtype(predictor) != model_dtype(policy):
        predictor = copy.deepcopy(predictor).to(model_dtype(policy))
    s = as_tensor("states", states, model_dtype(policy))
    spec.layout.check_batch("states", s, spec.layout.state)
    pen = compile_penalty(spec)
    r, _ = _full(spec, pen, policy, predictor, s)
    ok = safe_mask(r, tolerance)
    return {
        "passed": bool(ok.all()),
        "violations": int((~ok).sum()),
        "violating_scalars": int((r > tolerance).sum()),
        "max_residual": float(r.max()) if r.numel() else None,
        "n": int(s.shape[0]),
        "tolerance": float(tolerance),
    }


def repair(
    spec: SpecIR | str | os.PathLike[str],
    policy: nn.Module,
    predictor: nn.Module | None,
    data: Any,
    *,
    method: Method = "sarp",
    seed: int = 0,
    layers: Any = None,
    bc_weight: float = 0.0,
    smooth_weight: float = 0.0,
    augment: str = "none",
    eps: Any = None,
    augment_copies: int = 1,
    pgd_steps: int = 3,
    stop_fraction: float = 0.5,
    reset_optimizer: bool = True,
    cap_lr_decay: float = 1.0,
    progress: bool = True,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
    callback: Callable[[dict[str, Any]], None] | None = None,
    qp_options: Mapping[str, Any] | None = None,
    margins: Mapping[str, float] | None = None,
    weights: Mapping[str, float] | None = None,
    targets: Any = None,
    guard_layer: bool = False,
    guard_slack: float = DEFAULT_GUARD_SLACK,
    guard_margin: bool = False,
    guard_rate_floor: float | None = None,
    guard_rate_weight: float = 0.0,
    guard_rate_perturbed: bool = True,
    guard_rate_init: float | None = None,
    rate_excess_weight: float = 0.0,
    rate_excess_floor: float = 0.0,
    rate_excess_target: bool = False,
    pre_guard_weight: float = 0.0,
    warm_start: Any = None,
    **options: Any,
) -> RepairResult:
    """Repair ``policy`` so that every repair-set state satisfies the spec's repair constraints.

    spec: a `SpecIR`, a path to a ``.sarp`` file or the spec text. policy: an MLP (N, Ds) -> (N, Da), an
    ``nn.Sequential`` or an ``nn.Module`` whose forward chains Linear layers and activations;
    predictor: (N, P) -> (N, Dz) or None when the spec declares none; it is never modified.
    data: states (N, Ds) or a mapping with ``states`` and optionally ``actions`` (N, Da).
    ``options``: any `RepairOptions` field (mu0, beta, eta, mu_max, epochs, outer_iterations,
    lr, batch, tolerance, margin, time_budget), overriding the spec's ``repair { }`` block.
    ``margin`` (an option): train on residual + margin; ``stop_fraction``: stop early once every
    repair sample has residual <= tolerance - stop_fraction · margin. ``augment`` ("none",
    "random", "pgd") with ``eps`` (scalar or (Ds,)), ``augment_copies`` and ``pgd_steps``: also
    penalise perturbed states within s ± eps. ``smooth_weight`` (>= 0; needs an action with a
    time axis): weight of mean ||Δ_t π_θ(s) - Δ_t π_orig(s)||² in the loss. ``reset_optimizer``: fresh Adam moments at every
    outer iteration (μ changes by β between them). ``cap_lr_decay``: once μ has reached
    ``mu_max``, multiply the learning rate by this factor after every outer iteration (1 = off).
    ``checkpoint``: a file written atomically after every outer iteration; ``resume=True``
    continues from it. ``callback(history_entry)`` runs after each outer iteration.
    Ctrl-C returns the best iterate so far with ``interrupted=True``.

    Per constraint (keys: a constraint's name, e.g. ``"speed.2"``, or its declaration's, ``"speed"``,
    which covers every part of a chain; the full name wins; unknown names raise `RepairError`):
    ``margins={"pressure_limit": 2.0}`` (>= 0, in the constraint's unit) overrides the spec's
    ``margin NAME = ...`` and the repair-wide ``margin``; ``weights={"ankle_rate": 2.0}`` (> 0)
    overrides the spec's weights. The SafetyCheck and ``margin_reached`` then use each
    constraint's own margin; ``result.per_constraint`` reports each one.
    ``targets``: (N, Da) actions, one row per repair state, that replace π_orig(s_i) in the
    distance term (and the smoothness term) for the rows that are finite; a row of NaN keeps
    π_orig(s_i). Meant for feasibility witnesses at states where π_orig is unsafe
    (`FeasibilityResult.repair_targets`). Metrics still compare with π_orig.

    ``guard_layer=True`` appends the exact guard layer (`sarpdsl.repairing.guard_layer`) for the
    spec's action-only box and rate constraints to the repaired policy: its actions satisfy those
    constraints by construction (bounds moved inwards by ``guard_slack · (1 + |bound|)`` against
    float32 rounding), ``result.policy`` includes the layer (the model to save, run and certify)
    and the layer's parameters stay fixed; only the policy's own Linear layers are trained
    (``layers`` indexes those). The distance and smoothness terms compare with the guarded
    original policy; E, violations_before and the metrics with the original as given.
    ``config["guard_layer"]`` records which constraints the layer guarantees and its bounds.

    ``warm_start``: the `RepairResult` of an earlier repair of the same policy against the same
    spec (and the same ``guard_layer``), e.g. the previous round of the repair-certify loop on a
    slightly smaller repair set: training starts from its policy, multipliers λ and penalty
    weight μ instead of the original policy with λ = 0, μ = mu0 (the objective is unchanged: the
    distance terms still compare with the original policy). Its policy is iterate 0, so the
    result is never worse on the repair set than the warm start by the best-iterate rule.

    ``guard_margin=True`` (with ``guard_layer``): the layer enforces each constraint it covers at
    that constraint's repair margin (``|Δa| <= 8`` with margin 3: steps of at most 5 deg) instead of
    at the spec's bound, so the margin holds by construction too, for every input.
    ``guard_rate_floor`` (> 0, in the action's unit; with ``guard_layer``): the layer's step limit
    becomes state-dependent, ``floor + clip(h(s), 0, R - floor)`` with R the layer's fixed limit
    (the spec's, less its guard margin) and h one extra output of the policy's last Linear per
    rate-limited series (`guard_layer.add_rate_heads`; it starts just below the floor): repair
    can raise a state's step limit where that lowers its penalty, and R holds by construction.
    ``guard_rate_weight`` (>= 0; needs ``targets``): supervise the allowance outputs from the
    targets, scaled by μ like the constraints (an unscaled weight was drowned by the penalty).
    Where a state's target plan steps beyond the floor (by up to R) its allowance h_s is pulled up
    to reach that step, ``relu(h*_s - h_s)²``; at every other state it is pulled just below
    0, ``relu(h_s + κ)²`` (κ: the allowance's initial value), so the limit stays at the floor where
    no target needs more. Both hinge on h itself, so a state's allowance does not lose its gradient
    when it sits at the floor. ``guard_rate_perturbed`` (default True): the augmented copies of a
    state (``augment``) get its supervision too; False: the nominal states only. The history counts
    ``rate_allowance_states``: repair states whose limit is above the floor. ``guard_rate_init``
    (in the action's unit, <= 0): the allowance outputs' initial value instead of just above 0; below
    0 no constraint gradient reaches an allowance until the supervision lifts it (``guard_rate_weight``).
    ``rate_excess_weight`` (>= 0; needs an action time axis) with ``rate_excess_floor`` (>= 0, in
    the action's unit): penalise, scaled by μ, every step of the policy's own plan (before a guard
    layer) that exceeds both the original plan's step at the same place and the floor, so the
    repaired plan is no more jagged than the original (the guard layer never increases a step).
    ``rate_excess_target=True`` (needs ``targets``): at the states with a target, the allowance reads
    the target's steps instead of the original plan's (no step beyond the plan repair aims at).
    ``pre_guard_weight`` (>= 0; needs ``guard_layer=True``): penalise, scaled by μ, the plan before
    the guard layer for leaving the guard's constraints (with their margins), so the optimiser is
    not blind where the layer's clips saturate. The history then counts ``pre_guard_outside``
    (repair states whose pre-layer plan leaves the layer's bounds) per outer iteration.
    """
    t_wall0, t_cpu0 = time.perf_counter(), time.process_time()
    spec = _as_spec(spec)
    if method not in _METHODS:
        raise RepairError(f"unknown repair method {method!r}; expected one of {', '.join(_METHODS)}")
    if augment not in _AUGMENT:
        raise RepairError(f"unknown augmentation {augment!r}; expected one of {', '.join(_AUGMENT)}")
    if not spec.constraints:
        raise RepairError(f"{spec.path}: the spec has no repair constraints (only monitors?), nothing to repair")
    opts = merged_options(spec.options, options)
    policy = as_mlp(policy, "policy")  # a plain nn.Module chain of layers is traced into nn.Sequential
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    check_models(spec.layout, policy, predictor)
    params0 = list(policy.parameters())
    dtype = params0[0].dtype if params0 else torch.float32
    if predictor is not None and model_dtype(predictor) != dtype:
        predictor = copy.deepcopy(predictor).to(dtype)  # a float32/float64 mix: run both in the policy's dtype
    s, a_star = repair_tensors(spec, data, dtype)
    if bc_weight < 0 or not math.isfinite(bc_weight):
        raise RepairError(f"bc_weight must be finite and >= 0, got {bc_weight!r}")
    if bc_weight > 0 and a_star is None:
        raise RepairError("bc_weight > 0 needs expert actions: pass data={'states': ..., 'actions': ...}")
    if smooth_weight < 0 or not math.isfinite(smooth_weight):
        raise RepairError(f"smooth_weight must be finite and >= 0, got {smooth_weight!r}")
    if smooth_weight > 0:
        _time_diff_axis(spec.layout.action)  # fails early when the action has no time axis
    for name, val in (("rate_excess_weight", rate_excess_weight), ("rate_excess_floor", rate_excess_floor),
                      ("pre_guard_weight", pre_guard_weight)):
        if not (math.isfinite(val) and val >= 0):
            raise RepairError(f"{name} must be finite and >= 0, got {val!r}")
    if rate_excess_weight > 0:
        _time_diff_axis(spec.layout.action, "rate_excess_weight > 0")
    if rate_excess_target and (rate_excess_weight <= 0 or targets is None):
        raise RepairError("rate_excess_target=True needs rate_excess_weight > 0 and targets")
    if pre_guard_weight > 0 and not guard_layer:
        raise RepairError("pre_guard_weight > 0 needs guard_layer=True (it penalises the plan before the layer)")
    if guard_rate_floor is not None and not guard_layer:
        raise RepairError("guard_rate_floor needs guard_layer=True (it sets the guard layer's step limit)")
    if not (math.isfinite(guard_rate_weight) and guard_rate_weight >= 0):
        raise RepairError(f"guard_rate_weight must be finite and >= 0, got {guard_rate_weight!r}")
    if guard_rate_init is not None and (guard_rate_floor is None or not (math.isfinite(guard_rate_init)
                                                                         and guard_rate_init <= 0)):
        raise RepairError(f"guard_rate_init needs guard_rate_floor and must be finite and <= 0, got {guard_rate_init!r}")
    if guard_rate_weight > 0 and (guard_rate_floor is None or targets is None):
        raise RepairError("guard_rate_weight > 0 needs guard_rate_floor and targets (it reads the step allowance "
                          "each target plan needs above the floor)")
    if not 0.0 < cap_lr_decay <= 1.0:
        raise RepairError(f"cap_lr_decay must be in (0, 1], got {cap_lr_decay!r}")
    if not 0.0 <= stop_fraction <= 1.0:
        raise RepairError(f"stop_fraction must be in [0, 1], got {stop_fraction!r}")
    if int(augment_copies) < 1 or int(pgd_steps) < 1:
        raise RepairError("augment_copies and pgd_steps must be >= 1")
    if resume and checkpoint is None:
        raise RepairError("resume=True needs a checkpoint path")
    seed = check_seed(seed, RepairError)
    if not isinstance(policy, nn.Sequential):
        raise RepairError(f"the policy must be an nn.Sequential MLP, got {type(policy).__name__}")
    pen = compile_penalty(spec, default_margin=opts.margin, margins=margins, weights=weights)
    target_t = target_tensor(spec, targets, s)
    guard = None
    if guard_layer:
        if method == "qp":
            raise RepairError("guard_layer=True is not supported with method='qp' (use method='sarp' or 'penalty')")
        floor = None if guard_rate_floor is None else float(guard_rate_floor)
        guard = action_guard(spec, float(guard_slack), rate_floor=floor)
        if guard_margin:  # the layer enforces each guarded constraint at its repair margin
            assert pen.margins is not None
            guard = action_guard(spec, float(guard_slack), rate_floor=floor, margins={
                n: m for n, m in pen.by_constraint(pen.margins).items() if n in guard.names and m > 0})
    elif guard_margin:
        raise RepairError("guard_margin=True needs guard_layer=True")

    config: dict[str, Any] = {
        "method": method,
        "seed": int(seed),
        "options": {f.name: getattr(opts, f.name) for f in fields(opts)},
        "layers": layers if layers is None else [int(i) for i in layers],
        "bc_weight": float(bc_weight),
        "augment": augment,
        "augment_copies": int(augment_copies),
        "pgd_steps": int(pgd_steps),
        "stop_fraction": float(stop_fraction),
        "reset_optimizer": bool(reset_optimizer),
        "cap_lr_decay": float(cap_lr_decay),
        "eps": None if eps is None else np.asarray(eps, dtype=np.float64).tolist(),
        "n_samples": int(s.shape[0]),
        "spec": spec.path,
        "constraints": [c.name for c in spec.constraints],
    }
    if smooth_weight > 0:  # only when used, so that existing checkpoints keep their config key
        config["smooth_weight"] = float(smooth_weight)
    if rate_excess_weight > 0:  # the same
        config["rate_excess"] = {"weight": float(rate_excess_weight), "floor": float(rate_excess_floor)}
        if rate_excess_target:
            config["rate_excess"]["reference"] = "target"
    if pre_guard_weight > 0:
        config["pre_guard_weight"] = float(pre_guard_weight)
    if guard_rate_weight > 0:
        config["guard_rate_weight"] = float(guard_rate_weight)
        if guard_rate_perturbed and augment != "none":
            config["guard_rate_perturbed"] = True
    if guard_rate_init is not None:
        config["guard_rate_init"] = float(guard_rate_init)
    assert pen.margins is not None
    per_margin, per_weight = pen.by_constraint(pen.margins), pen.by_constraint(pen.weights)
    if margins or any(c.repair_margin is not None for c in spec.constraints):
        config["margins"] = per_margin  # only when set, for the same reason
    if weights:
        config["weights"] = per_weight
    if target_t is not None:
        config["targets"] = {"rows": int(torch.isfinite(target_t[:, 0]).sum()), "sha256": _hash_tensor(target_t)}
    if guard is not None:  # only when used, so that existing checkpoints keep their config key
        config["guard_layer"] = guard.to_json()
    warm = None
    if warm_start is not None:  # only when used, so that existing checkpoints keep their config key
        warm = _warm_state(warm_start, pen)
        config["warm_start"] = {"policy": _hash_state(warm[0]), "mu": warm[2],
                                "lambdas": None if warm[1] is None else _hash_tensor(warm[1])}

    if method == "qp":
        if rate_excess_weight > 0:
            raise RepairError("rate_excess_weight is not supported with method='qp' (use method='sarp' or 'penalty')")
        if len(set(per_margin.values())) > 1:
            raise RepairError("method='qp' takes one margin for every constraint; per-constraint margins "
                              f"{per_margin} differ (use method='sarp' or 'penalty')")
        if target_t is not None:
            raise RepairError("method='qp' does not support targets (use method='sarp' or 'penalty')")
        if per_margin:
            opts = replace(opts, margin=next(iter(per_margin.values())))
        return _repair_qp(spec, policy, predictor, s, a_star, opts, config, seed, qp_options, t_wall0, t_cpu0)
    work = copy.deepcopy(policy)
    if guard is not None:  # an adaptive layer reads step allowances from extra outputs of the last Linear
        work = add_rate_heads(work, guard, guard_rate_init)
    lin = linear_layers(work)
    chosen = select_layers(work, layers)  # the policy's own Linear layers (the guard's are appended after)
    config["layers"] = chosen
    reference: nn.Module = policy
    n_head = len(work)  # work[:n_head] is the policy's own plan (before any guard layer)
    if guard is not None:
        work = with_guard(work, guard)
        reference = guarded_copy(policy, guard)
    guard_cols = None
    if guard is not None and pre_guard_weight > 0:
        guard_cols = torch.zeros(pen.total, dtype=torch.bool)
        for name in guard.names:
            guard_cols[pen.slices[name]] = True
    for p in work.parameters():
        p.requires_grad_(False)
    trainable: list[nn.Parameter] = []
    for i in chosen:
        for p in lin[i].parameters():
            p.requires_grad_(True)
            trainable.append(p)
    eps_vec = eps_vector(spec, eps, spec.layout.state.size).to(dtype) if augment != "none" else None
    if eps_vec is not None:
        config["eps"] = eps_vec.tolist()

    pred_flags = [p.requires_grad for p in predictor.parameters()] if predictor is not None else []
    if predictor is not None:
        for p in predictor.parameters():
            p.requires_grad_(False)
    try:
        return _run(spec, pen, policy, work, predictor, trainable, s, a_star, opts, config, method, int(seed),
                    bc_weight, augment, eps_vec, int(augment_copies), int(pgd_steps), progress,
                    None if checkpoint is None else Path(checkpoint), resume, callback, t_wall0, t_cpu0,
                    target_t, reference, warm, n_head=n_head, guard_cols=guard_cols,
                    rate_excess=(float(rate_excess_weight), float(rate_excess_floor)),
                    rate_excess_target=bool(rate_excess_target), pre_guard_weight=float(pre_guard_weight), guard=guard,
                    rate_weight=float(guard_rate_weight), rate_perturbed=bool(guard_rate_perturbed))
    finally:
        if predictor is not None:
            for p, flag in zip(predictor.parameters(), pred_flags):
                p.requires_grad_(flag)


def _repair_qp(spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, s: torch.Tensor,
               a_star: torch.Tensor | None, opts: RepairOptions, config: dict[str, Any], seed: int,
               qp_options: Mapping[str, Any] | None, t_wall0: float, t_cpu0: float) -> RepairResult:
    try:
        from sarpdsl.repairing.qp import qp_repair  # helper module; optional until it lands
    except ImportError as exc:
        raise RepairError(f"method='qp' needs sarpdsl.repairing.qp, which is not available: {exc}") from exc
    kw: dict[str, Any] = {"margin": opts.margin, "seed": seed}
    if opts.time_budget > 0:
        kw["time_limit"] = opts.time_budget
    kw.update(dict(qp_options or {}))
    config["qp_options"] = _jsonable(kw)
    out = qp_repair(spec, policy, predictor, s, **kw)
    repaired = out.policy
    pen = compile_penalty(spec, default_margin=float(opts.margin))
    tol = float(opts.tolerance)
    r0, _ = _full(spec, pen, policy, predictor, s)
    r1, _ = _full(spec, pen, repaired, predictor, s)
    ok1 = safe_mask(r1, tol)
    metrics = evaluate(spec, policy, repaired, predictor, s, expert_actions=a_star, tolerance=tol)
    wall = time.perf_counter() - t_wall0
    n_viol1 = int((~ok1).sum())
    margin_ok = bool(safe_mask(r1 + opts.margin, tol).all())
    entry: dict[str, Any] = {"iteration": 1, "epochs": 0, "loss": None, "penalty": None, "violations": int((~ok1).sum()),
             "violating_scalars": int((r1 > tol).sum()), "margin_violations": int((~safe_mask(r1 + opts.margin, tol)).sum()),
             "max_residual": float(r1.max()), "lambda_max": 0.0, "lambda_mean": 0.0, "mu": 0.0, "time": wall,
             "safe": bool(ok1.all()), "margin_reached": bool(safe_mask(r1 + opts.margin, tol).all())}
    return RepairResult(
        policy=repaired, original_policy=policy, history=[entry], metrics=metrics, config=config,
        safe=bool(ok1.all()), interrupted=False, method="qp", tolerance=tol, margin=float(opts.margin),
        margin_reached=margin_ok, stop_reason="qp_solved", best_iteration=1,
        violations_before=int((~safe_mask(r0, tol)).sum()), violations_after=n_viol1,
        max_residual_after=float(r1.max()), achieved_margin=float(tol - r1.max()), elapsed=wall,
        cpu_time=time.process_time() - t_cpu0,
        info={"qp": _jsonable(dict(getattr(out, "info", {}) or {}))}, per_constraint=_per_constraint_report(pen, r1, tol),
    )
