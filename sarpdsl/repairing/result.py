"""What `repair` returns: `RepairResult` (the repaired policy, its history, metrics and per-constraint
SafetyCheck), and the JSON conversion its reports use."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.networks.models import model_hash
from sarpdsl.repairing.penalty import CompiledPenalty

__all__ = ["RepairResult"]


@dataclass
class RepairResult:
    """The outcome of `repair`.

    ``policy`` is the repaired copy (the best iterate: fewest violating samples, then fewest
    samples short of the stopping margin, then lowest loss); ``original_policy`` the untouched input.
    ``safe`` is the SafetyCheck of ``policy`` on the whole repair set: every residual <=
    ``tolerance``. ``margin_reached``: every residual <= tolerance - margin; ``achieved_margin`` =
    tolerance - max residual (>= 0 iff safe). ``history`` has one dict per outer iteration (keys:
    iteration, epochs, loss, penalty, violations, violating_scalars, margin_violations,
    stop_violations, achieved_margin, max_residual, lambda_max, lambda_mean, mu, time, safe,
    margin_reached, margin_violations_by); ``mu`` and ``lambda_*`` are the values used during that iteration.
    ``margin`` is the repair-wide margin; ``per_constraint[name]`` = {margin, weight, unit,
    violations (samples with residual > tolerance), margin_violations (samples short of this
    constraint's margin), max_residual, achieved_margin (tolerance - max residual, in the
    constraint's unit), margin_reached} for each repair constraint, on the returned policy.
    ``margin_reached`` is True iff every constraint reached its own margin.
    """

    policy: nn.Sequential
    original_policy: nn.Module
    history: list[dict[str, Any]]
    metrics: dict[str, Any]
    config: dict[str, Any]
    safe: bool
    interrupted: bool
    method: str
    tolerance: float
    margin: float
    margin_reached: bool
    stop_reason: str
    best_iteration: int
    violations_before: int
    violations_after: int
    max_residual_after: float | None
    achieved_margin: float | None = None
    lambdas: dict[str, list[float]] = field(default_factory=dict)
    mu: float = 0.0
    elapsed: float = 0.0
    cpu_time: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    per_constraint: dict[str, dict[str, Any]] = field(default_factory=dict)

    def margins_not_reached(self) -> list[str]:
        """Names of the constraints whose repair margin was not reached on the repair set."""
        return [n for n, d in self.per_constraint.items() if not d["margin_reached"]]

    def to_dict(self) -> dict[str, Any]:
        """Everything but the models, JSON-able (with the models' sha256 hashes)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("policy", "original_policy")}
        out["policy_hash"] = model_hash(self.policy)
        try:
            out["original_policy_hash"] = model_hash(self.original_policy)
        except Exception:  # a non-Sequential original cannot be hashed by architecture
            out["original_policy_hash"] = None
        return _jsonable(out)

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray | torch.Tensor):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def _per_constraint_report(pen: CompiledPenalty, r: torch.Tensor, tol: float) -> dict[str, dict[str, Any]]:
    """r: (N, C_total) residuals of the returned policy -> the per-constraint SafetyCheck."""
    assert pen.margins is not None
    out: dict[str, dict[str, Any]] = {}
    for c in pen.constraints:
        sl = pen.slices[c.name]
        rc = r[:, sl]
        m = float(pen.margins[sl][0]) if rc.shape[1] else 0.0
        mx = float(rc.max()) if rc.numel() else None
        short = int((rc + m > tol).any(dim=1).sum()) if rc.numel() else 0
        out[c.name] = {
            "margin": m, "weight": float(pen.weights[sl][0]) if rc.shape[1] else float(c.weight), "unit": c.unit,
            "violations": int((rc > tol).any(dim=1).sum()) if rc.numel() else 0, "margin_violations": short,
            "max_residual": mx, "achieved_margin": None if mx is None else tol - mx, "margin_reached": short == 0,
        }
    return out
