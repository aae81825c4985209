"""Issue 10, sixth pass: does repairing on a second stretch of gait carry to new windows? Tuning data only.

For each seed and pressure case, `run_case` repairs with the default recipe (``base``) and with the
first half of validation's *tuning* half added to the repair set (``tune_q1``: `tune_repair_frac`
0.5, i.e. validation rows 0..224 via `data.head_walk`, with the case's warps). One repair per run
(no loop, certification or replay). Both are scored on the tuning half's **second** half (``q2``:
tuning windows starting at row 225 or later, so no row is shared with the added states): E,
E_witnessed (plain witnesses, searched once per seed and case), the witnessed share, newly unsafe
windows and the jaggedness (`signals`). `run_case` scores the held-out half internally; this script
neither prints nor writes those numbers. Writes ``benchmarks/results/bench_prosthesis_tune_repair.json``.

    python benchmarks/bench_prosthesis_tune_repair.py --seeds 0 1 2 --cases pressure_full
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.data import split_holdout, split_tune_heldout, window_walk
from sarpdsl.casestudies.prosthesis.scoring import constraint_safe, split_block, witness_search
from sarpdsl.casestudies.prosthesis.settings import GUARD_LAYER_CASE_SETTINGS
from sarpdsl.language.spec import load_spec

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_prosthesis_recipe import run_candidate  # noqa: E402  (the sibling script's helpers)
from bench_prosthesis_tuning import _digest, merged_runs, seed_case_models, tuning_parser, write_runs  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_prosthesis_tune_repair.json"
Q1_FRAC = 0.5  # of the tuning half: rows 0..224 of the validation walk


def candidates(case: str) -> dict[str, P.CaseSettings]:
    base = GUARD_LAYER_CASE_SETTINGS[case]
    return {"base": base, "tune_q1": dataclasses.replace(base, tune_repair_frac=Q1_FRAC)}


def q2_windows(case: str, validation_walk: Any) -> Any:
    """The tuning windows that start in the tuning half's second half (rows 225..449)."""
    va = window_walk(validation_walk, P.CASE_OBSERVATION[case])
    tune, _ = split_tune_heldout(va)
    _, q2 = split_holdout(tune, 1.0 - Q1_FRAC)
    return q2


def main() -> int:
    ap = tuning_parser(__doc__)
    args = ap.parse_args()
    tw, vw = P.load_walk("train"), P.load_walk("validation")
    for seed, case, policy, predictor in seed_case_models(args):
        spec = load_spec(str(P.spec_path(case, "guarded")))
        pspec = load_spec(str(P.spec_path(case, "paper")))
        q2 = q2_windows(case, vw)
        unsafe = ~constraint_safe(spec, policy, predictor, q2.states)["all"]
        wit = np.zeros(len(q2), dtype=bool)
        wit[unsafe], _, _ = witness_search(spec, predictor, q2.states[unsafe], q2.actions[unsafe], policy, seed, False)
        for name, st in candidates(case).items():
            if args.configs and name not in args.configs:
                continue
            repaired, res, cost = run_candidate(case, policy, predictor, seed, st, tw, vw)
            block = split_block(spec, pspec, policy, repaired, predictor, q2, wit)[0]
            row = {"seed": seed, "case": case, "config": name, "settings": st.to_json(),
                   "q2": _digest(block) | {"newly_unsafe": block["table"]["newly_unsafe"], "n": len(q2),
                                           "first_row": int(q2.start.min())},
                   "repair": {k: res["repair"][k] for k in ("n_base_repair_states", "validation_rows_in_repair_set",
                                                           "safe_on_repair_set", "violations_after", "wall_s",
                                                           "cpu_s")}} | cost
            runs = merged_runs(OUT, row)
            g, o = block["signals"]["repaired"], block["signals"]["original"]
            print(f"seed {seed} {case:16s} {name:8s} q2 E {block['E']:.1f} E_w {block['E_witnessed']} "
                  f"wit {block['witnessed_pct']} newly unsafe {block['table']['newly_unsafe']} "
                  f"rate>5 {g['pct_windows_plan_rate_gt_5']:.1f}% (orig {o['pct_windows_plan_rate_gt_5']:.1f}%) "
                  f"repair set {res['repair']['n_base_repair_states']} wall {cost['wall_s']:.0f}s "
                  f"cpu {cost['cpu_s']:.0f}s", flush=True)
            write_runs(OUT, "bench_prosthesis_tune_repair",
                       "default recipe with / without validation rows 0..224 in the repair set, scored on the "
                       "tuning windows starting at row 225 or later (tuning data only)", runs, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
