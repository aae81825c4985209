"""Issue 10: is "E_witnessed >= 99 %" compatible with "no more jagged than the original"? (tuning half only)

The feasibility witnesses behind E_witnessed are admissible plans under the guarded spec (steps
<= 8 deg). This script searches the same unsafe-before windows again (`sarpdsl.feasibility`, the
demo's search options) under the same spec with the rate guard tightened to ``--rate`` deg
(default 5, the jaggedness threshold of `signals.*.pct_windows_plan_rate_gt_5`), and reports,
among the windows with an 8-deg witness, the share that also has a smooth witness
(``smooth_share_of_witnessed``), and the *no-more-jagged ceiling*: the share of 8-deg-witnessed
windows where a plan exists that satisfies the spec and is no more jagged than the original
plan in the sense of the metric (a smooth witness if the original plan's steps are all <= the
rate, else the 8-deg witness; an upper bound, since an original step above the rate
allows only that window to be jagged). Only the tuning half of validation is scored.
Writes ``benchmarks/results/bench_prosthesis_smooth_ceiling.json``.

    python benchmarks/bench_prosthesis_smooth_ceiling.py --seeds 0 --cases pressure_full pressure_partial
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
from sarpdsl.casestudies.prosthesis.data import split_tune_heldout, window_walk
from sarpdsl.casestudies.prosthesis.scoring import constraint_safe, witness_search
from sarpdsl.language.spec import as_spec, load_spec
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.reports.provenance import provenance

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "bench_prosthesis_smooth_ceiling.json"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--cases", nargs="+", default=["pressure_full", "pressure_partial"])
    ap.add_argument("--rate", type=float, default=5.0)
    ap.add_argument("--cache", default=str(ROOT / "runs" / "model-cache"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows: list[dict[str, Any]] = json.loads(OUT.read_text()).get("runs", []) if OUT.is_file() else []
    for seed in args.seeds:
        for case in args.cases:
            t0, c0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()
            obs = P.CASE_OBSERVATION[case]
            policy, predictor, _ = P.train_models(obs, seed, cache_dir=args.cache)
            path = P.spec_path(case, "guarded")
            spec = load_spec(str(path))
            text = path.read_text()
            if "|Δankle| <= 8 deg" not in text:
                raise SystemExit(f"{path}: expected the rate guard `|Δankle| <= 8 deg`")
            smooth = as_spec(text.replace("|Δankle| <= 8 deg", f"|Δankle| <= {args.rate:g} deg"))
            tune, _ = split_tune_heldout(window_walk(P.load_walk("validation"), obs))
            unsafe = ~constraint_safe(spec, policy, predictor, tune.states)["all"]
            st, ac = tune.states[unsafe], tune.actions[unsafe]
            wit8, _, _ = witness_search(spec, predictor, st, ac, policy, seed, False)
            wit5, _, _ = witness_search(smooth, predictor, st, ac, policy, seed, False)
            with torch.no_grad():
                orig_rate = np.abs(np.diff(policy(torch.from_numpy(st)).numpy(), axis=1)).max(axis=1)
            reach = np.where(orig_rate <= args.rate, wit5, wit8)
            n8 = int(wit8.sum())
            row = {"seed": seed, "case": case, "rate_deg": args.rate, "split": "tune", "n_unsafe_before": int(unsafe.sum()),
                   "witnessed_8deg": n8, "witnessed_smooth": int(wit5.sum()),
                   "witnessed_pct_8deg": 100.0 * n8 / max(int(unsafe.sum()), 1),
                   "witnessed_pct_smooth": 100.0 * float(wit5.sum()) / max(int(unsafe.sum()), 1),
                   "smooth_share_of_witnessed": 100.0 * float((wit5 & wit8).sum()) / max(n8, 1),
                   "no_more_jagged_ceiling_of_witnessed": 100.0 * float((reach & wit8).sum()) / max(n8, 1),
                   "orig_rate_gt_pct_of_unsafe": 100.0 * float(np.mean(orig_rate > args.rate)) if unsafe.any() else None,
                   "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                   "load_before": list(load0), "load_after": list(os.getloadavg())}
            print(json.dumps(row), flush=True)
            rows = [r for r in rows if (r["seed"], r["case"], r["rate_deg"]) != (seed, case, args.rate)] + [row]
            out = {"benchmark": "bench_prosthesis_smooth_ceiling",
                   "what": "share of the witnessed unsafe-before tuning windows that also have a witness with steps <= "
                           "rate deg (tuning half of validation only)", "runs": rows,
                   "provenance": provenance({"seeds": args.seeds, "cases": args.cases, "rate": args.rate})}
            atomic_write_bytes(OUT, json.dumps(out, indent=1).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
