"""Pressure repair with physical guards: can repair still exploit the predictor?

With the committed recipe (`DEFAULT_SETTINGS["pressure_full"]`) the pressure_full repair reaches
validation E = 100% by planning ankle angles the expert never produced (far outside the train
range, jagged), where the learned predictor's force output is meaningless. This benchmark repairs
the same cached case-study models against ``specs/prosthesis_pressure_full_guarded.sarp`` (the
pressure limit plus ``ankle_range: -20 deg <= ankle <= 70 deg`` and ``ankle_rate: |Δankle| <= 5 deg``),
mirroring `prosthesis.run_case` (train-walk repair set, PGD worst cases within ± eps_scale x the
estimated sensor noise, lr 1e-4) with two margin configurations, because the repair option
``margin`` is one number applied to every scalar residual in its own unit:

* ``global_m5``: the pressure_full recipe unchanged (margin 5): force target <= 44.9, but also a
  rate target of |Δankle| <= 0 deg and a range target of -15..65 deg;
* ``tight_m1``: repair against an in-memory copy of the guarded spec whose pressure limit is
  tightened to ``pressure <= 45`` with margin option 1 (targets: force <= 44, range -19..69 deg,
  rate <= 4 deg); scoring always uses the guarded spec as written;
* ``tight_m1_noaug``: ``tight_m1`` without the PGD worst cases (does the repair set alone fit?);
* ``tight_m1_noaug_long``: ``tight_m1_noaug`` with 60 outer iterations of 20 epochs (4 x the budget).

Scored on the validation walk (never seen by repair) and train with `sarpdsl.repairing.metrics.evaluate`:
E for the whole guarded spec and for the pressure constraint alone (`prosthesis_pressure_full.sarp`),
% windows whose plan changes by > 5 deg in one step, ankle min/max, SE_action, SE_state, the
train SafetyCheck and repair wall/CPU seconds. Writes ``benchmarks/results/bench_guarded_pressure.json``.

Measured (seeds 0-2, all four configs): the train SafetyCheck fails every run (30/60 outer
iterations used up, 113-336 repair states still violating), validation E of the pressure constraint
alone falls to 40-71% (100% unguarded), and repaired plans still leave -20..70 deg on validation
(ankle -48.9..98.5): with the guards the pressure limit is not reachable through this predictor.

    .venv/bin/python benchmarks/bench_guarded_pressure.py
    .venv/bin/python benchmarks/bench_guarded_pressure.py --seeds 0 --configs tight_m1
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

import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.settings import DEFAULT_SETTINGS
from sarpdsl.language.spec import load_spec, parse_spec
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.repairing.metrics import evaluate
from sarpdsl.repairing.sarp import repair
from sarpdsl.reports.provenance import provenance

ROOT = Path(__file__).resolve().parent.parent
GUARDED = ROOT / "specs" / "prosthesis_pressure_full_guarded.sarp"
PRESSURE = ROOT / "specs" / "prosthesis_pressure_full.sarp"
BASE = DEFAULT_SETTINGS["pressure_full"]
CONFIGS: dict[str, dict[str, Any]] = {
    "global_m5": {"repair": dict(BASE.repair), "pressure_line": None},
    "tight_m1": {"repair": {**BASE.repair, "margin": 1.0}, "pressure_line": "constraint pressure_limit: pressure <= 45"},
    "tight_m1_noaug": {"repair": {**BASE.repair, "margin": 1.0, "augment": "none"},
                       "pressure_line": "constraint pressure_limit: pressure <= 45"},
    "tight_m1_noaug_long": {"repair": {**BASE.repair, "margin": 1.0, "augment": "none", "outer_iterations": 60,
                                       "epochs": 20},
                            "pressure_line": "constraint pressure_limit: pressure <= 45"},
}
KEYS = ("E", "safe_pct_before", "safe_pct_after", "n_unsafe_before", "n_unsafe_after", "newly_unsafe",
        "RC_action", "SE_action", "SE_state")
ORIG_LINE = "constraint pressure_limit: pressure < 50 margin 0.1"


def repair_spec(config: str) -> Any:
    """The spec repair trains on: the guarded spec, or a copy with a tightened pressure limit."""
    text = GUARDED.read_text()
    line = CONFIGS[config]["pressure_line"]
    if line is None:
        return load_spec(str(GUARDED))
    if ORIG_LINE not in text:
        raise RuntimeError(f"{GUARDED} no longer contains {ORIG_LINE!r}")
    return parse_spec(text.replace(ORIG_LINE, line), path=f"{GUARDED.name}[{config}]")


def plan_stats(policy: torch.nn.Module, predictor: torch.nn.Module, windows: Any) -> dict[str, float]:
    """Ankle plans of ``policy`` on ``windows``: the case study's side-effect digest
    (`prosthesis.signal_summary`: plan rate and predicted force) plus the plans' range."""
    sig = P.case_signals(policy, predictor, windows)
    a = sig["ankle"]  # (N, 30)
    out_of_range = (a.min(axis=1) < -20.0) | (a.max(axis=1) > 70.0)
    return {**P.signal_summary(sig), "ankle_min": float(a.min()), "ankle_max": float(a.max()),
            "pct_windows_out_of_range": 100.0 * float(out_of_range.mean())}


