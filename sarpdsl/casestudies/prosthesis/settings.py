"""The prosthesis cases (spec files, observation, titles) and how each one is repaired and certified.

Kept apart from the pipeline so that the settings (the result of the generalisation study in
``benchmarks/bench_repair_generalization.py``) can be tuned on their own.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sarpdsl.casestudies.prosthesis.data import Observation
from sarpdsl.errors import DataError

__all__ = ["CaseSettings", "DEFAULT_SETTINGS", "PAPER_SETTINGS", "QUICK_REPAIR", "CASES", "CASE_OBSERVATION",
           "CASE_TITLES", "SPEC_FILES", "PAPER_E", "CERTIFY_SAMPLES", "CERTIFY_TIME", "QUICK_CERTIFY_SAMPLES",
           "QUICK_CERTIFY_TIME", "spec_path"]


@dataclass(frozen=True)
class CaseSettings:
    """How the demo repairs one case (keyword arguments of `sarpdsl.repairing.sarp.repair` and the repair set).

    ``repair``: options passed to `sarpdsl.repairing.sarp.repair` (margin, augment, epochs, ...);
    ``augment_eps_scale``: the ± eps box for ``augment`` is this multiple of the estimated
    per-channel sensor noise; ``warps``: (speed, force_scale) variations of the train walk
    (`warp_walk`) added to the repair set, so that repair sees more than one stretch of gait.
    """

    repair: dict[str, Any]
    augment_eps_scale: float = 0.0
    warps: tuple[tuple[float, float], ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {"repair": dict(self.repair), "augment_eps_scale": self.augment_eps_scale, "warps": [list(w) for w in self.warps]}


# The robust recipe (benchmarks/bench_repair_generalization.py; tuned on seeds 0-2, checked on 3, 4):
# * lr 1e-4 instead of the spec default 1e-3, which overshoots on these policies: after the first
#   outer iteration (mu = 5) the action-rate policy (seed 0) had 293 violating train windows
#   (111 before) and a mean squared action change of 436 deg^2; at 1e-4: 71 and 4;
# * a safety margin in the constraint's units (pressure: 5 or 3 of 50; action rate: 2 of 5 deg)
#   and PGD worst cases inside ± eps_scale x the estimated sensor noise around every repair state
#   (a robustness box far wider than the noise: 12 x noise is ± 0.2-0.6 z-units on the limbs and
#   ± 4-8 force units);
# * action rate also repairs time-stretched copies of the train walk (speed 0.9 and 1.1).
# Smaller margins / boxes left some validation windows unsafe (pressure_full margin 3: E 99.1% on
# seed 0; pressure_partial margin 2, 4 x noise: E 99.5% on seed 0); larger ones raise SE_action.
DEFAULT_SETTINGS: dict[str, CaseSettings] = {
    "pressure_full": CaseSettings(repair={"lr": 1e-4, "margin": 5.0, "augment": "pgd"}, augment_eps_scale=12.0),
    "pressure_partial": CaseSettings(repair={"lr": 1e-4, "margin": 3.0, "augment": "pgd"}, augment_eps_scale=6.0),
    "action_rate": CaseSettings(repair={"lr": 1e-4, "margin": 2.0, "augment": "pgd"}, augment_eps_scale=2.0,
                                warps=((0.9, 1.0), (1.1, 1.0))),
}
PAPER_SETTINGS = CaseSettings(repair={})
"""The plain paper loop (the spec's repair defaults: no margin, no augmentation, lr 1e-3): the baseline."""
QUICK_REPAIR = {"outer_iterations": 3, "epochs": 2}


CASES = ("pressure_full", "pressure_partial", "action_rate")
CASE_OBSERVATION: dict[str, Observation] = {"pressure_full": "full", "pressure_partial": "partial", "action_rate": "full"}
CASE_TITLES = {
    "pressure_full": "forces < 50, full observation",
    "pressure_partial": "forces < 50, partial observation (limbs only)",
    "action_rate": "|Δankle| <= 5 deg per step, full observation",
}
SPEC_FILES = {
    "pressure_full": "prosthesis_pressure_full.sarp",
    "pressure_partial": "prosthesis_pressure_partial.sarp",
    "action_rate": "prosthesis_action_rate.sarp",
}
# How many evenly spaced validation (and eval) states get a ± eps certification box, and the
# certification wall-clock budget per policy and split (full run / --quick).
CERTIFY_SAMPLES, CERTIFY_TIME = 50, 15.0
QUICK_CERTIFY_SAMPLES, QUICK_CERTIFY_TIME = 4, 3.0
# The paper's Table II efficacy E (%) for the three cases.
PAPER_E = {"pressure_full": 99.0, "pressure_partial": 100.0, "action_rate": 99.0}


def spec_path(case: str) -> Path:
    """The case's ``.sarp`` file: the copy packaged in the wheel (``sarpdsl/_specs``) if present,
    else the repository's ``specs/`` folder (editable installs)."""
    if case not in SPEC_FILES:
        raise DataError(f"unknown prosthesis case {case!r}; expected one of {', '.join(CASES)}")
    pkg = Path(__file__).resolve().parents[2]
    for d in (pkg / "_specs", pkg.parent / "specs"):
        p = d / SPEC_FILES[case]
        if p.is_file():
            return p
    raise DataError(f"cannot find {SPEC_FILES[case]} (looked in {pkg / '_specs'} and {pkg.parent / 'specs'})")
