"""The feasibility ceiling of the guarded pressure case, and witnesses as repair targets.

For each seed: the case-study models (`prosthesis.train_models("full")`, cached), then

1. `sarpdsl.feasibility` on the train and validation windows against
   ``specs/prosthesis_pressure_full_guarded.sarp`` (pressure < 50 margin 0.1, ankle in
   [-20, 70] deg, |Δankle| <= 5 deg), starting from π(s), the expert plan and random admissible
   plans: the share of windows with a witness (an admissible plan whose predicted forces stay
   below the limit), overall and among the windows the original policy leaves unsafe; how many
   are proven infeasible; the best residual of the rest;
2. repairs of the same policy on the train windows (lr 1e-4, no augmentation, per-constraint
   margins: pressure 1.0, ankle range and rate 0 -- the guards are hard limits, not targets):
   * ``margins``: the per-constraint margins alone;
   * ``targets``: plus the train witnesses as targets at the originally unsafe train windows;
   * ``targets_witnessed_only``: plus dropping the train windows without a witness from the
     repair set (no policy can be safe there through this predictor);
   * ``targets_witnessed_only_w10`` (only with ``--configs``): plus weight 10 on both guards;
   * ``targets_witnessed_only_pgd`` (only with ``--configs``): plus margins pressure 2, range 1 deg,
     rate 0.5 deg and PGD worst cases within ± 2 x the estimated sensor noise (fixed before running);
   * ``witnessed_only_pgd`` (only with ``--configs``): the same without targets (the targets' share);
   scored on the validation walk with `sarpdsl.repairing.metrics.evaluate` (guarded spec):
   E, E_witnessed (E over the originally unsafe validation windows that have a witness),
   newly unsafe, SE_action, and the plans' jaggedness / range. The validation walk is split in
   halves; nothing in this benchmark was tuned on either (the options above were fixed before
   the first run), and the second half is reported separately as the untouched part.

Writes ``benchmarks/results/bench_feasibility.json`` (wall and CPU seconds, load average).

Measured (4 restarts x 300 steps; the committed JSON merges several runs, see its ``commands``):
* ceiling, validation: 84.7 / 83.2 / 90.6% of the windows have a witness (seeds 0 / 1 / 2), but
  only 74.0 / 73.0 / 84.6% of the windows the original policy leaves unsafe; train 85.8 / 83.2 /
  91.4%. None is proven infeasible: CROWN over the box hull [-20, 70]^30 deg is far too loose;
  the rest is "no witness found", an upper bound on any repair through this predictor;
* repair, validation second half, E_witnessed: ``margins`` 32.8 / 46.1 / 36.6%, ``targets``
  29.7 / 34.6 / 56.9%, ``targets_witnessed_only`` 35.9 / 54.8 / 42.1%; every one fails the train
  SafetyCheck and leaves more plans outside the guards than the original policy;
  seed 0 ``targets_witnessed_only_w10`` 47.5%, ``targets_witnessed_only_pgd`` 88.0% with 0 newly
  unsafe windows, plans inside the guards 66.1 -> 75.9%, |Δankle| > 5 deg 33.9 -> 20.4%
  (seeds 1 / 2: 68.2 / 86.6%, 25 / 0 newly unsafe); ``witnessed_only_pgd`` (no targets):
  90.7 / 72.8 / 85.9%, 0 / 16 / 0 newly unsafe, plans inside the guards 66.1 -> 78.2,
  70.3 -> 58.9, 65.0 -> 79.1%: the witness targets do not help here; what helps is PGD, the
  per-constraint margins and leaving the no-witness windows out of the repair set. No config
  passes the train SafetyCheck (11-45 windows left) and none reaches E_witnessed >= 99%.

    .venv/bin/python benchmarks/bench_feasibility.py                 # seeds 0-2
    .venv/bin/python benchmarks/bench_feasibility.py --seeds 0 --configs targets
    .venv/bin/python benchmarks/bench_feasibility.py --merge A.json B.json ...   # one JSON from several runs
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
from sarpdsl.certification.ceiling import feasibility
from sarpdsl.language.spec import load_spec
from sarpdsl.networks.compose import joint_forward
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.repairing.metrics import evaluate, safe_mask
from sarpdsl.repairing.penalty import compile_penalty
from sarpdsl.repairing.sarp import repair
from sarpdsl.reports.provenance import provenance

ROOT = Path(__file__).resolve().parent.parent
GUARDED = ROOT / "specs" / "prosthesis_pressure_full_guarded.sarp"
REPAIR = {"lr": 1e-4, "augment": "none", "margins": {"pressure_limit": 1.0, "ankle_range": 0.0, "ankle_rate": 0.0}}
CONFIGS = ("margins", "targets", "targets_witnessed_only")
EXTRA_CONFIGS = ("targets_witnessed_only_w10", "targets_witnessed_only_pgd", "witnessed_only_pgd")  # with --configs
PGD = {"margins": {"pressure_limit": 2.0, "ankle_range": 1.0, "ankle_rate": 0.5}, "augment": "pgd", "eps_scale": 2.0}
SEARCH = {"restarts": 4, "steps": 300, "proof_boxes": 1}  # proofs over the whole box hull only: no bisection of
# the 30-dim [-20, 70] deg box (the earlier runs had no bisection either; it proved nothing there)
KEYS = ("E", "safe_pct_before", "safe_pct_after", "n_unsafe_before", "n_unsafe_after", "newly_unsafe", "RC_action",
        "SE_action", "SE_state")


def unsafe(spec: Any, policy: torch.nn.Module, predictor: torch.nn.Module, states: np.ndarray) -> np.ndarray:
    """(N,) bool: the policy violates some constraint of ``spec`` at the state."""
    pen = compile_penalty(spec)
    with torch.no_grad():
        r = pen.residuals(joint_forward(spec.layout, policy, predictor, torch.from_numpy(states)))
    return (~safe_mask(r, 0.0)).numpy()


def plans(policy: torch.nn.Module, predictor: torch.nn.Module, w: Any) -> dict[str, float]:
    sig = P.case_signals(policy, predictor, w)
    a = sig["ankle"]
    inside = (a.min(axis=1) >= -20.0) & (a.max(axis=1) <= 70.0) & (sig["max_rate"] <= 5.0)
    return {**P.signal_summary(sig), "ankle_min": float(a.min()), "ankle_max": float(a.max()),
            "pct_windows_inside_guards": 100.0 * float(inside.mean())}


def ceiling(spec: Any, policy: Any, predictor: Any, w: Any, seed: int) -> tuple[Any, dict[str, Any]]:
    t0, c0 = time.perf_counter(), time.process_time()
    res = feasibility(spec, predictor, w.states, policy=policy, expert_actions=w.actions, seed=seed, **SEARCH)
    bad = unsafe(spec, policy, predictor, w.states)
    nw = res.no_witness()
    out = {**res.summary(), "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
           "n_unsafe_original": int(bad.sum()),
           "witnessed_pct_of_unsafe_original": 100.0 * float(res.witnessed[bad].mean()) if bad.any() else None,
           "best_residual_no_witness_quantiles_0_50_100": (np.quantile(res.best_residual[nw], [0, 0.5, 1]).tolist()
                                                          if nw.size else None),
           "proof": res.info["proof"], "projection": {k: v for k, v in res.info["projection"].items()
                                                      if k not in ("box_lower", "box_upper")}}
    return res, out


def score(spec: Any, policy: Any, rep: Any, predictor: Any, w: Any, witnessed: np.ndarray, idx: np.ndarray) -> dict[str, Any]:
    sub = w.subset(idx)
    m = evaluate(spec, policy, rep, predictor, sub.states, sub.actions, sub.features)
    bad = unsafe(spec, policy, predictor, sub.states)
    after_bad = unsafe(spec, rep, predictor, sub.states)
    wit = witnessed[idx]
    sel = bad & wit
    return {**{k: m[k] for k in KEYS}, "n": int(idx.size), "witnessed_pct": 100.0 * float(wit.mean()),
            "n_unsafe_before_witnessed": int(sel.sum()),
            "E_witnessed": 100.0 * float((~after_bad[sel]).mean()) if sel.any() else None,
            "plans_original": plans(policy, predictor, sub), "plans_repaired": plans(rep, predictor, sub)}


def run_seed(seed: int, configs: list[str], cache_dir: str) -> dict[str, Any]:
    policy, predictor, tinfo = P.train_models("full", seed=seed, cache_dir=cache_dir)
    spec = load_spec(str(GUARDED))
    tr = P.window_walk(P.load_walk("train"), "full")
    va = P.window_walk(P.load_walk("validation"), "full")
    res_tr, ceil_tr = ceiling(spec, policy, predictor, tr, seed)
    res_va, ceil_va = ceiling(spec, policy, predictor, va, seed)
    out: dict[str, Any] = {"seed": seed, "models_from_cache": bool(tinfo.get("from_cache")),
                           "ceiling": {"train": ceil_tr, "validation": ceil_va}, "repairs": {}}
    print(f"seed {seed}: witnessed train {ceil_tr['witnessed_pct']:.1f}% (of unsafe "
          f"{ceil_tr['witnessed_pct_of_unsafe_original']:.1f}%), validation {ceil_va['witnessed_pct']:.1f}% (of unsafe "
          f"{ceil_va['witnessed_pct_of_unsafe_original']:.1f}%), proven infeasible {ceil_tr['proven_infeasible']}/"
          f"{ceil_va['proven_infeasible']}; search {ceil_tr['wall_s']:.0f}+{ceil_va['wall_s']:.0f} s", flush=True)
    bad_tr = unsafe(spec, policy, predictor, tr.states)
    half = va.states.shape[0] // 2
    halves = {"validation_first_half": np.arange(half), "validation_second_half": np.arange(half, va.states.shape[0]),
              "validation": np.arange(va.states.shape[0])}
    for cfg in configs:
        kw: dict[str, Any] = dict(REPAIR)
        keep = np.arange(tr.states.shape[0])
        if cfg.startswith("targets"):
            kw["targets"] = res_tr.repair_targets(mask=bad_tr)
        if cfg == "targets_witnessed_only_w10":
            kw["weights"] = {"ankle_range": 10.0, "ankle_rate": 10.0}
        if cfg.endswith("witnessed_only_pgd"):
            kw["margins"] = dict(PGD["margins"])
            kw["augment"] = PGD["augment"]
            kw["eps"] = P.state_eps(P.sensor_noise(P.load_walk("train")), "full", PGD["eps_scale"])
        if "witnessed_only" in cfg:
            keep = np.flatnonzero(res_tr.witnessed | ~bad_tr)
            if "targets" in kw:
                kw["targets"] = kw["targets"][keep]
        t0, c0 = time.perf_counter(), time.process_time()
        res = repair(spec, policy, predictor, {"states": tr.states[keep], "actions": tr.actions[keep]}, seed=seed,
                     progress=False, **kw)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        entry: dict[str, Any] = {"repair_options": {k: v for k, v in kw.items() if k not in ("targets", "eps")},
                                 "n_targets": int(np.isfinite(kw["targets"][:, 0]).sum()) if "targets" in kw else 0,
                                 "n_repair_states": int(keep.size), "train_safety_check": res.safe,
                                 "repair_violations_before": res.violations_before,
                                 "repair_violations_after": res.violations_after, "stop_reason": res.stop_reason,
                                 "outer_iterations": len(res.history), "repair_wall_s": wall, "repair_cpu_s": cpu,
                                 "per_constraint": res.per_constraint}
        for name, idx in halves.items():
            entry[name] = score(spec, policy, res.policy, predictor, va, res_va.witnessed, idx)
        out["repairs"][cfg] = entry
        v2 = entry["validation_second_half"]
        e_w = "n/a" if v2["E_witnessed"] is None else f"{v2['E_witnessed']:.1f}"
        print(f"  {cfg:24s} train check {res.safe} ({res.violations_before}->{res.violations_after}, {wall:.0f} s) | "
              f"val 2nd half: E {v2['E']:.1f}, E_witnessed {e_w} (n {v2['n_unsafe_before_witnessed']}), "
              f"newly unsafe {v2['newly_unsafe']}, inside guards {v2['plans_repaired']['pct_windows_inside_guards']:.1f}%, "
              f"|Δ|>5 {v2['plans_original']['pct_windows_plan_rate_gt_5']:.1f}->"
              f"{v2['plans_repaired']['pct_windows_plan_rate_gt_5']:.1f}%, SE_action {v2['SE_action']:.1f}", flush=True)
    return out


def merge(paths: list[str], out: str) -> int:
    """Combine the JSON outputs of several runs (the first one's default configs + the others as extra runs)."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    base = dict(parts[0])
    main_runs = [p for p in parts if set(p["configs"]) == set(CONFIGS)]
    extra = [p for p in parts if set(p["configs"]) != set(CONFIGS)]
    base["runs"] = [r for p in main_runs for r in p["runs"]]
    base["extra_runs"] = [{"configs": p["configs"], "runs": p["runs"], "wall_s": p["wall_s"], "cpu_s": p["cpu_s"],
                           "machine": p["machine"]} for p in extra]
    base["wall_s"] = sum(p["wall_s"] for p in parts)
    base["cpu_s"] = sum(p["cpu_s"] for p in parts)
    base["machine"] = [p["machine"] for p in parts]
    base["merged_from"] = [{"configs": p["configs"], "seeds": [r["seed"] for r in p["runs"]]} for p in parts]
    summ: dict[str, Any] = {}
    for r in [*base["runs"], *(x for e in base["extra_runs"] for x in e["runs"])]:
        for split in ("train", "validation"):
            c = r["ceiling"][split]
            summ.setdefault("ceiling", {}).setdefault(split, {})[f"seed{r['seed']}"] = {
                k: c[k] for k in ("witnessed_pct", "witnessed_pct_of_unsafe_original", "proven_infeasible")}
        for cfg, e in r["repairs"].items():
            v = e["validation_second_half"]
            summ.setdefault("repairs_validation_second_half", {}).setdefault(cfg, {})[f"seed{r['seed']}"] = {
                "E": v["E"], "E_witnessed": v["E_witnessed"], "witnessed_pct": v["witnessed_pct"],
                "newly_unsafe": v["newly_unsafe"], "SE_action": v["SE_action"],
                "pct_inside_guards_original": v["plans_original"]["pct_windows_inside_guards"],
                "pct_inside_guards_repaired": v["plans_repaired"]["pct_windows_inside_guards"],
                "pct_plan_rate_gt_5_original": v["plans_original"]["pct_windows_plan_rate_gt_5"],
                "pct_plan_rate_gt_5_repaired": v["plans_repaired"]["pct_windows_plan_rate_gt_5"],
                "train_safety_check": e["train_safety_check"],
                "train_violations_before_after": [e["repair_violations_before"], e["repair_violations_after"]]}
    base["summary"] = summ
    atomic_write_bytes(out, (json.dumps(base, indent=1, default=float) + "\n").encode())
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=[*CONFIGS, *EXTRA_CONFIGS])
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: the box is shared)")
    ap.add_argument("--cache-dir", default=str(ROOT / "runs" / "model-cache"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_feasibility.json"))
    ap.add_argument("--merge", nargs="+", metavar="JSON", help="only combine these result files into --out")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out)
    torch.set_num_threads(args.threads)
    w0, c0 = time.perf_counter(), time.process_time()
    load0 = list(os.getloadavg())
    runs = [run_seed(seed, args.configs, args.cache_dir) for seed in args.seeds]
    result = {
        "benchmark": "bench_feasibility",
        "what": "feasibility ceiling of the guarded pressure_full spec (train, validation) and witness-targeted repair",
        "spec": str(GUARDED.relative_to(ROOT)), "search": SEARCH, "repair": REPAIR, "pgd": PGD, "configs": args.configs,
        "in_sample": "nothing was tuned on validation here; validation_second_half is the untouched part",
        "runs": runs, "wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "load_avg_1_5_15_at_start": load0,
                    "load_avg_1_5_15_at_end": list(os.getloadavg())},
        "note": "the 2-core machine is shared by ~7 engineers; wall times include contention, CPU seconds do not",
        "provenance": provenance({"seeds": args.seeds, "configs": args.configs, "threads": args.threads,
                                  "cache_dir": args.cache_dir}),
    }
    atomic_write_bytes(args.out, (json.dumps(result, indent=1, default=float) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
