"""Tuning study for issue 11 (session 12): repair options at the DART expert recipe, eval seed 1000 only.

Runs `run_demo` (no certification; rows original, sarp_penalty, sarp_lagrangian) with one variant of
the repair settings on data seed SEED in world 0 and appends one JSON line to
``benchmarks/results/nav_tuning_p12_repair.jsonl``. Data and models are cached in ``runs/work_s<SEED>``
(or a demo directory's ``.work`` given with ``--work``).

    PYTHONPATH=. .venv/bin/python benchmarks/nav_tuning_p12_repair.py onpol 0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sarpdsl.casestudies.navigation.pipeline import run_demo  # noqa: E402
from sarpdsl.casestudies.navigation.settings import DEFAULT  # noqa: E402

# variant -> repair option overrides, repair set, collision label
VARIANTS: dict[str, dict[str, Any]] = {
    "base": {"repair_set": "expert+onpolicy"},  # the previous recipe's repair (margin 0.02)
    "m0": {"repair": {"margin": 0.0}, "repair_set": "expert+onpolicy"},
    "m0_mu50": {"repair": {"margin": 0.0, "mu_max": 50.0}, "repair_set": "expert+onpolicy"},
    "hold": {"repair_set": "expert+onpolicy", "label_kind": "hold_k"},
    "onpol_m0": {"repair": {"margin": 0.0}, "repair_set": "onpolicy"},
    "onpol": {"repair_set": "onpolicy"},  # chosen
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variant", choices=list(VARIANTS))
    ap.add_argument("seed", type=int)
    ap.add_argument("--work", default=None, help="a cache directory to reuse (default runs/work_<seed>)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "nav_tuning_p12_repair.jsonl"))
    a = ap.parse_args()
    v = VARIANTS[a.variant]
    methods = {m: replace(DEFAULT.methods[m], repair={**DEFAULT.methods[m].repair, **v.get("repair", {})},
                          repair_set=v["repair_set"]) for m in ("sarp_penalty", "sarp_lagrangian")}
    st = replace(DEFAULT, methods={**DEFAULT.methods, **methods}, certify_states=0,
                 label_kind=v.get("label_kind", DEFAULT.label_kind))
    out = ROOT / "runs" / "tune" / f"{a.variant}_s{a.seed}"
    out.mkdir(parents=True, exist_ok=True)
    work = Path(a.work) if a.work else ROOT / "runs" / f"work_s{a.seed}"
    work.mkdir(parents=True, exist_ok=True)
    if not (out / ".work").exists():
        os.symlink(work.resolve(), out / ".work")
    r = run_demo(out, seed=a.seed, eval_seed=1000, methods=("original", "sarp_penalty", "sarp_lagrangian"), settings=st,
                 progress=False)
    res = {"variant": a.variant, "options": v, "seed": a.seed, "eval_seed": 1000,
           **{m: {k: r["table"][m][k] for k in ("GR", "E", "timeout_pct", "ended_in_contact_pct")}
              | {"stall_orig_moves": r["table"][m]["stall"].get("stalled_where_original_moves_pct")} for m in r["table"]},
           "repair": {m: [x["repair"]["violations_before"], x["repair"]["violations_after"], x["n_repair_states"]]
                      for m, x in r["repair"].items()}}
    print(json.dumps(res))
    with open(a.out, "a") as f:
        f.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
