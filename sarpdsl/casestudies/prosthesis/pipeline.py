"""The prosthesis pipeline: repair, score, certify and replay each case (`run_case`), and the
whole demo (`run_demo`: train, every case, report)."""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.harness import Stopwatch, certify_summary, subsample
from sarpdsl.casestudies.harness import progress as _progress
from sarpdsl.casestudies.prosthesis.data import (
    CERTIFY_EPS_SCALE,
    CHANNELS,
    TUNE_FRAC,
    H,
    Q,
    Walk,
    Windows,
    certify_domains,
    certify_eps,
    head_walk,
    load_walk,
    sensor_noise,
    split_tune_heldout,
    state_eps,
    warp_walk,
    window_walk,
)
from sarpdsl.casestudies.prosthesis.models import TrainConfig, train_models
from sarpdsl.casestudies.prosthesis.replay import PDGains, closed_loop_replay
from sarpdsl.casestudies.prosthesis.report import write_report
from sarpdsl.casestudies.prosthesis.settings import (
    CASE_OBSERVATION,
    CASE_TITLES,
    CASES,
    CERTIFY_SAMPLES,
    CERTIFY_TIME,
    DEFAULT_VARIANT,
    DEMO_WORKERS,
    FEASIBILITY_OPTIONS,
    FEASIBILITY_QUICK,
    GUARD_ANKLE_RANGE,
    GUARD_ANKLE_RATE,
    PAPER_E,
    QUICK_CERTIFY_SAMPLES,
    QUICK_CERTIFY_TIME,
    QUICK_REPAIR,
    VARIANT_SETTINGS,
    CaseSettings,
    check_variant,
    loop_settings,
    spec_path,
)
from sarpdsl.errors import DataError
from sarpdsl.networks.models import model_hash, save_model

__all__ = ["case_signals", "signal_summary", "table_row", "constraint_safe", "witness_search", "witness_scores",
           "run_case", "run_demo", "eval_digest", "EVAL_DIGEST_KEYS",
           "demo_workers"]


def _sig_max(x: np.ndarray) -> np.ndarray:
    return x.max(axis=tuple(range(1, x.ndim)))


@torch.no_grad()
def case_signals(policy: nn.Module, predictor: nn.Module, windows: Windows) -> dict[str, np.ndarray]:
    """Per-window signals for plots: planned ankle (N, 30), predicted forces (N, 30, 4), their
    maxima, and the largest |Δankle| inside each plan (N,)."""
    s = torch.from_numpy(windows.states)
    a = policy(s)
    z = predictor(torch.cat([s, a], dim=1)).numpy().reshape(len(windows), Q, 8)
    an = a.numpy()
    return {
        "ankle": an,
        "forces": z[:, :, 4:],
        "max_force": _sig_max(z[:, :, 4:]),
        "max_rate": np.abs(np.diff(an, axis=1)).max(axis=1),
    }


def signal_summary(sig: dict[str, np.ndarray]) -> dict[str, float]:
    """Open-loop side-effect digest of `case_signals` over the windows: the largest predicted
    force and plan rate, the share (%) of windows whose prediction reaches 50 or whose plan
    changes by more than 5 deg in one step (both constraints are shown for every case), the
    planned ankle range, and the share (%) of windows whose whole plan is inside the guards of
    the guarded specs (ankle within `GUARD_ANKLE_RANGE`, |Δankle| <= `GUARD_ANKLE_RATE`)."""
    lo, hi = GUARD_ANKLE_RANGE
    inside = (sig["ankle"].min(axis=1) >= lo) & (sig["ankle"].max(axis=1) <= hi) & (sig["max_rate"] <= GUARD_ANKLE_RATE)
    return {
        "max_predicted_force": float(sig["max_force"].max()),
        "pct_windows_force_ge_50": 100.0 * float(np.mean(sig["max_force"] >= 50.0)),
        "max_plan_rate": float(sig["max_rate"].max()),
        "pct_windows_plan_rate_gt_5": 100.0 * float(np.mean(sig["max_rate"] > 5.0)),
        "ankle_min": float(sig["ankle"].min()),
        "ankle_max": float(sig["ankle"].max()),
        "pct_windows_inside_guards": 100.0 * float(np.mean(inside)),
    }


def table_row(metrics: dict[str, Any], pressure_metrics: dict[str, Any]) -> dict[str, Any]:
    """The Table II analogue of one case on one split (keys are stable; percentages).

    ``E``, ``safe_pct_before``, ``safe_pct_after``, ``newly_unsafe``, ``RC_action``, ``SE_action``,
    ``SE_state`` come from `sarpdsl.repairing.metrics.evaluate` with the case's own spec; ``RC_pressure``
    is ``RC_signals["pressure"]`` from evaluating the same models with the pressure spec of the
    same observation (so it exists for the action-rate case too).
    """
    return {
        "E": metrics["E"],
        "RC_pressure": pressure_metrics["RC_signals"].get("pressure"),
        "RC_action": metrics["RC_action"],
        "SE_state": metrics["SE_state"],
        "SE_action": metrics["SE_action"],
        "safe_pct_before": metrics["safe_pct_before"],
        "safe_pct_after": metrics["safe_pct_after"],
        "newly_unsafe": metrics["newly_unsafe"],
        "n": metrics["n"],
        "n_unsafe_before": metrics["n_unsafe_before"],
    }




