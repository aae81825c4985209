"""Front-end speed: parse, check and lower a generated 200-constraint spec.

The spec uses the prosthesis layout (state obs[t=10, ch=8], action ankle[t=30], feature
pred[t=30, ch=8]) and cycles through every constraint form of the language: bounds on
indexed signals (implicit forall), chains, ``|Δx|``, explicit ``forall`` with index
arithmetic, ``min``/``max``/``sum``, ``abs``, scaled sums, ``and``, weights, margins and
``==`` with a tolerance, plus a certify domain. Each repetition runs the real path
(`sarpdsl.language.parser.parse` -> `sarpdsl.language.checker.check` -> `sarpdsl.language.lower.lower`) on the same text;
the Lark parser is built once per process (``functools.lru_cache``) and that one-off cost is
reported separately as ``cold_build``.

    .venv/bin/python benchmarks/bench_parse.py [--constraints 200] [--repeats 30]

Writes benchmarks/results/bench_parse.json (wall and CPU seconds; target: parse + check under
100 ms on the 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "bench_parse.json"
TARGET_MS = 100.0

HEADER = """\
const horizon = 30
const max_rate = 5 deg
state   obs[t=10, ch=8]
action  ankle[t=30] deg
feature pred[t=30, ch=8]
predictor input = [obs, ankle]
signal limbs[1..4] := obs[ch=1..4]
signal force[1..4] := obs[ch=5..8]
signal pressure[sensor=1..4] := pred[ch=5..8]
signal femur := pred[ch=1]
"""


def _constraint(i: int) -> str:
    """The i-th generated constraint (11 forms, the thresholds vary with i)."""
    s, t, b = 1 + i % 4, 1 + i % 30, 40 + i % 17
    forms = [
        f"constraint c{i}: pressure[sensor={s}] < {b} margin 0.1",
        f"constraint c{i}: pressure@{t} <= {b}.5 weight 2",
        f"constraint c{i}: |Δankle| <= {1 + i % 9} deg",
        f"constraint c{i}: forall k in 1..horizon-1: |ankle@(k+1) - ankle@k| <= max_rate",
        f"constraint c{i}: -20 deg <= ankle[t={t}..30] <= {60 + i % 10} deg",
        f"constraint c{i}: max(pressure) <= {b + 5}",
        f"constraint c{i}: sum(pressure) / 4 <= {b - 5} and min(pressure) >= 0",
        f"constraint c{i}: 2 * pressure[sensor=1] - pressure[sensor={s}] <= {b}",
        f"constraint c{i}: abs(femur@{t} - femur@1) <= {1 + i % 3}.25",
        f"constraint c{i}: forall k in 1..{1 + i % 10}: pressure[sensor={s}]@k + 0.5 * pressure[sensor=1]@(k+1) <= {b}",
        f"constraint c{i}: ankle@{t} - ankle@1 == 0 deg tolerance 90 deg",
    ]
    return forms[i % len(forms)]


def generate_spec(n: int) -> str:
    """A valid spec with ``n`` constraint statements."""
    lines = [HEADER] + [_constraint(i) for i in range(n)]
    lines.append("certify local:\n    around samples eps limbs 0.05, force 1.0\n    ensure c0, c2")
    return "\n".join(lines) + "\n"


def _stats(xs: list[float]) -> dict[str, float]:
    return {
        "median_ms": 1000 * statistics.median(xs),
        "min_ms": 1000 * min(xs),
        "max_ms": 1000 * max(xs),
        "mean_ms": 1000 * statistics.fmean(xs),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--constraints", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)

    import lark
    import numpy as np
    import torch

    import sarpdsl
    from sarpdsl.language import parser as P
    from sarpdsl.language.checker import check
    from sarpdsl.language.lower import lower
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    text = generate_spec(args.constraints)

    w0, c0 = time.perf_counter(), time.process_time()
    P._lark()  # build the LALR tables once, as every later parse reuses them
    cold = {"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0}

    stages: dict[str, dict[str, list[float]]] = {
        k: {"wall": [], "cpu": []} for k in ("parse", "check", "lower", "parse_check", "total")
    }
    scalar = statements = 0
    for _ in range(args.repeats):
        w, c = [time.perf_counter()], [time.process_time()]
        ast = P.parse(text, "<bench>")
        w.append(time.perf_counter())
        c.append(time.process_time())
        checked = check(ast)
        w.append(time.perf_counter())
        c.append(time.process_time())
        ir = lower(checked)
        w.append(time.perf_counter())
        c.append(time.process_time())
        for key, clock in (("wall", w), ("cpu", c)):
            stages["parse"][key].append(clock[1] - clock[0])
            stages["check"][key].append(clock[2] - clock[1])
            stages["lower"][key].append(clock[3] - clock[2])
            stages["parse_check"][key].append(clock[2] - clock[0])
            stages["total"][key].append(clock[3] - clock[0])
        statements = sum(1 for s in ast.statements if type(s).__name__ == "ConstraintDecl")
        scalar = sum(c.count for c in ir.constraints)

    result: dict[str, Any] = {
        "benchmark": "bench_parse",
        "description": "parse -> check -> lower of a generated spec; Lark parser cached after the cold build",
        "config": {
            "constraint_statements": statements,
            "normalized_constraints": len(ir.constraints),
            "scalar_constraints": scalar,
            "spec_chars": len(text),
            "spec_lines": text.count("\n"),
            "repeats": args.repeats,
            "seed": None,  # the generated spec is deterministic
        },
        "cold_build": cold,
        "stages": {k: {"wall": _stats(v["wall"]), "cpu": _stats(v["cpu"])} for k, v in stages.items()},
        "target_ms": TARGET_MS,
        "meets_target": {
            "parse_check_median_cpu": 1000 * statistics.median(stages["parse_check"]["cpu"]) < TARGET_MS,
            "total_median_cpu": 1000 * statistics.median(stages["total"]["cpu"]) < TARGET_MS,
            "parse_check_median_wall": 1000 * statistics.median(stages["parse_check"]["wall"]) < TARGET_MS,
            "total_median_wall": 1000 * statistics.median(stages["total"]["wall"]) < TARGET_MS,
        },
        "machine": {
            "nproc": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "loadavg_1m_at_start": load0,
            "loadavg_1m_at_end": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "note": "wall exceeds CPU when other processes share the 2 cores; CPU time is the process's own work",
        },
        "versions": {
            "sarpdsl": sarpdsl.__version__,
            "lark": lark.__version__,
            "numpy": np.__version__,
            "torch": torch.__version__,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    tmp.replace(args.out)
    for k, v in result["stages"].items():
        print(
            f"{k:<12} wall median {v['wall']['median_ms']:7.1f} ms (min {v['wall']['min_ms']:6.1f})   "
            f"cpu median {v['cpu']['median_ms']:7.1f} ms (min {v['cpu']['min_ms']:6.1f})"
        )
    print(f"cold Lark build: {cold['wall_s'] * 1000:.0f} ms wall; {statements} statements -> {scalar} scalar constraints")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