def run_one(seed: int, config: str, *, cache_dir: str) -> dict[str, Any]:
    policy, predictor, tinfo = P.train_models("full", seed=seed, cache_dir=cache_dir)
    guarded, pspec, rspec = load_spec(str(GUARDED)), load_spec(str(PRESSURE)), repair_spec(config)
    tw, vw = P.load_walk("train"), P.load_walk("validation")
    tr, va = P.window_walk(tw, "full"), P.window_walk(vw, "full")
    kwargs = dict(CONFIGS[config]["repair"])
    if kwargs.get("augment", "none") != "none":
        kwargs["eps"] = P.state_eps(P.sensor_noise(tw), "full", BASE.augment_eps_scale)
    t0, c0 = time.perf_counter(), time.process_time()
    res = repair(rspec, policy, predictor, {"states": tr.states, "actions": tr.actions}, seed=seed, progress=False, **kwargs)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rep = res.policy
    out: dict[str, Any] = {
        "seed": seed, "config": config, "repair_options": {k: v for k, v in kwargs.items() if k != "eps"},
        "augment_eps_scale": BASE.augment_eps_scale, "repair_spec_pressure_line": CONFIGS[config]["pressure_line"] or ORIG_LINE,
        "train_safety_check": res.safe,
        "train_safety_check_spec": "tightened copy" if CONFIGS[config]["pressure_line"] else "guarded",
        "stop_reason": res.stop_reason, "outer_iterations": len(res.history), "best_iteration": res.best_iteration,
        "n_repair_states": int(tr.states.shape[0]), "repair_violations_before": res.violations_before,
        "repair_violations_after": res.violations_after, "repair_wall_s": wall, "repair_cpu_s": cpu,
        "models_from_cache": bool(tinfo.get("from_cache")),
    }
    for name, w in (("train", tr), ("validation", va)):
        mg = evaluate(guarded, policy, rep, predictor, w.states, w.actions, w.features)
        mp = evaluate(pspec, policy, rep, predictor, w.states, w.actions, w.features)
        out[name] = {"guarded": {k: mg[k] for k in KEYS}, "pressure_only": {k: mp[k] for k in KEYS},
                     "plans_original": plan_stats(policy, predictor, w), "plans_repaired": plan_stats(rep, predictor, w)}
    return out


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: the box is shared)")
    ap.add_argument("--cache-dir", default=str(ROOT / "runs" / "model-cache"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_guarded_pressure.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    w0, c0 = time.perf_counter(), time.process_time()
    runs = []
    for seed in args.seeds:
        for cfg in args.configs:
            r = run_one(seed, cfg, cache_dir=args.cache_dir)
            runs.append(r)
            v = r["validation"]
            po, pr = v["plans_original"], v["plans_repaired"]
            print(f"seed {seed} {cfg:9s}: train check {r['train_safety_check']} ({r['outer_iterations']} it, "
                  f"{r['repair_wall_s']:.1f} s wall, {r['repair_cpu_s']:.1f} s cpu) | val E guarded "
                  f"{_fmt(v['guarded']['E'])}, E pressure {_fmt(v['pressure_only']['E'])}, safe guarded "
                  f"{v['guarded']['safe_pct_before']:.1f}->{v['guarded']['safe_pct_after']:.1f}% | |Δankle|>5 "
                  f"{po['pct_windows_plan_rate_gt_5']:.1f}->{pr['pct_windows_plan_rate_gt_5']:.1f}% | ankle "
                  f"[{pr['ankle_min']:.1f}, {pr['ankle_max']:.1f}] | SE_action {v['guarded']['SE_action']:.1f}, "
                  f"SE_state {v['guarded']['SE_state']:.1f}", flush=True)
    result = {
        "benchmark": "bench_guarded_pressure",
        "what": "pressure_full repair against specs/prosthesis_pressure_full_guarded.sarp (train walk), scored on validation",
        "spec": str(GUARDED.relative_to(ROOT)), "configs": CONFIGS, "base_settings": BASE.to_json(),
        "runs": runs,
        "wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_avg_1_5_15_at_end": list(os.getloadavg())},
        "note": "the 2-core machine is shared by ~5 engineers; wall times include contention, CPU seconds do not",
        "provenance": provenance({"seeds": args.seeds, "configs": args.configs, "threads": args.threads,
                                  "cache_dir": args.cache_dir}),
    }
    atomic_write_bytes(args.out, (json.dumps(result, indent=1) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
