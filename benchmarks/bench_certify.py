"""Certification benchmark: time and tightness of IBP, CROWN, alpha-CROWN and MILP, and a hard exact instance.

Part 1 (bound engines): the navigation layout of specs/nav_collision.sarp, policy
14 -> 256 -> 256 -> 2 (ReLU) and collision predictor 16 -> 128 -> 2 (softmax), seeded random
weights (the collision logit's bias lowered by 2.5 so that p[collision] <= 0.1 holds on part
of the workspace), compiled by sarpdsl.certification.compiler into one float64 network (the real code path of
`certify`). Two families of 1, 64 and 1024 boxes:

* ``local``: +-2 % of each state range around uniformly drawn workspace states (what an
  ``around samples`` domain certifies);
* ``partition``: the workspace split into B equal cells along the first log2(B) ray dims.

For every method (ibp, crown = native batched CROWN, crown-bp = the bound_propagation
library's CROWN, alpha-crown, best) it records wall and CPU seconds of one batched call
(after a warm-up call), and tightness against sampled maxima (1e5 samples for one box,
2,000 per box otherwise), in the logit difference (raw output) and in p[collision]. The
exact MILP (cvxpy + HiGHS) runs on a few small local boxes, and on one partition box with a
time limit, to report how far the bounds are from the exact maximum where it is affordable.

Part 2 (hard instance): a 14 -> 32 -> 32 -> 2 ReLU net over [-0.3, 0.3]^14, constraint
``a[0] <= threshold``. The true maximum comes from the exact MILP; then `certify()` runs with
the threshold at max + 1e-4 (must be HOLDS) and max - 1e-4 (must be VIOLATED, with a
counterexample re-checked through the plain torch model in float64), each with
time_budget = 20 s, and again with 120 s if the 20 s run is UNKNOWN.

    .venv/bin/python benchmarks/bench_certify.py [--threads 2] [--quick] [--out PATH]

The machine is shared: the JSON records os.getloadavg() before and after every part, and CPU
seconds (time.process_time, all threads of this process) next to wall seconds.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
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
from sarpdsl.certification.backend import make_backend, preactivation_bounds  # noqa: E402
from sarpdsl.certification.compiler import CompiledNet, compile_constraints  # noqa: E402
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec  # noqa: E402
from sarpdsl.certification.falsify import pgd_maximize  # noqa: E402
from sarpdsl.certification.milp import count_unstable, milp_max_rows  # noqa: E402
from sarpdsl.ir import Gather  # noqa: E402
from sarpdsl.language.spec import load_spec  # noqa: E402
from sarpdsl.networks.models import mlp  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_certify.json"
METHODS = ["ibp", "crown", "crown-bp", "alpha-crown", "best"]


class Timer:
    def __enter__(self) -> Timer:
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w
        self.cpu = time.process_time() - self.c


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def nav_net(seed: int) -> tuple[Any, CompiledNet]:
    spec = load_spec(ROOT / "specs" / "nav_collision.sarp")
    torch.manual_seed(seed)
    policy = mlp(14, [256, 256], 2)
    predictor = mlp(16, [128], 2, out_activation="softmax")
    with torch.no_grad():  # a low collision logit, so that p[collision] <= 0.1 holds on part of the workspace
        predictor[-2].bias[1] -= 2.5
    return spec, compile_constraints(spec.layout, policy, predictor, spec.constraints)


def box_sets(spec: Any, n: int, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    dom = spec.domains[0]
    lo0, hi0 = dom.lower.astype(np.float64), dom.upper.astype(np.float64)
    span = hi0 - lo0
    c = lo0 + span * rng.random((n, 14))
    local = (np.maximum(c - 0.02 * span, lo0), np.minimum(c + 0.02 * span, hi0))
    k = round(math.log2(n))
    bits = ((np.arange(n)[:, None] >> np.arange(k)[None, :]) & 1).astype(np.float64)  # (n, k) cell index bits
    plo, phi = np.tile(lo0, (n, 1)), np.tile(hi0, (n, 1))
    half = span[:k] / 2
    plo[:, :k] = lo0[:k] + bits * half
    phi[:, :k] = plo[:, :k] + half
    return {"local": local, "partition": (plo, phi)}


def sampled_max(net: CompiledNet, lo: np.ndarray, hi: np.ndarray, per_box: int, rng: np.random.Generator) -> np.ndarray:
    """(B,) max raw output over per_box points per box (1/3 vertices, the rest uniform)."""
    out = np.empty(lo.shape[0])
    step = max(1, 200_000 // per_box)
    with torch.no_grad():
        for i in range(0, lo.shape[0], step):
            b = min(step, lo.shape[0] - i)
            u = rng.random((b, per_box, 14))
            u[:, : per_box // 3] = u[:, : per_box // 3] < 0.5
            x = lo[i : i + b, None, :] + (hi - lo)[i : i + b, None, :] * u
            out[i : i + b] = net.raw(torch.from_numpy(x.reshape(-1, 14))).reshape(b, per_box, -1)[..., 0].amax(1).numpy()
    return out


def part1(args: argparse.Namespace) -> dict[str, Any]:
    spec, net = nav_net(args.seed)
    rng = np.random.default_rng(args.seed)
    margin = 1e-6
    results: list[dict[str, Any]] = []
    for n in (1, 64, 1024):
        for family, (lo, hi) in box_sets(spec, n, rng).items():
            per_box = 100_000 if n == 1 else 2_000
            smax = sampled_max(net, lo, hi, per_box, rng)
            p_smax = net.post_numpy(smax[:, None])[:, 0]
            entry: dict[str, Any] = {"boxes": n, "family": family, "samples_per_box": per_box, "methods": {}}
            print(f"[part1] {family} x {n}: load {_load()}", flush=True)
            for m in METHODS:
                if args.quick and m in ("crown-bp", "alpha-crown", "best") and n == 1024:
                    continue
                be = make_backend(m)
                be.upper(net, lo[:2], hi[:2])  # warm-up (imports, JIT, caches)
                with Timer() as t:
                    ub = be.upper(net, lo, hi)[:, 0]
                p_ub = net.post_numpy(ub[:, None])[:, 0]
                res = p_ub  # residual = p[collision] - 0.1
                entry["methods"][m] = {
                    "wall_s": t.wall,
                    "cpu_s": t.cpu,
                    "sound_vs_samples": bool(np.all(ub >= smax - 1e-9 * (1 + np.abs(smax)))),
                    "logit_gap_median": float(np.median(ub - smax)),
                    "logit_gap_max": float(np.max(ub - smax)),
                    "p_gap_median": float(np.median(p_ub - p_smax)),
                    "p_gap_max": float(np.max(p_ub - p_smax)),
                    "proved_p_le_0.1": int(np.sum(res <= -margin)),
                    "load_after": _load(),
                }
                print(f"  {m:12s} wall {t.wall:7.3f}s cpu {t.cpu:7.3f}s  median logit gap {np.median(ub - smax):.4f}"
                      f"  proved {int(np.sum(res <= -margin))}/{n}", flush=True)
            entry["milp"] = milp_rows(net, lo, hi, family, n, args, entry["methods"])
            results.append(entry)
    return {"network": net.describe(), "relu_neurons": net.n_relu(), "seed": args.seed, "results": results}


def milp_rows(net: CompiledNet, lo: np.ndarray, hi: np.ndarray, family: str, n: int, args: argparse.Namespace,
              methods: dict[str, Any]) -> list[dict[str, Any]]:
    """Exact MILP on the first few boxes (local: up to 4 boxes, 60 s each; partition: the first box, 30 s)."""
    if args.quick:
        return []
    k = min(n, 4) if family == "local" else 1
    limit = 60.0 if family == "local" else 30.0
    pre = preactivation_bounds(net, lo[:k], hi[:k])
    unstable = count_unstable(pre, net)
    crown = make_backend("crown").upper(net, lo[:k], hi[:k])[:, 0]
    alpha = make_backend("alpha-crown").upper(net, lo[:k], hi[:k])[:, 0]
    out = []
    for i in range(k):
        with Timer() as t:
            r = milp_max_rows(net, np.arange(1), lo[i], hi[i], [(a[i], b[i]) for a, b in pre], time_limit=limit)
        row = {"box": i, "unstable_relus": int(unstable[i]), "binaries": r.binaries, "exact": r.exact,
               "upper": float(r.upper[0]), "incumbent": float(r.value), "wall_s": t.wall, "cpu_s": t.cpu,
               "time_limit_s": limit, "crown_minus_milp_upper": float(crown[i] - r.upper[0]),
               "alpha_minus_milp_upper": float(alpha[i] - r.upper[0]),
               "crown_ge_milp_incumbent": bool(crown[i] >= r.value - 1e-9)}
        print(f"  milp box {i}: exact {r.exact} upper {r.upper[0]:.5f} crown {crown[i]:.5f} "
              f"({int(unstable[i])} unstable) wall {t.wall:.1f}s cpu {t.cpu:.1f}s", flush=True)
        out.append(row)
    return out


def hard_net(seed: int) -> tuple[Any, Any, np.ndarray, np.ndarray, Gather]:
    torch.manual_seed(seed)
    policy = mlp(14, [32, 32], 2)
    layout = toy_layout(14, 2)
    a0 = Gather(np.array([layout.action_offset]), "a0")
    return policy, layout, -0.3 * np.ones(14), 0.3 * np.ones(14), a0


def part2(args: argparse.Namespace) -> dict[str, Any]:
    policy, layout, lo, hi, a0 = hard_net(args.hard_seed)
    net = compile_constraints(layout, policy, None, [constraint("a0", a0, "<=", 0.0)])
    out: dict[str, Any] = {"network": f"14 -> 32 -> 32 -> 2 ReLU (torch.manual_seed({args.hard_seed})), output 0",
                           "box": "[-0.3, 0.3]^14", "load_before": _load()}
    pre = preactivation_bounds(net, lo[None], hi[None])
    out["unstable_relus_at_root"] = int(count_unstable(pre, net)[0])
    print(f"[part2] exact MILP for the true maximum (limit {args.milp_limit:.0f}s), load {_load()}", flush=True)
    with Timer() as t:
        exact = milp_max_rows(net, np.arange(1), lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=args.milp_limit)
    out["exact_milp"] = {"exact": exact.exact, "max": exact.value, "upper": float(exact.upper[0]), "wall_s": t.wall,
                         "cpu_s": t.cpu, "binaries": exact.binaries, "load_after": _load()}
    print(f"  exact {exact.exact} max {exact.value:.9f} upper {exact.upper[0]:.9f} wall {t.wall:.1f}s cpu {t.cpu:.1f}s",
          flush=True)
    if not exact.exact:
        out["note"] = "MILP did not finish: no true maximum, threshold tests skipped"
        return out
    _xs, vals = pgd_maximize(net, [np.arange(1)], lo[None], hi[None], [0], restarts=512, steps=30, samples=2048)
    out["pgd_max"] = float(vals[0])
    out["pgd_le_milp_upper"] = bool(vals[0] <= exact.upper[0])
    true_max = float(exact.value)
    # warm-up: imports (torch._dynamo via torch.optim for alpha-CROWN), HiGHS, on a different small problem
    with Timer() as t:
        warm_pol, warm_layout, wlo, whi, wa = hard_net(args.hard_seed + 1000)
        certify(toy_spec(warm_layout, [constraint("w", wa, "<=", 10.0)], lower=wlo, upper=whi), warm_pol, None,
                time_budget=5)
    out["warmup_wall_s"] = t.wall
    runs = []
    for delta, expect in ((1e-4, "HOLDS"), (-1e-4, "VIOLATED")):
        thr = true_max + delta
        spec = toy_spec(layout, [constraint("a0", a0, "<=", thr)], lower=lo, upper=hi)
        for budget in (20.0, 120.0):
            with Timer() as t:
                # the ground truth is the float64 model's MILP maximum: certify that semantics
                cert = certify(spec, policy, None, time_budget=budget, seed=0, semantics="float64")
            c = cert.constraints[0]
            row: dict[str, Any] = {"threshold": thr, "delta": delta, "expected": expect, "time_budget_s": budget,
                                   "verdict": c.verdict, "upper_bound": c.upper_bound, "wall_s": t.wall, "cpu_s": t.cpu,
                                   "timings": cert.timings, "load_after": _load()}
            if c.verdict == "VIOLATED" and c.counterexample is not None:
                with torch.no_grad():
                    v = copy.deepcopy(policy).double()(torch.tensor([c.counterexample["state"]], dtype=torch.float64))
                row["counterexample_value_plain_torch"] = float(v[0, 0])
                row["counterexample_really_violates"] = bool(float(v[0, 0]) > thr)
                row["counterexample_in_box"] = bool(np.all(np.asarray(c.counterexample["state"]) >= lo)
                                                    and np.all(np.asarray(c.counterexample["state"]) <= hi))
            row["correct"] = c.verdict == expect
            row["definite_within_20s_wall"] = c.verdict in ("HOLDS", "VIOLATED") and t.wall <= 20.0
            print(f"  thr max{delta:+.0e} budget {budget:.0f}s: {c.verdict} (expected {expect}) "
                  f"wall {t.wall:.1f}s cpu {t.cpu:.1f}s load {_load()}", flush=True)
            runs.append(row)
            if c.verdict != "UNKNOWN":
                break
    out["certify_runs"] = runs
    return out


def jsonable(v: Any) -> Any:
    """Non-finite floats as the strings "inf", "-inf", "nan" (strict JSON, like certificate.json)."""
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hard-seed", type=int, default=0)
    ap.add_argument("--milp-limit", type=float, default=900.0)
    ap.add_argument("--quick", action="store_true", help="skip the slow library methods at 1024 boxes and the MILP rows")
    ap.add_argument("--parts", nargs="+", default=["1", "2"])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    report: dict[str, Any] = {
        "benchmark": "bench_certify",
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "load_start": _load()},
        "provenance": provenance({"seed": args.seed, "hard_seed": args.hard_seed, "threads": args.threads,
                                  "quick": args.quick, "milp_limit": args.milp_limit, "parts": args.parts}),
        "command": " ".join([".venv/bin/python", "benchmarks/bench_certify.py", *sys.argv[1:]]),
    }
    t0 = time.perf_counter()
    c0 = time.process_time()
    if "1" in args.parts:
        report["bounds"] = part1(args)
    if "2" in args.parts:
        report["hard_instance"] = part2(args)
    report["total_wall_s"] = time.perf_counter() - t0
    report["total_cpu_s"] = time.process_time() - c0
    report["machine"]["load_end"] = _load()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(jsonable(report), indent=2, allow_nan=False))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
