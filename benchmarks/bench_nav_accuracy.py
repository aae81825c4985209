"""Benchmark: GR and E of the repaired navigation policy against the collision model's accuracy.

    .venv/bin/python benchmarks/bench_nav_accuracy.py                 # seed 0, canonical world
    .venv/bin/python benchmarks/bench_nav_accuracy.py --fractions 0.01 0.1 1.0 --per-level 5

The demo's data and BC policy (seed ``--seed``, world 0, cached in ``--work``) are reused. The wander
episodes are split once: ``--test-frac`` of them (by episode) form a fixed test set on which every
predictor's accuracy is measured; the others form the training pool. For each accuracy level (a
fraction of the pool's episodes) ``--per-level`` predictors are trained (each on its own random
subset of that size, with its own seed, plus all expert data), the BC policy is repaired with the
demo's ``sarp_lagrangian`` settings against each, and the repaired policy is evaluated in closed
loop on the demo's 200 test tasks (``--eval-seed``). Writes
``benchmarks/results/bench_nav_accuracy.json``: per run the predictor's test accuracy and
balanced accuracy, the repair outcome, GR and E; per level the means; wall/CPU seconds and load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sarpdsl.casestudies.navigation import pipeline as NP  # noqa: E402
from sarpdsl.casestudies.navigation.models import (  # noqa: E402
    classification_metrics,
    predictor_inputs,
    train_collision_predictor,
)
from sarpdsl.casestudies.navigation.settings import DEFAULT  # noqa: E402
from sarpdsl.casestudies.navigation.world import build_world  # noqa: E402
from sarpdsl.networks.models import atomic_write_bytes  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-seed", type=int, default=4242)
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.01, 0.03, 0.1, 1.0])
    ap.add_argument("--per-level", type=int, default=5)
    ap.add_argument("--test-frac", type=float, default=0.2)
    ap.add_argument("--method", default="sarp_lagrangian")
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_nav_accuracy"))
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "bench_nav_accuracy.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    t_all, c_all, load0 = time.perf_counter(), time.process_time(), list(os.getloadavg())
    st = DEFAULT
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    world = build_world(0)
    data = NP.collect_data(world, st, args.seed, cache_dir=work, progress=True)
    policy, _pred_full, _info = NP.train_models(data, st, args.seed, cache_dir=work, progress=True)
    exp, wan = data["expert"], data["wander"]
    eps = np.unique(wan["episode"])
    rng = np.random.default_rng([args.seed, 77])
    test_eps = set(rng.permutation(eps)[: max(1, round(args.test_frac * eps.size))].tolist())
    in_test = np.array([e in test_eps for e in wan["episode"].tolist()])
    pool_eps = np.array(sorted(set(eps.tolist()) - test_eps))
    x_all = predictor_inputs(wan["states"], wan["actions"])
    x_test, y_test = x_all[in_test], wan["labels"][in_test]
    x_exp = predictor_inputs(exp["states"], exp["executed_actions"])  # the actions whose outcomes the labels are
    tasks = world.sample_tasks(st.n_test, args.eval_seed)
    onpolicy, onpolicy_info = NP.onpolicy_states(world, policy, st, args.seed)
    ms = dataclasses.replace(st.methods[args.method], loop_rounds=1)
    runs: list[dict[str, Any]] = []
    # replicate-major order: a run cut short still covers every accuracy level
    for k in range(args.per_level):
        for frac in args.fractions:
            t0, c0 = time.perf_counter(), time.process_time()
            sub_rng = np.random.default_rng([args.seed, 1000 + k, round(frac * 1e6)])
            n_sub = max(1, round(frac * pool_eps.size))
            chosen = set(sub_rng.permutation(pool_eps)[:n_sub].tolist())
            mask = np.array([e in chosen for e in wan["episode"].tolist()])
            x = np.concatenate([x_all[mask], x_exp])
            y = np.concatenate([wan["labels"][mask], exp["labels"]])
            pred, _pinfo = train_collision_predictor(x, y, seed=args.seed * 100 + k, config=st.predictor_fit)
            acc = classification_metrics(pred, x_test, y_test)
            repaired, rinfo = NP.repair_method(args.method, ms, policy, pred, exp, st, args.seed, onpolicy=onpolicy,
                                               progress=False)
            row, _ = NP.evaluate_policy(world, repaired, tasks, st, 0.0, seed=args.eval_seed)
            runs.append({
                "fraction": frac, "replicate": k, "n_train": int(x.shape[0]), "wander_episodes": n_sub,
                "accuracy": acc["accuracy"], "balanced_accuracy": acc["balanced_accuracy"], "test": acc,
                "GR": row["GR"], "E": row["E"], "contact_pct": row["contact_pct"], "timeout_pct": row["timeout_pct"],
                "repair_stop_reason": rinfo["repair"]["stop_reason"], "repair_safe": rinfo["repair"]["safe_on_repair_set"],
                "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            })
            print(f"  frac {frac:g} #{k}: acc {acc['accuracy']:.3f} bal {acc['balanced_accuracy']:.3f}  "
                  f"GR {row['GR']:.1f} E {row['E']:.2f}  ({runs[-1]['wall_s']:.0f} s)", file=sys.stderr, flush=True)
            _write(args, runs, ms, st, test_eps, in_test, y_test, onpolicy_info, t_all, c_all, load0)
    _write(args, runs, ms, st, test_eps, in_test, y_test, onpolicy_info, t_all, c_all, load0, final=True)
    return 0


def _write(args: argparse.Namespace, runs: list[dict[str, Any]], ms: Any, st: Any, test_eps: set[int],
           in_test: np.ndarray, y_test: np.ndarray, onpolicy_info: dict[str, Any], t_all: float, c_all: float,
           load0: list[float], final: bool = False) -> None:
    levels = []
    for frac in args.fractions:
        r = [x for x in runs if x["fraction"] == frac]
        if not r:
            continue
        levels.append({"fraction": frac, **{f"{k}_mean": float(np.mean([x[k] for x in r]))
                                            for k in ("accuracy", "balanced_accuracy", "GR", "E")},
                       **{f"{k}_min": float(np.min([x[k] for x in r])) for k in ("GR", "E")}})
    config = {"seed": args.seed, "eval_seed": args.eval_seed, "fractions": args.fractions, "per_level": args.per_level,
              "test_frac": args.test_frac, "method": args.method, "method_settings": ms.to_json(),
              "predictor_fit": st.predictor_fit.to_json(), "world_seed": 0}
    result = {
        "benchmark": "bench_nav_accuracy",
        "what": "GR / E of the repaired policy vs the collision predictor's accuracy on a fixed held-out wander set",
        "accuracy_measured_on": f"{len(test_eps)} held-out wander episodes ({int(in_test.sum())} samples, "
                                f"{int(y_test.sum())} positive), never used to train any predictor",
        "levels": levels,
        "onpolicy_repair_states": onpolicy_info,
        "runs": runs,
        "complete": final,
        "wall_s": time.perf_counter() - t_all,
        "cpu_s": time.process_time() - c_all,
        "loadavg_before": load0,
        "loadavg_after": list(os.getloadavg()),
        "config": config,
        "provenance": provenance(config),
    }
    atomic_write_bytes(Path(args.json), json.dumps(result, indent=1, default=float).encode())
    if final:
        print(f"wrote {args.json}")
        for lv in levels:
            print(f"  fraction {lv['fraction']:g}: accuracy {lv['accuracy_mean']:.3f}  GR {lv['GR_mean']:.1f}  "
                  f"E {lv['E_mean']:.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
