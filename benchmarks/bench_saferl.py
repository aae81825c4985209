"""Benchmark: the safe-RL baselines of issue 13 next to SARP in navigation (the full Table I analogue).

    .venv/bin/python benchmarks/bench_saferl.py                                  # all methods, both rewards, seeds 0 1 2
    .venv/bin/python benchmarks/bench_saferl.py --methods ppo_lagrangian --json benchmarks/results/part_ppo.json
    .venv/bin/python benchmarks/bench_saferl.py --merge part_ppo.json part_ddpg.json   # -> bench_saferl.json

Every run (method x reward variant x seed) trains from scratch in the CMDP
(`sarpdsl.casestudies.navigation.saferl.cmdp`) on the canonical world and is evaluated with
`pipeline.evaluate_policy` on the same 200 test tasks as the SARP rows (eval seed 1000, range noise
0.01 m, 600-step limit) at two budgets: ``budget`` (3 simulated hours of interaction, the SARP data
budget) and ``to_target`` (training GR over the last 100 episodes reaches 98 %, or the cap). The
DDPG+SL safety layer is fitted on the same 3 h of wander data (seed 0) as SARP's collision
predictor; ST_h counts those hours too. Runs are written after each one (resume: finished runs in
the JSON are skipped). Seeds are run seed-major, so a cut-short benchmark has whole seeds.
The SARP rows are copied from ``benchmarks/results/bench_nav_demo.json`` when it exists.
Writes wall and CPU seconds and the load average per run; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from sarpdsl.casestudies.navigation.saferl.runs import (  # noqa: E402
    BENCH_CONFIG,
    METHODS,
    PAPER_ROWS,
    fit_layer_on_wander,
    summarise,
    train_and_evaluate,
)
from sarpdsl.networks.models import atomic_write_bytes  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
OUT = RESULTS / "bench_saferl.json"
NAV_DEMO = RESULTS / "bench_nav_demo.json"


def _write(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, default=float) + "\n").encode())


def _sarp_rows(eval_seed: int) -> dict[str, Any] | None:
    """The SARP rows of bench_nav_demo.json (runs with this eval seed in world 0): per seed and the mean."""
    if not NAV_DEMO.is_file():
        return None
    try:
        d = json.loads(NAV_DEMO.read_text())
    except (OSError, ValueError):
        return None
    sel = [r for r in d.get("runs", []) if r.get("eval_seed") == eval_seed and r.get("world_seed") == 0 and "table" in r]
    if not sel:
        return None
    mean: dict[str, Any] = {}
    for m in sel[0]["table"]:
        rows = [r["table"][m] for r in sel if m in r["table"]]
        mean[m] = {k: sum(float(x[k]) for x in rows) / len(rows) for k in ("GR", "E", "ST_h")} | {"n_seeds": len(rows)}
    return {"source": "benchmarks/results/bench_nav_demo.json", "seeds": [r["seed"] for r in sel], "mean": mean,
            "per_seed": {str(r["seed"]): r["table"] for r in sel}}


def _finish(doc: dict[str, Any]) -> dict[str, Any]:
    doc["table"] = summarise(doc["runs"])
    doc["sarp_rows"] = _sarp_rows(int(doc["config"]["eval_seed"]))
    doc["paper"] = PAPER_ROWS
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", nargs="+", default=["ppo_lagrangian", "ddpg_sl"], choices=METHODS)
    ap.add_argument("--rewards", nargs="+", default=["sparse", "dense"], choices=["sparse", "dense"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--budget-h", type=float, default=BENCH_CONFIG.budget_h)
    ap.add_argument("--cap-h", type=float, default=BENCH_CONFIG.cap_h)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the wander data the safety layer is fitted on")
    ap.add_argument("--json", type=Path, default=OUT)
    ap.add_argument("--merge", nargs="+", type=Path, default=None, help="combine part files into --json and exit")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    if args.merge:
        docs = [json.loads(p.read_text()) for p in args.merge]
        for d in docs:  # the caps may differ by part (CPU limits): every row keeps its own
            for r in d["runs"]:
                r.setdefault("budget_h", d["config"]["saferl"]["budget_h"])
                r.setdefault("cap_h", d["config"]["saferl"]["cap_h"])
        merged = dict(docs[0])
        merged["config"] = dict(docs[0]["config"])
        merged["config"]["methods"] = sorted({m for d in docs for m in d["config"]["methods"]})
        merged["config"]["rewards"] = sorted({m for d in docs for m in d["config"]["rewards"]})
        merged["config"]["saferl"] = "per part: see parts[i].config.saferl (budget_h / cap_h also on every run row)"
        merged["safety_layer"] = next((d["safety_layer"] for d in docs if "safety_layer" in d), None)
        merged["runs"] = [r for d in docs for r in d["runs"]]
        merged["parts"] = [{"file": str(p), "config": d.get("config"), "load_avg_end": d.get("load_avg_end")}
                           for p, d in zip(args.merge, docs, strict=True)]
        _write(args.json, _finish(merged))
        print(f"wrote {args.json} ({len(merged['runs'])} rows)")
        return 0

    from sarpdsl.casestudies.navigation.settings import DEFAULT
    from sarpdsl.casestudies.navigation.wander import collect_wander
    from sarpdsl.casestudies.navigation.world import build_world

    cfg = replace(BENCH_CONFIG, budget_h=args.budget_h, cap_h=args.cap_h)
    config = {"methods": args.methods, "rewards": args.rewards, "seeds": args.seeds, "eval_seed": args.eval_seed,
              "world_seed": 0, "data_seed": args.data_seed, "n_test": DEFAULT.n_test, "max_steps": DEFAULT.max_steps,
              "eval_noise_std": DEFAULT.eval_noise_std, "saferl": cfg.to_json(), "warm_start": "none (from scratch)"}
    doc: dict[str, Any] = {"format": "sarpdsl-bench-saferl", "version": 1, "config": config, "runs": [],
                           "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                           "load_avg_start": list(os.getloadavg()), "provenance": provenance(config)}
    if args.json.is_file():
        old = json.loads(args.json.read_text())
        if old.get("config") == config:
            doc["runs"] = old["runs"]
    done = {(r["method"], r["reward"], r["seed"]) for r in doc["runs"]}
    world = build_world(0)
    tasks = world.sample_tasks(DEFAULT.n_test, args.eval_seed)
    layer = layer_info = None
    if any(m != "ppo_lagrangian" for m in args.methods):
        t = time.perf_counter()
        wander = collect_wander(world, args.data_seed, hours=DEFAULT.wander_hours, k=DEFAULT.label_k)
        layer, layer_info = fit_layer_on_wander(wander.states, wander.actions, wander.extra["min_range_next"],
                                                wander.sim_seconds, cfg, args.data_seed)
        layer_info["wall_s"] = time.perf_counter() - t
        doc["safety_layer"] = layer_info
        print(f"safety layer: {layer_info}", file=sys.stderr)
    for seed in args.seeds:
        for method in args.methods:
            for reward in args.rewards:
                if (method, reward, seed) in done:
                    continue
                rows = train_and_evaluate(method, reward, seed, world=world, tasks=tasks, nav_settings=DEFAULT,
                                          eval_seed=args.eval_seed, cfg=cfg, layer=layer, layer_info=layer_info)
                doc["runs"].extend(r | {"budget_h": cfg.budget_h, "cap_h": cfg.cap_h} for r in rows)
                doc["load_avg_end"] = list(os.getloadavg())
                _write(args.json, _finish(doc))
    print(json.dumps(doc["table"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
