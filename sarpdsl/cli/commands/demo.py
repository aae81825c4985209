"""``sarp demo prosthesis|navigation``: a case study end to end (train, repair, certify, report)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

NAME = "demo"
HELP = "run a case study end to end: train, repair, certify, replay and write a report"

_STUDIES = ("prosthesis", "navigation")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", choices=_STUDIES, help="the case study to run (prosthesis: real walking-gait data; "
                        "navigation: a simulated robot on a hospital floor)")
    parser.add_argument("--quick", action="store_true",
                        help="small scale for CI: few training epochs and repair iterations (numbers are not representative)")
    parser.add_argument("--out", metavar="DIR", default=None,
                        help="output directory (default: runs/<study>-<UTC timestamp>)")
    parser.add_argument("--seed", type=int, default=0, help="seed for training and repair (default 0)")
    parser.add_argument("--eval-seed", type=int, default=None, metavar="N",
                        help="navigation: seed of the 200 test tasks and the evaluation's sensor noise (default 1000)")
    parser.add_argument("--world-seed", type=int, default=None, metavar="N",
                        help="navigation: clutter layout of the test trajectories (0 = the canonical world, default; "
                             "other seeds move the clutter: a generalisation test)")
    parser.add_argument("--baselines", action="store_true",
                        help="navigation: also train short safe-RL baselines (PPO-Lagrangian, DDPG+SL) and add them to "
                             "the table (the full runs: benchmarks/bench_saferl.py)")
    parser.add_argument("--train-world-seed", type=int, default=None, metavar="N",
                        help="navigation: clutter layout the data are collected in (default 0, the canonical world)")
    parser.add_argument("--eval-data", metavar="DIR", default=None,
                        help="a folder with your own walk: dankle_test.npy (T,1), dfemur_dtibia_test.npy (T,4), "
                             "force_test.npy (T,4); scored with the same metrics and certified")
    parser.add_argument("--cases", default=None,
                        help="comma-separated subset of pressure_full,pressure_partial,action_rate (default: all three)")
    parser.add_argument("--certify-samples", type=int, default=None, metavar="N",
                        help="number of evenly spaced validation (and eval) states to certify around; "
                             "0 skips certification (default 50; 4 with --quick)")
    parser.add_argument("--certify-time", type=float, default=None, metavar="SECONDS",
                        help="time budget (s) of the certification splitting phase, per policy and split "
                             "(default 15; 3 with --quick)")
    parser.add_argument("--variant", choices=("guarded", "guarded-single", "guarded-blend", "guarded-penalty", "paper"),
                        default="guarded",
                        help="guarded (default): the pressure cases repair against specs with ankle guards taken from the "
                             "expert's plans, and every repaired policy ends in the exact guard layer (the ankle guards "
                             "hold by construction, the action rate in real arithmetic); pressure_full's policy is a "
                             "predictor switch "
                             "between a 5 deg and an 8 deg repair; guarded-single: the same with one repair per case "
                             "(no switch); guarded-blend: the switch plus a blend of the two repairs' plans where both break "
                             "the limit (about twice the time); guarded-penalty: the same specs, guards "
                             "enforced by the repair penalty only; paper: the paper's unguarded specs, for comparison")
    parser.add_argument("--no-loop", action="store_true",
                        help="one repair per case instead of the repair-certify loop (faster; no counterexample feedback)")
    parser.add_argument("--no-feasibility", action="store_true",
                        help="skip the feasibility search (no E_witnessed / witnessed_pct)")
    parser.add_argument("--no-progress", action="store_true", help="do not print progress to stderr")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="prosthesis: worker processes that run the cases side by side (default 2, at most one per "
                             "case and CPU core; 1 = one after the other)")


def run(args: argparse.Namespace) -> int:
    from sarpdsl.errors import DataError

    if args.study == "navigation":
        return _run_navigation(args)
    if args.eval_seed is not None or args.world_seed is not None or args.train_world_seed is not None or args.baselines:
        raise DataError("--eval-seed, --world-seed, --train-world-seed and --baselines apply to the navigation study only")
    if args.workers is not None and args.workers < 1:
        raise DataError(f"--workers must be >= 1, got {args.workers}")
    from sarpdsl.casestudies.prosthesis import CASES, run_demo

    out = Path(args.out) if args.out else Path("runs") / f"prosthesis-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
    from sarpdsl.files import check_output_dir
    check_output_dir(out, ("report.html", "report.json"))  # before hours of work
    cases = CASES if args.cases is None else tuple(c.strip() for c in args.cases.split(",") if c.strip())
    if not cases:
        raise DataError("--cases is empty")
    try:
        report = run_demo(
            out, seed=args.seed, quick=args.quick, eval_data=args.eval_data, cases=cases,
            certify_samples=args.certify_samples, certify_time_budget=args.certify_time, variant=args.variant,
            loop=not args.no_loop, feasibility=not args.no_feasibility, progress=not args.no_progress,
            workers=args.workers,
        )
    except KeyboardInterrupt:
        # trained models and repair checkpoints already on disk are reused by the same command
        print(f"interrupted: no report written; rerun the same command (--out {out}) to resume", file=sys.stderr)
        raise
    print(f"report: {out / 'report.html'}  (JSON: {out / 'report.json'})")
    for case, res in report["cases"].items():
        t = res["validation"]["table"]
        e = "n/a" if t["E"] is None else f"{t['E']:.2f}%"
        cert = res.get("certification", {}).get("repaired", {}).get("verdict", "not run")
        hv = res["heldout"]
        eh = "n/a" if hv["E"] is None else f"{hv['E']:.2f}%"
        ew = "n/a" if hv.get("E_witnessed") is None else f"{hv['E_witnessed']:.2f}%"
        if hv.get("layer_witnessed_pct") is not None:  # the guard layer is tighter than the spec: its own ceiling
            el = "n/a" if hv.get("E_layer_witnessed") is None else f"{hv['E_layer_witnessed']:.2f}%"
            ew += (f" (inside the guard layer's bounds: {hv['layer_witnessed_pct']:.1f}% of unsafe windows reachable, "
                   f"E there {el})")
        loop = res.get("loop")
        rounds = f"  loop: {loop['rounds']} round(s), certified on train boxes: {loop['certified']}" if loop else ""
        print(f"  {case:17s} validation E = {e:8s} safe {t['safe_pct_before']:5.1f}% -> {t['safe_pct_after']:5.1f}%  "
              f"newly unsafe {t['newly_unsafe']}  held-out E = {eh}, E_witnessed = {ew}  "
              f"certificate (repaired, ± eps boxes): {cert}{rounds}")
    if args.quick:
        print("note: --quick runs at CI scale; its numbers are not representative", file=sys.stderr)
    return 0


def _run_navigation(args: argparse.Namespace) -> int:
    from sarpdsl.errors import DataError

    if args.eval_data is not None or args.cases is not None or args.certify_samples is not None or args.certify_time is not None:
        raise DataError("--eval-data, --cases, --certify-samples and --certify-time apply to the prosthesis study only")
    out = Path(args.out) if args.out else Path("runs") / f"navigation-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
    from sarpdsl.files import check_output_dir
    check_output_dir(out, ("report.html", "report.json"))  # before the heavy imports: a typo fails fast
    from sarpdsl.casestudies.navigation.pipeline import run_demo

    eval_seed = 1000 if args.eval_seed is None else args.eval_seed
    world_seed = 0 if args.world_seed is None else args.world_seed
    train_world_seed = 0 if args.train_world_seed is None else args.train_world_seed
    try:
        report = run_demo(out, seed=args.seed, eval_seed=eval_seed, world_seed=world_seed,
                          train_world_seed=train_world_seed, quick=args.quick, progress=not args.no_progress,
                          baselines=args.baselines)
    except KeyboardInterrupt:
        print(f"interrupted: no report written; rerun the same command (--out {out}) to reuse the cached stages",
              file=sys.stderr)
        raise
    print(f"report: {out / 'report.html'}  (JSON: {out / 'report.json'})")
    for m, row in report["table"].items():
        print(f"  {m:28s} GR = {row['GR']:5.1f}%  E = {row['E']:6.2f}%  ST = {row['ST_h']:.2f} h")
    if args.baselines and report.get("baselines"):
        for r in report["baselines"]["table"].values():
            print(f"  {r['title'] + ' ' + r['reward'] + ' ' + r['budget']:28s} GR = {r['GR']:5.1f}%  E = {r['E']:6.2f}%  "
                  f"ST = {r['ST_h']:.2f} h")
    for m, c in report["certification"].items():
        counts = ", ".join(f"{d}: " + "/".join(str(c[d]['entries'][0]['boxes'][k]) for k in ("holds", "violated", "unknown"))
                           for d in ("noise", "scan") if d in c)
        print(f"  certificate {m:28s} HOLDS/VIOLATED/UNKNOWN boxes  {counts}")
    if args.quick:
        print("note: --quick runs at CI scale; its numbers are not representative", file=sys.stderr)
    return 0
