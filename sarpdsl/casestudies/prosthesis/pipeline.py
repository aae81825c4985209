"""The prosthesis pipeline: repair, score, certify and replay each case (`run_case`), and the
whole demo (`run_demo`: train, every case, report)."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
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
    H,
    Q,
    Walk,
    Windows,
    certify_domains,
    certify_eps,
    load_walk,
    sensor_noise,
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
    DEFAULT_SETTINGS,
    PAPER_E,
    QUICK_CERTIFY_SAMPLES,
    QUICK_CERTIFY_TIME,
    QUICK_REPAIR,
    SPEC_FILES,
    CaseSettings,
    spec_path,
)
from sarpdsl.errors import DataError
from sarpdsl.networks.models import model_hash, save_model

__all__ = ["case_signals", "signal_summary", "table_row", "run_case", "run_demo"]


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
    force and plan rate, and the share (%) of windows whose prediction reaches 50 or whose plan
    changes by more than 5 deg in one step (both constraints are shown for every case)."""
    return {
        "max_predicted_force": float(sig["max_force"].max()),
        "pct_windows_force_ge_50": 100.0 * float(np.mean(sig["max_force"] >= 50.0)),
        "max_plan_rate": float(sig["max_rate"].max()),
        "pct_windows_plan_rate_gt_5": 100.0 * float(np.mean(sig["max_rate"] > 5.0)),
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




def run_case(
    case: str,
    policy: nn.Module,
    predictor: nn.Module,
    *,
    seed: int = 0,
    quick: bool = False,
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
    checkpoint: str | Path | None = None,
    progress: bool = False,
) -> tuple[nn.Sequential, dict[str, Any], dict[str, Any]]:
    """Repair one case on the train split and score it on validation (and on ``eval_walk``).

    Returns ``(repaired_policy, result, arrays)``: ``result`` is JSON-able (repair summary,
    metrics on train / validation / eval, the Table II rows, certification digests, closed-loop
    replay summaries); ``arrays`` holds numpy signals for the report's plots.
    ``certify_eps8`` (8,): per-channel box half-width (default `certify_eps` of the train
    split's `sensor_noise`). A Ctrl-C during repair saves the checkpoint and re-raises
    KeyboardInterrupt (rerunning with the same ``checkpoint`` resumes).
    ``certify_eval_original=False`` certifies only the repaired policy around ``eval_walk`` states.
    """
    from sarpdsl.language.spec import load_spec
    from sarpdsl.repairing.metrics import evaluate
    from sarpdsl.repairing.sarp import repair
    if case not in CASES:
        raise DataError(f"unknown prosthesis case {case!r}; expected one of {', '.join(CASES)}")
    obs = CASE_OBSERVATION[case]
    st = settings if settings is not None else DEFAULT_SETTINGS[case]
    spec = load_spec(str(spec_path(case)))
    pspec = spec if case.startswith("pressure") else load_spec(str(spec_path("pressure_full")))
    tw = train_walk if train_walk is not None else load_walk("train")
    vw = validation_walk if validation_walk is not None else load_walk("validation")
    tr, va = window_walk(tw, obs), window_walk(vw, obs)
    repair_sets = [tr] + [window_walk(warp_walk(tw, sp, fs), obs) for sp, fs in st.warps]
    s_rep = np.concatenate([w.states for w in repair_sets])
    a_rep = np.concatenate([w.actions for w in repair_sets])
    kwargs = dict(st.repair)
    if quick:
        kwargs.update(QUICK_REPAIR)
    noise = sensor_noise(tw)
    if kwargs.get("augment", "none") != "none":
        kwargs["eps"] = state_eps(noise, obs, st.augment_eps_scale)
    resume = checkpoint is not None and Path(checkpoint).is_file()
    _progress(f"[{case}] repairing on {s_rep.shape[0]} states ({len(repair_sets)} walk variants)"
              f"{' (resuming from its checkpoint)' if resume else ''} ...", progress)
    sw = Stopwatch()
    res = repair(
        spec, policy, predictor, {"states": s_rep, "actions": a_rep}, seed=seed, progress=progress,
        checkpoint=checkpoint, resume=resume, **kwargs,
    )
    repair_wall, repair_cpu = sw.wall_s, sw.cpu_s
    if res.interrupted:  # the checkpoint holds the last finished outer iteration
        raise KeyboardInterrupt
    repaired = res.policy
    eps8 = certify_eps(noise) if certify_eps8 is None else np.asarray(certify_eps8, dtype=np.float64)
    cert_doms = certify_domains(spec, eps8, obs)

    def score(w: Windows) -> tuple[dict[str, Any], dict[str, Any]]:
        m = evaluate(spec, policy, repaired, predictor, w.states, w.actions, w.features)
        pm = m if pspec is spec else evaluate(pspec, policy, repaired, predictor, w.states, w.actions, w.features)
        return m, pm

    m_tr, pm_tr = score(tr)
    m_va, pm_va = score(va)
    result: dict[str, Any] = {
        "case": case,
        "title": CASE_TITLES[case],
        "spec": SPEC_FILES[case],
        "observation": obs,
        "paper_E": PAPER_E[case],
        "settings": {**st.to_json(), "quick_overrides": QUICK_REPAIR if quick else {}},
        "repair": {
            "safe_on_repair_set": res.safe,
            "stop_reason": res.stop_reason,
            "interrupted": res.interrupted,
            "outer_iterations": len(res.history),
            "best_iteration": res.best_iteration,
            "n_repair_states": int(s_rep.shape[0]),
            "violations_before": res.violations_before,
            "violations_after": res.violations_after,
            "max_residual_after": res.max_residual_after,
            "tolerance": res.tolerance,
            "margin": res.margin,
            "wall_s": repair_wall,
            "cpu_s": repair_cpu,
            "history": res.history,
        },
        "train": {"table": table_row(m_tr, pm_tr), "metrics": m_tr},
        "validation": {"table": table_row(m_va, pm_va), "metrics": m_va},
    }
    arrays: dict[str, Any] = {
        "validation_before": case_signals(policy, predictor, va),
        "validation_after": case_signals(repaired, predictor, va),
        "validation_expert_ankle": va.actions,
        "validation_true_forces": va.features.reshape(len(va), Q, 8)[:, :, 4:],
    }
    result["validation"]["signals"] = {
        "original": signal_summary(arrays["validation_before"]),
        "repaired": signal_summary(arrays["validation_after"]),
    }
    if do_certify:
        result["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, va.states,
                                                certify_samples, certify_time_budget, seed, progress, case)
    if do_replay:
        _progress(f"[{case}] closed-loop replay of the validation walk ...", progress)
        rp_orig = closed_loop_replay(policy, predictor, vw, obs)
        rp_rep = closed_loop_replay(repaired, predictor, vw, obs)
        result["replay"] = {"original": rp_orig["summary"], "repaired": rp_rep["summary"]}
        arrays["replay"] = {"original": rp_orig, "repaired": rp_rep, "recorded_ankle": vw.ankle[H:]}
    if eval_walk is not None:
        ev = window_walk(eval_walk, obs)
        m_ev, pm_ev = score(ev)
        ev_out: dict[str, Any] = {"table": table_row(m_ev, pm_ev), "metrics": m_ev, "n": len(ev)}
        if do_certify:
            ev_out["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, ev.states,
                                                    certify_samples, certify_time_budget, seed, progress, f"{case}/eval",
                                                    original=certify_eval_original)
        result["eval"] = ev_out
    return repaired, result, arrays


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
    progress: bool = True,
) -> dict[str, Any]:
    """Train, repair, certify and replay every case; write models and the report into ``out_dir``.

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
    for case in cases:
        obs = CASE_OBSERVATION[case]
        policy, predictor = trained[obs]
        sw = Stopwatch()
        try:
            repaired, res, arr = run_case(
                case, policy, predictor, seed=seed, quick=quick, train_walk=train_walk, validation_walk=val_walk,
                eval_walk=eval_walk, certify_samples=n_cert, certify_time_budget=t_cert, certify_eps8=eps8,
                do_certify=n_cert > 0, certify_eval_original=not quick,
                checkpoint=work / _checkpoint_name(case, seed, quick, policy, predictor),
                progress=progress,
            )
        except KeyboardInterrupt:
            _progress(f"interrupted during {case} (finished training and repair iterations are kept in {work})", True)
            raise
        timing[f"case_{case}"] = sw.to_json()
        save_model(repaired, out / f"repaired_{case}.sarpmodel")
        results[case] = res
        arrays[case] = arr
        t = res["validation"]["table"]
        _progress(f"[{case}] validation: E = {_pct(t['E'])}, safe {t['safe_pct_before']:.1f}% -> {t['safe_pct_after']:.1f}%, "
                  f"newly unsafe {t['newly_unsafe']}", progress)
    timing["total_wall_s"] = total.wall_s
    timing["total_cpu_s"] = total.cpu_s
    config = {
        "seed": seed,
        "quick": quick,
        "cases": list(cases),
        "H": H,
        "Q": Q,
        "certify_samples": n_cert,
        "certify_time_budget_s": t_cert,
        "certify_eps_scale": CERTIFY_EPS_SCALE,
        "certify_eval_original": not quick,
        "eval_data": None if eval_data is None else str(eval_data),
        "settings": {c: DEFAULT_SETTINGS[c].to_json() for c in cases},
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
        report["eval"] = {
            c: {k: results[c]["eval"]["table"][k] for k in
                ("E", "RC_pressure", "RC_action", "SE_state", "SE_action", "safe_pct_before", "safe_pct_after")}
            | {"n": results[c]["eval"]["n"],
               "certification_verdict": results[c]["eval"].get("certification", {}).get("repaired", {}).get("verdict")}
            for c in cases
        }
    write_report(out, report, arrays)
    return report


def _checkpoint_name(case: str, seed: int, quick: bool, policy: nn.Module, predictor: nn.Module) -> str:
    """Repair checkpoint file name, keyed by everything that shapes the repair: a changed recipe
    or model starts a fresh repair instead of tripping over a stale checkpoint."""
    st = DEFAULT_SETTINGS[case]
    key = json.dumps({"case": case, "seed": seed, "settings": st.to_json(), "quick": QUICK_REPAIR if quick else None,
                      "policy": model_hash(policy), "predictor": model_hash(predictor)}, sort_keys=True, default=str)
    return f"repair_{case}_s{seed}{'_quick' if quick else ''}_{hashlib.sha256(key.encode()).hexdigest()[:12]}.ckpt"


def _pct(v: float | None) -> str:
    return "n/a (no unsafe samples)" if v is None else f"{v:.2f}%"
