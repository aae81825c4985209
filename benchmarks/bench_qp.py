"""QP repair (sarpdsl.repairing.qp) against gradient SARP repair (sarpdsl.repair, method="sarp").

Cases:
* ``prosthesis_rate``: the real gait data (sarpdsl/data/prosthesis), full observation,
  ``|Δankle| <= 5 deg`` (specs/prosthesis_action_rate.sarp); BC policy 80 -> 512 -> 512 -> 30
  and predictor from sarpdsl.casestudies.prosthesis.train_models (seeded, cached under
  runs/bench_qp_cache). Repair on the train windows, measure on the validation windows.
* ``nav_speed``: synthetic navigation data (below), policy 14 -> 256 -> 256 -> 2 trained by
  behaviour cloning on a synthetic expert that often drives faster than 0.9 m/s;
  ``0 <= v <= 0.9 m/s`` (specs/nav_speed.sarp). 1,000 repair states, 2,000 validation states.

For each case and method: the paper's metrics from sarpdsl.repairing.metrics.evaluate (E, SE_action,
SE_state, safe % before/after, newly unsafe) on the repair set and on validation, the weight
change ||Δθ|| (all parameters, and the last layer alone), wall and CPU seconds. QP repair is
run over a sweep of margins (a generalisation aid, in the constraint's units: the repair set must
satisfy residual <= -margin), optionally also on noise-augmented repair states (--augment-copies).
The gradient SARP baselines are the paper's plain loop (spec defaults) and, for the prosthesis case,
the case study's tuned recipe (sarpdsl.casestudies.prosthesis.settings.DEFAULT_SETTINGS).

    .venv/bin/python benchmarks/bench_qp.py [--seed 0] [--cases prosthesis_rate nav_speed]

Writes benchmarks/results/bench_qp.json (atomically).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "bench_qp.json"


def _log(msg: str) -> None:
    print(f"[bench_qp {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _param_delta(a: nn.Module, b: nn.Module) -> tuple[float, float]:
    """-> (||θ_b - θ_a|| over all parameters, over the last Linear only)."""
    pa, pb = list(a.parameters()), list(b.parameters())
    total = math.sqrt(sum(float(((x.detach().double() - y.detach().double()) ** 2).sum()) for x, y in zip(pa, pb)))
    last = math.sqrt(sum(float(((x.detach().double() - y.detach().double()) ** 2).sum()) for x, y in zip(pa[-2:], pb[-2:])))
    return total, last


def _metrics(spec: Any, orig: nn.Module, rep: nn.Module, pred: nn.Module | None, split: dict[str, Any]) -> dict[str, Any]:
    from sarpdsl.repairing.metrics import evaluate
    m = evaluate(spec, orig, rep, pred, split["states"], expert_actions=split.get("actions"),
                 true_features=split.get("features"))
    keep = ("n", "n_unsafe_before", "n_unsafe_after", "safe_pct_before", "safe_pct_after", "E", "newly_unsafe",
            "RC_action", "RC_feature", "SE_action", "SE_state", "max_residual_before", "max_residual_after")
    return {k: m.get(k) for k in keep}


def _augmented(states: np.ndarray, eps: np.ndarray | None, copies: int, seed: int) -> np.ndarray:
    """(N, Ds) states plus ``copies`` uniform perturbations of each inside ± eps: ((1+copies)·N, Ds)."""
    if eps is None or copies <= 0:
        return states
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-1.0, 1.0, size=(copies, *states.shape)) * eps
    return np.concatenate([states, (states[None] + noise).reshape(-1, states.shape[1]).astype(states.dtype)])


def _run_qp(spec: Any, policy: nn.Module, pred: nn.Module | None, train: dict[str, Any], val: dict[str, Any],
            margin: float, seed: int, eps: np.ndarray | None = None, copies: int = 0) -> dict[str, Any]:
    from sarpdsl.repairing.qp import qp_repair
    states = _augmented(train["states"], eps, copies, seed)
    w0, c0 = time.perf_counter(), time.process_time()
    out = qp_repair(spec, policy, pred, states, margin=margin, seed=seed)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    d_all, d_last = _param_delta(policy, out.policy)
    info = out.info
    return {
        "method": "qp", "margin": margin, "augment_copies": copies if eps is not None else 0,
        "n_qp_states": int(states.shape[0]), "safe_on_repair_set": out.safe, "status": info["status"],
        "wall_s": wall, "cpu_s": cpu, "dtheta_all": d_all, "dtheta_last_layer": d_last,
        "repair_set": _metrics(spec, policy, out.policy, pred, train),
        "validation": _metrics(spec, policy, out.policy, pred, val),
        "qp": {k: info[k] for k in ("solver", "objective", "dW_norm", "db_norm", "iterations", "relinearizations",
                                     "active_set_sizes", "working_samples", "basis_dims", "rows_total",
                                     "feature_rank", "guard_max", "timings", "post_check")},
    }


def _run_sarp(spec: Any, policy: nn.Module, pred: nn.Module | None, train: dict[str, Any], val: dict[str, Any],
              seed: int) -> dict[str, Any]:
    from sarpdsl.repairing.sarp import repair
    w0, c0 = time.perf_counter(), time.process_time()
    res = repair(spec, policy, pred, train["states"], method="sarp", seed=seed, progress=False)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    d_all, d_last = _param_delta(policy, res.policy)
    return {
        "method": "sarp", "safe_on_repair_set": bool(res.safe), "stop_reason": res.stop_reason,
        "outer_iterations": len(res.history), "wall_s": wall, "cpu_s": cpu, "dtheta_all": d_all,
        "dtheta_last_layer": d_last, "options": res.config.get("options"),
        "repair_set": _metrics(spec, policy, res.policy, pred, train),
        "validation": _metrics(spec, policy, res.policy, pred, val),
    }


def _run_sarp_recipe(spec: Any, policy: nn.Module, pred: nn.Module | None, train: dict[str, Any], val: dict[str, Any],
                     seed: int) -> dict[str, Any]:
    """Gradient SARP with the prosthesis case study's action-rate recipe (DEFAULT_SETTINGS['action_rate']:
    margin, lr, PGD augmentation, time-stretched walks), through the case study's own `run_case`."""
    from sarpdsl.casestudies import prosthesis as P
    from sarpdsl.casestudies.prosthesis.settings import DEFAULT_SETTINGS

    w0, c0 = time.perf_counter(), time.process_time()
    rep, result, _ = P.run_case("action_rate", policy, pred, seed=seed, do_certify=False, do_replay=False)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    d_all, d_last = _param_delta(policy, rep)
    return {
        "method": "sarp_recipe", "settings": DEFAULT_SETTINGS["action_rate"].to_json(),
        "safe_on_repair_set": bool(result["repair"]["safe_on_repair_set"]), "stop_reason": result["repair"]["stop_reason"],
        "outer_iterations": result["repair"]["outer_iterations"], "n_repair_states": result["repair"]["n_repair_states"],
        "wall_s": wall, "cpu_s": cpu, "repair_wall_s": result["repair"]["wall_s"], "repair_cpu_s": result["repair"]["cpu_s"],
        "dtheta_all": d_all, "dtheta_last_layer": d_last,
        "repair_set": _metrics(spec, policy, rep, pred, train),
        "validation": _metrics(spec, policy, rep, pred, val),
    }


