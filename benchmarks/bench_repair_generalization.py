"""Does repair generalise? Repair on the real train walk, measure on the validation walk.

For each prosthesis case (pressure_full, pressure_partial, action_rate) and seed, the case
study's models (`sarpdsl.casestudies.prosthesis.train_models`, cached under runs/model-cache)
are repaired by the demo's own code path (`prosthesis.run_case`, certification and replay off)
with two configurations:

* ``paper``: the plain paper loop (`PAPER_SETTINGS`: the spec's repair defaults, no margin,
  no augmentation, stop at the first passing SafetyCheck);
* ``paper_lrdecay``: the same loop with ``cap_lr_decay=0.5`` (halve the learning rate after
  every outer iteration once μ is capped), an attempt to stop the loop oscillating at
  μ = mu_max. Measured (seeds 0-2): it passes the train SafetyCheck only on pressure_full and
  action_rate seed 0 (elsewhere the lr decays to nothing first), and even where it passes on
  train, validation E is low (action rate seed 0: 26.7%): fitting the repair set is not enough;
* ``robust``: the case study's `DEFAULT_SETTINGS` (lr 1e-4, a safety margin, PGD worst cases
  within ± eps around the repair states, time-stretched walk copies for action rate);
* ``robust_smooth`` (not run by default): ``robust`` plus ``smooth_weight=10`` (penalise
  ||Δ_t π_θ(s) − Δ_t π_orig(s)||² along the ankle plan), an attempt to stop the pressure repairs
  lowering the predicted forces with jagged ankle plans.

Every run is scored on the validation windows (never seen by training or repair) and on the
train windows with `sarpdsl.repairing.metrics.evaluate` (E, % safe, newly unsafe, RC, SE), plus the plan
jaggedness on validation (`prosthesis.signal_summary`: % of windows whose plan changes by more
than 5 deg in one step, the largest step change), original and repaired. Per-run
numbers and mean/min/max per case and configuration go to
``benchmarks/results/bench_repair_generalization.json``.

    .venv/bin/python benchmarks/bench_repair_generalization.py                 # 3 cases x seeds 0,1,2 x 2 configs
    .venv/bin/python benchmarks/bench_repair_generalization.py --cases pressure_full --seeds 0 --configs robust
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.settings import DEFAULT_SETTINGS, PAPER_SETTINGS, CaseSettings
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.reports.provenance import provenance

ROOT = Path(__file__).resolve().parent.parent
CASES = ("pressure_full", "pressure_partial", "action_rate")
CONFIGS = ("paper", "paper_lrdecay", "robust")
ALL_CONFIGS = (*CONFIGS, "robust_smooth")
SMOOTH_WEIGHT = 10.0
PAPER_LRDECAY = CaseSettings(repair={"cap_lr_decay": 0.5})
KEYS = ("E", "safe_pct_before", "safe_pct_after", "n_unsafe_before", "n_unsafe_after", "newly_unsafe",
        "max_residual_before", "max_residual_after", "RC_action", "RC_feature", "SE_action", "SE_state")
SUMMARY_KEYS = ("E", "safe_pct_before", "safe_pct_after", "newly_unsafe", "SE_action", "SE_state", "RC_action")


def settings_for(case: str, config: str) -> CaseSettings:
    if config == "paper":
        return PAPER_SETTINGS
    if config == "paper_lrdecay":
        return PAPER_LRDECAY
    if config == "robust":
        return DEFAULT_SETTINGS[case]
    if config == "robust_smooth":
        d = DEFAULT_SETTINGS[case]
        return CaseSettings(repair={**d.repair, "smooth_weight": SMOOTH_WEIGHT}, augment_eps_scale=d.augment_eps_scale,
                            warps=d.warps)
    raise ValueError(f"unknown config {config!r}")


def run_one(case: str, seed: int, config: str, *, cache_dir: str) -> dict[str, Any]:
    """Train-or-load the models, repair with `run_case`, and collect train/validation metrics."""
    policy, predictor, tinfo = P.train_models(P.CASE_OBSERVATION[case], seed=seed, cache_dir=cache_dir)
    st = settings_for(case, config)
    _, res, _ = P.run_case(case, policy, predictor, seed=seed, settings=st, do_certify=False, do_replay=False)
    rep = res["repair"]
    pacc = tinfo.get("predictor_accuracy", {}).get("validation", {})
    return {
        "case": case, "seed": seed, "config": config, "spec": res["spec"], "settings": st.to_json(),
        "train_safety_check": rep["safe_on_repair_set"], "stop_reason": rep["stop_reason"],
        "outer_iterations": rep["outer_iterations"], "best_iteration": rep["best_iteration"],
        "n_repair_states": rep["n_repair_states"], "repair_violations_before": rep["violations_before"],
        "repair_violations_after": rep["violations_after"], "repair_max_residual_after": rep["max_residual_after"],
        "repair_wall_s": rep["wall_s"], "repair_cpu_s": rep["cpu_s"],
        "train": {k: res["train"]["metrics"][k] for k in KEYS},
        "validation": {k: res["validation"]["metrics"][k] for k in KEYS},
        "validation_table": res["validation"]["table"],
        # plan jaggedness on validation: pct_windows_plan_rate_gt_5, max_plan_rate (deg/step), ...
        "validation_signals": res["validation"]["signals"],
        "models_from_cache": bool(tinfo.get("from_cache")),
        "predictor_validation": {"forces_r2": pacc.get("forces", {}).get("r2"), "limbs_r2": pacc.get("limbs", {}).get("r2"),
                                 "force50_agreement": pacc.get("force50_agreement")},
    }


def _stats(vals: list[float]) -> dict[str, float]:
    return {"mean": float(np.mean(vals)), "min": float(np.min(vals)), "max": float(np.max(vals))}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """-> {case: {config: {seeds, train_safety_check_all, validation_<key>: {mean,min,max}, repair_*_s}}}."""
    grouped: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for r in runs:
        grouped.setdefault(r["case"], {}).setdefault(r["config"], []).append(r)
    summary: dict[str, Any] = {}
    for case, by_cfg in grouped.items():
        summary[case] = {}
        for cfg, rs in by_cfg.items():
            s: dict[str, Any] = {"seeds": [r["seed"] for r in rs],
                                 "train_safety_check_all": all(r["train_safety_check"] for r in rs),
                                 "train_newly_unsafe_total": int(sum(r["train"]["newly_unsafe"] for r in rs))}
            for key in SUMMARY_KEYS:
                vals = [r["validation"][key] for r in rs if r["validation"][key] is not None]
                if vals:
                    s[f"validation_{key}"] = _stats(vals)
            for side in ("original", "repaired"):
                for key in ("pct_windows_plan_rate_gt_5", "max_plan_rate"):
                    s[f"validation_{side}_{key}"] = _stats([r["validation_signals"][side][key] for r in rs])
            for key in ("repair_wall_s", "repair_cpu_s"):
                s[key] = _stats([r[key] for r in rs])
            summary[case][cfg] = s
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(ALL_CONFIGS))
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: the box is shared)")
    ap.add_argument("--cache-dir", default=str(ROOT / "runs" / "model-cache"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_repair_generalization.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    w0, c0 = time.perf_counter(), time.process_time()
    runs = []
    for case in args.cases:
        for seed in args.seeds:
            for cfg in args.configs:
                r = run_one(case, seed, cfg, cache_dir=args.cache_dir)
                runs.append(r)
                v = r["validation"]
                sg = r["validation_signals"]
                e = "n/a" if v["E"] is None else f"{v['E']:.2f}"
                print(f"{case:16s} seed {seed} {cfg:6s}: train safe {r['train_safety_check']} "
                      f"({r['outer_iterations']} it, {r['repair_wall_s']:.1f} s wall, {r['repair_cpu_s']:.1f} s cpu) | "
                      f"val E {e}, safe {v['safe_pct_before']:.1f}->{v['safe_pct_after']:.1f}%, newly {v['newly_unsafe']}, "
                      f"SE_action {v['SE_action']:.1f}, SE_state {v['SE_state']:.1f}, RC_action {v['RC_action']:.1f} | "
                      f"train newly {r['train']['newly_unsafe']} | plan |Δankle|>5: "
                      f"{sg['original']['pct_windows_plan_rate_gt_5']:.1f}->{sg['repaired']['pct_windows_plan_rate_gt_5']:.1f}% "
                      f"of windows, max {sg['original']['max_plan_rate']:.1f}->{sg['repaired']['max_plan_rate']:.1f} deg/step",
                      flush=True)
    result = {
        "benchmark": "bench_repair_generalization",
        "what": "repair on the train walk (prosthesis.run_case), metrics on the validation walk (sarpdsl/data/prosthesis)",
        "settings": {"paper": PAPER_SETTINGS.to_json(), "paper_lrdecay": PAPER_LRDECAY.to_json(),
                     "robust": {c: DEFAULT_SETTINGS[c].to_json() for c in args.cases},
                     "robust_smooth": {c: settings_for(c, "robust_smooth").to_json() for c in args.cases}},
        "summary": summarise(runs),
        "runs": runs,
        "wall_s": time.perf_counter() - w0,
        "cpu_s": time.process_time() - c0,
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_avg_1_5_15_at_end": list(os.getloadavg())},
        "note": "the 2-core machine is shared by ~5 engineers; wall times include contention, CPU seconds do not",
        "provenance": provenance({"cases": args.cases, "seeds": args.seeds, "configs": args.configs,
                                  "threads": args.threads, "cache_dir": args.cache_dir}),
    }
    atomic_write_bytes(args.out, (json.dumps(result, indent=1) + "\n").encode())
    print(json.dumps(result["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
