"""Penalty compiler: a spec's constraints -> one vectorised torch function of the joint vector.

Every IR `Constraint` has a residual expression of shape (K_c,) that holds iff it is <= 0
(``==`` residuals are already ``|q - b| - tol``). The compiled penalty concatenates the
residuals of all constraints in spec order into one (N, C_total) tensor,
``C_total = sum_c K_c``, and the violation is ``relu(residual + margin)``.

Everything is evaluated by the IR atoms' own ``evaluate`` methods (index_select, adds,
abs, reductions), so there is no Python loop over samples or time steps; the only loop is
over the handful of constraints. Gradients flow to the policy through
``x = joint_forward(layout, policy, predictor, s)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from sarpdsl.errors import RepairError
from sarpdsl.ir import Constraint, SpecIR
from sarpdsl.networks.compose import joint_forward

__all__ = ["CompiledPenalty", "compile_penalty"]


@dataclass(frozen=True, eq=False)
class CompiledPenalty:
    """The residuals of a fixed list of constraints, as one (N, C_total) tensor.

    ``slices[name]`` is the column range of constraint ``name``; ``weights`` (C_total,) holds
    each column's constraint weight; ``labels[j]`` names column j (``"pressure_limit[t=3, sensor=2]"``).
    """

    constraints: tuple[Constraint, ...]
    slices: Mapping[str, slice]
    weights: torch.Tensor
    labels: tuple[str, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.constraints)

    @property
    def total(self) -> int:
        """C_total: the number of scalar residuals per sample."""
        return int(self.weights.numel())

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        """x: (N, D) joint vector -> (N, C_total) residuals; a column holds iff its entry is <= 0."""
        parts = [c.residual.evaluate(x).reshape(x.shape[0], c.count) for c in self.constraints]
        return torch.cat(parts, dim=1)

    def violations(self, x: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
        """x: (N, D) -> (N, C_total) nonnegative violations ``relu(residual + margin)``."""
        return torch.relu(self.residuals(x) + margin)

    def split(self, t: torch.Tensor) -> dict[str, torch.Tensor]:
        """(N, C_total) -> {constraint name: (N, K_c)} views."""
        return {name: t[:, sl] for name, sl in self.slices.items()}

    def state_residuals(
        self, spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, s: torch.Tensor
    ) -> torch.Tensor:
        """s: (N, Ds) states -> (N, C_total) residuals of ``x = [s, π(s), f(s, π(s))]``.

        Differentiable w.r.t. the policy's parameters (and the states).
        """
        return self.residuals(joint_forward(spec.layout, policy, predictor, s))


def compile_penalty(
    spec: SpecIR, *, names: Sequence[str] | None = None, include_monitors: bool = False
) -> CompiledPenalty:
    """Compile the spec's repair constraints (optionally also monitors, or only ``names``)."""
    pool = (*spec.constraints, *spec.monitors) if include_monitors or names is not None else spec.constraints
    if names is not None:
        by_name = {c.name: c for c in pool}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise RepairError(f"unknown constraint(s) {missing}; the spec defines {sorted(by_name)}")
        chosen = tuple(by_name[n] for n in names)
    else:
        chosen = tuple(pool)
    slices: dict[str, slice] = {}
    weights: list[torch.Tensor] = []
    labels: list[str] = []
    start = 0
    for c in chosen:
        if c.name in slices:
            raise RepairError(f"constraint name `{c.name}` appears twice")
        slices[c.name] = slice(start, start + c.count)
        start += c.count
        weights.append(torch.full((c.count,), float(c.weight)))
        if c.labels and len(c.labels) == c.count:
            labels.extend(f"{c.name}[{lab}]" for lab in c.labels)
        else:
            labels.extend(f"{c.name}[{k}]" if c.count > 1 else c.name for k in range(c.count))
    w = torch.cat(weights) if weights else torch.zeros(0)
    return CompiledPenalty(constraints=chosen, slices=slices, weights=w, labels=tuple(labels))
