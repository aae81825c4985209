"""Wiring: s -> a = pi(s) -> z = f(predictor_input(s, a)) -> joint vector x = [s, a, z]."""

from __future__ import annotations

import torch
from torch import nn

from sarpdsl.errors import ShapeError
from sarpdsl.ir import Layout

__all__ = ["joint_forward", "check_models"]


def _io_dims(model: nn.Module) -> tuple[int | None, int | None]:
    linears = [m for m in model.modules() if isinstance(m, nn.Linear)]
    if not linears:
        return None, None
    return linears[0].in_features, linears[-1].out_features


def check_models(layout: Layout, policy: nn.Module, predictor: nn.Module | None) -> None:
    """Check the models' input/output sizes against the spec's declarations; name both shapes."""
    pin, pout = _io_dims(policy)
    if pin is not None and pin != layout.state.size:
        raise ShapeError(
            f"policy takes input of shape (N, {pin}), but state `{layout.state.name}`{layout.state.shape_str()} "
            f"declared at {layout.state.span} has shape (N, {layout.state.size})"
        )
    if pout is not None and pout != layout.action.size:
        raise ShapeError(
            f"policy returns shape (N, {pout}), but action `{layout.action.name}`{layout.action.shape_str()} "
            f"declared at {layout.action.span} has shape (N, {layout.action.size})"
        )
    if layout.feature is None:
        if predictor is not None:
            raise ShapeError("a predictive model was given, but the spec declares no feature tensor or predictor input")
        return
    if predictor is None:
        raise ShapeError(f"the spec declares a predictive model at {layout.predictor_span}, but none was given")
    fin, fout = _io_dims(predictor)
    if fin is not None and fin != layout.predictor_in_dim:
        raise ShapeError(
            f"predictor takes input of shape (N, {fin}), but the predictor input declared at "
            f"{layout.predictor_span} has shape (N, {layout.predictor_in_dim})"
        )
    if fout is not None and fout != layout.feature.size:
        raise ShapeError(
            f"predictor returns shape (N, {fout}), but feature `{layout.feature.name}`{layout.feature.shape_str()} "
            f"declared at {layout.feature.span} has shape (N, {layout.feature.size})"
        )


def joint_forward(layout: Layout, policy: nn.Module, predictor: nn.Module | None, s_flat: torch.Tensor) -> torch.Tensor:
    """s_flat: (N, Ds) -> joint vector x: (N, Ds + Da + Dz). Differentiable w.r.t. policy parameters."""
    layout.check_batch("state batch", s_flat, layout.state)
    a = policy(s_flat)
    z = predictor(layout.predictor_inputs(s_flat, a)) if layout.feature is not None and predictor is not None else None
    return layout.joint(s_flat, a, z)
