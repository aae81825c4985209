"""Small hard certification cases: random ReLU nets with exact maxima, thresholds just above / below them.

Generator (seeded, no data): families of small random ReLU policies (PyTorch's default Linear
init via `sarpdsl.networks.models.mlp`, ``torch.manual_seed(seed)``) over boxes,

    thin2d   2-32-32-32-1 over a thin 2-D box (widths 1.5 x 0.1 around a random centre in [-0.5, 0.5]^2)
    cube4    4-24-24-24-1 over [-0.3, 0.3]^4
    wide14   14-32-32-2 over a 0.2-wide box around a random centre in [-0.2, 0.2]^14 (output 0)
    deep6    6-32-32-1 over [-0.5, 0.5]^6
    mid8     8-20-20-20-1 over [-0.25, 0.25]^8
    wide10   10-24-24-24-2 over a 0.3-wide box around a random centre in [-0.2, 0.2]^10 (output 0)
    hard14   14-32-32-2 over [-0.3, 0.3]^14: exactly bench_certify.py's hard instance (torch.manual_seed(seed))

21 nets, 42 queries. Tried and left out because the exact MILP did not finish (no ground truth):
3-48-48-1 over [-1, 1]^3 (92 binaries, not optimal after 600 s wall / 77 s CPU on the loaded machine),
and nets with He-initialised weights over the same boxes (not optimal after 120 s). hard14-s0's maximum
is the one bench_certify.py computed for the same net (benchmarks/results/bench_certify_hard_seed0.json).

The exact maximum of output 0 over the box comes from the MILP (`sarpdsl.certification.milp`,
cvxpy + HiGHS, solved to optimality); maxima are cached in
``benchmarks/results/bench_certify_hard_maxima.json`` keyed by case name and a hash of the
weights and box, so reruns only solve new cases. A case whose MILP does not finish within
``--milp-limit`` is dropped and recorded as dropped (no exact maximum, no queries).

Two queries per net, constraint ``a[0] <= threshold``:
    holds     threshold = max + f * max(|max|, 0.05)   (expected HOLDS)
    violated  threshold = max - f * max(|max|, 0.05)   (expected VIOLATED)
with f drawn uniformly from [0.001, 0.003] per net (the 0.05 floor keeps the gap above the
certification margin when a maximum is near 0). HOLDS is expected when the threshold is above
the MILP's proven upper bound, VIOLATED when it is below the MILP's incumbent (a real value).

Each query runs `certify(spec, policy, time_budget=20)` (the real code path) and records the
verdict, wall and CPU seconds, the certificate timings, the method that closed it (from the
regions' ``closed_by``, where the code records it) and the machine load. A VIOLATED verdict's
counterexample is re-evaluated through the plain float64 torch policy. Any wrong verdict (HOLDS
where the true max is above the threshold, VIOLATED without a real in-box counterexample) makes the
benchmark print WRONG and exit with status 1.

    .venv/bin/python benchmarks/bench_certify_hard.py --label after
    .venv/bin/python benchmarks/bench_certify_hard.py --label before --code-root /tmp/base   # old code

``--code-root`` imports sarpdsl from another tree (e.g. a ``git archive`` of the commit before the
change), so "before" numbers come from the old code with this same generator. Runs with different
labels are merged into one JSON (``runs[label]``). All numbers are in-sample: the generator and the
method were developed together on these cases.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def _early_code_root() -> None:
    # --code-root must take effect before sarpdsl is imported
    argv = sys.argv
    for k, a in enumerate(argv):
        if a == "--code-root" and k + 1 < len(argv):
            sys.path.insert(0, str(Path(argv[k + 1]).resolve()))
            return
        if a.startswith("--code-root="):
            sys.path.insert(0, str(Path(a.split("=", 1)[1]).resolve()))
            return
    sys.path.insert(0, str(ROOT))


_early_code_root()

import numpy as np  # noqa: E402
import torch  # noqa: E402

import sarpdsl  # noqa: E402
from sarpdsl.certification import certify  # noqa: E402
from sarpdsl.certification.backend import preactivation_bounds  # noqa: E402
from sarpdsl.certification.compiler import compile_constraints  # noqa: E402
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec  # noqa: E402
from sarpdsl.certification.milp import count_unstable, milp_max_rows  # noqa: E402
from sarpdsl.ir import Gather  # noqa: E402
from sarpdsl.networks.models import mlp  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_certify_hard.json"
MAXIMA = ROOT / "benchmarks" / "results" / "bench_certify_hard_maxima.json"

# family -> (input dim, hidden widths, outputs, seeds, box maker)
FAMILIES: dict[str, tuple[int, list[int], int, list[int]]] = {
    "thin2d": (2, [32, 32, 32], 1, [0, 1, 2, 3]),
    "cube4": (4, [24, 24, 24], 1, [0, 1, 2, 3]),
    "wide14": (14, [32, 32], 2, [0, 1, 2, 3]),
    "deep6": (6, [32, 32], 1, [0, 1, 2]),
    "mid8": (8, [20, 20, 20], 1, [0, 1, 2]),
    "wide10": (10, [24, 24, 24], 2, [0, 1]),
    "hard14": (14, [32, 32], 2, [0]),
}


# fixed per-family seed offsets (families left out keep their numbers, so the nets above do not change)
_FAMILY_ID = {"thin2d": 1, "cube4": 2, "wide14": 3, "deep6": 4, "mid8": 5, "wide10": 7, "hard14": 8}


def make_case(family: str, seed: int) -> dict[str, Any]:
    """-> {"name", "policy", "lower" (Ds,), "upper" (Ds,), "f"} for one generated case."""
    ds, hidden, out, _ = FAMILIES[family]
    # hard14 seed s is exactly bench_certify.py's hard instance (torch.manual_seed(s), [-0.3, 0.3]^14)
    fid = _FAMILY_ID[family]
    torch.manual_seed(seed if family == "hard14" else 1000 * fid + seed)
    policy = mlp(ds, hidden, out).double()
    rng = np.random.default_rng(7919 * fid + seed)
    if family == "thin2d":
        c = rng.uniform(-0.5, 0.5, 2)
        half = np.array([0.75, 0.05])
        lo, hi = c - half, c + half
    elif family == "cube4":
        lo, hi = -0.3 * np.ones(4), 0.3 * np.ones(4)
    elif family == "wide14":
        c = rng.uniform(-0.2, 0.2, 14)
        lo, hi = c - 0.1, c + 0.1
    elif family == "deep6":
        lo, hi = -0.5 * np.ones(6), 0.5 * np.ones(6)
    elif family == "mid8":
        lo, hi = -0.25 * np.ones(8), 0.25 * np.ones(8)
    elif family == "hard14":
        lo, hi = -0.3 * np.ones(14), 0.3 * np.ones(14)
    elif family == "wide10":
        c = rng.uniform(-0.2, 0.2, 10)
        lo, hi = c - 0.15, c + 0.15
    else:
        raise ValueError(family)
    f = float(rng.uniform(0.001, 0.003))
    return {"name": f"{family}-s{seed}", "family": family, "seed": seed, "policy": policy, "lower": lo, "upper": hi,
            "f": f, "shape": "-".join(str(v) for v in [ds, *hidden, out])}


def case_hash(case: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for p in case["policy"].state_dict().values():
        h.update(p.detach().cpu().numpy().astype(np.float64).tobytes())
    h.update(np.asarray(case["lower"], np.float64).tobytes())
    h.update(np.asarray(case["upper"], np.float64).tobytes())
    return h.hexdigest()[:16]


def _layout_and_a0(ds: int, da: int) -> tuple[Any, Gather]:
    layout = toy_layout(ds, da)
    return layout, Gather(np.array([layout.action_offset]), "a0")


def exact_max(case: dict[str, Any], limit: float) -> dict[str, Any]:
    ds = case["lower"].size
    da = case["policy"][-1].out_features
    layout, a0 = _layout_and_a0(ds, da)
    net = compile_constraints(layout, case["policy"], None, [constraint("a0", a0, "<=", 0.0)])
    lo, hi = case["lower"][None], case["upper"][None]
    pre = preactivation_bounds(net, lo, hi)
    w0, c0 = time.perf_counter(), time.process_time()
    res = milp_max_rows(net, np.arange(1), case["lower"], case["upper"], [(a[0], b[0]) for a, b in pre], time_limit=limit)
    return {"hash": case_hash(case), "exact": bool(res.exact), "max": float(res.value), "upper": float(res.upper[0]),
            "state": None if res.state is None else res.state.tolist(), "binaries": int(res.binaries),
            "unstable_relus_at_root": int(count_unstable(pre, net)[0]), "milp_wall_s": time.perf_counter() - w0,
            "milp_cpu_s": time.process_time() - c0, "milp_limit_s": limit, "load_after": _load()}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, (np.floating, np.integer)):
        return jsonable(v.item())
    return v


def _write(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(jsonable(data), indent=1, allow_nan=False) + "\n")
    tmp.replace(path)


def _git_commit(tree: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(tree), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        marker = tree / "COMMIT"
        return marker.read_text().strip() if marker.exists() else "unknown"


def closed_by(cert: Any) -> str:
    """The methods named in the regions' ``closed_by`` of a HOLDS entry ("n/a" where the code records none)."""
    names = sorted({str(r.get("closed_by")) for r in cert.regions if r.get("verdict") == "HOLDS" and r.get("closed_by")})
    return "+".join(names) if names else "n/a"


