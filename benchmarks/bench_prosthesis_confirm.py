"""Issue 10: confirm a recipe choice on seeds no guarded recipe was chosen on (after the choice).

Runs `prosthesis.run_case` (guarded variant, one repair per case: no loop, certification or
replay, as `bench_prosthesis_recipe.py` does) for the named candidates of
`bench_prosthesis_recipe.py` on other seeds (default 3 and 4: every guarded recipe was chosen on
seeds 0-2), and records the tuning *and* the held-out half of validation. It is a check of a
decision already taken, not a selection: run it only after the recipe is fixed, and say so when
quoting it. Writes ``benchmarks/results/bench_prosthesis_confirm.json`` (wall + CPU seconds and
machine load per run).

    python benchmarks/bench_prosthesis_confirm.py --seeds 3 4 --cases pressure_full --configs sw45_gm sw45_gm_warp
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.reports.provenance import provenance

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_prosthesis_recipe import _candidates, run_candidate  # noqa: E402  (the sibling scripts' candidates and helpers)
from bench_prosthesis_tuning import _digest, merged_runs, seed_case_models, tuning_parser  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_prosthesis_confirm.json"


def main() -> int:
    ap = tuning_parser(__doc__)
    ap.set_defaults(seeds=[3, 4], cases=["pressure_full"])
    args = ap.parse_args()
    if any(not c.startswith("pressure") for c in args.cases):  # the recipe candidates vary the pressure cases
        ap.error(f"the recipe candidates are for the pressure cases only, got --cases {' '.join(args.cases)}")
    tw, vw = P.load_walk("train"), P.load_walk("validation")
    for seed, case, policy, predictor in seed_case_models(args):
        cands = _candidates(case)
        for name in args.configs or ["sw45_gm"]:
            if name not in cands:
                raise SystemExit(f"unknown candidate {name!r}; expected one of {', '.join(cands)}")
            st = cands[name]
            _, res, cost = run_candidate(case, policy, predictor, seed, st, tw, vw)
            row = {"seed": seed, "case": case, "config": name, "settings": st.to_json(),
                   "tune": _digest(res["tune"]), "heldout": _digest(res["heldout"]),
                   "repair": {k: res["repair"][k] for k in ("safe_on_repair_set", "outer_iterations",
                                                           "violations_before", "violations_after")}} | cost
            wall, cpu = cost["wall_s"], cost["cpu_s"]
            runs = merged_runs(OUT, row)
            h, t = row["heldout"], row["tune"]
            print(f"seed {seed} {case:16s} {name:16s} held-out E {h['E']:.1f} E_w {h['E_witnessed']} "
                  f"E_layer_w {h.get('E_layer_witnessed')} newly unsafe {h['table']['newly_unsafe']} "
                  f"rate>5 {h['signals']['repaired']['pct_windows_plan_rate_gt_5']:.1f}% | tune E_w "
                  f"{t['E_witnessed']} newly unsafe {t['table']['newly_unsafe']} wall {wall:.0f}s cpu {cpu:.0f}s",
                  flush=True)
            out = {"benchmark": "bench_prosthesis_confirm",
                   "what": "recipe candidates on seeds no guarded recipe was chosen on, tuning and held-out "
                           "halves of validation (a check after the choice, not a selection)",
                   "runs": runs, "provenance": provenance({"seeds": args.seeds, "cases": args.cases,
                                                           "configs": args.configs, "threads": args.threads})}
            atomic_write_bytes(OUT, json.dumps(out, indent=1, default=str).encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
