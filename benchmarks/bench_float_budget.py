"""Float error budget benchmark: size and cost of the float32-sound / float64-arithmetic budget.

Part 1 (navigation layout, as bench_certify.py part 1): policy 14 -> 256 -> 256 -> 2 (ReLU) and
collision predictor 16 -> 128 -> 2 (softmax), seeded random weights, the collision logit's bias
lowered by 2.5; 64 boxes of each family (``local``: +-2 % of the ranges around random states;
``partition``: the workspace cut into 64 cells) and the full workspace. For each it records the
wall/CPU time of one batched native-CROWN bound call and of `ErrorModel.residual_upper` on the same
boxes (the overhead of the budget), and the budget terms in p[collision] units: the float32
inference term and the float64 bound-arithmetic term (median and max over boxes), next to the
largest float32-vs-float64 difference observed on 2,000 sampled states per box (in-sample: the
same boxes).

Part 2 (certify, both semantics): `certify()` on the 64 local boxes of the nav spec
(p[collision] <= 0.1) with time_budget 20 s, semantics float32 and float64 (after one untimed
warm-up call): verdict counts, wall/CPU seconds, and the error budget the certificate reports.

Part 3 (constructed nets, tests/test_cert_float32.py): the cancelling-weights nets, verdict in
each semantics and the float32 / float64 maxima over 2,001 grid points.

    .venv/bin/python benchmarks/bench_float_budget.py [--threads 1] [--seed 0] [--out PATH]

The machine is shared: the JSON records os.getloadavg() around every part and CPU seconds
(time.process_time) next to wall seconds.
"""

from __future__ import annotations

import argparse
import copy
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
sys.path.insert(0, str(ROOT / "tests"))

from sarpdsl.certification import certify  # noqa: E402
from sarpdsl.certification.backend import make_backend  # noqa: E402
from sarpdsl.certification.compiler import compile_constraints  # noqa: E402
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec  # noqa: E402
from sarpdsl.certification.fperror import ErrorModel, float32_joint_forward  # noqa: E402
from sarpdsl.ir import Gather  # noqa: E402
from sarpdsl.language.spec import load_spec  # noqa: E402
from sarpdsl.networks.compose import joint_forward  # noqa: E402
from sarpdsl.networks.models import atomic_write_bytes, mlp  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402


class Timer:
    def __enter__(self) -> Timer:
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w
        self.cpu = time.process_time() - self.c


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _nav(seed: int) -> tuple[Any, torch.nn.Sequential, torch.nn.Sequential]:
    spec = load_spec(ROOT / "specs" / "nav_collision.sarp")
    torch.manual_seed(seed)
    policy = mlp(14, [256, 256], 2)
    predictor = mlp(16, [128], 2, out_activation="softmax")
    with torch.no_grad():
        predictor[-2].bias[1] -= 2.5
    return spec, policy.float(), predictor.float()


def _boxes(spec: Any, n: int, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    dom = spec.domains[0]
    lo0, hi0 = dom.lower.astype(np.float64), dom.upper.astype(np.float64)
    span = hi0 - lo0
    c = lo0 + span * rng.random((n, 14))
    local = (np.maximum(c - 0.02 * span, lo0), np.minimum(c + 0.02 * span, hi0))
    k = 6
    bits = ((np.arange(n)[:, None] >> np.arange(k)[None, :]) & 1).astype(np.float64)
    plo, phi = np.tile(lo0, (n, 1)), np.tile(hi0, (n, 1))
    plo[:, :k] = lo0[:k] + bits * span[:k] / 2
    phi[:, :k] = plo[:, :k] + span[:k] / 2
    return {"local": local, "partition": (plo, phi), "full": (lo0[None], hi0[None])}


def _stats(v: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(v)), "max": float(np.max(v))}


