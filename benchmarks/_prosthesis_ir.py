"""Prosthesis specs for the repair benchmarks.

Loads the real spec files from ``specs/`` when the front end and the files exist; otherwise
builds the same constraints as hand-made IR (layout of docs/ARCHITECTURE.md), so the
benchmarks do not depend on the parser landing first. `spec_source` says which was used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sarpdsl.ir import Abs, Constraint, Gather, Layout, Linear, SignalInfo, Span, SpecIR, TensorDecl

ROOT = Path(__file__).resolve().parent.parent
SPEC_FILES = {
    "pressure_full": "specs/prosthesis_pressure_full.sarp",
    "pressure_partial": "specs/prosthesis_pressure_partial.sarp",
    "action_rate": "specs/prosthesis_action_rate.sarp",
}
OBSERVATION = {"pressure_full": "full", "pressure_partial": "partial", "action_rate": "full"}


def hand_spec(case: str) -> SpecIR:
    """The case's constraint as hand-built IR: forces < 50 (as <= 50) or |Δankle| <= 5."""
    span = Span.unknown(f"<hand:{case}>")
    c = 8 if OBSERVATION[case] == "full" else 4
    ds, da = 10 * c, 30
    state = TensorDecl("state", "obs", ("t", "ch"), (10, c), "t", span)
    action = TensorDecl("action", "ankle", ("t",), (30,), "t", span)
    feature = TensorDecl("feature", "pred", ("t", "ch"), (30, 8), "t", span)
    layout = Layout(state, action, feature, np.arange(ds + da), span)
    zoff = ds + da
    force_idx = zoff + np.arange(30)[:, None] * 8 + np.arange(4, 8)[None, :]  # (30, 4)
    ankle_idx = ds + np.arange(30)
    signals = {
        "pressure": SignalInfo("pressure", "feature", ("t", "sensor"), (30, 4), (0, 1), force_idx, None, "t", span),
        "ankle": SignalInfo("ankle", "action", ("t",), (30,), (0,), ankle_idx, "deg", "t", span),
    }
    if case.startswith("pressure"):
        labels = tuple(f"t={t}, sensor={k + 1}" for t in range(30) for k in range(4))
        cons = Constraint("pressure_limit", Gather(force_idx.reshape(-1), "pressure"), "<=", 50.0, span,
                          axes=("t", "sensor"), axis_sizes=(30, 4), labels=labels)
    else:
        rate = Linear(((1.0, Gather(ankle_idx[1:], "ankle")), (-1.0, Gather(ankle_idx[:-1], "ankle"))))
        cons = Constraint("ankle_rate", Abs(rate), "<=", 5.0, span, axes=("t",), axis_sizes=(29,),
                          labels=tuple(f"t={t}" for t in range(29)), unit="deg")
    return SpecIR(path=span.path, source="", layout=layout, signals=signals, constants={}, constraints=(cons,))


def prosthesis_spec(case: str, *, prefer_files: bool = True) -> tuple[SpecIR, str]:
    """-> (spec, source): the spec file if it loads, else the hand-built IR."""
    path = ROOT / SPEC_FILES[case]
    if prefer_files and path.is_file():
        try:
            from sarpdsl.language.spec import load_spec
            return load_spec(str(path)), SPEC_FILES[case]
        except ImportError:
            pass
    return hand_spec(case), "hand-built IR (benchmarks/_prosthesis_ir.py)"
