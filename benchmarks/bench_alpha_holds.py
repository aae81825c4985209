"""Prosthesis certification HOLDS counts per case, before and after the native α-CROWN.

Models: a finished ``sarp demo prosthesis --out DIR`` run (full scale): ``policy_<obs>``,
``predictor_<obs>`` and ``repaired_<case>.sarpmodel`` in ``--demo-dir``. Boxes: exactly the
demo's certification boxes: ± eps (the sensor-noise estimate per channel, `certify_eps`) around
50 evenly spaced validation states of each case's observation.

For every case, policy (original, repaired) and time budget, `certify(..., backend="auto")` runs
twice on the same boxes and seed:

* ``before``: ``escalation="alpha-crown-bp"``: undecided root boxes get the library's α-CROWN
  (bound_propagation, one α per neuron shared by all outputs; what `auto` did before);
* ``after``: the default ``escalation="alpha-crown"``: the native α-CROWN (per-output slopes).

Budget 0 = root bound + one falsification round (no splitting): the verdicts then depend on the
bound engines only. Budget 15 s = the demo's setting (with splitting and MILP: wall-clock
dependent on a shared machine, so the load is recorded).

``--parts roots`` instead records, per case and policy, the root bound (worst row, force or
degree units) of every box that CROWN ∩ IBP leaves open, from CROWN, the library's α-CROWN and
the native α-CROWN, next to the best value PGD finds (a lower estimate of the true maximum).

    .venv/bin/python benchmarks/bench_alpha_holds.py --demo-dir runs/demo_before_s0 [--budgets 0 15]
    .venv/bin/python benchmarks/bench_alpha_holds.py --demo-dir runs/demo_before_s0 --parts roots \
        --out benchmarks/results/bench_alpha_roots.json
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

from sarpdsl.casestudies.prosthesis import (  # noqa: E402
    CASE_OBSERVATION,
    CASES,
    certify_domains,
    certify_eps,
    load_walk,
    sensor_noise,
    spec_path,
    window_walk,
)
from sarpdsl.certification import certify  # noqa: E402
from sarpdsl.certification.backend import make_backend  # noqa: E402
from sarpdsl.certification.compiler import compile_constraints  # noqa: E402
from sarpdsl.certification.falsify import pgd_maximize  # noqa: E402
from sarpdsl.language.spec import load_spec  # noqa: E402
from sarpdsl.networks.models import load_model, model_hash  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_alpha_holds.json"
ENGINES = {"before": "alpha-crown-bp", "after": "alpha-crown"}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def root_bounds(spec: Any, domains: list[Any], policy: Any, predictor: Any, states: np.ndarray, seed: int) -> dict[str, Any]:
    """Worst-row root bounds (oriented units) of the boxes CROWN ∩ IBP leaves open, per engine, and PGD's best value."""
    net = compile_constraints(spec.layout, policy, predictor, domains[0].constraints)
    lo, hi = domains[0].boxes(states)
    thr = net.thresholds[0]

    def worst(raw: np.ndarray) -> np.ndarray:
        return np.max(net.post_numpy(raw), axis=1) + thr

    crown = worst(make_backend("crown-ibp").upper(net, lo, hi))
    open_ = np.flatnonzero(crown > thr - 1e-6)
    out: dict[str, Any] = {"threshold": thr, "open_boxes": open_.tolist(), "crown_ibp": crown[open_].tolist()}
    if open_.size == 0:
        return out
    lo, hi = lo[open_], hi[open_]
    for name, be in (("alpha_crown_bp", "alpha-crown-bp"), ("alpha_crown_native", "alpha-crown")):
        w, c = time.perf_counter(), time.process_time()
        out[name] = worst(make_backend(be).upper(net, lo, hi)).tolist()
        out[f"{name}_wall_s"], out[f"{name}_cpu_s"] = time.perf_counter() - w, time.process_time() - c
    rows = [np.arange(net.out_dim)] * open_.size
    xs, _ = pgd_maximize(net, rows, lo, hi, [seed + int(b) for b in open_], restarts=64, steps=50, samples=512)
    out["pgd_best"] = worst(net.raw(torch.from_numpy(xs)).detach().numpy()).tolist()
    print(f"  roots: open {open_.tolist()} crown {np.round(out['crown_ibp'], 2).tolist()} "
          f"native {np.round(out['alpha_crown_native'], 2).tolist()} pgd {np.round(out['pgd_best'], 2).tolist()}", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo-dir", type=Path, required=True)
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--budgets", nargs="+", type=float, default=[0.0, 15.0])
    ap.add_argument("--samples", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parts", nargs="+", choices=["counts", "roots"], default=["counts"])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    eps8 = certify_eps(sensor_noise(load_walk("train")))
    val_walk = load_walk("validation")
    report: dict[str, Any] = {
        "benchmark": "bench_alpha_holds",
        "demo_dir": str(args.demo_dir),
        "engines": {"before": "auto, escalation alpha-crown-bp (library)", "after": "auto, escalation alpha-crown (native)"},
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "load_start": _load()},
        "provenance": provenance({"seed": args.seed, "budgets": args.budgets, "samples": args.samples,
                                  "cases": args.cases, "threads": args.threads}),
        "command": " ".join([".venv/bin/python", "benchmarks/bench_alpha_holds.py", *sys.argv[1:]]),
        "cases": {},
    }
    t0 = time.perf_counter()
    for case in args.cases:
        obs = CASE_OBSERVATION[case]
        spec = load_spec(str(spec_path(case)))
        domains = certify_domains(spec, eps8, obs)
        states = window_walk(val_walk, obs).states.astype(np.float64)
        idx = np.unique(np.linspace(0, states.shape[0] - 1, args.samples).round().astype(np.int64))
        predictor = load_model(args.demo_dir / f"predictor_{obs}.sarpmodel")
        pols = {"original": load_model(args.demo_dir / f"policy_{obs}.sarpmodel"),
                "repaired": load_model(args.demo_dir / f"repaired_{case}.sarpmodel")}
        entry: dict[str, Any] = {"observation": obs, "boxes": int(idx.size), "eps_per_channel": eps8.tolist(),
                                 "predictor_sha256": model_hash(predictor), "runs": []}
        if "roots" in args.parts:
            entry["roots"] = {p: root_bounds(spec, domains, pol, predictor, states[idx], args.seed) for p, pol in pols.items()}
        for pname, pol in (pols.items() if "counts" in args.parts else []):
            for budget in args.budgets:
                for when, esc in ENGINES.items():
                    lb = _load()
                    w, c = time.perf_counter(), time.process_time()
                    cert = certify(spec, pol, predictor, samples=states[idx], domains=domains, time_budget=budget,
                                   seed=args.seed, escalation=esc)
                    wall, cpu = time.perf_counter() - w, time.process_time() - c
                    e = cert.constraints[0]
                    row = {"policy": pname, "policy_sha256": model_hash(pol), "time_budget_s": budget, "when": when,
                           "escalation": esc, "verdict": e.verdict, **{k: e.boxes[k] for k in ("holds", "violated", "unknown")},
                           "upper_bound": e.upper_bound, "threshold": e.threshold, "wall_s": round(wall, 2),
                           "cpu_s": round(cpu, 2), "bound_s": round(cert.timings["bound_s"], 2), "load_before": lb,
                           "load_after": _load()}
                    entry["runs"].append(row)
                    print(f"[{case}] {pname:8s} budget {budget:4.0f}s {when:6s}: holds {row['holds']:2d} violated "
                          f"{row['violated']:2d} unknown {row['unknown']:2d}  wall {wall:.1f}s cpu {cpu:.1f}s "
                          f"load {row['load_after']}", flush=True)
        report["cases"][case] = entry
    report["total_wall_s"] = time.perf_counter() - t0
    report["machine"]["load_end"] = _load()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2, allow_nan=False))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