def part1(seed: int) -> list[dict[str, Any]]:
    spec, policy, predictor = _nav(seed)
    cons = spec.constraints
    net = compile_constraints(spec.layout, policy, predictor, cons)
    em = ErrorModel(net, spec.layout, policy, predictor, cons, "float32")
    crown = make_backend("crown")
    rng = np.random.default_rng(seed)
    out = []
    p64, f64 = copy.deepcopy(policy).double(), copy.deepcopy(predictor).double()
    for family, (lo, hi) in _boxes(spec, 64, rng).items():
        print(f"[part1] {family}: load {_load()}", flush=True)
        crown.upper(net, lo[:1], hi[:1])
        em.residual_upper(np.zeros((1, net.out_dim)), lo[:1], hi[:1])  # warm-up
        with Timer() as tb:
            raw = crown.upper(net, lo, hi)
        with Timer() as te:
            _, inf32, arith = em.residual_upper(raw, lo, hi)
        observed = np.zeros(lo.shape[0])
        with torch.no_grad():
            for b in range(lo.shape[0]):
                s = torch.from_numpy(lo[b] + (hi[b] - lo[b]) * rng.random((2000, 14)))
                r32 = cons[0].residual.evaluate(float32_joint_forward(spec.layout, policy, predictor, s)).numpy()
                r64 = cons[0].residual.evaluate(joint_forward(spec.layout, p64, f64, s)).numpy()
                observed[b] = float(np.abs(r32 - r64).max())
        out.append({
            "family": family, "boxes": int(lo.shape[0]),
            "crown_wall_s": tb.wall, "crown_cpu_s": tb.cpu, "budget_wall_s": te.wall, "budget_cpu_s": te.cpu,
            "inference_term": _stats(inf32[:, 0]), "arithmetic_term": _stats(arith[:, 0]),
            "observed_float32_minus_float64_in_sample": _stats(observed),
            "budget_dominates_observed": bool(np.all(inf32[:, 0] >= observed)),
            "load": _load(),
        })
    return out


def part2(seed: int, budget: float) -> list[dict[str, Any]]:
    spec, policy, predictor = _nav(seed)
    rng = np.random.default_rng(seed)
    lo, hi = _boxes(spec, 64, rng)["local"]
    samples = 0.5 * (lo + hi)
    dom = spec.domains[0]
    from sarpdsl.ir import CertifyDomain
    span = dom.upper - dom.lower
    local = CertifyDomain("local", "around_samples", tuple(dom.constraints), dom.span, eps=0.02 * span)
    res = []
    # warm-up (one-off imports: torch._dynamo via alpha-CROWN takes seconds cold), untimed
    certify(spec, policy, predictor, samples=samples[:2], domains=[local], time_budget=1.0, seed=seed)
    for semantics in ("float32", "float64"):
        print(f"[part2] {semantics}: load {_load()}", flush=True)
        with Timer() as t:
            cert = certify(spec, policy, predictor, samples=samples, domains=[local], time_budget=budget, seed=seed,
                           semantics=semantics)
        e = cert.constraints[0]
        res.append({"semantics": semantics, "boxes": e.boxes, "verdict": e.verdict, "upper_bound": e.upper_bound,
                    "volume_fraction": e.volume_fraction,
                    "error_budget_max_inference": e.error_budget["max_inference"],
                    "error_budget_max_arithmetic": e.error_budget["max_arithmetic"],
                    "wall_s": t.wall, "cpu_s": t.cpu, "load": _load()})
    return res


def part3() -> list[dict[str, Any]]:
    from test_cert_float32 import _cancelling_pair, _cancelling_wide
    out = []
    for name, make in (("pair", _cancelling_pair), ("wide256", _cancelling_wide)):
        pol, thr, lo, hi = make()
        pol = pol.float()
        layout = toy_layout(1, 1)
        a = Gather(np.array([layout.action_offset]), "a")
        spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=lo, upper=hi)
        s = torch.linspace(float(lo[0]), float(hi[0]), 2001, dtype=torch.float64)[:, None]
        with torch.no_grad():
            y32 = float(pol(s.float()).max())
            y64 = float(copy.deepcopy(pol).double()(s).max())
        row: dict[str, Any] = {"net": name, "threshold": thr, "float32_grid_max": y32, "float64_grid_max": y64}
        for semantics in ("float64", "float32"):
            e = certify(spec, pol, None, time_budget=5, semantics=semantics).constraints[0]
            row[semantics] = {"verdict": e.verdict, "upper_bound": e.upper_bound,
                              "counterexample_value": None if e.counterexample is None else e.counterexample["value"]}
        out.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-budget", type=float, default=20.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bench_float_budget.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    c0, w0 = time.process_time(), time.perf_counter()
    report: dict[str, Any] = {
        "provenance": provenance({"seed": args.seed, "threads": args.threads, "time_budget": args.time_budget}),
        "load_start": _load(),
        "part1_budget_size_and_cost": part1(args.seed),
        "part2_certify_semantics": part2(args.seed, args.time_budget),
        "part3_constructed_nets": part3(),
    }
    report["total_wall_s"] = time.perf_counter() - w0
    report["total_cpu_s"] = time.process_time() - c0
    report["load_end"] = _load()
    atomic_write_bytes(args.out, (json.dumps(report, indent=2) + "\n").encode())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
