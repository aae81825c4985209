"""``sarp feasible SPEC --predictor F --samples S.npy [--policy P] [--expert A.npy] --out DIR``.

Searches, for every sample state, an admissible action that satisfies the spec according to
the predictor (`sarpdsl.feasibility`). Writes ``DIR/report.html`` and then ``DIR/feasibility.json``
atomically; prints the summary on stdout. ``DIR/feasibility.sarpckpt`` is written after every
restart and ``--resume`` continues after the last completed one. Exit status 0 (also when some states have no witness:
that is a finding, not an error), 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

NAME = "feasible"
CHECKPOINT_NAME = "feasibility.sarpckpt"
HELP = "the feasibility ceiling: per state, is there an admissible action that satisfies the spec?"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the .sarp spec file")
    p.add_argument("--predictor", help="predictive model (.sarpmodel or .onnx); required when the spec declares one")
    p.add_argument("--samples", required=True,
                   help="states: .npy (N, Ds), or .npz with `states` (and optionally `actions`, the expert's)")
    p.add_argument("--policy", help="policy model: its action pi(s) is one starting point")
    p.add_argument("--expert", metavar="A.npy", help="expert actions (N, Da): another starting point")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--restarts", type=int, default=8, help="starting points per state (default 8)")
    p.add_argument("--steps", type=int, default=200, help="projected-gradient steps per start (default 200)")
    p.add_argument("--lr", type=float, help="step size in action units (default: 2%% of the action box width)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tolerance", type=float, default=0.0, help="a witness has every residual <= this (default 0)")
    p.add_argument("--time-budget", type=float, help="seconds; no new restarts after it")
    p.add_argument("--aim", action="append", default=[], metavar="NAME=VALUE",
                   help="aim this far inside constraint NAME, in its unit (repeatable); on an action box or rate "
                        "limit it shrinks the admissible set, e.g. --aim ankle_rate=3.5 for steps <= 4.5 under 8")
    p.add_argument("--no-proof", action="store_true", help="do not try to prove the states without a witness infeasible")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--resume", action="store_true", help=f"continue after the last completed restart (DIR/{CHECKPOINT_NAME})")


def _load(path: str) -> Any:
    try:
        from sarpdsl.networks.onnx_io import load_any_model
    except ImportError:  # ONNX support not installed: the safe format only
        from sarpdsl.networks.models import load_model as load_any_model
    return load_any_model(path)


def _fmt(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.4g}"


def report_html(result: Any, inputs: dict[str, Any], prov: dict[str, Any]) -> str:
    from sarpdsl.reports.html import esc, page, table

    summ = result.summary()
    rows = []
    shown = np.argsort(-result.best_residual, kind="stable")[:50]  # the hardest states first
    for i in shown:
        rows.append([int(i), str(result.status[i]), _fmt(float(result.best_residual[i])),
                     ", ".join(result.violated[i]) or "-", ", ".join(result.binding[i]) or "-"])
    body = [
        "<h1>Feasibility ceiling</h1>",
        f"<p>{esc(result.statement())}.</p>",
        table(["", "value"], [["states", summ["n"]], ["with a witness", summ["witnessed"]],
                              ["witnessed %", f"{summ['witnessed_pct']:.2f}"], ["no witness", summ["no_witness"]],
                              ["proven infeasible", summ["proven_infeasible"]], ["tolerance", summ["tolerance"]]]),
        "<p class=\"note\">A witness is an admissible action whose residuals (every constraint of the spec, "
        "through the predictor) are all &lt;= tolerance, re-checked on the real models. \"no_witness\" means "
        "none was found by the search: an upper bound on what repair can reach through this predictor, not a "
        "proof. \"proven_infeasible\" is proved by a sound bound over the box hull of the admissible actions.</p>",
        f"<p>Projected exactly: {esc(', '.join(result.projected) or 'none')}. "
        f"Penalised: {esc(', '.join(result.penalised) or 'none')}.</p>",
        "<h2>Hardest states (up to 50, by best residual)</h2>",
        table(["state", "status", "best residual", "violated", "binding"], rows, left_cols=2),
        "<h2>Inputs and provenance</h2>",
        f"<pre>{esc(json.dumps({'inputs': inputs, 'info': result.info, 'provenance': prov}, indent=1))}</pre>",
    ]
    return page("sarp feasible", "\n".join(body))


def run(args: argparse.Namespace) -> int:
    from sarpdsl.certification.ceiling import feasibility
    from sarpdsl.errors import DataError
    from sarpdsl.files import check_output_dir
    from sarpdsl.language.spec import load_spec
    from sarpdsl.networks.models import atomic_write_bytes
    from sarpdsl.repairing.sarp import load_data
    from sarpdsl.reports.provenance import provenance

    out = check_output_dir(args.out, ("report.html", "feasibility.json", CHECKPOINT_NAME))  # before any work
    spec = load_spec(args.spec)
    predictor = _load(args.predictor) if args.predictor else None
    from sarpdsl.cli.commands.repair import name_value_pairs

    aims = name_value_pairs(args.aim, "--aim")
    policy = _load(args.policy) if args.policy else None
    data = load_data(args.samples)
    expert = data.get("actions")
    if args.expert:
        p = Path(args.expert)
        if not p.is_file():
            raise DataError(f"{p}: no such file")
        try:
            expert = np.load(p, allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{p}: cannot read expert actions ({exc})") from exc
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / CHECKPOINT_NAME
    if not args.resume and ckpt.exists():
        ckpt.unlink()  # a fresh run must not mix with an old checkpoint
    result = feasibility(
        spec, predictor, data["states"], policy=policy, expert_actions=expert, restarts=args.restarts,
        steps=args.steps, lr=args.lr, seed=args.seed, time_budget=args.time_budget, progress=not args.no_progress,
        tolerance=args.tolerance, prove=not args.no_proof, checkpoint=ckpt, resume=args.resume, aims=aims or None,
    )
    inputs = {"spec": args.spec, "predictor": args.predictor, "samples": args.samples, "policy": args.policy,
              "expert": args.expert or ("samples:actions" if expert is not None else None)}
    prov = provenance({"restarts": args.restarts, "steps": args.steps, "lr": args.lr, "seed": args.seed,
                       "tolerance": args.tolerance, "time_budget": args.time_budget, "proof": not args.no_proof,
                       "aims": aims or None})
    body = {"inputs": inputs, **result.to_json(), "provenance": prov}
    atomic_write_bytes(out / "report.html", report_html(result, inputs, prov).encode())
    atomic_write_bytes(out / "feasibility.json", (json.dumps(body, indent=1, allow_nan=False) + "\n").encode())
    summ = result.summary()
    print(f"feasibility: {summ['witnessed']}/{summ['n']} states with a witness ({summ['witnessed_pct']:.2f}%), "
          f"{summ['no_witness']} without, {summ['proven_infeasible']} proven infeasible")
    print(result.statement())
    print(f"wrote {out / 'feasibility.json'}, {out / 'report.html'}")
    return 0
