"""Tuning script of issue 11's stall investigation (docs/navigation.md, "Why the repaired robot stalled").

Repairs the demo's BC policy with variants of ``sarp_penalty`` / ``sarp_lagrangian`` on seed 0 and
evaluates them on the *tuning* eval seed 1000 only (it refuses the untuned 4242). Reuses a demo's cache
(``--work DIR/.work`` of ``sarp demo navigation --out DIR --seed 0``). Appends one JSON line per call
to ``--log``; the lines of the investigation are in ``benchmarks/results/nav_tuning_p11.json``.

    PYTHONPATH=. .venv/bin/python benchmarks/nav_tuning_p11.py --work runs/d0/.work --tag feas_m02 \\
        --opts '{"repair": {"margin": 0.02}}'

Options: ``--filter none|feasible`` (drop the repair states no grid action makes safe),
``--label within_k|hold_k`` (the collision label), ``--opts`` (MethodSettings overrides; ``repair``
merges into the repair options), ``--agg N`` (N rounds: add the repaired policy's own training-task
states to the repair set and repair again from the original), ``--anchor P`` (of those, keep only
states where the original action has p_collision <= P). The row ``hold_feas_m02_clamp`` of the results
also wrapped the predictor to read the action clipped to the action box (an exact ReLU clip folded into
its first layer); that option gave nothing and was dropped, it is not in this script.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sarpdsl.casestudies.navigation import pipeline as NP  # noqa: E402
from sarpdsl.casestudies.navigation.settings import DEFAULT  # noqa: E402
from sarpdsl.casestudies.navigation.world import build_world  # noqa: E402

UNTUNED_EVAL_SEED = 4242


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--work", required=True)
    ap.add_argument("--methods", nargs="+", default=["sarp_penalty", "sarp_lagrangian"])
    ap.add_argument("--filter", choices=("none", "feasible"), default="feasible")
    ap.add_argument("--label", choices=("within_k", "hold_k"), default="within_k")
    ap.add_argument("--opts", default="{}")
    ap.add_argument("--tag", default="")
    ap.add_argument("--log", default="nav_tuning_p11.jsonl")
    ap.add_argument("--agg", type=int, default=0)
    ap.add_argument("--anchor", type=float, default=0.0)
    a = ap.parse_args()
    if a.eval_seed == UNTUNED_EVAL_SEED:
        print(f"{UNTUNED_EVAL_SEED} is the untuned eval seed: not for tuning", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    st = dataclasses.replace(DEFAULT, label_kind=a.label)
    world = build_world(0)
    data = NP.collect_data(world, st, a.seed, cache_dir=Path(a.work))
    policy, pred, info = NP.train_models(data, st, a.seed, cache_dir=Path(a.work))
    onp, _ = NP.onpolicy_states(world, policy, st, a.seed)
    exp = dict(data["expert"])

    @torch.no_grad()
    def p_at(states: np.ndarray, pol: torch.nn.Module) -> np.ndarray:
        s = torch.tensor(states, dtype=torch.float32)
        return pred(torch.cat([s, pol(s)], 1))[:, 1].double().numpy()

    hold = info["predictor_accuracy"]["holdout"]
    print(f"predictor holdout accuracy {hold['accuracy']:.3f} balanced {hold['balanced_accuracy']:.3f}")
    for name, s in (("expert", exp["states"]), ("onpolicy", onp)):
        ok, _pmin = NP.feasible_states(pred, s, 0.1)
        print(f"{name}: {int((~ok).sum())} / {len(s)} infeasible, {int((p_at(s, policy) > 0.1).sum())} violated")
    opts = json.loads(a.opts)
    tasks = world.sample_tasks(st.n_test, a.eval_seed)
    res: dict[str, Any] = {}
    for m in a.methods:
        ms = st.methods[m]
        ms = dataclasses.replace(ms, drop_infeasible=(a.filter == "feasible"), repair={**ms.repair, **opts.get("repair", {})},
                                 **{k: v for k, v in opts.items() if k != "repair"})
        t = time.process_time()
        rp, ri = NP.repair_method(m, ms, policy, pred, exp, st, a.seed, onpolicy=onp, cache_dir=None, progress=False)
        onp_m = onp
        for r_ in range(a.agg):
            extra, einfo = NP.onpolicy_states(world, rp, st, a.seed)
            if a.anchor:
                extra = extra[p_at(extra, policy) <= a.anchor]
            print(f"  aggregation round {r_}: repaired training-task GR {einfo['GR']:.1f}, {len(extra)} states added")
            onp_m = np.concatenate([onp_m, extra])
            rp, ri = NP.repair_method(m, ms, policy, pred, exp, st, a.seed, onpolicy=onp_m, cache_dir=None, progress=False)
        row, _arr = NP.evaluate_policy(world, rp, tasks, st, 0.0, seed=a.eval_seed, reference=policy)
        r = ri["repair"]
        res[m] = {k: row[k] for k in ("GR", "E", "timeout_pct", "ended_in_contact_pct", "v_mean", "stall")} | {
            "viol_before": r["violations_before"], "viol_after": r["violations_after"], "cpu": time.process_time() - t}
        print(a.tag, m, json.dumps(res[m], default=float), flush=True)
    with open(a.log, "a") as f:
        f.write(json.dumps({"tag": a.tag, "seed": a.seed, "eval_seed": a.eval_seed, "filter": a.filter,
                            "label_kind": a.label, "opts": opts, "agg": a.agg, "anchor": a.anchor, "res": res},
                           default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
