"""``sarp certify SPEC --policy P [--predictor F] [--samples S.npy] [--out DIR] ...``

Certifies the policy (and predictor) against every ``certify`` domain of the spec, writes
``DIR/certificate.json`` and ``DIR/certificate.html`` (both atomically) and prints one line
per constraint and domain. Progress (boxes done, verdicts so far) goes to stderr unless
``--no-progress``. Exit status: 0 only if every entry HOLDS, 1 if any entry is VIOLATED or
UNKNOWN, 2 on errors (including a spec with no ``certify`` domain: nothing to certify).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sarpdsl.errors import CertificationError, DataError
from sarpdsl.ir import TensorDecl

NAME = "certify"
OUTPUT_NAMES = ("certificate.json", "certificate.html")
HELP = "prove the spec's constraints over its certify domains; write certificate.json and certificate.html"

__all__ = ["NAME", "HELP", "add_arguments", "run", "load_samples", "load_models", "warn_unused_samples", "write_certificate",
           "summary_lines", "OUTPUT_NAMES"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the .sarp spec file")
    p.add_argument("--policy", required=True, help="policy model: .onnx or the safe .sarpmodel format")
    p.add_argument("--predictor", help="predictive model (.onnx or .sarpmodel), if the spec declares one")
    p.add_argument("--samples", help="states for `around samples` domains: .npy (M, Ds) or .npz with one array or `states`")
    p.add_argument("--out", default="certificate", help="output directory (default: ./certificate)")
    p.add_argument("--backend", default="auto",
                   help="bound backend: auto (default), ibp, crown, alpha-crown, crown-ibp, best, "
                        "crown-bp or alpha-crown-bp (the library's CROWN / alpha-CROWN)")
    p.add_argument("--alpha-iterations", type=int, default=None, metavar="N",
                   help="projected Adam steps of the native alpha-CROWN on the output rows; the hidden "
                        "layers get half (default 30; 0 = CROWN)")
    p.add_argument("--alpha-lr", type=float, default=None, metavar="LR",
                   help="step size of the native alpha-CROWN's slopes (default 0.5)")
    p.add_argument("--alpha-intermediate", action=argparse.BooleanOptionalAction, default=None,
                   help="native alpha-CROWN also optimises the hidden layers' bounds (default on; "
                        "--no-alpha-intermediate: final layer only, about 2-3x faster, looser)")
    p.add_argument("--margin", type=float, default=1e-6, help="HOLDS requires upper bound <= threshold - margin (default 1e-6)")
    p.add_argument("--time-budget", type=float, default=None,
                   help="seconds for bounding, falsification and splitting per box chunk (default 60; "
                        "the root bound pass and a first falsification round always run)")
    p.add_argument("--max-depth", type=int, default=None, help="maximum input-splitting depth (default 40)")
    p.add_argument("--max-nodes", type=int, default=None, help="maximum branch-and-bound nodes (default 20000)")
    p.add_argument("--milp", choices=("auto", "never", "always"), default=None,
                   help="exact MILP at small ReLU leaves (default auto)")  # fmt: skip
    p.add_argument("--split", choices=("auto", "input", "relu"), default=None,
                   help="how open boxes are split: auto (default: ReLU-split branch and bound on ReLU nets, input "
                        "splitting on others), input (cutoff MILP + input splitting) or relu")
    p.add_argument("--seed", type=int, default=0, help="seed for falsification and sampling (default 0)")
    p.add_argument("--semantics", choices=("float32", "float64"), default="float32",
                   help="arithmetic the verdicts cover: float32 inference (default) or float64")  # fmt: skip
    p.add_argument("--device-bounds", action=argparse.BooleanOptionalAction, default=True,
                   help="on ReLU nets, also bound the models with their own float rounding inside CROWN "
                        "(default on; --no-device-bounds: the error budget added afterwards only)")
    p.add_argument("--guard-tail", action=argparse.BooleanOptionalAction, default=True,
                   help="prove the action constraints a policy's final guard layer enforces from that layer's own "
                        "weights, for every finite input (default on; --no-guard-tail: the bound engine decides them)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://host:8786) to farm boxes out to")
    p.add_argument("--no-html", action="store_true", help="write only certificate.json")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")


def load_samples(path: str | os.PathLike[str], state: TensorDecl, fits: type[np.floating] = np.float32) -> np.ndarray:
    """Read states (M, Ds) float64 from .npy (never unpickling) or .npz; validate the shape against ``state`` (the
    spec's state `TensorDecl`: (M, Ds) or (M, *its sizes), not any shape with as many entries) and the numbers
    (`sarpdsl.files.real_array`: real, finite, within the range of ``fits``, the dtype the models run in)."""
    from sarpdsl.files import load_array, real_array

    p = Path(path)
    loaded = load_array(p, "samples file")
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            keys = list(loaded.keys())
            if "states" not in keys and len(keys) != 1:
                raise DataError(f"{p}: .npz holds {keys}; expected one array or one named `states`")
            try:
                arr = loaded["states" if "states" in keys else keys[0]]
            except ValueError as exc:  # an object array inside the archive needs pickle
                raise DataError(f"{p}: cannot read samples ({exc})") from None
    else:
        arr = loaded
    if arr.dtype.kind not in "iuf":
        raise DataError(f"{p}: samples have dtype {arr.dtype}, expected real numbers (integers or floats)")
    flat = state.flat_rows(arr, f"{p}: samples", DataError)
    if flat.shape[0] == 0:
        raise DataError(f"{p}: the samples file holds no states")
    return real_array(flat, f"{p}: samples", fits)


def warn_unused_samples(spec: Any, samples_arg: str | None) -> None:
    """``--samples`` only feeds `around samples` domains: say so on stderr when none uses it."""
    if samples_arg and not any(d.kind == "around_samples" for d in spec.domains):
        print(f"note: --samples {samples_arg} is not used: the spec declares no `around samples` certify domain",
              file=sys.stderr)


def load_models(policy_path: str, predictor_path: str | None) -> tuple[Any, Any]:
    from sarpdsl.networks.onnx_io import load_any_model
    policy = load_any_model(policy_path)
    predictor = load_any_model(predictor_path) if predictor_path else None
    return policy, predictor


def write_certificate(cert_json: dict[str, Any], out_dir: Path, *, html: bool = True) -> list[Path]:
    """Write certificate.json (and certificate.html) into ``out_dir`` atomically; JSON first."""
    from sarpdsl.networks.models import atomic_write_bytes
    written = []
    jpath = out_dir / "certificate.json"
    try:
        text = json.dumps(cert_json, indent=2, allow_nan=False)
    except ValueError as exc:  # NaN/inf must be written as strings by the certificate; never emit invalid JSON
        raise CertificationError(f"certificate holds a non-finite number that JSON cannot represent: {exc}") from exc
    atomic_write_bytes(jpath, (text + "\n").encode("utf-8"))
    written.append(jpath)
    if html:
        from sarpdsl.certification.report import render_certificate_html
        hpath = out_dir / "certificate.html"
        atomic_write_bytes(hpath, render_certificate_html(cert_json).encode("utf-8"))
        written.append(hpath)
    return written


def _g(v: Any) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f"{f:.6g}" if math.isfinite(f) else str(f)


def summary_lines(cert: dict[str, Any]) -> list[str]:
    """One line per (constraint, domain) from the certificate JSON, plus the overall verdict."""
    from sarpdsl.certification.certificate import leaf_methods, tail_proof_note

    lines = []
    for c in cert["constraints"]:
        unit = f" {c['unit']}" if c.get("unit") else ""
        line = (
            f"{c['verdict']:<8}  {c['name']} @ {c['domain']}: upper bound {_g(c['upper_bound'])}{unit}, "
            f"threshold {_g(c['threshold'])}{unit}, margin {_g(c.get('margin', cert.get('margin')))}"
        )
        vf = c.get("volume_fraction") or {}
        line += tail_proof_note(c["verdict"], leaf_methods(c.get("proofs") or []))
        if c["verdict"] == "UNKNOWN":
            line += f"; open volume {100 * float(vf.get('open', vf.get('unknown', float('nan')))):.3g}%"
            best = c.get("best_found")
            if isinstance(best, dict):
                line += f"; best found {_g(best.get('value'))}{unit} (the maximum lies between it and the bound)"
        cex = c.get("counterexample")
        if c["verdict"] == "VIOLATED" and isinstance(cex, dict):
            state = cex.get("state") or []
            shown = ", ".join(_g(v) for v in state[:6]) + (", ..." if len(state) > 6 else "")
            line += f"; counterexample value {_g(cex.get('value'))} at s = [{shown}]"
        lines.append(line)
    counts = {k: sum(c["verdict"] == k for c in cert["constraints"]) for k in ("HOLDS", "VIOLATED", "UNKNOWN")}
    lines.append(
        f"overall: {cert['verdict']} ({counts['HOLDS']} HOLDS, {counts['VIOLATED']} VIOLATED, {counts['UNKNOWN']} UNKNOWN); "
        f"verdicts cover {cert.get('dtype', 'float64')} inference"
    )
    return lines


def run(args: argparse.Namespace) -> int:
    from sarpdsl.certification.queue import make_executor
    from sarpdsl.language.spec import load_spec
    from sarpdsl.networks.compose import check_models
    if not (math.isfinite(args.margin) and args.margin >= 0):
        raise DataError(f"--margin must be a finite number >= 0, got {args.margin!r} (a negative margin would accept violations)")
    if args.time_budget is not None and not (math.isfinite(args.time_budget) and args.time_budget > 0):
        raise DataError(f"--time-budget must be a positive number of seconds, got {args.time_budget!r}")
    from sarpdsl.files import check_output_dir
    out = check_output_dir(args.out, OUTPUT_NAMES)  # before any work: a finished run must not be lost to --out
    spec = load_spec(args.spec)
    if not spec.domains:
        raise CertificationError(f"{args.spec}: the spec declares no `certify` domain; nothing to certify")
    policy, predictor = load_models(args.policy, args.predictor)
    check_models(spec.layout, policy, predictor)  # shape errors before any work, naming both shapes
    fits = np.float64 if args.semantics == "float64" else np.float32
    samples = (load_samples(args.samples, spec.layout.state, fits)
               if args.samples else None)
    warn_unused_samples(spec, args.samples)
    from sarpdsl.certification import certify
    options: dict[str, Any] = {"backend": args.backend, "margin": args.margin, "seed": args.seed,
                               "semantics": args.semantics, "device_bounds": args.device_bounds,
                               "guard_tail": args.guard_tail}
    if args.time_budget is not None:
        options["time_budget"] = args.time_budget
    if args.max_depth is not None:
        options["max_depth"] = args.max_depth
    if args.max_nodes is not None:
        options["max_nodes"] = args.max_nodes
    if args.milp is not None:
        options["milp"] = args.milp
    if args.alpha_iterations is not None:
        if args.alpha_iterations < 0:
            raise DataError(f"--alpha-iterations must be >= 0, got {args.alpha_iterations}")
        options["alpha_iterations"] = args.alpha_iterations
    if args.alpha_lr is not None:
        if not (math.isfinite(args.alpha_lr) and args.alpha_lr > 0):
            raise DataError(f"--alpha-lr must be a positive number, got {args.alpha_lr!r}")
        options["alpha_lr"] = args.alpha_lr
    if args.alpha_intermediate is not None:
        options["alpha_intermediate"] = args.alpha_intermediate
    if args.split is not None:
        options["split"] = args.split
    executor = make_executor(args.scheduler)
    try:
        cert = certify(
            spec,
            policy,
            predictor,
            samples=samples,
            executor=executor,
            progress=not args.no_progress,
            policy_path=str(args.policy),
            predictor_path=str(args.predictor) if args.predictor else None,
            **options,
        )
    finally:
        close = getattr(executor, "close", None)
        if close is not None:
            close()
    data = cert.to_json()
    written = write_certificate(data, out, html=not args.no_html)
    for line in summary_lines(data):
        print(line)
    print("wrote " + ", ".join(str(p) for p in written))
    all_hold = bool(data["constraints"]) and all(c["verdict"] == "HOLDS" for c in data["constraints"])
    return 0 if all_hold else 1
