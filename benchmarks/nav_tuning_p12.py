"""Tuning study for issue 11 (session 12): the expert's noise and route variation against the BC policy's GR.

Measures the ORIGINAL (BC) policy only, closed loop, on the tuning eval seed (default 1000; never 4242),
for several expert-data variants (`collect_expert` options). Each variant: collect 2 x 6 x 5 expert
trajectories in world 0 with the data seed, train the demo's BC policy (`DEFAULT.policy_fit`), evaluate
on 200 test tasks. Appends one JSON line per (variant, seed) to ``--out`` (jsonl).

    PYTHONPATH=. .venv/bin/python benchmarks/nav_tuning_p12.py --variants base dart --seeds 0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sarpdsl.casestudies.navigation.evaluation import evaluate_policy, stalled_robots  # noqa: E402,F401
from sarpdsl.casestudies.navigation.expert import collect_expert  # noqa: E402
from sarpdsl.casestudies.navigation.models import train_bc_policy  # noqa: E402
from sarpdsl.casestudies.navigation.settings import DEFAULT  # noqa: E402
from sarpdsl.casestudies.navigation.world import build_world  # noqa: E402

# variant name -> collect_expert keyword options
VARIANTS: dict[str, dict[str, Any]] = {
    "base": {},  # the previous recipe: per-trajectory route noise 1.5, noise (0.05, 0.15) in the labels
    "no_route_noise": {"route_sigma": 0.0},
    "shared_route": {"route_mode": "shared"},
    "clean_labels": {"record": "clean"},
    "dart": {"record": "clean", "noise_v": 0.15, "noise_w": 0.5},
    "dart_big": {"record": "clean", "noise_v": 0.25, "noise_w": 0.8},
    "dart_shared": {"record": "clean", "noise_v": 0.15, "noise_w": 0.5, "route_mode": "shared"},
    "dart_big_shared": {"record": "clean", "noise_v": 0.25, "noise_w": 0.8, "route_mode": "shared"},
    "dart_huge_shared": {"record": "clean", "noise_v": 0.35, "noise_w": 1.2, "route_mode": "shared"},
    "dart_big_none": {"record": "clean", "noise_v": 0.25, "noise_w": 0.8, "route_sigma": 0.0},
}
# BC fit overrides (FitConfig fields) by name
FITS: dict[str, dict[str, Any]] = {"demo": {}, "no_input_noise": {"input_noise": 0.0}, "input_noise_0.1": {"input_noise": 0.1}}


def run(variant: str, seed: int, eval_seed: int, world_seed: int, fit: str = "demo",
        train_worlds: tuple[int, ...] = (0,)) -> dict[str, Any]:
    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    parts = [collect_expert(build_world(w), seed, n_traj=DEFAULT.expert_traj, **VARIANTS[variant]) for w in train_worlds]
    states = np.concatenate([p.states for p in parts])
    actions = np.concatenate([p.actions for p in parts])
    groups = np.concatenate([p.episode + 1000 * i for i, p in enumerate(parts)])
    pol, info = train_bc_policy(states, actions, seed=seed, config=replace(DEFAULT.policy_fit, **FITS[fit]), groups=groups)
    ex = parts[0]
    ew = build_world(world_seed)
    tasks = ew.sample_tasks(DEFAULT.n_test, eval_seed)
    row, _ = evaluate_policy(ew, pol, tasks, DEFAULT, sum(p.sim_seconds for p in parts) / 3600, seed=eval_seed)
    keep = ("GR", "E", "timeout_pct", "ended_in_contact_pct", "mean_steps", "v_mean")
    out = {"variant": variant, "options": VARIANTS[variant], "fit": fit, "seed": seed, "eval_seed": eval_seed,
           "world_seed": world_seed, "train_worlds": list(train_worlds), **{k: row[k] for k in keep},
           "stalled_pct": row["stall"]["stalled_pct"],
           "expert": {"reached_pct": 100 * float(np.mean(ex.extra["reached"])),
                      "collided_pct": 100 * float(np.mean(ex.extra["collided"])),
                      "steps_max": int(ex.extra["steps"].max()), "steps_mean": float(ex.extra["steps"].mean()),
                      "samples": len(ex)},
           "bc_epochs": info["epochs_run"], "bc_holdout_rmse": info["holdout_rmse_per_action"],
           "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "load": list(os.getloadavg())}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--fit", default="demo", choices=list(FITS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--world-seed", type=int, default=0, help="evaluation world (not 1 or 2: those are test worlds)")
    ap.add_argument("--train-worlds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "nav_tuning_p12.jsonl"))
    a = ap.parse_args()
    if a.eval_seed == 4242 or a.world_seed in (1, 2) or {1, 2} & set(a.train_worlds):
        print("eval seed 4242 and worlds 1 and 2 are for the final measurement: not for tuning", file=sys.stderr)
        return 2
    for s in a.seeds:
        for v in a.variants:
            r = run(v, s, a.eval_seed, a.world_seed, a.fit, tuple(a.train_worlds))
            print(json.dumps(r), flush=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(r) + "\n")
            print(f"{v} {a.fit} train {a.train_worlds} eval world {a.world_seed} seed {s}: GR {r['GR']:.1f} "
                  f"E {r['E']:.2f} timeout {r['timeout_pct']:.1f} stalled "
                  f"{r['stalled_pct']:.1f} contact {r['ended_in_contact_pct']:.1f} ({r['wall_s']:.0f} s)",
                  file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
