"""How the prosthesis case study repairs each case: the repair options and repair-set recipe.

Kept apart from `sarpdsl.casestudies.prosthesis` so that the settings (the result of the
generalisation study in ``benchmarks/bench_repair_generalization.py``) can be tuned on their own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["CaseSettings", "DEFAULT_SETTINGS", "PAPER_SETTINGS", "QUICK_REPAIR"]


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
