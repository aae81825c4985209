"""Benchmark: the full (non-quick) prosthesis demo, all three cases, cold cache and warm cache.

    .venv/bin/python benchmarks/bench_demo.py                 # seed 0, cold + warm
    .venv/bin/python benchmarks/bench_demo.py --seeds 0 1 2   # a cold run per seed, warm rerun of the first
    .venv/bin/python benchmarks/bench_demo.py --predictor-study   # predictor variants -> bench_predictor_study.json

    .venv/bin/python benchmarks/bench_demo.py --seeds 0 1 2 --no-warm --variant guarded

Runs exactly what ``sarp demo prosthesis --out DIR`` runs (`sarpdsl.casestudies.prosthesis.run_demo`):
training, feasibility search, the repair-certify loop, certification, closed-loop replay, report.
Per case and seed it records the held-out / tuning / whole-validation E, E_witnessed and
witnessed share, the plans' guard and jaggedness shares, the loop rounds, and the share of
validation boxes that HOLD next to the same share in ``--baseline`` (the run before issue 10).
The JSON is rewritten after every seed; ``--append`` keeps earlier seeds' runs. "Cold" deletes DIR first (no trained
models, no repair checkpoints); "warm" reruns into the same DIR (training and repair come from the
cache, certification, replay and report are redone). Writes ``benchmarks/results/bench_demo.json``
with wall and CPU seconds per stage, the Table II analogue per case and seed, certification
verdict counts, replay maxima, machine info (nproc, torch threads, load average) and versions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sarpdsl.casestudies import prosthesis as P  # noqa: E402
from sarpdsl.casestudies.harness import cpu_seconds  # noqa: E402
from sarpdsl.networks.models import atomic_write_bytes  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

BUDGET_S = 600.0  # the budget: all three cases in <= 10 minutes on 2 cores


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _loadavg() -> list[float] | None:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return None


_SPLIT_KEYS = ("E", "E_witnessed", "witnessed_pct", "n_unsafe_before", "n_witnessed", "E_pressure_only",
               "E_layer_witnessed", "layer_witnessed_pct", "n_layer_witnessed")


def _split(block: dict[str, Any]) -> dict[str, Any]:
    """One split's digest: the issue's keys plus both policies' plan signals."""
    return {k: block.get(k) for k in _SPLIT_KEYS} | {"n": block["n"], "table": block["table"],
                                                      "signals": block["signals"]}


def _digest(report: dict[str, Any]) -> dict[str, Any]:
    """Per case: validation/train tables, tune/held-out digests, loop rounds, certification counts
    and seconds, replay maxima, repair info."""
    out: dict[str, Any] = {}
    for case, res in report["cases"].items():
        d: dict[str, Any] = {
            "validation": res["validation"]["table"],
            "train": res["train"]["table"],
            "splits": {k: _split(res[k]) for k in ("validation", "tune", "heldout")},
            "paper_E": res["paper_E"],
            "case_timing": res.get("timing"),
            "repair": {k: res["repair"][k] for k in ("stop_reason", "safe_on_repair_set", "outer_iterations",
                                                      "n_repair_states", "wall_s", "cpu_s")},
        }
        if "loop" in res:
            lp = res["loop"]
            d["loop"] = {k: lp.get(k) for k in ("rounds", "certified", "stop_reason", "certify_boxes", "final_repair_set",
                                                "time_cap_hit", "warm_outer_iterations")} | {"history": lp["history"]}
        if "certification" in res:
            d["certification"] = {}
            for who in ("original", "repaired"):
                c = res["certification"][who]
                boxes = [e["boxes"] for e in c["entries"]]
                d["certification"][who] = {
                    "verdict": c["verdict"],
                    "n_boxes": c["n_boxes"],
                    **{k: sum(b.get(k, 0) for b in boxes) for k in ("holds", "violated", "unknown")},
                    "seconds": c["seconds"],
                }
        if "replay" in res:
            d["replay"] = {who: {k: res["replay"][who][k] for k in ("max_predicted_force", "max_action_rate",
                                                                   "max_plan_rate", "pct_steps_force_ge_50")}
                           for who in ("original", "repaired")}
        out[case] = d
    return out


