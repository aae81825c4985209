"""``sarp recheck DIR/certificate.json --policy P [--predictor F] [--spec S] [--samples S.npy]``

Re-checks a certificate independently (`sarpdsl.certification.recheck`): counterexamples are
re-evaluated on the plain models in the covered dtype, HOLDS boxes are re-proved leaf by leaf
with another bound engine / the exact MILP, and every verdict must agree with its counts.
Prints one line per entry. Exit status: 0 iff everything re-checks, 1 if anything does not,
2 on bad input (missing files, malformed certificate).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from sarpdsl.errors import DataError

NAME = "recheck"
HELP = "re-check a certificate: re-evaluate counterexamples, re-prove HOLDS boxes with an independent method"

__all__ = ["NAME", "HELP", "add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("certificate", help="certificate.json written by `sarp certify` (or its directory)")
    p.add_argument("--policy", required=True, help="policy model: .onnx or .sarpmodel (must be the certified one)")
    p.add_argument("--predictor", help="predictive model (.onnx or .sarpmodel), if the spec declares one")
    p.add_argument("--spec", help="the .sarp spec (default: the path recorded in the certificate)")
    p.add_argument("--samples", help="states for `around samples` domains (.npy/.npz), as given to certify")
    p.add_argument("--time-budget", type=float, default=120.0,
                   help="seconds for re-proving HOLDS leaves (default 120)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from sarpdsl.certification.certificate import Certificate
    from sarpdsl.certification.recheck import recheck_certificate
    from sarpdsl.cli.commands.certify import load_models, load_samples
    from sarpdsl.language.spec import load_spec

    if not (math.isfinite(args.time_budget) and args.time_budget > 0):
        raise DataError(f"--time-budget must be a positive number of seconds, got {args.time_budget!r}")
    path = Path(args.certificate)
    if path.is_dir():
        path = path / "certificate.json"
    if not path.is_file():
        raise DataError(f"{path}: no such certificate file")
    cert = Certificate.load(path)
    spec_path = args.spec or cert.spec.get("path")
    if not spec_path or not Path(spec_path).is_file():
        raise DataError(f"the certified spec {spec_path!r} is not readable; pass it with --spec")
    spec = load_spec(spec_path)
    policy, predictor = load_models(args.policy, args.predictor)
    samples = load_samples(args.samples, spec.layout.state) if args.samples else None
    report = recheck_certificate(
        cert, spec, policy, predictor, samples=samples, time_budget=args.time_budget, progress=sys.stderr.isatty()
    )
    for line in report.lines():
        print(line)
    return 0 if report.ok else 1