def run_query(case: dict[str, Any], mx: dict[str, Any], kind: str, budget: float, extra: dict[str, Any]) -> dict[str, Any]:
    ds = case["lower"].size
    policy = case["policy"]
    layout, a0 = _layout_and_a0(ds, policy[-1].out_features)
    gap = case["f"] * max(abs(mx["max"]), 0.05)
    thr = mx["max"] + gap if kind == "holds" else mx["max"] - gap
    if kind == "holds":
        assert thr > mx["upper"], "threshold must lie above the MILP's proven upper bound"
    spec = toy_spec(layout, [constraint("a0", a0, "<=", thr)], lower=case["lower"], upper=case["upper"])
    load0 = _load()
    w0, c0 = time.perf_counter(), time.process_time()
    cert = certify(spec, policy, None, time_budget=budget, seed=0, **extra)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    c = cert.constraints[0]
    expected = "HOLDS" if kind == "holds" else "VIOLATED"
    row: dict[str, Any] = {
        "case": case["name"], "shape": case["shape"], "lower": case["lower"].tolist(), "upper": case["upper"].tolist(),
        "exact_max": mx["max"], "milp_upper": mx["upper"], "threshold": thr, "gap": gap, "query": kind,
        "expected": expected, "verdict": c.verdict, "wall_s": wall, "cpu_s": cpu, "time_budget_s": budget,
        "upper_bound": c.upper_bound, "timings": cert.timings, "closed_by": closed_by(cert) if c.verdict == "HOLDS" else None,
        "load_before": load0, "load_after": _load(),
    }
    wrong = False
    if c.verdict == "HOLDS":
        wrong = thr <= mx["max"]  # a real input reaches mx["max"] > threshold
    elif c.verdict == "VIOLATED":
        x = np.asarray(c.counterexample["state"], dtype=np.float64) if c.counterexample else None
        if x is None:
            wrong = True
        else:
            with torch.no_grad():
                v = float(copy.deepcopy(policy).double()(torch.from_numpy(x[None]))[0, 0])
            inside = bool(np.all(x >= case["lower"]) and np.all(x <= case["upper"]))
            row["counterexample_value_plain_torch"] = v
            row["counterexample_in_box"] = inside
            wrong = not (inside and v > thr)
    row["wrong"] = bool(wrong)
    row["decided"] = c.verdict in ("HOLDS", "VIOLATED")
    return row


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    walls = [r["wall_s"] for r in rows]
    dec = [r for r in rows if r["decided"]]
    return {
        "queries": len(rows),
        "decided": len(dec),
        "wrong": sum(1 for r in rows if r["wrong"]),
        "unknown": [f"{r['case']}:{r['query']}" for r in rows if r["verdict"] == "UNKNOWN"],
        "decided_within_20s_wall": sum(1 for r in dec if r["wall_s"] <= 20.0),
        "wall_s_median": float(np.median(walls)) if walls else None,
        "wall_s_max": float(np.max(walls)) if walls else None,
        "wall_s_total": float(np.sum(walls)) if walls else None,
        "cpu_s_total": float(np.sum([r["cpu_s"] for r in rows])) if rows else None,
        "holds_wall_s_median": float(np.median([r["wall_s"] for r in rows if r["query"] == "holds"] or [0.0])),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--label", default="after", help="key under `runs` (e.g. before / after)")
    ap.add_argument("--code-root", default=None, help="import sarpdsl from this tree (e.g. the old code)")
    ap.add_argument("--budget", type=float, default=20.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--milp-limit", type=float, default=600.0)
    ap.add_argument("--only", nargs="*", default=None, help="case names (e.g. thin2d-s0) or families to run")
    ap.add_argument("--maxima-only", action="store_true", help="only compute / cache the exact maxima")
    ap.add_argument("--split", default=None, help="pass split=... to certify (new code only)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = [make_case(f, s) for f, (_, _, _, seeds) in FAMILIES.items() for s in seeds]
    if args.only:
        cases = [c for c in cases if c["name"] in args.only or c["family"] in args.only]
    maxima: dict[str, Any] = json.loads(MAXIMA.read_text()) if MAXIMA.exists() else {}
    for case in cases:
        have = maxima.get(case["name"])
        fresh = have is not None and have.get("hash") == case_hash(case)
        if fresh and (have["exact"] or have["milp_limit_s"] >= args.milp_limit):
            continue
        print(f"[maxima] {case['name']} ({case['shape']}): MILP, limit {args.milp_limit:.0f}s, load {_load()}", flush=True)
        m = exact_max(case, args.milp_limit)
        print(f"  exact {m['exact']} max {m['max']:.9g} upper {m['upper']:.9g} ({m['binaries']} binaries) "
              f"wall {m['milp_wall_s']:.1f}s cpu {m['milp_cpu_s']:.1f}s", flush=True)
        # re-read before writing: several --maxima-only processes may fill the cache in parallel
        maxima = json.loads(MAXIMA.read_text()) if MAXIMA.exists() else {}
        maxima[case["name"]] = m
        _write(MAXIMA, maxima)
    if args.maxima_only:
        return 0
    extra: dict[str, Any] = {} if args.split is None else {"split": args.split}
    # warm-up outside the timings: first-call imports (torch._dynamo via alpha-CROWN), HiGHS
    for fam in ("cube4", "deep6"):  # low-dim and higher-dim paths (input splitting / ReLU BaB)
        warm = make_case(fam, 99)
        layout, a0 = _layout_and_a0(warm["lower"].size, 1)
        certify(toy_spec(layout, [constraint("w", a0, "<=", 0.0)], lower=warm["lower"], upper=warm["upper"]),
                warm["policy"], None, time_budget=2, **extra)
    rows: list[dict[str, Any]] = []
    dropped: list[str] = []
    code_root = Path(args.code_root).resolve() if args.code_root else ROOT
    for case in cases:
        mx = maxima[case["name"]]
        if not mx["exact"]:
            dropped.append(case["name"])
            continue
        for kind in ("holds", "violated"):
            row = run_query(case, mx, kind, args.budget, extra)
            rows.append(row)
            flag = "WRONG" if row["wrong"] else ("ok" if row["verdict"] == row["expected"] else "open")
            print(f"{case['name']:10s} {kind:8s} {row['verdict']:8s} {flag:5s} wall {row['wall_s']:6.2f}s "
                  f"cpu {row['cpu_s']:6.2f}s by {row['closed_by']} load {_load()}", flush=True)
    report: dict[str, Any] = json.loads(args.out.read_text()) if args.out.exists() else {}
    report.update({"benchmark": "bench_certify_hard", "maxima_file": str(MAXIMA.relative_to(ROOT)),
                   "families": {k: {"shape": "-".join(map(str, [v[0], *v[1], v[2]])), "seeds": v[3]}
                                for k, v in FAMILIES.items()},
                   "in_sample": "yes: the generator and the BaB were developed on these cases"})
    runs = report.setdefault("runs", {})
    # a run over a subset (--only) merges into the label's earlier rows (same case and query replaced)
    prev = runs.get(args.label, {})
    new_keys = {(r["case"], r["query"]) for r in rows}
    kept = [r for r in prev.get("queries", []) if (r["case"], r["query"]) not in new_keys]
    rows = kept + rows
    commands = [*prev.get("commands", []), " ".join([".venv/bin/python", "benchmarks/bench_certify_hard.py", *sys.argv[1:]])]
    runs[args.label] = {
        "code_root": str(code_root), "code_commit": _git_commit(code_root), "sarpdsl_file": sarpdsl.__file__,
        "commands": commands,
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads()},
        "provenance": provenance({"budget": args.budget, "threads": args.threads, "split": args.split,
                                  "only": args.only, "label": args.label}),
        "summary": summarize(rows), "dropped_no_exact_max": dropped, "queries": rows,
    }
    _write(args.out, report)
    s = runs[args.label]["summary"]
    print(f"[{args.label}] decided {s['decided']}/{s['queries']}, wrong {s['wrong']}, unknown {s['unknown']}; wrote {args.out}")
    if s["wrong"]:
        print("WRONG VERDICTS: see `wrong` in the JSON", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
