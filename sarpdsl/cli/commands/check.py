"""``sarp check FILE...``: parse and check specs, and show what each one means.

For each valid file it prints the tensors and layout, every normalized constraint (how
many scalar constraints it expands to, over which axes, its unit and its residual form
``r <= 0``), the monitors, the certification domains and the repair options. Exit status
0 if every file is valid, 1 otherwise (each file's error is printed).
"""

from __future__ import annotations

import argparse
import sys
from typing import TextIO

import numpy as np

from sarpdsl.errors import SpecError
from sarpdsl.ir import Constraint, SpecIR
from sarpdsl.ir.layout import TensorDecl
from sarpdsl.ir.spec import RepairOptions
from sarpdsl.language.printer import fmt_number
from sarpdsl.language.spec import load_spec

__all__ = ["NAME", "HELP", "add_arguments", "run", "describe"]

NAME = "check"
HELP = "check .sarp spec files and print their normalized constraints"

_MAX_RESIDUAL_CHARS = 160


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE", help="spec files (.sarp) to check")
    parser.add_argument("--quiet", "-q", action="store_true", help="print only errors and a one-line summary per file")
    parser.add_argument(
        "--full", action="store_true", help=f"do not truncate residual forms (default: {_MAX_RESIDUAL_CHARS} characters)"
    )


def _n(k: int, word: str) -> str:
    return f"{k} {word}" + ("" if k == 1 else "s")


def _num(v: float) -> str:
    return fmt_number(v) if np.isfinite(v) else repr(v)


def _tensor_line(decl: TensorDecl, offset: int) -> str:
    return (
        f"  {decl.role:<8}{decl.name}{decl.shape_str()}  "
        f"({decl.size} {'entry' if decl.size == 1 else 'entries'}, joint positions {offset}..{offset + decl.size - 1}"
        + (f", time axis `{decl.time_axis}`" if decl.time_axis else "")
        + ")"
    )


def _constraint_lines(c: Constraint, full: bool) -> list[str]:
    axes = ", ".join(f"{a}={n}" for a, n in zip(c.axes, c.axis_sizes)) if c.axes else "scalar"
    residual = str(c.residual)
    if not full and len(residual) > _MAX_RESIDUAL_CHARS:
        residual = residual[: _MAX_RESIDUAL_CHARS - 3] + "..."
    extra = []
    if c.strict or c.margin:
        extra.append(f"margin {_num(c.margin)}")
    if c.sense == "==":
        extra.append(f"tolerance {_num(c.tolerance)}")
    if c.weight != 1.0:
        extra.append(f"weight {_num(c.weight)}")
    if c.repair_margin is not None:
        extra.append(f"repair margin {_num(c.repair_margin)}")
    where = f"{c.span.line}:{c.span.column}"
    src = " ".join(c.source.split())
    if len(src) > _MAX_RESIDUAL_CHARS:
        src = src[: _MAX_RESIDUAL_CHARS - 3] + "..."
    return [
        f"  {c.name}: {c.count} scalar over [{axes}], unit {c.unit or '-'}, at line {where}",
        f"      source    {src}",
        f"      means     {c.threshold_text()}" + (f" ({', '.join(extra)})" if extra else ""),
        f"      residual  {residual} <= 0",
    ]


def _predictor_text(idx: np.ndarray, n_sa: int) -> str:
    """E.g. ``110 entries = concat(state, action)`` or ``70 entries: joint positions 0..3, 8..11, ...``."""
    head = f"{idx.size} {'entry' if idx.size == 1 else 'entries'}"
    if idx.size == n_sa and np.array_equal(idx, np.arange(n_sa)):
        return f"{head} = concat(state, action)"
    runs: list[str] = []
    start = prev = int(idx[0])
    for v in [*(int(x) for x in idx[1:]), None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        runs.append(str(start) if start == prev else f"{start}..{prev}")
        if v is not None:
            start = prev = v
    shown = ", ".join(runs[:8]) + (f", ... ({len(runs)} runs)" if len(runs) > 8 else "")
    return f"{head} taken from concat(state, action) at joint positions {shown}"


def _options_line(o: RepairOptions) -> str:
    d = RepairOptions()
    parts = []
    for name in RepairOptions.field_names():
        v = getattr(o, name)
        mark = "" if v == getattr(d, name) else "*"
        parts.append(f"{name}={_num(float(v))}{mark}")
    return "  " + "  ".join(parts)


def describe(spec: SpecIR, *, full: bool = False) -> str:
    """The human-readable summary ``sarp check`` prints for a valid spec."""
    lay = spec.layout
    n_scalar = sum(c.count for c in spec.constraints)
    out = [
        f"{spec.path}: ok ({_n(len(spec.constraints), 'constraint')}, {n_scalar} scalar; "
        f"{_n(len(spec.monitors), 'monitor')}; {_n(len(spec.domains), 'domain')})"
    ]
    out.append("tensors:")
    out.append(_tensor_line(lay.state, lay.state_offset))
    out.append(_tensor_line(lay.action, lay.action_offset))
    if lay.feature is not None:
        out.append(_tensor_line(lay.feature, lay.feature_offset))
        assert lay.predictor_input is not None
        out.append(f"  predictor input: {_predictor_text(lay.predictor_input, lay.state.size + lay.action.size)}")
    else:
        out.append("  no predictive model (constraints on state and action only)")
    out.append("constraints:")
    for c in spec.constraints:
        out += _constraint_lines(c, full)
    if spec.monitors:
        out.append("monitors (evaluation only):")
        for c in spec.monitors:
            out += _constraint_lines(c, full)
    if spec.domains:
        out.append("certification domains:")
    for d in spec.domains:
        names = ", ".join(c.name for c in d.constraints)
        if d.kind == "box":
            assert d.lower is not None and d.upper is not None
            vol = f"lower in [{_num(float(d.lower.min()))}, {_num(float(d.lower.max()))}], "
            vol += f"upper in [{_num(float(d.upper.min()))}, {_num(float(d.upper.max()))}]"
            out.append(f"  {d.name}: one box over all {d.lower.size} state entries ({vol})")
        else:
            assert d.eps is not None
            nz = int(np.count_nonzero(d.eps))
            vals = sorted({float(v) for v in d.eps})
            shown = ", ".join(_num(v) for v in vals[:6]) + (", ..." if len(vals) > 6 else "")
            out.append(
                f"  {d.name}: +- eps around each data sample; eps > 0 on {nz} of {d.eps.size} state entries (values {shown})"
            )
        out.append(f"      ensure {names}")
    out.append("repair options (* = differs from the default):")
    out.append(_options_line(spec.options))
    return "\n".join(out)


def run(args: argparse.Namespace, *, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    out = stdout or sys.stdout
    err = stderr or sys.stderr
    status = 0
    for path in args.files:
        try:
            spec = load_spec(path)
        except SpecError as exc:
            status = 1
            print(str(exc), file=err)
            continue
        if args.quiet:
            print(f"{path}: ok", file=out)
        else:
            print(describe(spec, full=args.full), file=out)
            print(file=out)
    return status
