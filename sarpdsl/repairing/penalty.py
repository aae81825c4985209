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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from difflib import get_close_matches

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
    ``margins`` (C_total,) holds each column's repair margin (in the constraint's unit) when the
    penalty was compiled with a ``default_margin``; None otherwise.
    """

    constraints: tuple[Constraint, ...]
    slices: Mapping[str, slice]
    weights: torch.Tensor
    labels: tuple[str, ...]
    margins: torch.Tensor | None = None

    def by_constraint(self, column_values: torch.Tensor) -> dict[str, float]:
        """(C_total,) per-column values that are constant per constraint -> {constraint name: value}."""
        return {name: float(column_values[sl][0]) if sl.stop > sl.start else 0.0 for name, sl in self.slices.items()}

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

    def violations(self, x: torch.Tensor, margin: float | torch.Tensor = 0.0) -> torch.Tensor:
        """x: (N, D) -> (N, C_total) nonnegative violations ``relu(residual + margin)`` (margin: scalar or (C_total,))."""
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


def per_constraint_values(chosen: Sequence[Constraint], values: Mapping[str, float] | None, what: str,
                    positive: bool) -> dict[str, float]:
    """{declaration or constraint name: value} -> {constraint name: value}; a full name (``speed.2``)
    wins over its declaration's (``speed``). Unknown names raise one `RepairError` with a near miss."""
    if not values:
        return {}
    names = [c.name for c in chosen]
    decls = {n.split(".", 1)[0] for n in names}
    out: dict[str, float] = {}
    for key, raw in values.items():
        key = str(key)
        if key not in names and key not in decls:
            pool = sorted({*names, *decls})
            close = get_close_matches(key, pool, n=1)
            hint = f"; did you mean `{close[0]}`?" if close else f" (constraints: {', '.join(pool)})"
            raise RepairError(f"{what}: unknown constraint `{key}`{hint}")
        try:
            v = float(raw)
        except (TypeError, ValueError) as exc:
            raise RepairError(f"{what}[{key!r}] must be a number, got {raw!r}") from exc
        if not math.isfinite(v) or (v <= 0 if positive else v < 0):
            raise RepairError(f"{what}[{key!r}] = {v!r} is invalid: it must be finite and {'> 0' if positive else '>= 0'}")
    for n in names:
        decl = n.split(".", 1)[0]
        if n in values:
            out[n] = float(values[n])
        elif decl in values:
            out[n] = float(values[decl])
    return out


def compile_penalty(
    spec: SpecIR,
    *,
    names: Sequence[str] | None = None,
    include_monitors: bool = False,
    default_margin: float | None = None,
    margins: Mapping[str, float] | None = None,
    weights: Mapping[str, float] | None = None,
) -> CompiledPenalty:
    """Compile the spec's repair constraints (optionally also monitors, or only ``names``).

    ``weights``: {constraint or declaration name: weight > 0}, overriding the spec's weights.
    ``default_margin`` (>= 0, the repair-wide margin): also build the per-column repair margins,
    each constraint's from ``margins`` (same keys, values >= 0, in the constraint's unit), else its
    spec ``margin NAME = ...``, else ``default_margin``. Unknown names raise `RepairError`.
    """
    pool = (*spec.constraints, *spec.monitors) if include_monitors or names is not None else spec.constraints
    if names is not None:
        by_name = {c.name: c for c in pool}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise RepairError(f"unknown constraint(s) {missing}; the spec defines {sorted(by_name)}")
        chosen = tuple(by_name[n] for n in names)
    else:
        chosen = tuple(pool)
    weight_of = per_constraint_values(chosen, weights, "weights", positive=True)
    margin_of = per_constraint_values(chosen, margins, "margins", positive=False)
    if margins and default_margin is None:
        raise RepairError("per-constraint margins need the repair-wide default margin")
    slices: dict[str, slice] = {}
    weight_cols: list[torch.Tensor] = []
    margin_cols: list[torch.Tensor] = []
    labels: list[str] = []
    start = 0
    for c in chosen:
        if c.name in slices:
            raise RepairError(f"constraint name `{c.name}` appears twice")
        slices[c.name] = slice(start, start + c.count)
        start += c.count
        weight_cols.append(torch.full((c.count,), weight_of.get(c.name, float(c.weight)), dtype=torch.float64))
        if default_margin is not None:
            m = margin_of.get(c.name, c.repair_margin if c.repair_margin is not None else float(default_margin))
            margin_cols.append(torch.full((c.count,), float(m), dtype=torch.float64))
        if c.labels and len(c.labels) == c.count:
            labels.extend(f"{c.name}[{lab}]" for lab in c.labels)
        else:
            labels.extend(f"{c.name}[{k}]" if c.count > 1 else c.name for k in range(c.count))
    w = torch.cat(weight_cols) if weight_cols else torch.zeros(0, dtype=torch.float64)
    mv = None if default_margin is None else (torch.cat(margin_cols) if margin_cols else torch.zeros(0, dtype=torch.float64))
    return CompiledPenalty(constraints=chosen, slices=slices, weights=w, labels=tuple(labels), margins=mv)