# ------------------------------------------------------------------------------------------ cases


def prosthesis_case(seed: int) -> tuple[Any, nn.Module, nn.Module | None, dict[str, Any], dict[str, Any], dict[str, Any]]:
    from sarpdsl.casestudies.prosthesis import load_windows, train_models
    from sarpdsl.language.spec import load_spec
    spec = load_spec(ROOT / "specs" / "prosthesis_action_rate.sarp")
    t0 = time.perf_counter()
    policy, pred, info = train_models("full", seed, cache_dir=ROOT / "runs" / "bench_qp_cache")
    tr, va = load_windows("train", "full"), load_windows("validation", "full")
    train = {"states": tr.states, "actions": tr.actions, "features": tr.features}
    val = {"states": va.states, "actions": va.actions, "features": va.features}
    meta = {"spec": "specs/prosthesis_action_rate.sarp", "n_repair": int(tr.states.shape[0]),
            "n_validation": int(va.states.shape[0]), "models_from_cache": info.get("from_cache"),
            "model_seconds": time.perf_counter() - t0, "policy": "80 -> 512 -> 512 -> 30 ReLU (BC, train split)"}
    return spec, policy, pred, train, val, meta


def _nav_states(n: int, rng: np.random.Generator) -> np.ndarray:
    rays = rng.uniform(0.12, 3.5, size=(n, 10))
    dist = rng.uniform(0.0, 5.0, size=(n, 1))
    ang = rng.uniform(-math.pi, math.pi, size=(n, 1))
    speed = rng.uniform(0.0, 0.9, size=(n, 1))
    return np.concatenate([rays, dist, np.sin(ang), np.cos(ang), speed], axis=1).astype(np.float32)


def _nav_expert(s: np.ndarray) -> np.ndarray:
    """A synthetic expert: faster with clear space and a distant goal ahead (often > 0.9 m/s)."""
    clear = s[:, :10].min(axis=1)
    v = 0.35 * clear + 0.12 * s[:, 10] * np.clip(s[:, 12], 0.0, None) + 0.3 * s[:, 13]
    w = 1.2 * s[:, 11] - 0.3 * (s[:, 4] - s[:, 5])
    return np.stack([v, w], axis=1).astype(np.float32)


