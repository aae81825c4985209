"""The checked, lowered spec: what every later stage consumes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import torch

from sarpdsl.ir.constraint import Constraint
from sarpdsl.ir.domain import CertifyDomain
from sarpdsl.ir.layout import Layout, SignalInfo

__all__ = ["RepairOptions", "SpecIR"]


@dataclass(frozen=True)
class RepairOptions:
    """Repair options a spec may set in its ``repair { ... }`` block (any field name below).

    Paper defaults: mu0 = 5, beta = 5, eta = 0.001.
    """

    mu0: float = 5.0  # initial penalty weight
    beta: float = 5.0  # penalty growth factor per outer iteration
    eta: float = 0.001  # dual ascent step for the multipliers
    mu_max: float = 1e4  # cap on the penalty weight
    epochs: int = 10  # epochs per outer iteration
    outer_iterations: int = 30  # maximum outer (multiplier/penalty) iterations
    lr: float = 1e-3
    batch: int = 128
    tolerance: float = 0.0  # SafetyCheck accepts residual <= tolerance
    margin: float = 0.0  # repair aims for residual <= -margin (safety margin)
    time_budget: float = 0.0  # seconds; 0 means no limit

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True, eq=False)
class SpecIR:
    path: str
    source: str
    layout: Layout
    signals: Mapping[str, SignalInfo]
    constants: Mapping[str, float]
    constraints: tuple[Constraint, ...]  # role "repair": enforced by repair, proved by certify
    monitors: tuple[Constraint, ...] = ()  # role "monitor": evaluation-only predicates
    domains: tuple[CertifyDomain, ...] = ()
    options: RepairOptions = field(default_factory=RepairOptions)

    @property
    def has_predictor(self) -> bool:
        return self.layout.has_predictor

    def constraint(self, name: str) -> Constraint:
        for c in (*self.constraints, *self.monitors):
            if c.name == name:
                return c
        raise KeyError(name)

    def violations(self, x: torch.Tensor, *, monitors: bool = False) -> dict[str, torch.Tensor]:
        """x: (N, D) joint vector -> {constraint name: (N, K_c) violations relu(residual)}."""
        cs = self.monitors if monitors else self.constraints
        return {c.name: c.violation(x) for c in cs}
