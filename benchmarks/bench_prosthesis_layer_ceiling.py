"""Issue 10, sixth pass: how many unsafe tuning windows a layer of each rate and range can reach (tuning data only).

For pressure_full, seed by seed: the original policy's unsafe windows on the tuning half of
validation, and how many of them have a feasibility witness (`sarpdsl.feasibility`, the demo's
search options) under the spec's guards (steps <= 8 deg, -20..70 deg) and under tighter admissible
sets given as aims: steps <= 7, 6 and 5 deg, and steps <= 5 deg inside -18..68 deg (the fourth and
fifth passes' layer). Writes ``benchmarks/results/bench_prosthesis_layer_ceiling.json``.

    python benchmarks/bench_prosthesis_layer_ceiling.py --seeds 0 1
    python benchmarks/bench_prosthesis_layer_ceiling.py --seeds 0 --restarts 24 --steps 400   # a stronger search
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.scoring import constraint_safe, witness_search
from sarpdsl.language.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_prosthesis_tuning import merged_runs, seed_case_models, tuning_parser, write_runs  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_prosthesis_layer_ceiling.json"
AIMS: dict[str, dict[str, float] | None] = {
    "spec_8deg": None, "rate_7deg": {"ankle_rate": 1.0}, "rate_6deg": {"ankle_rate": 2.0},
    "rate_5deg": {"ankle_rate": 3.0}, "rate_5deg_range_18_68": {"ankle_rate": 3.0, "ankle_range": 2.0},
}


def main() -> int:
    ap = tuning_parser(__doc__)
    ap.set_defaults(seeds=[0, 1], cases=["pressure_full"])
    ap.add_argument("--restarts", type=int, default=None, help="search restarts (default: the demo's)")
    ap.add_argument("--steps", type=int, default=None, help="search steps per restart (default: the demo's)")
    args = ap.parse_args()
    search = {k: v for k, v in (("restarts", args.restarts), ("steps", args.steps)) if v is not None}
    config = "layer_ceiling" + "".join(f"_{k}{v}" for k, v in search.items())
    vw = P.load_walk("validation")
    for seed, case, policy, predictor in seed_case_models(args):
        spec = load_spec(str(P.spec_path(case, "guarded")))
        tune, _ = P.split_tune_heldout(P.window_walk(vw, P.CASE_OBSERVATION[case]))
        unsafe = ~constraint_safe(spec, policy, predictor, tune.states)["all"]
        t0, c0 = time.perf_counter(), time.process_time()
        counts: dict[str, Any] = {}
        for name, aims in AIMS.items():
            wit, _, _ = witness_search(spec, predictor, tune.states[unsafe], tune.actions[unsafe], policy, seed, False,
                                       aims=aims, options=search or None)
            counts[name] = int(np.sum(wit))
        row = {"seed": seed, "case": case, "config": config, "tune_unsafe_windows": int(unsafe.sum()),
               "witnessed": counts, "aims": AIMS, "search": search or "the demo's (FEASIBILITY_OPTIONS)",
               "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
        print(f"seed {seed} {case}: {int(unsafe.sum())} unsafe tuning windows; witnessed {counts}", flush=True)
        write_runs(OUT, "bench_prosthesis_layer_ceiling",
                   "unsafe tuning windows with a witness under the spec's guards and under tighter rate / range aims "
                   "(tuning data only)", merged_runs(OUT, row), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