def _one(out: Path, seed: int, certify_samples: int | None, certify_time: float | None, variant: str,
         workers: int | None = None) -> dict[str, Any]:
    t0, c0 = time.perf_counter(), cpu_seconds()  # CPU of this process and of the demo's case workers
    load0 = _loadavg()
    report = P.run_demo(out, seed=seed, quick=False, certify_samples=certify_samples,
                        certify_time_budget=certify_time, variant=variant, progress=True, workers=workers)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    stages = dict(report["timing"])
    for case, res in report["cases"].items():
        if "certification" in res:
            stages[f"certify_{case}_s"] = sum(res["certification"][w]["seconds"] or 0.0 for w in ("original", "repaired"))
        stages[f"repair_{case}"] = {"wall_s": res["repair"]["wall_s"], "cpu_s": res["repair"]["cpu_s"]}
    return {"wall_s": wall, "cpu_s": cpu, "workers": report["timing"].get("workers", 1), "loadavg_before": load0,
            "loadavg_after": _loadavg(), "stages": stages,
            "cases": _digest(report), "noise": report["noise"], "models": {
                obs: {"predictor_validation": {g: m["predictor_accuracy"]["validation"][g] for g in ("limbs", "forces")},
                      "policy_validation": m["policy_accuracy"]["validation"],
                      "policy_epochs": m["policy_training"]["epochs_run"],
                      "predictor_epochs": m["predictor_training"]["epochs_run"]}
                for obs, m in report["models"].items()}}


