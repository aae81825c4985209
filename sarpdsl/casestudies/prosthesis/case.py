"""One prosthesis case (`run_case`): its repair inside the repair-certify loop (twice, composed into a
predictor switch, when the recipe names a fallback), then its scores on every split, its certificate
around validation (and eval) states and its closed-loop replay."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from sarpdsl.casestudies.harness import Stopwatch, cache_key, certify_summary, clean_json, subsample
from sarpdsl.casestudies.harness import progress as _progress
from sarpdsl.casestudies.prosthesis.data import (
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
from sarpdsl.casestudies.prosthesis.replay import closed_loop_replay
from sarpdsl.casestudies.prosthesis.scoring import (
    constraint_safe,
    split_block,
    switch_usage,
    verdict_keys,
    witness_search,
)
from sarpdsl.casestudies.prosthesis.settings import (
    CASE_OBSERVATION,
    CASE_TITLES,
    CASES,
    DEFAULT_VARIANT,
    PAPER_E,
    QUICK_REPAIR,
    VARIANT_SETTINGS,
    CaseSettings,
    check_variant,
    loop_settings,
    spec_path,
)
from sarpdsl.errors import DataError, SarpError
from sarpdsl.networks.models import atomic_write_bytes, load_model, save_model

__all__ = ["run_case", "repair_fallback", "fallback_result_paths"]


def _rows(mask: np.ndarray | None, rows: np.ndarray) -> np.ndarray | None:
    """``mask[rows]`` of an optional per-window array (None stays None)."""
    return None if mask is None else mask[rows]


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
    fallback_elsewhere: bool = False,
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
    loop, and each scored split its ``switch_usage``). A fallback recipe may name a fallback of its own:
    the fallback policy is then that recipe's switch, so the case plays a cascade (the primary's plan,
    else the first fallback's, else the second's, each where the predictor says it meets the spec).
    ``repair_only``: return right after the repair (and loop, and the switch with a fallback), with only
    ``repair``, ``loop``, ``guard_layer``, ``timing`` (and ``switch``) in the result.
    ``fallback_elsewhere`` (with a fallback and a ``checkpoint``): another process runs `repair_fallback` of this
    case at the same time (the demo's workers); wait for its result instead of repairing the fallback here.
    """
    from sarpdsl.certification.loop import repair_until_certified
    from sarpdsl.certification.switch import plan_blend, predictor_switch, switch_gate
    from sarpdsl.language.spec import load_spec
    from sarpdsl.networks.models import model_hash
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

    fallback: nn.Module | None = None
    fb_out: dict[str, Any] | None = None

    def fallback_of_case() -> tuple[nn.Module, dict[str, Any]]:
        return repair_fallback(case, policy, predictor, settings=st, checkpoint=ckpt, wait=fallback_elsewhere, seed=seed,
                               quick=quick, variant=variant, train_walk=tw, validation_walk=vw, do_replay=do_replay,
                               do_loop=do_loop, do_feasibility=do_feasibility, progress=progress)

    if st.blend_weight and (st.fallback is None or not (st.blend_weight > 0 and np.isfinite(st.blend_weight))):
        raise DataError(f"blend_weight must be finite and > 0, with a fallback; got {st.blend_weight!r}")

    def switch_of(pol: nn.Module, fb: nn.Module) -> tuple[nn.Module, Any, tuple[nn.Module, nn.Module] | None]:
        """The case's policy from a primary and the fallback: their switch, and with ``blend_weight`` the switch
        of that and their blend (a third plan, played where the predictor says the switch's plan breaks the
        spec and the blend's meets it). -> (policy, the inner switch's `SwitchInfo`, (inner switch, blend) or None)."""
        sw_net, info = predictor_switch(spec, pol, fb, predictor, gate_margin=st.switch_margin, ramp=st.switch_ramp)
        if not st.blend_weight:
            return sw_net, info, None
        blend = plan_blend(spec, pol, fb, predictor, st.blend_weight)
        outer = predictor_switch(spec, sw_net, blend, predictor, gate_margin=st.switch_margin, ramp=st.switch_ramp)[0]
        return outer, info, (sw_net, blend)

    compose: Callable[[nn.Module], nn.Module] | None = None
    if st.fallback is not None and st.switch_loop and not repair_only:
        fallback, fb_out = fallback_of_case()  # first: the primary's loop certifies the switch built with it

        def compose_switch(pol: nn.Module) -> nn.Module:
            assert fallback is not None
            return switch_of(pol, fallback)[0]
        compose = compose_switch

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
            warm_options={"outer_iterations": int(loop_cfg["warm_outer_iterations"])}, compose=compose,
            compose_key="" if fallback is None else f"switch {st.switch_ramp} {st.switch_margin} {model_hash(fallback)}"
                        + (f" blend {st.blend_weight}" if st.blend_weight else ""),
            **kwargs)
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
                    "certifies": "the predictor switch (primary of each round, fixed fallback)" if compose is not None
                    else "the repaired policy",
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
    primary: nn.Module | None = None
    blend_parts: tuple[nn.Module, nn.Module] | None = None
    switch_out: dict[str, Any] | None = None
    if st.fallback is not None:
        if fallback is None:
            fallback, fb_out = fallback_of_case()
        primary = repaired
        sw = Stopwatch()
        repaired, sinfo, blend_parts = switch_of(primary, fallback)
        timing["switch_build"] = sw.to_json()

        def gate(states: np.ndarray) -> np.ndarray:  # (N, Ds) -> the switch's gate (N,), 0: primary, 1: fallback
            assert primary is not None and fallback is not None
            return switch_gate(spec, primary, fallback, predictor, states, gate_margin=st.switch_margin,
                               ramp=st.switch_ramp)

        def blend_gate(states: np.ndarray) -> np.ndarray:  # (N, Ds) -> the outer gate (N,), 0: the switch, 1: the blend
            assert blend_parts is not None
            return switch_gate(spec, blend_parts[0], blend_parts[1], predictor, states, gate_margin=st.switch_margin,
                               ramp=st.switch_ramp)
        blend_text = (f", else their blend guard(a_P + {st.blend_weight:g} (a_F - a_P)) where the predictor says that "
                      "one does" if st.blend_weight else "")
        switch_out = sinfo.to_json() | {
            "fallback": fb_out,
            **({"blend_weight": st.blend_weight} if st.blend_weight else {}),
            "guarantee": f"{', '.join(sinfo.guard)} hold for every input by construction of the switch's final guard "
                         "layer; the switch plays the primary repair's plan where the predictor says it meets "
                         f"{', '.join(sinfo.gate_constraints)}, else the fallback repair's where the predictor says that "
                         f"one does{blend_text} (narrow ramps mix the plans in between); that the plan meets them is "
                         "measured and certified, not guaranteed"}
    if repair_only:
        return repaired, {"repair": repair_block, "loop": loop_out, "guard_layer": guard_cfg, "settings": st.to_json(),
                          "feasibility": {"repair_set": feas_repair}, "timing": timing,
                          **({"switch": switch_out} if switch_out is not None else {})}, {}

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
        bounds = [v for k in ("lower", "upper") for v in (guard_cfg.get(k) or [])]
        if guard_cfg.get("step_up") and not any(v is not None for v in bounds):  # a rate-only layer (action_rate)
            result["guard_layer"]["guarantee"] += (
                "; exactly in real arithmetic: without a box bound the layer's running sums round at the scale of the "
                "plan's values, so float32 inference keeps the rate only where those values stay moderate (a huge "
                "input can break it); the certificate covers float32 inference over its boxes")
        if guard_cfg.get("adaptive_rate"):  # the limit a plan steps at is the policy's choice, below the guard
            result["guard_layer"]["guarantee"] += (
                f"; its step limit is state-dependent: {guard_cfg['adaptive_rate']['floor']:g} unless the policy's "
                "step-allowance output raises it, never beyond the rate guard (how often a plan steps above the floor "
                "is measured, not guaranteed)")
    result["train"] = split_block(spec, pspec, policy, repaired, predictor, tr, None)[0]
    lw_va = layer_wit.get("validation")
    result["validation"], sig_va = split_block(spec, pspec, policy, repaired, predictor, va, wit_va, lw_va)
    for name, w, rows in (("tune", va_tune, tune_rows), ("heldout", va_held, held_rows)):
        result[name] = split_block(spec, pspec, policy, repaired, predictor, w, _rows(wit_va, rows),
                                    _rows(lw_va, rows))[0]
    if primary is not None and fallback is not None:  # tune and held-out windows are rows of validation's
        gates = [("switch_usage", gate)] + ([("blend_usage", blend_gate)] if blend_parts is not None else [])
        for key, gate_of in gates:
            g_va = gate_of(va.states)
            for name, g in (("train", gate_of(tr.states)), ("validation", g_va), ("tune", g_va[tune_rows]),
                            ("heldout", g_va[held_rows])):
                result[name][key] = switch_usage(g)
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
        result["validation"].update(verdict_keys(result["certification"]))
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
        ev_out, _ = split_block(spec, pspec, policy, repaired, predictor, ev, wit_ev, layer_wit.get("eval"))
        if primary is not None and fallback is not None:
            ev_out["switch_usage"] = switch_usage(gate(ev.states))
            if blend_parts is not None:
                ev_out["blend_usage"] = switch_usage(blend_gate(ev.states))
        if do_certify:
            ev_out["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, ev.states,
                                                    certify_samples, certify_time_budget, seed, progress, f"{case}/eval",
                                                    original=certify_eval_original)
            ev_out.update(verdict_keys(ev_out["certification"]))
        result["eval"] = ev_out
    if feas_out:
        result["feasibility"] = feas_out
    result["timing"] = timing
    return repaired, result, arrays


