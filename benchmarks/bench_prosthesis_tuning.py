"""Choosing the guarded prosthesis recipe on the *tuning part* only (the honest protocol).

Runs `prosthesis.run_case` (guarded variant, one repair per case: no loop, certification or
replay, to keep each candidate cheap) for candidate recipes and prints / writes only numbers on
the tuning part: the train split and the first half of validation (`data.split_tune_heldout`).
`run_case` also scores the held-out second half of validation internally; this script
neither prints nor writes those numbers, so they cannot steer the choice. Writes
``benchmarks/results/bench_prosthesis_tuning.json`` (wall + CPU seconds and the machine load per run).

    python benchmarks/bench_prosthesis_tuning.py --seeds 0 --cases pressure_full pressure_partial
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.settings import GUARDED_CASE_SETTINGS, CaseSettings
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.reports.provenance import provenance

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "bench_prosthesis_tuning.json"


# the first guarded recipe tried (per-constraint margins only), from which the candidates vary
_PLAIN = {
    "pressure_full": CaseSettings(
        repair={"lr": 1e-4, "margins": {"pressure_limit": 5.0, "ankle_range": 1.0, "ankle_rate": 0.5}, "augment": "pgd"},
        augment_eps_scale=12.0),
    "pressure_partial": CaseSettings(
        repair={"lr": 1e-4, "margins": {"pressure_limit": 3.0, "ankle_range": 1.0, "ankle_rate": 0.5}, "augment": "pgd"},
        augment_eps_scale=6.0),
}


def _candidates(case: str) -> dict[str, CaseSettings]:
    base = _PLAIN[case]
    rep = dict(base.repair)
    m = dict(rep.get("margins", {}))
    m2 = m | {"ankle_range": 2.0, "ankle_rate": 3.0}
    return {
        "base": base,
        "chosen": GUARDED_CASE_SETTINGS[case],
        "targets": dataclasses.replace(base, witness_targets=True),
        "smooth1": dataclasses.replace(base, repair=rep | {"smooth_weight": 1.0}),
        "tgt_drop_m2": dataclasses.replace(base, repair=rep | {"margins": m2}, witness_targets=True, drop_unwitnessed=True),
        "tgt_drop_m2_smooth1": dataclasses.replace(base, repair=rep | {"margins": m2, "smooth_weight": 1.0},
                                                   witness_targets=True, drop_unwitnessed=True),
        "drop_m2_smooth1": dataclasses.replace(base, repair=rep | {"margins": m2, "smooth_weight": 1.0},
                                               drop_unwitnessed=True),
        # guards weighted 10 x in the penalty
        "tgt_drop_m2_s1_w10": dataclasses.replace(
            base, repair=rep | {"margins": m2, "smooth_weight": 1.0, "weights": {"ankle_range": 10.0, "ankle_rate": 10.0}},
            witness_targets=True, drop_unwitnessed=True),
        "tgt_drop_m2_s1_w10_eps4": dataclasses.replace(
            base, repair=rep | {"margins": m2, "smooth_weight": 1.0, "weights": {"ankle_range": 10.0, "ankle_rate": 10.0}},
            witness_targets=True, drop_unwitnessed=True, augment_eps_scale=4.0),
    }


def _digest(block: dict[str, Any]) -> dict[str, Any]:
    keys = ("E", "E_witnessed", "witnessed_pct", "n_unsafe_before", "n_witnessed", "E_pressure_only",
            "E_layer_witnessed", "layer_witnessed_pct", "n_layer_witnessed")
    return {k: block.get(k) for k in keys} | {"table": block["table"], "signals": block["signals"]}


def tuning_parser(doc: str | None) -> argparse.ArgumentParser:
    """The arguments every tuning-part recipe script takes (also `bench_prosthesis_recipe.py`)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--cases", nargs="+", default=["pressure_full", "pressure_partial"])
    ap.add_argument("--configs", nargs="+", default=None)
    ap.add_argument("--cache", default=str(ROOT / "runs" / "model-cache"))
    ap.add_argument("--threads", type=int, default=1)
    return ap


def merged_runs(out: Path, row: dict[str, Any]) -> list[dict[str, Any]]:
    """The runs already in ``out`` with ``row`` replacing the one of the same (seed, case, config).

    Re-read before every write: several of these scripts may run at once (different cases)."""
    runs = json.loads(out.read_text()).get("runs", []) if out.is_file() else []
    key = (row["seed"], row["case"], row["config"])
    return [r for r in runs if (r["seed"], r["case"], r["config"]) != key] + [row]


def seed_case_models(args: argparse.Namespace) -> Iterator[tuple[int, str, torch.nn.Sequential, torch.nn.Module]]:
    """Set torch's threads, then (seed, case, policy, predictor) for every seed and case of ``args``
    (the trained models come from the cache when there)."""
    torch.set_num_threads(args.threads)
    for seed in args.seeds:
        for case in args.cases:
            policy, predictor, _ = P.train_models(P.CASE_OBSERVATION[case], seed, cache_dir=args.cache)
            yield seed, case, policy, predictor


def write_runs(out: Path, benchmark: str, what: str, runs: list[dict[str, Any]], args: argparse.Namespace) -> None:
    """Write a recipe script's runs and provenance to ``out`` (atomically; after every run)."""
    body = {"benchmark": benchmark, "what": what, "runs": runs,
            "provenance": provenance({"seeds": args.seeds, "cases": args.cases, "threads": args.threads})}
    atomic_write_bytes(out, json.dumps(body, indent=1, default=str).encode())


def main() -> int:
    args = tuning_parser(__doc__).parse_args()
    tw, vw = P.load_walk("train"), P.load_walk("validation")
    for seed, case, policy, predictor in seed_case_models(args):
        for name, st in _candidates(case).items():
            if args.configs and name not in args.configs:
                continue
            t0, c0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()
            _, res, _ = P.run_case(case, policy, predictor, seed=seed, variant="guarded", settings=st, train_walk=tw,
                                   validation_walk=vw, do_certify=False, do_replay=False, do_loop=False)
            row = {"seed": seed, "case": case, "config": name, "settings": st.to_json(),
                   "train": _digest(res["train"]), "tune": _digest(res["tune"]),
                   "repair": {k: res["repair"][k] for k in ("safe_on_repair_set", "stop_reason", "outer_iterations",
                                                           "violations_after", "per_constraint")},
                   "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                   "load_before": list(load0), "load_after": list(os.getloadavg())}
            runs = merged_runs(OUT, row)
            t, g = row["tune"], row["tune"]["signals"]["repaired"]
            print(f"seed {seed} {case:16s} {name:16s} tune E {t['E']:.1f} E_w {t['E_witnessed']} wit {t['witnessed_pct']} "
                  f"inside guards {g['pct_windows_inside_guards']:.1f}% rate>5 {g['pct_windows_plan_rate_gt_5']:.1f}% "
                  f"(orig {row['tune']['signals']['original']['pct_windows_plan_rate_gt_5']:.1f}%) "
                  f"wall {row['wall_s']:.0f}s cpu {row['cpu_s']:.0f}s", flush=True)
            write_runs(OUT, "bench_prosthesis_tuning",
                       "guarded prosthesis recipes scored on the tuning part only (train + first half of validation)",
                       runs, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