def nav_case(seed: int) -> tuple[Any, nn.Module, nn.Module | None, dict[str, Any], dict[str, Any], dict[str, Any]]:
    from sarpdsl.language.spec import load_spec
    from sarpdsl.networks.models import mlp
    spec = load_spec(ROOT / "specs" / "nav_speed.sarp")
    rng = np.random.default_rng(seed)
    s_fit, s_rep, s_val = _nav_states(4000, rng), _nav_states(1000, rng), _nav_states(2000, rng)
    torch.manual_seed(seed)
    policy = mlp(14, [256, 256], 2)
    x, y = torch.from_numpy(s_fit), torch.from_numpy(_nav_expert(s_fit))
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    t0 = time.perf_counter()
    for step in range(1500):  # full-batch behaviour cloning
        idx = torch.randint(0, x.shape[0], (256,), generator=torch.Generator().manual_seed(seed * 100_003 + step))
        loss = ((policy(x[idx]) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    with torch.no_grad():
        bc_mse = float(((policy(x) - y) ** 2).mean())
    train = {"states": s_rep, "actions": _nav_expert(s_rep)}
    val = {"states": s_val, "actions": _nav_expert(s_val)}
    meta = {"spec": "specs/nav_speed.sarp", "n_repair": 1000, "n_validation": 2000, "bc_fit_mse": bc_mse,
            "bc_steps": 1500, "bc_seconds": time.perf_counter() - t0,
            "policy": "14 -> 256 -> 256 -> 2 ReLU (BC on a synthetic expert)",
            "data": "rays U[0.12,3.5] m, goal dist U[0,5] m, goal angle U[-pi,pi] (sin, cos), speed U[0,0.9]"}
    return spec, policy, None, train, val, meta


# (build, QP margins to sweep, augmentation copies). Augmentation adds uniform perturbations of every
# repair state inside the spec's `around samples` eps box (the certification box: sensor noise).
CASES = {"prosthesis_rate": (prosthesis_case, (0.0, 0.5, 1.0, 1.5)), "nav_speed": (nav_case, (0.0, 0.02, 0.05))}


def _domain_eps(spec: Any) -> np.ndarray | None:
    for d in spec.domains:
        if getattr(d, "eps", None) is not None:
            return np.asarray(d.eps, dtype=np.float32)
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--no-sarp", action="store_true", help="skip the gradient SARP baselines")
    ap.add_argument("--augment-copies", type=int, default=0, metavar="K",
                    help="also run QP on the repair states plus K uniform perturbations of each inside the spec's "
                         "`around samples` eps box (default 0: off; slow, the QP grows K+1 times)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    from sarpdsl.networks.models import atomic_write_bytes
    from sarpdsl.reports.provenance import provenance
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    results: dict[str, Any] = {
        "benchmark": "bench_qp",
        "provenance": provenance({"seed": args.seed, "cases": args.cases, "sarp_baseline": not args.no_sarp,
                                   "augment_copies": args.augment_copies}),
        "machine": {"cpu_count": os.cpu_count(), "loadavg_at_start": load,
                    "note": "2 cores shared with other jobs; wall time includes contention, CPU time does not"},
        "metrics_definitions": "sarpdsl.repairing.metrics.evaluate (docs/repair.md); dtheta_* = Frobenius norm of the "
                               "parameter change; E and SE in percent",
        "cases": {},
    }
    for name in args.cases:
        build, margins = CASES[name]
        copies = args.augment_copies
        _log(f"{name}: building data and models (seed {args.seed})")
        spec, policy, pred, train, val, meta = build(args.seed)
        eps = _domain_eps(spec)
        meta["augment_eps"] = None if eps is None else eps.tolist()
        case: dict[str, Any] = {"meta": meta, "runs": []}
        variants = [(m, 0) for m in margins] + ([(m, copies) for m in margins if m > 0] if eps is not None and copies else [])
        for m, k in variants:
            _log(f"{name}: QP repair, margin {m}, {k} perturbed copies per state")
            case["runs"].append(_run_qp(spec, policy, pred, train, val, m, args.seed, eps if k else None, k))
            r = case["runs"][-1]
            _log(f"  safe={r['safe_on_repair_set']} wall={r['wall_s']:.1f}s cpu={r['cpu_s']:.1f}s "
                 f"E_val={r['validation']['E']} SE_action_val={r['validation']['SE_action']}")
        if not args.no_sarp:
            _log(f"{name}: SARP repair (gradient, all layers)")
            case["runs"].append(_run_sarp(spec, policy, pred, train, val, args.seed))
            r = case["runs"][-1]
            _log(f"  safe={r['safe_on_repair_set']} wall={r['wall_s']:.1f}s cpu={r['cpu_s']:.1f}s "
                 f"E_val={r['validation']['E']} SE_action_val={r['validation']['SE_action']}")
            if name == "prosthesis_rate":
                _log(f"{name}: SARP repair with the case study's recipe")
                case["runs"].append(_run_sarp_recipe(spec, policy, pred, train, val, args.seed))
                r = case["runs"][-1]
                _log(f"  safe={r['safe_on_repair_set']} wall={r['wall_s']:.1f}s cpu={r['cpu_s']:.1f}s "
                     f"E_val={r['validation']['E']} SE_action_val={r['validation']['SE_action']}")
        results["cases"][name] = case
        atomic_write_bytes(args.out, json.dumps(results, indent=1, default=float).encode())
    try:
        results["machine"]["loadavg_at_end"] = os.getloadavg()
    except OSError:
        pass
    atomic_write_bytes(args.out, json.dumps(results, indent=1, default=float).encode())
    _log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