def fallback_result_paths(checkpoint: str | Path, key: str = "") -> tuple[Path, Path]:
    """Where `repair_fallback` keeps a case's finished fallback, beside the case's repair ``checkpoint`` (``key``: what
    else shaped it, see `_fallback_key`): the repaired policy (``.sarpmodel``), then its result as JSON, written last, so
    that the JSON marks both as complete."""
    ck = Path(checkpoint)
    stem = f"{ck.stem}_fallback_result{'_' + key if key else ''}"
    return ck.with_name(f"{stem}.sarpmodel"), ck.with_name(f"{stem}.json")


def _fallback_key(options: dict[str, Any]) -> str:
    """`harness.cache_key` of the `run_case` options that shape a fallback repair beyond the case's checkpoint name
    (which hashes the recipe, seed, quick and the models): loop, feasibility, replay, and the walks' data."""
    walks = [v for v in options.values() if isinstance(v, Walk)]
    return cache_key({k: v for k, v in options.items() if not isinstance(v, Walk)},
                     [arr for w in walks for arr in (w.ankle, w.limbs, w.forces)])


def _kept_fallback(paths: tuple[Path, Path]) -> tuple[nn.Module, dict[str, Any]] | None:
    """The fallback kept at ``paths``, or None if there is none or it cannot be read (then it is repaired again)."""
    if not paths[1].is_file():
        return None
    try:
        return load_model(paths[0]), json.loads(paths[1].read_text())
    except (SarpError, OSError, ValueError):  # a corrupt or half-deleted result from an earlier run
        return None


