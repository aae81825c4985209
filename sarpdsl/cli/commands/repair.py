"""``sarp repair SPEC --policy P --predictor F --data D --out DIR``: repair a policy against a spec.

Writes ``DIR/policy.sarpmodel`` (the repaired policy, safe format), ``DIR/repair.html`` and,
last, ``DIR/repair.json``; each atomically. ``--eval FILE`` also scores the repair on a held-out
split (same file format as ``--data``). ``DIR/checkpoint.sarpckpt`` is updated after every
outer iteration; ``--resume`` continues from it. ``--guard-layer`` appends the exact guard layer
(`sarpdsl.repairing.guard_layer`) to the saved policy. Exit status: 0 when the SafetyCheck passed,
1 when it did not, 130 when interrupted (the best result so far is still written), 2 on errors.

``--until-certified`` runs the repair-certify loop (`repair_until_certified`): repair, certify
the spec's domains (``around samples`` boxes around ``--certify-samples``, default the repair
states), add the counterexamples to the repair set, repeat, for at most ``--rounds`` rounds with
``--certify-time`` seconds of certification per round. It also writes ``DIR/certificate.json``
(the last round's certificate); the reports show every round. ``DIR/loop.sarpckpt`` is written
after every round and ``--resume`` continues after the last completed one. Exit status then:
0 when certified, 1 when not, 130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from sarpdsl.ir import RepairOptions

NAME = "repair"
HELP = "repair a policy so that the spec's constraints hold on the repair data (SARP)"

CHECKPOINT_NAME = "checkpoint.sarpckpt"
LOOP_CHECKPOINT_NAME = "loop.sarpckpt"
OUTPUT_NAMES = ("policy.sarpmodel", "repair.html", "repair.json", "certificate.json")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the .sarp spec file")
    p.add_argument("--policy", required=True, help="policy model (.sarpmodel, or .onnx)")
    p.add_argument("--predictor", help="predictive model (.sarpmodel or .onnx); required when the spec declares one")
    p.add_argument("--data", required=True,
                   help="repair data: .npy states (N, Ds), or .npz with `states` and optionally `actions` (expert labels)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--eval", dest="eval_data", metavar="FILE",
                   help="held-out split to score the repair on (same format as --data; `features` = true future features)")
    p.add_argument("--method", choices=("sarp", "penalty", "qp"), default="sarp",
                   help="sarp = augmented Lagrangian (default), penalty = penalty only, qp = provable last-layer QP")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help=f"continue from DIR/{CHECKPOINT_NAME}")
    p.add_argument("--layers", type=int, nargs="+", help="indices of the Linear layers to repair (default: all)")
    p.add_argument("--bc-weight", type=float, default=0.0, help="weight of behaviour cloning on the expert actions")
    p.add_argument("--augment", choices=("none", "random", "pgd"), default="none",
                   help="also repair perturbed states within ± eps (random samples or worst-case PGD)")
    p.add_argument("--eps", type=float, help="perturbation radius for --augment (default: the spec's around-samples eps)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--constraint-margin", action="append", default=[], metavar="NAME=VALUE",
                   help="repair margin of one constraint, in its unit (repeatable; overrides the spec's)")
    p.add_argument("--constraint-weight", action="append", default=[], metavar="NAME=VALUE",
                   help="penalty weight of one constraint (repeatable; overrides the spec's)")
    p.add_argument("--targets", metavar="T.npy",
                   help="(N, Da) actions replacing pi_orig(s) in the distance term; NaN rows keep pi_orig(s) "
                        "(e.g. the witnesses of `sarp feasible`)")
    p.add_argument("--guard-layer", action="store_true",
                   help="append the exact guard layer: the repaired policy's actions satisfy the spec's action-only "
                        "box and rate constraints by construction (saved with the policy)")
    p.add_argument("--guard-slack", type=float, default=None, metavar="FLOAT",
                   help="with --guard-layer: move each bound inwards by FLOAT x (1 + |bound|) (default 1e-3)")
    p.add_argument("--guard-margin", action="store_true",
                   help="with --guard-layer: the layer enforces each constraint it covers at its repair margin")
    p.add_argument("--guard-rate-floor", type=float, default=None, metavar="FLOAT",
                   help="with --guard-layer: a state-dependent step limit between FLOAT (the action's unit) and the "
                        "layer's limit, read from one extra policy output per rate-limited series")
    p.add_argument("--guard-rate-weight", type=float, default=None, metavar="FLOAT",
                   help="with --guard-rate-floor and --targets: pull each state's step limit to what its target "
                        "plan needs (the floor where it needs no more)")
    p.add_argument("--pre-guard-weight", type=float, default=None, metavar="FLOAT",
                   help="with --guard-layer: penalise (scaled by mu) the plan before the layer leaving the guards")
    p.add_argument("--rate-excess-weight", type=float, default=None, metavar="FLOAT",
                   help="penalise (scaled by mu) every step of the plan beyond max(|original step|, --rate-excess-floor)")
    p.add_argument("--rate-excess-floor", type=float, default=None, metavar="FLOAT",
                   help="with --rate-excess-weight: steps up to FLOAT (the action's unit) are never penalised")
    p.add_argument("--rate-excess-target", action="store_true",
                   help="with --rate-excess-weight and --targets: at states with a target, the allowance reads the "
                        "target plan's steps instead of the original's")
    lp = p.add_argument_group("repair-certify loop")
    lp.add_argument("--until-certified", action="store_true",
                    help="repair, certify, add the counterexamples, repeat (see --rounds, --certify-time)")
    lp.add_argument("--rounds", type=int, default=3, help="at most this many rounds (default 3)")
    lp.add_argument("--certify-time", type=float, default=60.0, help="certification seconds per round (default 60)")
    lp.add_argument("--certify-samples", metavar="FILE",
                    help="states for the spec's `around samples` domains (default: the repair states)")
    lp.add_argument("--certify-backend", default="auto", help="bound backend for the loop's certification")
    g = p.add_argument_group("repair options (override the spec's repair { } block)")
    for name in RepairOptions.field_names():
        default = getattr(RepairOptions(), name)
        g.add_argument(f"--{name.replace('_', '-')}", dest=f"opt_{name}", type=type(default), default=None,
                       metavar=type(default).__name__.upper(), help=f"(spec default if unset; built-in {default})")


def _load(path: str) -> nn.Sequential:
    try:
        from sarpdsl.networks.onnx_io import load_any_model
    except ImportError:  # ONNX support not installed: the safe format only
        from sarpdsl.networks.models import load_model as load_any_model
    return load_any_model(path)


def name_value_pairs(items: list[str], flag: str) -> dict[str, float]:
    from sarpdsl.errors import RepairError

    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise RepairError(f"{flag} takes NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError as exc:
            raise RepairError(f"{flag} {item!r}: {value!r} is not a number") from exc
    return out


def checked_states(path: str, data: dict[str, np.ndarray], policy: nn.Module) -> np.ndarray:
    """The ``states`` (N, Ds) of a loaded data file, checked by `sarpdsl.files.real_array` in the policy's
    dtype with the file named (the repair would check them again, without the name)."""
    import torch

    from sarpdsl.files import real_array
    from sarpdsl.networks.models import model_dtype

    return real_array(data["states"], f"{path}: states", np.float64 if model_dtype(policy) == torch.float64 else np.float32)


def run(args: argparse.Namespace) -> int:
    from sarpdsl.files import check_output_dir
    from sarpdsl.language.spec import load_spec
    from sarpdsl.networks.models import atomic_write_bytes, save_model
    from sarpdsl.repairing.metrics import evaluate
    from sarpdsl.repairing.report import report_html, report_json
    from sarpdsl.repairing.sarp import load_data, repair
    out = check_output_dir(args.out, (*OUTPUT_NAMES, CHECKPOINT_NAME))  # before any work starts
    spec = load_spec(args.spec)
    policy = _load(args.policy)
    predictor = _load(args.predictor) if args.predictor else None
    data = load_data(args.data)
    data["states"] = checked_states(args.data, data, policy)
    held_out = load_data(args.eval_data) if args.eval_data else None
    if held_out is not None:  # fail before the repair, not after it
        held_out["states"] = checked_states(args.eval_data, held_out, policy)
        from sarpdsl.repairing.metrics import as_tensor
        spec.layout.check_batch(f"{args.eval_data}: states", as_tensor("evaluation states", held_out["states"]),
                                spec.layout.state)
    out.mkdir(parents=True, exist_ok=True)
    options: dict[str, Any] = {
        name: getattr(args, f"opt_{name}") for name in RepairOptions.field_names() if getattr(args, f"opt_{name}") is not None
    }
    ckpt = out / CHECKPOINT_NAME
    for name in (*OUTPUT_NAMES, CHECKPOINT_NAME):  # temp files a hard-killed run (SIGKILL) may have left
        for stale in out.glob(f".{name}.*.tmp"):
            stale.unlink(missing_ok=True)
    if not args.resume and ckpt.exists():
        ckpt.unlink()  # a fresh run must not mix with an old checkpoint
    repair_data: dict[str, np.ndarray] = {"states": data["states"]}
    if "actions" in data:
        repair_data["actions"] = data["actions"]
    per_constraint: dict[str, Any] = {}
    if args.constraint_margin:
        per_constraint["margins"] = name_value_pairs(args.constraint_margin, "--constraint-margin")
    if args.constraint_weight:
        per_constraint["weights"] = name_value_pairs(args.constraint_weight, "--constraint-weight")
    if args.targets:
        per_constraint["targets"] = load_data(args.targets)["states"]  # a plain (N, Da) .npy array
    guard_only = {"--guard-slack": args.guard_slack, "--guard-margin": args.guard_margin or None,
                  "--pre-guard-weight": args.pre_guard_weight, "--guard-rate-floor": args.guard_rate_floor,
                  "--guard-rate-weight": args.guard_rate_weight}
    if args.guard_layer:
        per_constraint["guard_layer"] = True
        if args.guard_slack is not None:
            per_constraint["guard_slack"] = args.guard_slack
        if args.guard_margin:
            per_constraint["guard_margin"] = True
        if args.pre_guard_weight is not None:
            per_constraint["pre_guard_weight"] = args.pre_guard_weight
        if args.guard_rate_floor is not None:
            per_constraint["guard_rate_floor"] = args.guard_rate_floor
        if args.guard_rate_weight is not None:
            per_constraint["guard_rate_weight"] = args.guard_rate_weight
    elif any(v is not None for v in guard_only.values()):
        from sarpdsl.errors import RepairError

        flag = next(f for f, v in guard_only.items() if v is not None)
        raise RepairError(f"{flag} needs --guard-layer")
    for flag, given in (("--rate-excess-floor", args.rate_excess_floor is not None),
                        ("--rate-excess-target", args.rate_excess_target)):
        if given and args.rate_excess_weight is None:
            from sarpdsl.errors import RepairError

            raise RepairError(f"{flag} needs --rate-excess-weight")
    if args.rate_excess_weight is not None:
        per_constraint["rate_excess_weight"] = args.rate_excess_weight
        if args.rate_excess_floor is not None:
            per_constraint["rate_excess_floor"] = args.rate_excess_floor
        if args.rate_excess_target:
            per_constraint["rate_excess_target"] = True
    loop = None
    if args.until_certified:
        loop = _run_loop(args, spec, policy, predictor, repair_data, out, options, per_constraint)
        result = loop.repair_result
    else:
        result = repair(
            spec, policy, predictor, repair_data, method=args.method, seed=args.seed, layers=args.layers,
            bc_weight=args.bc_weight, augment=args.augment, eps=args.eps, progress=not args.no_progress,
            checkpoint=None if args.method == "qp" else ckpt, resume=args.resume, **per_constraint, **options,
        )
    if "features" in data:  # true future features: also the predicted-state side effect SE_state
        result.metrics = evaluate(spec, policy, result.policy, predictor, data["states"], data.get("actions"),
                                  data["features"], tolerance=result.tolerance)
    evaluation = None
    if held_out is not None:
        evaluation = evaluate(spec, policy, result.policy, predictor, held_out["states"], held_out.get("actions"),
                              held_out.get("features"), tolerance=result.tolerance)
    inputs = {"spec": args.spec, "policy": args.policy, "predictor": args.predictor, "data": args.data,
              "n_samples": int(data["states"].shape[0]), "eval": args.eval_data}
    loop_body = None if loop is None else loop.summary()
    save_model(result.policy, out / "policy.sarpmodel")
    if loop is not None:
        atomic_write_bytes(out / "certificate.json",
                           (json.dumps(loop.certificate.to_json(), indent=1, allow_nan=False) + "\n").encode())
    atomic_write_bytes(out / "repair.html",
                       report_html(result, spec, inputs=inputs, evaluation=evaluation, loop=loop_body).encode())
    body = report_json(result, spec, inputs=inputs, evaluation=evaluation, loop=loop_body)
    atomic_write_bytes(out / "repair.json", (json.dumps(body, indent=1, allow_nan=False) + "\n").encode())
    status = "PASSED" if result.safe else "FAILED"
    print(f"SafetyCheck {status} on {result.metrics['n']} repair samples (tolerance {result.tolerance:g}): "
          f"{result.violations_before} -> {result.violations_after} violating samples; "
          f"{len(result.history)} outer iterations, {result.elapsed:.1f} s; stop reason {result.stop_reason}",
          file=sys.stderr if result.interrupted else sys.stdout)
    short = [n for n in result.margins_not_reached() if result.per_constraint[n]["margin"] > 0]
    for n in short if not result.interrupted else []:
        pc = result.per_constraint[n]
        achieved = "n/a" if pc.get("achieved_margin") is None else f"{pc['achieved_margin']:.3g}"
        print(f"note: repair margin {pc['margin']:g} not reached on the repair set for {n} (achieved margin {achieved}; "
              "0 is the SafetyCheck boundary)", file=sys.stderr)
    if evaluation is not None:
        e_text = "n/a" if evaluation["E"] is None else f"{evaluation['E']:.2f}%"
        print(f"evaluation split ({evaluation['n']} samples): {evaluation['safe_pct_before']:.2f}% -> "
              f"{evaluation['safe_pct_after']:.2f}% safe, efficacy E = {e_text}, {evaluation['newly_unsafe']} newly unsafe")
    if loop is not None:
        for h in loop.history:
            print(f"round {h['round']}: repair set {h['repair_set']}, {h['verdict']} (entries {h['holds']} HOLDS, "
                  f"{h['violated']} VIOLATED, {h['unknown']} UNKNOWN; boxes {h['boxes']['holds']}/{h['boxes']['total']} "
                  f"hold), added {h['added_states']} states, {h['time_s']:.1f} s")
        print(f"loop: {'certified' if loop.certified else 'not certified'} after {loop.rounds} rounds "
              f"({loop.stop_reason})")
    print(f"wrote {out / 'policy.sarpmodel'}, {out / 'repair.json'}, {out / 'repair.html'}"
          + (f", {out / 'certificate.json'}" if loop is not None else ""))
    if loop is not None:
        if loop.stop_reason == "interrupted":
            print(f"interrupted: the last completed round was written; continue with --resume "
                  f"(checkpoint {out / LOOP_CHECKPOINT_NAME})", file=sys.stderr)
            return 130
        return 0 if loop.certified else 1
    if result.interrupted:
        print(f"interrupted: best result so far written; continue with --resume (checkpoint {ckpt})", file=sys.stderr)
        return 130
    return 0 if result.safe else 1


def _run_loop(args: argparse.Namespace, spec: Any, policy: nn.Module, predictor: nn.Module | None,
              repair_data: dict[str, np.ndarray], out: Path, options: dict[str, Any],
              per_constraint: dict[str, Any]) -> Any:
    """``--until-certified``: the repair-certify loop, checkpointed per round in DIR/loop.sarpckpt."""
    from sarpdsl.certification.loop import repair_until_certified
    from sarpdsl.errors import RepairError
    from sarpdsl.repairing.sarp import RepairResult, load_data

    if args.rounds < 1:
        raise RepairError(f"--rounds must be >= 1, got {args.rounds}")
    if not args.certify_time > 0:
        raise RepairError(f"--certify-time must be > 0 seconds, got {args.certify_time}")
    samples = (checked_states(args.certify_samples, load_data(args.certify_samples), policy) if args.certify_samples
               else repair_data["states"])
    ckpt = out / LOOP_CHECKPOINT_NAME
    if not args.resume and ckpt.exists():
        ckpt.unlink()
    kw: dict[str, Any] = dict(
        samples=samples, rounds=args.rounds, seed=args.seed, progress=not args.no_progress,
        certify_options={"time_budget": float(args.certify_time), "backend": args.certify_backend},
        checkpoint=ckpt, method=args.method, layers=args.layers, bc_weight=args.bc_weight, augment=args.augment,
        eps=args.eps, **per_constraint, **options,
    )
    loop = repair_until_certified(spec, policy, predictor, repair_data, resume=args.resume, **kw)
    if not isinstance(loop.repair_result, RepairResult):
        # the checkpoint held a finished loop but not its repair report: run it again from the start
        print("note: the loop checkpoint was complete but holds no repair report; running the loop again",
              file=sys.stderr)
        ckpt.unlink(missing_ok=True)
        loop = repair_until_certified(spec, policy, predictor, repair_data, **kw)
    return loop