def constraint_safe(spec: Any, policy: nn.Module, predictor: nn.Module, states: np.ndarray) -> dict[str, np.ndarray]:
    """Per repair constraint of ``spec``, which of the (N, Ds) ``states`` satisfy it with the
    policy's plan according to the predictor: {constraint name: (N,) bool, "all": (N,) bool}
    (a chained constraint appears both per part, ``name.1``, and as ``name``)."""
    from sarpdsl.networks.compose import joint_forward
    from sarpdsl.repairing.metrics import safe_mask
    from sarpdsl.repairing.penalty import compile_penalty

    pen = compile_penalty(spec)
    with torch.no_grad():
        x = joint_forward(spec.layout, policy, predictor, torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)))
        r = pen.residuals(x)
    out = {name: safe_mask(r[:, sl], 0.0).numpy() for name, sl in pen.slices.items()}
    for name in list(out):  # a chain `a <= x <= b` compiles to parts `name.1`, `name.2`: also their conjunction
        if "." in name:
            base = name.rsplit(".", 1)[0]
            out[base] = out[name] & out.get(base, np.ones_like(out[name]))
    out["all"] = safe_mask(r, 0.0).numpy()
    return out


def witness_search(spec: Any, predictor: nn.Module, states: np.ndarray, expert_actions: np.ndarray | None,
                   policy: nn.Module, seed: int, quick: bool, aims: dict[str, float] | None = None,
                   options: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Feasibility witnesses (`sarpdsl.feasibility`, with ``aims`` if given; ``options`` override the
    demo's search options outside --quick) at the (M, Ds) ``states``:
    -> (witnessed (M,) bool, witness actions (M, Da) with NaN rows where none was found, summary)."""
    from sarpdsl import feasibility

    da = spec.layout.action.size
    if states.shape[0] == 0:
        return np.zeros(0, dtype=bool), np.zeros((0, da)), {"n": 0}
    res = feasibility(spec, predictor, states, policy=policy, expert_actions=expert_actions, seed=seed, aims=aims,
                      **(FEASIBILITY_QUICK if quick else FEASIBILITY_OPTIONS | (options or {})))
    summary = res.summary() | {"wall_s": res.info.get("wall_s"), "cpu_s": res.info.get("cpu_s")}
    return np.asarray(res.witnessed, dtype=bool), np.asarray(res.witness, dtype=np.float64), summary


def _split_block(spec: Any, pspec: Any, policy: nn.Module, repaired: nn.Module, predictor: nn.Module, w: Windows,
                 witnessed: np.ndarray | None,
                 layer_witnessed: np.ndarray | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Scores of one split: (JSON block, plot arrays). ``witnessed`` (N,) bool: a feasibility
    witness exists at the window's state (None: not searched); ``layer_witnessed`` (N,) bool: a
    witness inside the guard layer's bounds exists (only when the layer enforces margins inside
    the spec's guards): adds ``E_layer_witnessed``, ``layer_witnessed_pct``, ``n_layer_witnessed``."""
    from sarpdsl.repairing.metrics import evaluate

    m = evaluate(spec, policy, repaired, predictor, w.states, w.actions, w.features)
    pm = m if pspec is spec else evaluate(pspec, policy, repaired, predictor, w.states, w.actions, w.features)
    before, after = case_signals(policy, predictor, w), case_signals(repaired, predictor, w)
    block: dict[str, Any] = {
        "n": len(w),
        "table": table_row(m, pm),
        "metrics": m,
        "E": m["E"],
        "signals": {"original": signal_summary(before), "repaired": signal_summary(after)},
    }
    if pspec is not spec:  # the pressure limit alone, for comparison with the paper's E
        block["E_pressure_only"] = pm["E"]
    safe_before = constraint_safe(spec, policy, predictor, w.states)["all"]
    safe_after = constraint_safe(spec, repaired, predictor, w.states)["all"]
    block.update(witness_scores(safe_before, safe_after, witnessed))
    if layer_witnessed is not None:
        lw = witness_scores(safe_before, safe_after, layer_witnessed)
        block.update({"E_layer_witnessed": lw["E_witnessed"], "layer_witnessed_pct": lw["witnessed_pct"],
                      "n_layer_witnessed": lw["n_witnessed"]})
    return block, {"before": before, "after": after}


def switch_usage(spec: Any, primary: nn.Module, fallback: nn.Module, predictor: nn.Module, states: np.ndarray,
                 st: CaseSettings) -> dict[str, float]:
    """Which plan a predictor switch plays at the (N, Ds) ``states``, % of them: the primary's (gate 0), the
    fallback's (gate 1), or a mix on the ramp (`sarpdsl.certification.switch.switch_gate`, float64)."""
    from sarpdsl.certification.switch import switch_gate

    g = switch_gate(spec, primary, fallback, predictor, states, gate_margin=st.switch_margin, ramp=st.switch_ramp)
    n = max(int(g.size), 1)
    return {"primary_pct": 100.0 * float(np.sum(g <= 0.0)) / n, "fallback_pct": 100.0 * float(np.sum(g >= 1.0)) / n,
            "ramp_pct": 100.0 * float(np.sum((g > 0.0) & (g < 1.0))) / n}


def _rows(mask: np.ndarray | None, rows: np.ndarray) -> np.ndarray | None:
    """``mask[rows]`` of an optional per-window array (None stays None)."""
    return None if mask is None else mask[rows]


def witness_scores(safe_before: np.ndarray, safe_after: np.ndarray, witnessed: np.ndarray | None) -> dict[str, Any]:
    """``E_witnessed``: % of the unsafe-before windows *with a witness* that are safe after repair;
    ``witnessed_pct``: % of the unsafe-before windows that have a witness (what any repair can
    reach through this predictor); ``safe_after_unwitnessed_pct``: % of the unsafe-before windows
    *without* a witness that are safe after repair (0 unless the search missed a witness).
    All None when undefined (no unsafe window, or no search)."""
    unsafe = ~safe_before
    out: dict[str, Any] = {"n_unsafe_before": int(unsafe.sum()), "n_witnessed": None, "E_witnessed": None,
                           "witnessed_pct": None, "safe_after_unwitnessed_pct": None}
    if witnessed is None or not unsafe.any():
        return out
    w = unsafe & witnessed
    nw = ~witnessed & unsafe
    out["n_witnessed"] = int(w.sum())
    out["witnessed_pct"] = 100.0 * float(w.sum()) / float(unsafe.sum())
    if w.any():
        out["E_witnessed"] = 100.0 * float((w & safe_after).sum()) / float(w.sum())
    if nw.any():
        out["safe_after_unwitnessed_pct"] = 100.0 * float((nw & safe_after).sum()) / float(nw.sum())
    return out


def run_case(
    case: str,
    policy: nn.Module,
    predictor: nn.Module,
    *,
    seed: int = 0,
    quick: bool = False,
    variant: str = DEFAULT_VARIANT,
    settings: CaseSettings | None = None,
    train_walk: Walk | None = None,
    validation_walk: Walk | None = None,
    eval_walk: Walk | None = None,
    certify_samples: int = 200,
    certify_time_budget: float = 60.0,
    certify_eps8: np.ndarray | None = None,
    certify_eval_original: bool = True,
    do_certify: bool = True,
    do_replay: bool = True,
    do_loop: bool = True,
    do_feasibility: bool = True,
    checkpoint: str | Path | None = None,
    progress: bool = False,
    repair_only: bool = False,
) -> tuple[nn.Sequential, dict[str, Any], dict[str, Any]]:
    """Repair one case on the train split (inside the repair-certify loop) and score it.

    Returns ``(repaired_policy, result, arrays)``: ``result`` is JSON-able (repair and loop
    summaries, metrics on train / validation / its tune and held-out halves / eval, the Table II
    rows, witnessed efficacy, certification digests, closed-loop replay summaries); ``arrays``
    holds numpy signals for the report's plots.
    ``variant``: ``guarded`` (pressure cases repair against the specs with ankle guards) or
    ``paper`` (the unguarded specs). ``do_loop``: run `repair_until_certified` (certify ± eps
    boxes around train states, add counterexamples and violating closed-loop train-walk states,
    repair again) instead of one repair. ``do_feasibility``: search feasibility witnesses for
    the unsafe-before windows (E_witnessed, witnessed_pct).
    ``certify_eps8`` (8,): per-channel box half-width (default `certify_eps` of the train
    split's `sensor_noise`). A Ctrl-C during repair saves the checkpoint and re-raises
    KeyboardInterrupt (rerunning with the same ``checkpoint`` resumes).
    ``certify_eval_original=False`` certifies only the repaired policy around ``eval_walk`` states.
    With ``settings.fallback`` the case is repaired twice and its policy is the two repairs'
    predictor switch (`sarpdsl.certification.switch`; ``result["switch"]`` holds the fallback's repair and
    loop, and each scored split its ``switch_usage``). ``repair_only``: return right after the repair
    (and loop), with only ``repair``, ``loop``, ``guard_layer`` and ``timing`` in the result.
    """
    from sarpdsl.certification.loop import repair_until_certified
    from sarpdsl.certification.switch import predictor_switch
    from sarpdsl.language.spec import load_spec
    from sarpdsl.repairing.sarp import repair

    if case not in CASES:
        raise DataError(f"unknown prosthesis case {case!r}; expected one of {', '.join(CASES)}")
    variant = check_variant(variant)
    obs = CASE_OBSERVATION[case]
    st = settings if settings is not None else VARIANT_SETTINGS[variant][case]
    spec = load_spec(str(spec_path(case, variant)))
    pspec = load_spec(str(spec_path(case if case.startswith("pressure") else "pressure_full", "paper")))
    if pspec.path == spec.path:
        pspec = spec
    tw = train_walk if train_walk is not None else load_walk("train")
    vw = validation_walk if validation_walk is not None else load_walk("validation")
    tr, va = window_walk(tw, obs), window_walk(vw, obs)
    va_tune, va_held = split_tune_heldout(va)
    if not 0.0 <= st.tune_repair_frac <= 1.0:
        raise DataError(f"tune_repair_frac must be in [0, 1], got {st.tune_repair_frac}")
    # the repair walks: train, and (tune_repair_frac) the first part of validation's tuning half;
    # each with its speed / force warps. The held-out half never enters.
    repair_walks = [tw] + ([head_walk(vw, TUNE_FRAC * st.tune_repair_frac)] if st.tune_repair_frac > 0 else [])
    repair_sets = [window_walk(w, obs) for w in repair_walks]
    repair_sets += [window_walk(warp_walk(w, sp, fs), obs) for w in repair_walks for sp, fs in st.warps]
    tune_rows_repaired = repair_walks[1].rows if len(repair_walks) > 1 else 0
    s_rep = np.concatenate([w.states for w in repair_sets])
    a_rep = np.concatenate([w.actions for w in repair_sets])
    kwargs = dict(st.repair)
    if quick:
        kwargs.update(QUICK_REPAIR)
    noise = sensor_noise(tw)
    if kwargs.get("augment", "none") != "none":
        kwargs["eps"] = state_eps(noise, obs, st.augment_eps_scale)
    eps8 = certify_eps(noise) if certify_eps8 is None else np.asarray(certify_eps8, dtype=np.float64)
    cert_doms = certify_domains(spec, eps8, obs)
    timing: dict[str, Any] = {}

    # feasibility at the repair states whose original plan is unsafe: witnesses as repair targets,
    # and (drop_unwitnessed) no repair states where no admissible plan is known to be safe
    targets: np.ndarray | None = None
    if (st.witness_targets or st.drop_unwitnessed) and do_feasibility:
        sw = Stopwatch()
        unsafe_rep = ~constraint_safe(spec, policy, predictor, s_rep)["all"]
        _progress(f"[{case}] feasibility search at {int(unsafe_rep.sum())} unsafe repair states ...", progress)
        wit_rep, acts_rep, summary = witness_search(spec, predictor, s_rep[unsafe_rep], a_rep[unsafe_rep], policy, seed,
                                                    quick)
        if st.target_aims and st.witness_targets:  # targets with room to spare where they exist, else the plain witness
            wit_aim, acts_aim, summary_aim = witness_search(spec, predictor, s_rep[unsafe_rep], a_rep[unsafe_rep], policy,
                                                            seed, quick, aims=dict(st.target_aims),
                                                            options=dict(st.target_search) or None)
            if st.aims_required:  # only states with a witness that keeps the aims are targets (and kept)
                acts_rep, wit_rep = acts_aim, wit_aim
            else:
                acts_rep = np.where(wit_aim[:, None], acts_aim, acts_rep)
                wit_rep = wit_rep | wit_aim
            summary = summary | {"target_aims": dict(st.target_aims), "targets_with_aims": int(wit_aim.sum()),
                                 "aims_search": summary_aim}
        rows = np.flatnonzero(unsafe_rep)[wit_rep]
        if st.witness_targets:
            targets = np.full(a_rep.shape, np.nan)
            targets[rows] = acts_rep[wit_rep]
        keep = np.ones(s_rep.shape[0], dtype=bool)
        if st.drop_unwitnessed:
            keep = ~unsafe_rep
            keep[rows] = True
            s_rep, a_rep = s_rep[keep], a_rep[keep]
            targets = None if targets is None else targets[keep]
        timing["feasibility_repair_set"] = sw.to_json()
        feas_repair = summary | {"targets": int(rows.size) if st.witness_targets else 0,
                                 "dropped_unwitnessed": int((~keep).sum())}
    else:
        feas_repair = None

    ckpt = None if checkpoint is None else Path(checkpoint)
    round_log: list[dict[str, Any]] = []

    def repair_round(spec_: Any, pol: nn.Module, pred: nn.Module | None, data: Any, seed: int = 0,
                     **opts: Any) -> Any:
        states = np.asarray(data["states"], dtype=np.float32)
        key = hashlib.sha256(states.tobytes()).hexdigest()[:10]
        ck = None if ckpt is None else ckpt.with_name(f"{ckpt.stem}_{key}{ckpt.suffix}")
        resume = ck is not None and ck.is_file()
        extra: dict[str, Any] = {}
        if targets is not None:
            extra["targets"] = np.concatenate([targets, np.full((states.shape[0] - targets.shape[0], targets.shape[1]),
                                                                np.nan)])
        _progress(f"[{case}] round {len(round_log) + 1}: repairing on {states.shape[0]} states "
                  f"({len(repair_sets)} walk variants + added states){' (resuming from its checkpoint)' if resume else ''} ...",
                  progress)
        res = repair(spec_, pol, pred, {"states": states, "actions": np.asarray(data["actions"], dtype=np.float32)},
                     seed=seed, progress=progress, checkpoint=ck, resume=resume, **extra, **opts)
        if res.interrupted:  # the checkpoint holds the last finished outer iteration
            raise KeyboardInterrupt
        round_log.append({"repair_wall_s": res.elapsed, "repair_cpu_s": res.cpu_time, "repair_set": int(states.shape[0]),
                          "outer_iterations": len(res.history), "repair_stop_reason": res.stop_reason,
                          "safe_on_repair_set": res.safe, "resumed": resume})
        return res

    def replay_violations(pol: nn.Module) -> np.ndarray:
        rp = closed_loop_replay(pol, predictor, tw, obs)
        bad = np.flatnonzero(~constraint_safe(spec, pol, predictor, rp["states"])["all"])
        pick = bad[subsample(bad.size, int(loop_cfg["replay_states"]))] if bad.size else bad
        round_log[-1].update({"replay_steps": int(rp["states"].shape[0]), "replay_violating_steps": int(bad.size)})
        return rp["states"][pick]

    loop_cfg = loop_settings(quick)
    sw = Stopwatch()
    data = {"states": s_rep, "actions": a_rep}
    loop_out: dict[str, Any] | None = None
    if do_loop:
        loop_idx = subsample(len(tr), int(loop_cfg["certify_samples"]))
        loop = repair_until_certified(
            spec, policy, predictor, data, samples=tr.states[loop_idx], rounds=int(loop_cfg["rounds"]), seed=seed,
            certify_options={"domains": cert_doms, "time_budget": float(loop_cfg["certify_time"])},
            repair_fn=repair_round, feedback=replay_violations if do_replay else None,
            time_budget=float(loop_cfg["time"]), warm_start=True,
            warm_options={"outer_iterations": int(loop_cfg["warm_outer_iterations"])}, **kwargs)
        res = loop.repair_result
        repaired = res.policy
        history = []
        for k, h in enumerate(loop.history):
            h = dict(h) | (round_log[k] if k < len(round_log) else {})
            history.append(h)
            _progress(f"[{case}] round {h['round']}: certificate on {loop_idx.size} train boxes {h['verdict']}, "
                      f"+{h['added_counterexamples']} counterexamples, +{h['added_feedback_states']} closed-loop states",
                      progress)
        loop_out = {"rounds": loop.rounds, "certified": loop.certified, "stop_reason": loop.stop_reason,
                    "history": history, "certify_boxes": int(loop_idx.size), "certify_sample_rows": loop_idx.tolist(),
                    "certify_time_budget_s": float(loop_cfg["certify_time"]), "max_rounds": int(loop_cfg["rounds"]),
                    "time_budget_s": float(loop_cfg["time"]), "time_cap_hit": loop.stop_reason == "time budget spent",
                    "warm_outer_iterations": int(loop_cfg["warm_outer_iterations"]),
                    "final_repair_set": int(loop.repair_states.shape[0]) if loop.repair_states is not None else None,
                    "certificate": certify_summary(loop.certificate, loop_idx)}
    else:
        res = repair_round(spec, policy, predictor, data, seed=seed, **kwargs)
        repaired = res.policy
    timing["repair_loop"] = sw.to_json()
    repair_block: dict[str, Any] = {
        "safe_on_repair_set": res.safe,
        "stop_reason": res.stop_reason,
        "interrupted": res.interrupted,
        "outer_iterations": len(res.history),
        "best_iteration": res.best_iteration,
        "n_repair_states": round_log[-1]["repair_set"],
        "n_base_repair_states": int(s_rep.shape[0]),
        "validation_rows_in_repair_set": tune_rows_repaired,
        "violations_before": res.violations_before,
        "violations_after": res.violations_after,
        "max_residual_after": res.max_residual_after,
        "tolerance": res.tolerance,
        "margin": res.margin,
        "per_constraint": getattr(res, "per_constraint", {}),
        "wall_s": res.elapsed,
        "cpu_s": res.cpu_time,
        "history": res.history,
    }
    guard_cfg = getattr(res, "config", {}).get("guard_layer")
    if repair_only:
        return repaired, {"repair": repair_block, "loop": loop_out, "guard_layer": guard_cfg, "settings": st.to_json(),
                          "feasibility": {"repair_set": feas_repair}, "timing": timing}, {}
    primary: nn.Module | None = None
    fallback: nn.Module | None = None
    switch_out: dict[str, Any] | None = None
    if st.fallback is not None:
        if st.fallback.fallback is not None:
            raise DataError("a fallback recipe cannot have a fallback of its own")
        _progress(f"[{case}] repairing the fallback policy of the predictor switch ...", progress)
        fallback, fb_out, _ = run_case(
            case, policy, predictor, seed=seed, quick=quick, variant=variant, settings=st.fallback, train_walk=tw,
            validation_walk=vw, do_certify=False, do_replay=do_replay, do_loop=do_loop, do_feasibility=do_feasibility,
            checkpoint=None if ckpt is None else ckpt.with_name(f"{ckpt.stem}_fallback{ckpt.suffix}"),
            progress=progress, repair_only=True)
        primary = repaired
        sw = Stopwatch()
        repaired, sinfo = predictor_switch(spec, primary, fallback, predictor, gate_margin=st.switch_margin,
                                           ramp=st.switch_ramp)
        timing["switch_build"] = sw.to_json()
        switch_out = sinfo.to_json() | {
            "fallback": fb_out,
            "guarantee": f"{', '.join(sinfo.guard)} hold for every input by construction of the switch's final guard "
                         "layer; the switch plays the primary repair's plan where the predictor says it meets "
                         f"{', '.join(sinfo.gate_constraints)}, else the fallback repair's where the predictor says that "
                         "one does (a narrow ramp mixes the two in between); that the plan meets them is measured and "
                         "certified, not guaranteed"}

    # feasibility witnesses at the unsafe-before windows of every scored split, and (for a layer at
    # guard margins) the witnesses inside the layer's bounds, by split name
    layer_aims: dict[str, float] = dict((getattr(res, "config", {}).get("guard_layer") or {}).get("margins") or {})
    layer_wit: dict[str, np.ndarray] = {}
    feas_out: dict[str, Any] = {} if feas_repair is None else {"repair_set": feas_repair}

    def witnessed_for(w: Windows, name: str) -> np.ndarray | None:
        if not do_feasibility:
            return None
        sw = Stopwatch()
        unsafe = ~constraint_safe(spec, policy, predictor, w.states)["all"]
        _progress(f"[{case}] feasibility search at {int(unsafe.sum())} unsafe-before {name} windows ...", progress)
        wit = np.zeros(len(w), dtype=bool)
        wit[unsafe], _, summary = witness_search(spec, predictor, w.states[unsafe], w.actions[unsafe], policy, seed, quick)
        if layer_aims:  # what the layer leaves reachable: witnesses inside its (tighter) bounds
            lw = np.zeros(len(w), dtype=bool)
            lw[unsafe], _, lsum = witness_search(spec, predictor, w.states[unsafe], w.actions[unsafe], policy, seed,
                                                 quick, aims=layer_aims)
            layer_wit[name] = lw
            summary = summary | {"layer_aims": layer_aims, "layer_search": lsum}
        feas_out[name] = summary
        timing[f"feasibility_{name}"] = sw.to_json()
        return wit

    wit_va = witnessed_for(va, "validation")
    tune_rows = np.searchsorted(va.start, va_tune.start)
    held_rows = np.searchsorted(va.start, va_held.start)
    result: dict[str, Any] = {
        "case": case,
        "variant": variant,
        "title": CASE_TITLES[case],
        "spec": spec_path(case, variant).name,
        "observation": obs,
        "paper_E": PAPER_E[case],
        "settings": {**st.to_json(), "quick_overrides": QUICK_REPAIR if quick else {}},
        "repair": repair_block,
    }
    if loop_out is not None:
        result["loop"] = loop_out
    if switch_out is not None:
        result["switch"] = switch_out
    if guard_cfg is not None:  # the constraints it covers hold by construction: say where the guarantee comes from
        result["guard_layer"] = guard_cfg | {
            "guarantee": f"{', '.join(guard_cfg['constraints'])} hold for every input by construction of the guard "
                         "layer appended to the repaired policy (not because of the repair); the layer is part of the "
                         "saved and certified model"}
        if guard_cfg.get("adaptive_rate"):  # the limit a plan steps at is the policy's choice, below the guard
            result["guard_layer"]["guarantee"] += (
                f"; its step limit is state-dependent: {guard_cfg['adaptive_rate']['floor']:g} unless the policy's "
                "step-allowance output raises it, never beyond the rate guard (how often a plan steps above the floor "
                "is measured, not guaranteed)")
    result["train"] = _split_block(spec, pspec, policy, repaired, predictor, tr, None)[0]
    lw_va = layer_wit.get("validation")
    result["validation"], sig_va = _split_block(spec, pspec, policy, repaired, predictor, va, wit_va, lw_va)
    for name, w, rows in (("tune", va_tune, tune_rows), ("heldout", va_held, held_rows)):
        result[name] = _split_block(spec, pspec, policy, repaired, predictor, w, _rows(wit_va, rows),
                                    _rows(lw_va, rows))[0]
    if primary is not None and fallback is not None:
        for name, w in (("train", tr), ("validation", va), ("tune", va_tune), ("heldout", va_held)):
            result[name]["switch_usage"] = switch_usage(spec, primary, fallback, predictor, w.states, st)
    result["protocol"] = {
        "tune": f"the train split and validation windows in rows 0..{int(va_tune.start.max()) + H + Q - 1} "
                f"({len(va_tune)} windows): may have been looked at while choosing the recipe"
                + (f"; validation rows 0..{tune_rows_repaired - 1} are also repair states (in-sample for repair)"
                   if tune_rows_repaired else ""),
        "heldout": f"validation windows starting at row {int(va_held.start.min())} or later ({len(va_held)} windows): "
                   "not used to choose the guarded recipe",
    }
    arrays: dict[str, Any] = {
        "validation_before": sig_va["before"],
        "validation_after": sig_va["after"],
        "validation_expert_ankle": va.actions,
        "validation_true_forces": va.features.reshape(len(va), Q, 8)[:, :, 4:],
    }
    if do_certify:
        sw = Stopwatch()
        result["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, va.states,
                                                certify_samples, certify_time_budget, seed, progress, case)
        result["validation"].update(_verdict_keys(result["certification"]))
        timing["certify_validation"] = sw.to_json()
    if do_replay:
        _progress(f"[{case}] closed-loop replay of the validation walk ...", progress)
        rp_orig = closed_loop_replay(policy, predictor, vw, obs)
        rp_rep = closed_loop_replay(repaired, predictor, vw, obs)
        result["replay"] = {"original": rp_orig["summary"], "repaired": rp_rep["summary"]}
        arrays["replay"] = {"original": rp_orig, "repaired": rp_rep, "recorded_ankle": vw.ankle[H:]}
    if eval_walk is not None:
        ev = window_walk(eval_walk, obs)
        wit_ev = witnessed_for(ev, "eval")
        ev_out, _ = _split_block(spec, pspec, policy, repaired, predictor, ev, wit_ev, layer_wit.get("eval"))
        if primary is not None and fallback is not None:
            ev_out["switch_usage"] = switch_usage(spec, primary, fallback, predictor, ev.states, st)
        if do_certify:
            ev_out["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, ev.states,
                                                    certify_samples, certify_time_budget, seed, progress, f"{case}/eval",
                                                    original=certify_eval_original)
            ev_out.update(_verdict_keys(ev_out["certification"]))
        result["eval"] = ev_out
    if feas_out:
        result["feasibility"] = feas_out
    result["timing"] = timing
    return repaired, result, arrays


def _verdict_keys(cert: dict[str, Any]) -> dict[str, Any]:
    """``certification_verdict`` (of the repaired policy) and its box counts summed over constraints."""
    rep = cert["repaired"]
    boxes = {k: sum(int(e["boxes"].get(k, 0)) for e in rep["entries"]) for k in ("holds", "violated", "unknown", "total")}
    # a box HOLDS only if every constraint holds on it; the per-constraint sums are what is reported
    return {"certification_verdict": rep["verdict"], "certification_boxes": boxes | {"n_boxes": rep["n_boxes"]}}


def _certify_both(spec: Any, domains: list[Any], original_policy: nn.Module, repaired: nn.Module, predictor: nn.Module,
                  states: np.ndarray, k: int, time_budget: float, seed: int, progress: bool,
                  what: str, original: bool = True) -> dict[str, Any]:
    """Certify the repaired (and, with ``original``, the original) policy on ± eps boxes around
    ``k`` evenly spaced rows of ``states`` (N, Ds); ``time_budget`` seconds each."""
    from sarpdsl.certification import certify
    idx = subsample(states.shape[0], k)
    out: dict[str, Any] = {"eps_per_channel": domains[0].eps[: domains[0].eps.shape[0] // H].tolist()}
    for name, pol in (("repaired", repaired), ("original", original_policy))[: 2 if original else 1]:
        _progress(f"[{what}] certifying the {name} policy on {idx.size} ± eps boxes ...", progress)
        cert = certify(spec, pol, predictor, samples=states[idx], domains=domains, time_budget=time_budget, seed=seed)
        out[name] = certify_summary(cert, idx)
    return out


def _noise_block(noise: np.ndarray, eps8: np.ndarray) -> dict[str, Any]:
    return {
        "per_channel": {ch: float(noise[k]) for k, ch in enumerate(CHANNELS)},
        "certify_eps": {ch: float(eps8[k]) for k, ch in enumerate(CHANNELS)},
        "eps_scale": CERTIFY_EPS_SCALE,
        "covers_noise": bool(np.all(eps8 >= noise)),
        "method": "Per-channel sensor-noise std estimated on the train split as std(x_t - (x_{t-1} + x_{t+1})/2) / "
        "sqrt(1.5) (exact for white noise on a locally linear signal; real curvature such as heel strike makes it an "
        f"overestimate). Certification boxes are ± eps around each certified state, eps = {CERTIFY_EPS_SCALE:g} x this "
        "estimate per channel (rounded up), applied to every one of the 10 history steps (the spec's own eps is "
        "replaced). The partial-observation case uses the four limb channels only.",
    }


def run_demo(
    out_dir: str | Path,
    *,
    seed: int = 0,
    quick: bool = False,
    eval_data: str | Path | None = None,
    cases: Sequence[str] = CASES,
    certify_samples: int | None = None,
    certify_time_budget: float | None = None,
    variant: str = DEFAULT_VARIANT,
    loop: bool = True,
    feasibility: bool = True,
    progress: bool = True,
    workers: int | None = None,
) -> dict[str, Any]:
    """Train, repair, certify and replay every case; write models and the report into ``out_dir``.

    ``variant``: ``guarded`` (default: the pressure cases repair against the specs with ankle
    guards) or ``paper`` (the paper's unguarded specs and recipe). ``loop``: each case runs the
    repair-certify loop (`run_case`); ``feasibility``: witnessed efficacy per case.
    ``workers``: processes that run the cases side by side (default `DEMO_WORKERS`; at most one
    per case and per CPU core; 1 runs them one after the other in this process). The cases are
    independent given the trained models, so the report is the same up to float rounding of the
    torch thread count (each worker gets ``torch.get_num_threads() // workers`` threads).

    Writes ``report.json``, ``report.html`` (only once everything is done; both atomic), the
    trained models ``policy_<obs>.sarpmodel`` / ``predictor_<obs>.sarpmodel`` and the repaired
    policies ``repaired_<case>.sarpmodel``. Intermediate state lives in ``out_dir/.work`` (model
    cache and repair checkpoints), so an interrupted run resumes where it stopped.
    Returns the report dict.
    """
    from sarpdsl.reports.provenance import provenance

    for c in cases:
        if c not in CASES:
            raise DataError(f"unknown prosthesis case {c!r}; expected one of {', '.join(CASES)}")
    variant = check_variant(variant)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: the output path exists and is not a directory")
    work = out / ".work"
    try:
        work.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the output directory: {exc}") from exc
    total = Stopwatch()
    eval_walk = load_walk("test", eval_data) if eval_data is not None else None
    train_walk, val_walk = load_walk("train"), load_walk("validation")
    n_cert = certify_samples if certify_samples is not None else (QUICK_CERTIFY_SAMPLES if quick else CERTIFY_SAMPLES)
    t_cert = certify_time_budget if certify_time_budget is not None else (QUICK_CERTIFY_TIME if quick else CERTIFY_TIME)
    if n_cert < 0 or not (t_cert >= 0 and math.isfinite(t_cert)):
        raise DataError(f"certify samples must be >= 0 and the certify time budget finite and >= 0, got {n_cert}, {t_cert}")
    n_workers = demo_workers(workers, len(cases))
    noise = sensor_noise(train_walk)
    eps8 = certify_eps(noise)
    timing: dict[str, Any] = {}
    models_info: dict[str, Any] = {}
    trained: dict[str, tuple[nn.Sequential, nn.Sequential]] = {}
    for obs in sorted({CASE_OBSERVATION[c] for c in cases}):
        sw = Stopwatch()
        policy, predictor, info = train_models(obs, seed, quick, cache_dir=work, progress=progress)  # type: ignore[arg-type]
        trained[obs] = (policy, predictor)
        info = {k: v for k, v in info.items() if k not in ("policy_training", "predictor_training")} | {
            "policy_training": {k: v for k, v in info["policy_training"].items() if k != "holdout_curve"},
            "predictor_training": {k: v for k, v in info["predictor_training"].items() if k != "holdout_curve"},
        }
        models_info[obs] = info
        timing[f"train_{obs}"] = sw.to_json() | {"from_cache": info.get("from_cache", False)}
        save_model(policy, out / f"policy_{obs}.sarpmodel")
        save_model(predictor, out / f"predictor_{obs}.sarpmodel")
    results: dict[str, Any] = {}
    arrays: dict[str, dict[str, Any]] = {}
    jobs: dict[str, dict[str, Any]] = {}
    for case in cases:
        policy, predictor = trained[CASE_OBSERVATION[case]]
        jobs[case] = dict(
            case=case, policy=policy, predictor=predictor, seed=seed, quick=quick, variant=variant,
            train_walk=train_walk, validation_walk=val_walk, eval_walk=eval_walk, certify_samples=n_cert,
            certify_time_budget=t_cert, certify_eps8=eps8, do_certify=n_cert > 0, certify_eval_original=not quick,
            do_loop=loop, do_feasibility=feasibility,
            checkpoint=work / _checkpoint_name(case, variant, seed, quick, policy, predictor), progress=progress)
    threads = max(1, torch.get_num_threads() // n_workers)
    for case, (repaired, res, arr, case_time) in _run_cases(jobs, n_workers, threads, work, progress):
        timing[f"case_{case}"] = case_time
        save_model(repaired, out / f"repaired_{case}.sarpmodel")
        results[case] = res
        arrays[case] = arr
        t = res["validation"]["table"]
        _progress(f"[{case}] validation: E = {_pct(t['E'])}, E_witnessed = {_pct(res['validation']['E_witnessed'])}, "
                  f"safe {t['safe_pct_before']:.1f}% -> {t['safe_pct_after']:.1f}%, newly unsafe {t['newly_unsafe']}; "
                  f"held-out half: E = {_pct(res['heldout']['E'])}, E_witnessed = {_pct(res['heldout']['E_witnessed'])}",
                  progress)
    timing["total_wall_s"] = total.wall_s
    timing["total_cpu_s"] = total.cpu_s  # with the case workers' CPU (reaped child processes)
    timing["workers"] = n_workers
    timing["torch_threads_per_case"] = threads
    config = {
        "seed": seed,
        "quick": quick,
        "variant": variant,
        "loop": loop,
        "feasibility": feasibility,
        "cases": list(cases),
        "workers": n_workers,
        "H": H,
        "Q": Q,
        "certify_samples": n_cert,
        "certify_time_budget_s": t_cert,
        "certify_eps_scale": CERTIFY_EPS_SCALE,
        "certify_eval_original": not quick,
        "eval_data": None if eval_data is None else str(eval_data),
        "settings": {c: VARIANT_SETTINGS[variant][c].to_json() for c in cases},
        "loop_settings": loop_settings(quick),
        "feasibility_options": FEASIBILITY_QUICK if quick else FEASIBILITY_OPTIONS,
        "guards": {"ankle_range_deg": list(GUARD_ANKLE_RANGE), "ankle_rate_deg_per_step": GUARD_ANKLE_RATE},
        "train_config": (TrainConfig.quick() if quick else TrainConfig()).to_json(),
        "replay_gains": asdict(PDGains()),
    }
    report: dict[str, Any] = {
        "format": "sarpdsl-prosthesis-report",
        "version": 1,
        "config": config,
        "cases": results,
        "models": models_info,
        "noise": _noise_block(noise, eps8),
        "timing": timing,
        "provenance": provenance(config),
    }
    if eval_walk is not None:
        report["eval"] = {c: eval_digest(results[c]["eval"]) for c in cases}
    write_report(out, report, arrays)
    return report


def demo_workers(workers: int | None, n_cases: int) -> int:
    """How many case worker processes `run_demo` starts: ``workers`` (default `DEMO_WORKERS`),
    at most ``n_cases`` and the number of CPU cores, at least 1."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise DataError(f"workers must be an integer >= 1, got {workers!r}")
    want = DEMO_WORKERS if workers is None else workers
    return max(1, min(want, n_cases, os.cpu_count() or 1))


def _case_job(job: dict[str, Any], threads: int | None = None) -> tuple[nn.Sequential, dict[str, Any], dict[str, Any],
                                                                          dict[str, float]]:
    """`run_case` of one demo case (in a worker process when ``threads`` is given: its torch
    threads) -> (repaired policy, result, arrays, {wall_s, cpu_s} of the case)."""
    if threads is not None:
        torch.set_num_threads(threads)
    job = dict(job)
    case, policy, predictor = job.pop("case"), job.pop("policy"), job.pop("predictor")
    sw = Stopwatch()
    repaired, res, arr = run_case(case, policy, predictor, **job)
    return repaired, res, arr, sw.to_json()


def _ignore_sigint() -> None:
    """Worker initialiser: Ctrl-C goes to the main process, which stops the workers."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_cases(jobs: dict[str, dict[str, Any]], n_workers: int, threads: int, work: Path,
               progress: bool) -> Iterator[tuple[str, tuple[nn.Sequential, dict[str, Any], dict[str, Any],
                                                             dict[str, float]]]]:
    """Run every case's `_case_job`, in this process (``n_workers`` 1) or in ``n_workers`` spawned
    worker processes (started in the order given: put the longest cases first); yields
    (case, job output) in the order of ``jobs``. The workers ignore Ctrl-C; on Ctrl-C this
    process stops them (each repair checkpoint holds its last finished outer iteration; the
    checkpoints are written atomically) and re-raises KeyboardInterrupt."""
    def interrupted(case: str) -> None:
        _progress(f"interrupted during {case} (finished training and repair iterations are kept in {work})", True)

    if n_workers <= 1:
        for case, job in jobs.items():
            try:
                out = _case_job(job)
            except KeyboardInterrupt:
                interrupted(case)
                raise
            yield case, out
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    _progress(f"running {len(jobs)} cases in {n_workers} worker processes ({threads} torch thread(s) each)", progress)
    others = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_ignore_sigint)
    case = next(iter(jobs))
    try:
        futures = {c: pool.submit(_case_job, job, threads) for c, job in jobs.items()}
        done = {}
        for case in jobs:
            done[case] = futures[case].result()
    except KeyboardInterrupt:
        interrupted(case)
        pool.shutdown(wait=False, cancel_futures=True)
        workers = [p for p in multiprocessing.active_children() if p not in others]
        for p in workers:
            p.terminate()
        for p in workers:
            p.join()
        raise
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)  # reaps the workers: their CPU time counts in the caller's Stopwatch
    yield from done.items()


EVAL_DIGEST_KEYS = ("E", "RC_pressure", "RC_action", "SE_state", "SE_action", "safe_pct_before", "safe_pct_after")


def eval_digest(block: dict[str, Any]) -> dict[str, Any]:
    """``eval.<case>`` of the report: the Table II keys, witnessed efficacy, both policies'
    signals and the repaired policy's certificate verdict with box counts."""
    out = {k: block["table"][k] for k in EVAL_DIGEST_KEYS} | {"n": block["n"]}
    for k in ("E_witnessed", "witnessed_pct", "n_witnessed", "n_unsafe_before", "safe_after_unwitnessed_pct",
              "E_pressure_only", "signals", "certification_verdict", "certification_boxes"):
        out[k] = block.get(k)
    for k in ("E_layer_witnessed", "layer_witnessed_pct", "n_layer_witnessed",  # only with a layer at margins
              "switch_usage"):  # only with a predictor switch
        if k in block:
            out[k] = block[k]
    return out


def _checkpoint_name(case: str, variant: str, seed: int, quick: bool, policy: nn.Module, predictor: nn.Module) -> str:
    """Repair checkpoint file name, keyed by everything that shapes the repair: a changed recipe
    or model starts a fresh repair instead of tripping over a stale checkpoint. Each round of
    the loop appends a hash of its repair set."""
    st = VARIANT_SETTINGS[variant][case]
    key = json.dumps({"case": case, "seed": seed, "settings": st.to_json(), "quick": QUICK_REPAIR if quick else None,
                      "policy": model_hash(policy), "predictor": model_hash(predictor)}, sort_keys=True, default=str)
    return f"repair_{case}_{variant}_s{seed}{'_quick' if quick else ''}_{hashlib.sha256(key.encode()).hexdigest()[:12]}.ckpt"


def _pct(v: float | None) -> str:
    return "n/a (no unsafe samples)" if v is None else f"{v:.2f}%"
