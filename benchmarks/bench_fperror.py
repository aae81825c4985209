"""Float32 error budget on the guarded prosthesis models: interval budget vs symbolic budget.

For each seed's demo output directory (``RUNS/seed<N>``, written by ``sarp demo prosthesis`` /
``benchmarks/bench_demo.py``: the original predictors and the repaired, guard-layered policies) and
each case, on the demo's certification boxes (the ± σ̂ boxes around `CERTIFY_SAMPLES` evenly spaced
validation states, as `case._certify_both` builds them):

1. **budget sizes**: per constraint, the float32-inference term of the interval budget (``SYMBOLIC =
   False``, the budget before this change) and of the current one (min of interval and symbolic),
   median and max over boxes, plus the float64 bound-arithmetic term (8 * 2^L * e_L, unchanged) and
   the wall/CPU seconds of one `ErrorModel` budget call on all boxes (cold cache);
2. **certificates**: `certify()` of the repaired policy on those boxes with the demo's time budget
   (`CERTIFY_TIME`), once with the interval budget and once with the current one: HOLDS / VIOLATED /
   UNKNOWN per constraint, wall/CPU seconds, and os.getloadavg() around each run.

3. **device-rounding bounds** (issue 10, ninth pass): per constraint, what the device-rounding CROWN bound
   (`compile_constraints(device_rounding=True)` + `NativeCrown(device_rounding=2^-24)`) adds over plain
   float64 CROWN on the same boxes, next to what the budget adds afterwards (float32 inference + float64
   arithmetic + compile fusions), with its wall/CPU seconds; and the certificates with ``device_bounds``
   off (``certify_current_no_device``) and on (``certify_current``).

The repair recipe and the prosthesis settings are untouched; the models are read, never written.
The boxes are validation boxes (the same the demo reports); nothing here was tuned on them.

    .venv/bin/python benchmarks/bench_fperror.py --runs DIR [--seeds 0 1 2] [--cases ...] [--out PATH]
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

import sarpdsl.certification.fperror as fp  # noqa: E402
from sarpdsl.casestudies.harness import subsample  # noqa: E402
from sarpdsl.casestudies.prosthesis.data import certify_domains, certify_eps, load_walk, sensor_noise, window_walk  # noqa: E402
from sarpdsl.casestudies.prosthesis.settings import CASE_OBSERVATION, CASES, CERTIFY_SAMPLES, CERTIFY_TIME, spec_path  # noqa: E402
from sarpdsl.certification import certify  # noqa: E402
from sarpdsl.certification.backend import NativeCrown  # noqa: E402
from sarpdsl.certification.compiler import compile_constraints  # noqa: E402
from sarpdsl.certification.falsify import PlainModels  # noqa: E402
from sarpdsl.language.spec import load_spec  # noqa: E402
from sarpdsl.networks.models import atomic_write_bytes, load_model  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

PREDICTOR = {"pressure_full": "full", "pressure_partial": "partial", "action_rate": "full"}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _stats(v: np.ndarray) -> dict[str, float]:
    """median and max over boxes of the per-box worst row: v (B, K)."""
    per_box = v.max(1)
    return {"median": float(np.median(per_box)), "max": float(per_box.max())}


def _budgets(spec: Any, pol: torch.nn.Module, pred: torch.nn.Module, doms: list[Any], lo: np.ndarray,
             hi: np.ndarray) -> dict[str, Any]:
    m = PlainModels.of(spec.layout, pol, pred, "float32")
    cons = tuple(doms[0].constraints)
    net = compile_constraints(spec.layout, m.policy, m.predictor, cons)
    out: dict[str, Any] = {"compiled_layers": len(net.layers), "float64_factor_8_2L": 8.0 * 2.0 ** len(net.layers)}
    terms = {}
    for name, sym in (("interval", False), ("symbolic", True)):
        fp.SYMBOLIC = sym
        try:
            em = fp.ErrorModel(net, spec.layout, m.policy, m.predictor, cons, "float32")
            w, c = time.perf_counter(), time.process_time()
            raw_e, inf32, _ = em._terms(lo, hi)
            out[f"{name}_wall_s"], out[f"{name}_cpu_s"] = time.perf_counter() - w, time.process_time() - c
        finally:
            fp.SYMBOLIC = True
        terms[name] = inf32
    crown = NativeCrown().upper(net, lo, hi)
    after = em.residual_upper(crown, lo, hi)[0] - crown  # everything the budget adds (current: symbolic on)
    dnet = compile_constraints(spec.layout, m.policy, m.predictor, cons, device_rounding=True)
    w, c = time.perf_counter(), time.process_time()
    dev = NativeCrown(device_rounding=fp.U32).upper(dnet, lo, hi) - crown
    out["device_wall_s"], out["device_cpu_s"] = time.perf_counter() - w, time.process_time() - c
    out["device_compiled_layers"] = len(dnet.layers)
    per: dict[str, Any] = {}
    for ci, con in enumerate(cons):
        a, b = net.constraint_rows[ci]
        per[con.name] = {"inference_interval": _stats(terms["interval"][:, a:b]),
                         "inference_current": _stats(terms["symbolic"][:, a:b]),
                         "float64_arith": _stats(raw_e[:, a:b]),
                         "budget_added_total": _stats(after[:, a:b]),
                         "device_over_crown": _stats(dev[:, a:b]),
                         "threshold": float(net.thresholds[ci])}
    out["per_constraint"] = per
    return out


def _certify(spec: Any, pol: torch.nn.Module, pred: torch.nn.Module, doms: list[Any], samples: np.ndarray,
             symbolic: bool, seed: int, time_budget: float, device: bool = True) -> dict[str, Any]:
    fp.SYMBOLIC = symbolic
    load0 = _load()
    w, c = time.perf_counter(), time.process_time()
    try:
        cert = certify(spec, pol, pred, samples=samples, domains=doms, time_budget=time_budget, seed=seed,
                       device_bounds=device)
    finally:
        fp.SYMBOLIC = True
    out: dict[str, Any] = {"wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c,
                           "load_before": load0, "load_after": _load(), "verdict": cert.verdict, "per_constraint": {}}
    for e in cert.constraints:
        eb = e.error_budget or {}
        out["per_constraint"][e.name] = {k: int(e.boxes.get(k, 0)) for k in ("holds", "violated", "unknown")} | {
            "upper_bound": e.upper_bound, "threshold": e.threshold,
            "max_inference": eb.get("max_inference"), "max_arithmetic": eb.get("max_arithmetic")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="directory with seed<N>/ demo outputs (guarded variant)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--no-certify", action="store_true", help="budget sizes only")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_fperror.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tw, vw = load_walk("train"), load_walk("validation")
    eps8 = certify_eps(sensor_noise(tw))
    result: dict[str, Any] = {"load_start": _load(), "seeds": {}}
    for seed in args.seeds:
        d = Path(args.runs) / f"seed{seed}"
        rows: dict[str, Any] = {}
        for case in args.cases:
            spec = load_spec(str(spec_path(case, "guarded")))
            pol = load_model(d / f"repaired_{case}.sarpmodel")
            pred = load_model(d / f"predictor_{PREDICTOR[case]}.sarpmodel")
            obs = CASE_OBSERVATION[case]
            va = window_walk(vw, obs)
            doms = certify_domains(spec, eps8, obs)
            samples = va.states[subsample(va.states.shape[0], CERTIFY_SAMPLES)]
            lo, hi = doms[0].boxes(samples)
            row: dict[str, Any] = {"n_boxes": int(lo.shape[0]), "budget": _budgets(spec, pol, pred, doms, lo, hi)}
            print(f"seed {seed} {case}: " + ", ".join(
                f"{k} {v['inference_interval']['median']:.4g} -> {v['inference_current']['median']:.4g} "
                f"(budget adds {v['budget_added_total']['median']:.4g}, device {v['device_over_crown']['median']:.4g})"
                for k, v in row["budget"]["per_constraint"].items()), file=sys.stderr, flush=True)
            if not args.no_certify:
                for name, sym, dev in (("interval", False, False), ("current_no_device", True, False),
                                       ("current", True, True)):
                    row[f"certify_{name}"] = _certify(spec, pol, pred, doms, samples, sym, seed, CERTIFY_TIME, dev)
                    print(f"  certify ({name} budget): " + ", ".join(
                        f"{k} H/V/U {v['holds']}/{v['violated']}/{v['unknown']}"
                        for k, v in row[f"certify_{name}"]["per_constraint"].items())
                        + f"  [{row[f'certify_{name}']['wall_s']:.1f} s wall]", file=sys.stderr, flush=True)
            rows[case] = row
        result["seeds"][str(seed)] = rows
    result["load_end"] = _load()
    result["provenance"] = provenance({"runs": str(args.runs), "seeds": args.seeds, "cases": args.cases,
                                       "certify_samples": CERTIFY_SAMPLES, "certify_time_budget_s": CERTIFY_TIME,
                                       "threads": args.threads, "sym_max_columns": fp.SYM_MAX_COLUMNS,
                                       "sym_chunk": fp.SYM_CHUNK})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, (json.dumps(result, indent=1) + "\n").encode())
    print(out)


if __name__ == "__main__":
    main()
