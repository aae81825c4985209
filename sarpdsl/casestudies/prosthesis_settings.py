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
    """How the demo repairs one case (keyword arguments of `sarpdsl.repair.repair` and the repair set).

    ``repair``: options passed to `sarpdsl.repair.repair` (margin, augment, epochs, ...);
    ``augment_eps_scale``: the ± eps box for ``augment`` is this multiple of the estimated
    per-channel sensor noise; ``warps``: (speed, force_scale) variations of the train walk
    (`warp_walk`) added to the repair set, so that repair sees more than one stretch of gait.
    """

    repair: dict[str, Any]
    augment_eps_scale: float = 0.0
    warps: tuple[tuple[float, float], ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {"repair": dict(self.repair), "augment_eps_scale": self.augment_eps_scale, "warps": [list(w) for w in self.warps]}


# The robust recipe (benchmarks/bench_repair_generalization.py; tuned on seed 0, confirmed on 1, 2):
# * lr 1e-4 instead of 1e-3: normalisation is folded into the first/last Linear layers, so many
#   weights are ~1e-3 and Adam's ~lr-sized steps at 1e-3 rewrite them (oscillating SafetyCheck,
#   RC_action ~100%);
# * a safety margin in the constraint's units (pressure: 5 of 50; action rate: 2 of 5 deg) and
#   PGD worst cases inside ± eps_scale x sensor noise around every repair state;
# * action rate also repairs time-stretched copies of the train walk (speed 0.9, 1.1).
DEFAULT_SETTINGS: dict[str, CaseSettings] = {
    "pressure_full": CaseSettings(repair={"lr": 1e-4, "margin": 5.0, "augment": "pgd"}, augment_eps_scale=12.0),
    "pressure_partial": CaseSettings(repair={"lr": 1e-4, "margin": 5.0, "augment": "pgd"}, augment_eps_scale=12.0),
    "action_rate": CaseSettings(repair={"lr": 1e-4, "margin": 2.0, "augment": "pgd"}, augment_eps_scale=2.0,
                                warps=((0.9, 1.0), (1.1, 1.0))),
}
PAPER_SETTINGS = CaseSettings(repair={})
"""The plain paper loop (the spec's repair defaults: no margin, no augmentation, lr 1e-3): the baseline."""
QUICK_REPAIR = {"outer_iterations": 3, "epochs": 2}