def predictor_study(json_path: Path, seed: int) -> int:
    """Train predictor variants per observation, *selected by the train-tail holdout* (the
    validation split is reported, never used to choose), to see whether the weak force
    prediction can be improved cheaply. Writes ``json_path``."""
    import dataclasses

    base = P.TrainConfig()
    variants = {
        "default (2x256)": base,
        "input noise 0.1": dataclasses.replace(base, input_noise=0.1),
        "input noise 0.3": dataclasses.replace(base, input_noise=0.3),
        "weight decay 1e-3": dataclasses.replace(base, weight_decay=1e-3),
        "linear skip path": dataclasses.replace(base, predictor_skip=True),
        "2x128": dataclasses.replace(base, predictor_hidden=(128, 128)),
        "2x512": dataclasses.replace(base, predictor_hidden=(512, 512)),
    }
    out: dict[str, Any] = {}
    t_all, c_all = time.perf_counter(), time.process_time()
    for obs in ("full", "partial"):
        tr, va = P.load_windows("train", obs), P.load_windows("validation", obs)  # type: ignore[arg-type]
        fit, hold = P.split_holdout(tr)
        rows = {}
        for name, cfg in variants.items():
            t0, c0 = time.perf_counter(), time.process_time()
            pred, info = P.train_predictor(fit, hold, seed=seed, config=cfg)
            h, v = P.predictor_accuracy(pred, hold), P.predictor_accuracy(pred, va)
            rows[name] = {"config": cfg.to_json(), "epochs": info["epochs_run"], "best_epoch": info["best_epoch"],
                          "holdout_forces_r2": h["forces"]["r2"], "holdout_limbs_r2": h["limbs"]["r2"],
                          "validation_forces_r2": v["forces"]["r2"], "validation_limbs_r2": v["limbs"]["r2"],
                          "validation_force50_agreement": v["force50_agreement"],
                          "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
            print(f"  {obs:7s} {name:18s} holdout forces R2 {h['forces']['r2']:.3f}  validation {v['forces']['r2']:.3f}",
                  file=sys.stderr, flush=True)
        best = max(rows, key=lambda k: rows[k]["holdout_forces_r2"])
        out[obs] = {"variants": rows, "chosen_by_holdout": best}
    result = {"benchmark": "bench_demo --predictor-study", "seed": seed, "selection": "train-tail holdout forces R2",
              "wall_s": time.perf_counter() - t_all, "cpu_s": time.process_time() - c_all,
              "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "cpu": _cpu_model()},
              "results": out, "provenance": provenance({"seed": seed})}
    atomic_write_bytes(json_path, json.dumps(result, indent=1).encode())
    print(f"wrote {json_path}: chosen by holdout: " + ", ".join(f"{o}: {r['chosen_by_holdout']}" for o, r in out.items()))
    return 0


def _holds_pct(case_digest: dict[str, Any]) -> float | None:
    """% of the repaired policy's validation boxes x constraints that HOLD."""
    c = case_digest.get("certification", {}).get("repaired")
    if not c:
        return None
    total = c["holds"] + c["violated"] + c["unknown"]
    return 100.0 * c["holds"] / total if total else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2 = the machine's cores)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench_demo"), help="work directory (deleted for cold runs)")
    ap.add_argument("--no-warm", action="store_true", help="skip the warm-cache rerun (of the first seed)")
    ap.add_argument("--variant", choices=("guarded", "guarded-single", "guarded-blend", "guarded-penalty", "paper"),
                    default="guarded")
    ap.add_argument("--append", action="store_true", help="keep the other seeds' runs already in --json")
    ap.add_argument("--baseline", default=str(ROOT / "benchmarks" / "results" / "bench_demo_before_issue10.json"),
                    help="an earlier bench_demo.json whose certificate box counts are shown next to the new ones")
    ap.add_argument("--workers", type=int, default=None,
                    help="the demo's case worker processes (default: the demo's own, DEMO_WORKERS; 1 = serial)")
    ap.add_argument("--certify-samples", type=int, default=None)
    ap.add_argument("--certify-time", type=float, default=None)
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_demo.json"))
    ap.add_argument("--predictor-study", action="store_true", help="only the predictor-variant study (1 thread)")
    args = ap.parse_args()
    if args.predictor_study:
        torch.set_num_threads(1)
        return predictor_study(ROOT / "benchmarks" / "results" / "bench_predictor_study.json", args.seeds[0])
    torch.set_num_threads(args.threads)
    runs: list[dict[str, Any]] = []
    baseline_path = Path(args.baseline).resolve()
    baseline = json.loads(baseline_path.read_text())["runs"] if baseline_path.is_file() else []
    path = Path(args.json)
    if args.append and path.is_file():  # keep the other seeds' runs of an earlier invocation (same variant)
        old = json.loads(path.read_text())
        if old.get("config", {}).get("variant") == args.variant:
            runs = [r for r in old.get("runs", []) if r["seed"] not in args.seeds]
    for seed in args.seeds:
        out = Path(args.out) / f"seed{seed}"
        if out.exists():
            shutil.rmtree(out)  # cold: no cached models, no repair checkpoints
        print(f"== seed {seed}: cold run", file=sys.stderr, flush=True)
        cold = _one(out, seed, args.certify_samples, args.certify_time, args.variant, args.workers)
        entry: dict[str, Any] = {"seed": seed, "cold": cold}
        if not args.no_warm and seed == args.seeds[0]:
            print(f"== seed {seed}: warm run (cached training and repair)", file=sys.stderr, flush=True)
            warm = _one(out, seed, args.certify_samples, args.certify_time, args.variant, args.workers)
            entry["warm"] = {k: warm[k] for k in ("wall_s", "cpu_s", "loadavg_before", "loadavg_after", "stages")}
            # the cache must reproduce the cold run's numbers exactly
            entry["warm_reproduces_cold"] = all(
                warm["cases"][c]["validation"] == cold["cases"][c]["validation"] for c in cold["cases"])
        runs.append(entry)
        runs.sort(key=lambda r: r["seed"])
        print(f"   cold {cold['wall_s']:.1f} s wall / {cold['cpu_s']:.1f} s CPU", file=sys.stderr, flush=True)
        _write(path, runs, baseline, baseline_path, args)  # after every seed, so a cut-off run keeps what it did
    return 0


def _write(path: Path, runs: list[dict[str, Any]], baseline: list[dict[str, Any]], baseline_path: Path,
           args: argparse.Namespace) -> None:
    summary: dict[str, Any] = {}
    for case in P.CASES:
        es = [r["cold"]["cases"][case]["validation"]["E"] for r in runs]
        es_f = [e for e in es if e is not None]
        summary[case] = {
            "paper_E": P.PAPER_E[case],
            "validation_E_per_seed": es,
            "validation_E_mean": float(np.mean(es_f)) if es_f else None,
            "validation_E_min": min(es_f) if es_f else None,
            "validation_E_max": max(es_f) if es_f else None,
            "certificate_repaired_per_seed": [r["cold"]["cases"][case].get("certification", {}).get("repaired", {})
                                              .get("verdict") for r in runs],
            "validation_boxes_holds_pct_per_seed": [_holds_pct(r["cold"]["cases"][case]) for r in runs],
            "baseline_validation_boxes_holds_pct_per_seed": [_holds_pct(b["cold"]["cases"][case]) for b in baseline
                                                             if case in b["cold"]["cases"]],
            "loop_rounds_per_seed": [r["cold"]["cases"][case].get("loop", {}).get("rounds") for r in runs],
            "loop_certified_per_seed": [r["cold"]["cases"][case].get("loop", {}).get("certified") for r in runs],
        }
        for split in ("tune", "heldout", "validation"):
            for k in ("E", "E_witnessed", "witnessed_pct", "E_layer_witnessed", "layer_witnessed_pct"):
                summary[case][f"{split}_{k}_per_seed"] = [r["cold"]["cases"][case]["splits"][split].get(k) for r in runs]
            for who in ("original", "repaired"):
                for k in ("pct_windows_inside_guards", "pct_windows_plan_rate_gt_5", "max_plan_rate"):
                    summary[case][f"{split}_{who}_{k}_per_seed"] = [
                        r["cold"]["cases"][case]["splits"][split]["signals"][who][k] for r in runs]
    cold_walls = [r["cold"]["wall_s"] for r in runs]
    config = {"seeds": [r["seed"] for r in runs], "threads": args.threads, "cases": list(P.CASES),
              "certify_samples": args.certify_samples or P.CERTIFY_SAMPLES,
              "certify_time_budget_s": args.certify_time or P.CERTIFY_TIME,
              "variant": args.variant, "workers": args.workers,
              "baseline": str(baseline_path.relative_to(ROOT)) if baseline else None,
              "settings": {c: P.VARIANT_SETTINGS[args.variant][c].to_json() for c in P.CASES}}
    result = {
        "benchmark": "bench_demo",
        "what": "sarp demo prosthesis (full scale, all three cases): train + repair + certify + replay + report",
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "cpu": _cpu_model(),
                    "platform": platform.platform(), "python": platform.python_version(),
                    "note": "shared machine: other jobs ran at the same time (see loadavg_before/after)"},
        "config": config,
        "budget_s": BUDGET_S,
        "cold_wall_s_max": max(cold_walls),
        "cold_cpu_s_max": max(r["cold"]["cpu_s"] for r in runs),
        "cold_loadavg_before_after": [[r["cold"]["loadavg_before"], r["cold"]["loadavg_after"]] for r in runs],
        "within_budget": max(cold_walls) <= BUDGET_S,
        "summary": summary,
        "runs": runs,
        "provenance": provenance(config),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, json.dumps(result, indent=1, default=float).encode())
    print(f"wrote {path}; cold wall {', '.join(f'{w:.0f}' for w in cold_walls)} s (budget {BUDGET_S:.0f} s)")
    for case, s in summary.items():
        print(f"  {case:17s} held-out E {s['heldout_E_per_seed']} E_witnessed {s['heldout_E_witnessed_per_seed']} "
              f"witnessed {s['heldout_witnessed_pct_per_seed']}  certificate {s['certificate_repaired_per_seed']} "
              f"HOLDS % {s['validation_boxes_holds_pct_per_seed']} (before: {s['baseline_validation_boxes_holds_pct_per_seed']})")




if __name__ == "__main__":
    raise SystemExit(main())
