"""What an UNKNOWN reports: root bound vs the refined proven bound vs best_found, on issue-12-like hard nets.

Three shapes from issue 12 part 2 (random ReLU nets, seeded): 2-32-32-32-1 over a thin 2-D box,
4-24-24-24-1 over [-0.3, 0.3]^4, 14-32-32-2 over a 0.2-wide box. For each, the threshold is set
``--rel-gap`` (default 0.02 %, of max(1, |value|)) above the largest value found by dense sampling (20,000 points) and
the root falsification round; the true maximum may be higher, so the expected verdict is not
known here (bench_certify_hard.py has exact maxima).
`certify()` runs with time_budget 0 (the root bound only) and with ``--time-budget`` seconds
(default 20), float32 semantics. Recorded per case: verdict, root upper bound, final upper
bound (for UNKNOWN: the max over the open leaves, the refined proven bound), best_found (a value
verified at a concrete input in float32), the remaining gap, volume fractions, error budget,
wall/CPU seconds and the machine load. In-sample: the thresholds come from the same samples.

    .venv/bin/python benchmarks/bench_certify_open.py [--time-budget 20] [--seed 0] [--seeds 2] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sarpdsl.certification import certify  # noqa: E402
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec  # noqa: E402
from sarpdsl.ir import Gather  # noqa: E402
from sarpdsl.networks.models import atomic_write_bytes, mlp  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

CASES = [  # (name, in, hidden, out, box half-widths)
    ("2-32-32-32-1 thin", 2, [32, 32, 32], 1, [0.5, 0.02]),
    ("4-24-24-24-1", 4, [24, 24, 24], 1, [0.3] * 4),
    ("14-32-32-2", 14, [32, 32], 2, [0.1] * 14),
]


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_case(
    name: str, d_in: int, hidden: list[int], d_out: int, half: list[float], seed: int, budget: float, rel_gap: float
) -> dict[str, Any]:
    torch.manual_seed(seed)
    policy = mlp(d_in, hidden, d_out).float()
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    hw = np.asarray(half, dtype=np.float64)
    lo, hi = -hw, hw
    s = torch.from_numpy(lo + (hi - lo) * np.random.default_rng(seed).random((20_000, d_in)))
    with torch.no_grad():
        sampled = float(policy(s.float()).max())
    # the root pass (bound + one falsification round) also searches: take the better estimate
    probe = certify(toy_spec(layout, [constraint("a", a, "<=", sampled)], lower=lo, upper=hi), policy, None,
                    time_budget=0.0, seed=seed).constraints[0]
    found = max(sampled, float(probe.best_found["value"]) if probe.best_found is not None else sampled)
    thr = found + rel_gap * max(1.0, abs(found))
    spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=lo, upper=hi)
    root = certify(spec, policy, None, time_budget=0.0, seed=seed).constraints[0]
    w0, c0 = time.perf_counter(), time.process_time()
    e = certify(spec, policy, None, time_budget=budget, seed=seed).constraints[0]
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    best = None if e.best_found is None else float(e.best_found["value"])
    return {
        "case": name, "seed": seed, "rel_gap": rel_gap, "threshold": thr, "sampled_max_in_sample": sampled, "search_max": found,
        "verdict": e.verdict, "root_upper_bound": root.upper_bound, "upper_bound": e.upper_bound,
        "best_found": best, "gap": None if best is None else e.upper_bound - best,
        "volume_fraction": e.volume_fraction, "error_budget_max_inference": e.error_budget["max_inference"],
        "time_budget_s": budget, "wall_s": wall, "cpu_s": cpu, "load": _load(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-budget", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, default=2, help="number of seeds (nets) per shape")
    ap.add_argument("--rel-gap", type=float, default=2e-4, help="threshold = best found + rel_gap * max(1, |best|)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_certify_open.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    # warm-up: one-off imports (alpha-CROWN's torch._dynamo, HiGHS), untimed
    run_case("warm-up", 2, [8], 1, [1.0, 1.0], 999, 1.0, args.rel_gap)
    rows = []
    for seed in range(args.seed, args.seed + args.seeds):
        for name, d_in, hidden, d_out, half in CASES:
            print(f"[open] {name} seed {seed}: load {_load()}", flush=True)
            rows.append(run_case(name, d_in, hidden, d_out, half, seed, args.time_budget, args.rel_gap))
            print(f"  {rows[-1]['verdict']}: root {rows[-1]['root_upper_bound']:.4g} -> {rows[-1]['upper_bound']:.4g}, "
                  f"best found {rows[-1]['best_found']}, threshold {rows[-1]['threshold']:.4g}", flush=True)
    report = {"provenance": provenance(vars(args)), "cases": rows}
    atomic_write_bytes(args.out, (json.dumps(report, indent=2) + "\n").encode())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
