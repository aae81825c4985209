"""``sarp export SPEC --policy P [--predictor F] [--samples S.npy] --out DIR``

Writes the composed network (s -> oriented constraint quantities) as ``DIR/network.onnx``
and one VNN-LIB 1.0 query per (constraint, certify domain, box) asserting the unsafe set,
plus ``DIR/instances.csv`` (VNN-COMP style) and ``DIR/manifest.json``. The ONNX file is
checked against the torch models with onnxruntime before anything is written. See
docs/reports-and-export.md for the layout and how to re-check with other verifiers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "export"
HELP = "write the composed network as ONNX and every certify query as a VNN-LIB file"

__all__ = ["NAME", "HELP", "add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the .sarp spec file")
    p.add_argument("--policy", required=True, help="policy model: .onnx or the safe .sarpmodel format")
    p.add_argument("--predictor", help="predictive model (.onnx or .sarpmodel), if the spec declares one")
    p.add_argument("--samples", help="states for `around samples` domains: .npy (M, Ds) or .npz")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--max-boxes", type=int, default=100, help="at most this many boxes per domain (default 100)")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                   help="element type of the ONNX graph (default float64, the precision sarp certifies in)")  # fmt: skip
    p.add_argument("--timeout", type=float, default=120.0, help="per-query timeout written to instances.csv (s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the self-check's random points")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime self-check (not recommended)")


def run(args: argparse.Namespace) -> int:
    import torch

    from sarpdsl.certification.export import export_queries
    from sarpdsl.cli.commands.certify import load_models, load_samples, warn_unused_samples
    from sarpdsl.errors import CertificationError
    from sarpdsl.files import check_output_dir
    from sarpdsl.language.spec import load_spec

    check_output_dir(args.out, ("network.onnx", "instances.csv", "manifest.json"))
    if Path(args.out, "vnnlib").exists() and not Path(args.out, "vnnlib").is_dir():
        from sarpdsl.errors import OutputError
        raise OutputError(f"--out {args.out}: {Path(args.out, 'vnnlib')} is a file; the queries go into that directory")
    spec = load_spec(args.spec)
    if not spec.domains:
        raise CertificationError(f"{args.spec}: the spec declares no `certify` domain, so there is nothing to export")
    policy, predictor = load_models(args.policy, args.predictor)
    samples = load_samples(args.samples, spec.layout.state) if args.samples else None
    warn_unused_samples(spec, args.samples)
    res = export_queries(
        spec,
        policy,
        predictor,
        args.out,
        samples=samples,
        max_boxes=args.max_boxes,
        dtype=torch.float32 if args.dtype == "float32" else torch.float64,
        timeout=args.timeout,
        check=not args.no_check,
        seed=args.seed,
        model_paths={"policy": args.policy, "predictor": args.predictor},
    )
    n_out = sum(o.count for o in res.outputs)
    print(f"wrote {res.onnx_path} (input s: {spec.layout.state.size}, outputs Y: {n_out}, {args.dtype})")
    for o in res.outputs:
        print(f"  Y_{o.start}..Y_{o.start + o.count - 1}: {o.name} (unsafe iff some Y >= {o.threshold!r})")
    print(f"wrote {len(res.queries)} VNN-LIB queries under {res.out_dir / 'vnnlib'}, instances.csv, manifest.json")
    if not args.no_check:
        print(f"self-check: onnxruntime vs torch, max |error| {res.max_abs_error:.3g}")
    for dom, n in res.skipped_boxes.items():
        print(f"note: domain `{dom}`: {n} boxes beyond --max-boxes {args.max_boxes} were not exported")
    return 0