def repair_fallback(case: str, policy: nn.Module, predictor: nn.Module, *, settings: CaseSettings, seed: int = 0,
                    quick: bool = False, variant: str = DEFAULT_VARIANT, train_walk: Walk | None = None,
                    validation_walk: Walk | None = None, do_replay: bool = True, do_loop: bool = True,
                    do_feasibility: bool = True, checkpoint: str | Path | None = None, wait: bool = False,
                    poll_s: float = 0.5, progress: bool = False) -> tuple[nn.Module, dict[str, Any]]:
    """The fallback repair of a case whose recipe ``settings`` names a ``fallback``: `run_case` of that recipe, inside its
    own repair-certify loop, ``repair_only`` -> (fallback policy, its result). The other options are `run_case`'s.

    The fallback depends only on the models and the recipe, not on the primary's repair, so the demo runs it in a
    worker of its own. With ``checkpoint`` (the case's repair checkpoint, whose name hashes the recipe and the models)
    the finished result is kept beside it (`fallback_result_paths`) and reused by a later call, e.g. when an interrupted
    demo resumes; ``wait``: another process is repairing it: poll every ``poll_s`` seconds until its result is there.
    """
    if settings.fallback is None:
        raise DataError(f"{case}: the recipe names no fallback")
    case_options: dict[str, Any] = dict(
        seed=seed, quick=quick, variant=variant,
        train_walk=train_walk if train_walk is not None else load_walk("train"),
        validation_walk=validation_walk if validation_walk is not None else load_walk("validation"),
        do_replay=do_replay, do_loop=do_loop, do_feasibility=do_feasibility)
    paths = None if checkpoint is None else fallback_result_paths(checkpoint, _fallback_key(case_options))
    if paths is not None:
        kept = _kept_fallback(paths)
        if kept is None and wait:  # the other worker writes it; the demo stops this one if that job fails
            _progress(f"[{case}] waiting for the fallback's repair (another worker) ...", progress)
            while (kept := _kept_fallback(paths)) is None:
                time.sleep(poll_s)
        if kept is not None:
            return kept
        if paths[1].is_file():
            _progress(f"[{case}] the kept fallback result {paths[1].name} cannot be read: repairing it again", progress)
            paths[1].unlink(missing_ok=True)  # the completion marker goes first, so nobody reads half of a new result
    _progress(f"[{case}] repairing the fallback policy of the predictor switch ...", progress)
    ckpt = None if checkpoint is None else Path(checkpoint)
    fb, out, _ = run_case(case, policy, predictor, settings=settings.fallback, do_certify=False, progress=progress,
                          checkpoint=None if ckpt is None else ckpt.with_name(f"{ckpt.stem}_fallback{ckpt.suffix}"),
                          repair_only=True, **case_options)
    out = clean_json(out)  # as a reader of the kept JSON gets it
    if paths is not None:
        save_model(fb, paths[0])
        atomic_write_bytes(paths[1], json.dumps(out, allow_nan=False).encode())
    return fb, out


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
