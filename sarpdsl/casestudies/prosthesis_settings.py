"""How the prosthesis case study repairs each case: the repair options and repair-set recipe.

Kept apart from `sarpdsl.casestudies.prosthesis` so that the settings (the result of the
generalisation study in ``benchmarks/bench_repair_generalization.py``) can be tuned on their own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["CaseSettings", "DEFAULT_SETTINGS", "QUICK_REPAIR"]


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


DEFAULT_SETTINGS: dict[str, CaseSettings] = {
    "pressure_full": CaseSettings(repair={"margin": 3.0, "augment": "pgd"}, augment_eps_scale=2.0),
    "pressure_partial": CaseSettings(repair={"margin": 3.0, "augment": "pgd"}, augment_eps_scale=2.0),
    "action_rate": CaseSettings(repair={"margin": 1.0, "augment": "pgd"}, augment_eps_scale=2.0),
}
QUICK_REPAIR = {"outer_iterations": 3, "epochs": 2}
