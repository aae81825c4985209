"""Benchmark: the full (non-quick) navigation demo, cold, per seed; plus the closing-note variants.

    .venv/bin/python benchmarks/bench_nav_demo.py                       # seed 0: cold run, canonical world
    .venv/bin/python benchmarks/bench_nav_demo.py --seeds 0 1 2 --variants

Runs exactly what ``sarp demo navigation --out DIR --seed S --eval-seed E --world-seed W`` runs
(`sarpdsl.casestudies.navigation.pipeline.run_demo`). "Cold" deletes DIR first (no data, no
models, no repairs cached). With ``--variants`` every seed also gets

* ``untuned_eval``: the same DIR rerun with ``--eval-seed UNTUNED`` (data, models and repairs come
  from the cache; only the evaluation and certification are redone) -- an eval seed never used
  while choosing the settings;
* ``world1`` / ``world2``: the same DIR rerun with ``--world-seed 1`` / ``2``: the policies trained
  and repaired in the canonical world, evaluated (untuned eval seed) and certified in a world
  whose clutter is moved (generalisation; data, models and repairs from the cache).

Writes ``benchmarks/results/bench_nav_demo.json`` (or ``--json``): wall and CPU seconds per run and
stage, the machine's load average before and after, the Table I analogue of every run next to the
paper's, certification verdict counts, versions.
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

from sarpdsl.casestudies.navigation.pipeline import run_demo  # noqa: E402
from sarpdsl.casestudies.navigation.settings import DEFAULT, METHODS, PAPER_TABLE  # noqa: E402
from sarpdsl.networks.models import atomic_write_bytes  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

BUDGET_S = 900.0  # issue 11: the whole demo in at most 15 minutes cold
TUNE_EVAL_SEED = 1000  # the demo's default eval seed: the one the settings were looked at on
UNTUNED_EVAL_SEED = 4242  # never used while choosing settings


def _loadavg() -> list[float]:
    return [float(x) for x in os.getloadavg()]


def _digest(report: dict[str, Any]) -> dict[str, Any]:
    cert = {}
    for m, c in report["certification"].items():
        cert[m] = {d: {"verdict": c[d]["verdict"], **{k: c[d]["entries"][0]["boxes"][k]
                                                      for k in ("holds", "violated", "unknown", "total")}}
                   for d in ("noise", "scan") if d in c}
    return {
        "table": {m: {k: report["table"][m][k] for k in ("GR", "E", "ST_h", "contact_pct", "ended_in_contact_pct",
                                                         "timeout_pct", "stall", "v_max", "pct_samples_v_gt_0.9")}
                  for m in report["table"]},
        "collision_model_accuracy": report["collision_model"]["accuracy"],
        "collision_model_balanced_accuracy": report["collision_model"]["balanced_accuracy"],
        "certification": cert,
        "repair": {m: {"stop_reason": r["repair"]["stop_reason"], "safe_on_repair_set": r["repair"]["safe_on_repair_set"],
                       "n_repair_states": r.get("n_repair_states"), "dropped_infeasible": r.get("dropped_infeasible"),
                       "violations_before": r["repair"]["violations_before"],
                       "violations_after": r["repair"]["violations_after"],
                       "loop": {k: r["loop"][k] for k in ("rounds", "certified", "stop_reason")} if "loop" in r else None}
                   for m, r in report["repair"].items()},
        "data": report["data"],
        "stages": report["timing"],
    }


def _run(out: Path, seed: int, eval_seed: int, world_seed: int, cold: bool,
         train_worlds: tuple[int, ...] = (0,)) -> dict[str, Any]:
    """One ``run_demo`` (training worlds ``train_worlds``, default the canonical one); ``cold`` deletes ``out`` first."""
    if cold and out.exists():
        shutil.rmtree(out)
    load0 = _loadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    report = run_demo(out, seed=seed, eval_seed=eval_seed, world_seed=world_seed, quick=False, progress=True,
                      train_world_seed=train_worlds[0] if len(train_worlds) == 1 else train_worlds)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    d = _digest(report)
    print(f"   seed {seed} world {world_seed} eval {eval_seed} ({'cold' if cold else 'cached'}): {wall:.0f} s wall, "
          f"{cpu:.0f} s CPU; " + ", ".join(f"{m} GR {r['GR']:.1f} E {r['E']:.2f}" for m, r in d["table"].items()),
          file=sys.stderr, flush=True)
    return {"seed": seed, "eval_seed": eval_seed, "world_seed": world_seed, "train_world_seeds": list(train_worlds),
            "cold": cold, "wall_s": wall, "cpu_s": cpu,
            "loadavg_before": load0, "loadavg_after": _loadavg(), **d}


def _summary(runs: list[dict[str, Any]], variant: str) -> dict[str, Any]:
    sel = [r for r in runs if r["variant"] == variant]
    out: dict[str, Any] = {"seeds": [r["seed"] for r in sel]}
    for m in METHODS:
        gr = [r["table"][m]["GR"] for r in sel if m in r["table"]]
        e = [r["table"][m]["E"] for r in sel if m in r["table"]]
        out[m] = {"GR_per_seed": gr, "E_per_seed": e,
                  "GR_mean": float(np.mean(gr)) if gr else None, "E_mean": float(np.mean(e)) if e else None,
                  "paper": PAPER_TABLE.get(m)}
    return out


def _merge(paths: list[Path], out: Path) -> int:
    parts = [json.loads(p.read_text()) for p in paths]
    runs = [r for part in parts for r in part["runs"]]
    base = parts[0]
    cold_walls = [r["wall_s"] for r in runs if r["cold"]]
    base.update(runs=runs, summary={v: _summary(runs, v) for v in sorted({r["variant"] for r in runs})},
                cold_wall_s_max=max(cold_walls) if cold_walls else None,
                within_budget=bool(cold_walls) and max(cold_walls) <= BUDGET_S,
                merged_from=[p.name for p in paths])
    base["config"]["seeds"] = sorted({r["seed"] for r in runs})
    atomic_write_bytes(out, json.dumps(base, indent=1, default=float).encode())
    print(f"wrote {out} ({len(runs)} runs from {len(paths)} files)")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--variants", action="store_true", help="also the untuned eval seed and world seeds 1 and 2")
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench_nav_demo"), help="work directory (deleted for cold runs)")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_nav_demo.json"))
    ap.add_argument("--train-world-seeds", type=int, nargs="+", default=[0],
                    help="collect the training data in these layouts (run_demo's train_world_seed); not 1 or 2, "
                         "the test layouts of the variants")
    ap.add_argument("--merge", nargs="+", metavar="JSON", default=None,
                    help="only merge result files of earlier (e.g. parallel) runs into --json")
    args = ap.parse_args()
    if args.merge:
        return _merge([Path(p) for p in args.merge], Path(args.json))
    torch.set_num_threads(1)
    train_worlds = tuple(args.train_world_seeds)
    if args.variants and ({1, 2} & set(train_worlds)):
        print("--train-world-seeds must not hold 1 or 2: the variants test in those layouts", file=sys.stderr)
        return 2
    runs: list[dict[str, Any]] = []
    for seed in args.seeds:
        base = Path(args.out) / f"seed{seed}"
        plan = [("canonical", base / "world0", TUNE_EVAL_SEED, 0, True)]
        if args.variants:
            plan += [("untuned_eval", base / "world0", UNTUNED_EVAL_SEED, 0, False),
                     ("world1", base / "world0", UNTUNED_EVAL_SEED, 1, False),
                     ("world2", base / "world0", UNTUNED_EVAL_SEED, 2, False)]
        for variant, out, ev, ws, cold in plan:
            print(f"== seed {seed}: {variant}", file=sys.stderr, flush=True)
            runs.append({"variant": variant, **_run(out, seed, ev, ws, cold, train_worlds)})
            _write(args, runs)  # after every run: a long benchmark keeps what it finished
    return 0


def _write(args: argparse.Namespace, runs: list[dict[str, Any]]) -> None:
    cold_walls = [r["wall_s"] for r in runs if r["cold"]]
    config = {"seeds": args.seeds, "variants": args.variants, "train_world_seeds": args.train_world_seeds,
              "tune_eval_seed": TUNE_EVAL_SEED,
              "untuned_eval_seed": UNTUNED_EVAL_SEED, "settings": DEFAULT.to_json(), "torch_threads": 1}
    result = {
        "benchmark": "bench_nav_demo",
        "what": "sarp demo navigation (full scale): data + models + 5 repaired rows (6 repairs: the loop row repairs "
                "twice) + closed-loop evaluation of 6 policies on 200 test trajectories + certification + report",
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "platform": platform.platform(),
                    "note": "shared machine: other jobs ran at the same time (see loadavg_before/after)"},
        "budget_s": BUDGET_S,
        "cold_wall_s_max": max(cold_walls) if cold_walls else None,
        "within_budget": bool(cold_walls) and max(cold_walls) <= BUDGET_S,
        "summary": {v: _summary(runs, v) for v in sorted({r["variant"] for r in runs})},
        "runs": runs,
        "config": config,
        "provenance": provenance(config),
    }
    path = Path(args.json)
    atomic_write_bytes(path, json.dumps(result, indent=1, default=float).encode())
    print(f"wrote {path}; cold wall {', '.join(f'{w:.0f}' for w in cold_walls)} s (budget {BUDGET_S:.0f} s)", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
