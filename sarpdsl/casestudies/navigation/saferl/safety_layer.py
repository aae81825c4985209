"""Dalal et al.'s (2018) safety layer for one constraint, over the navigation CMDP.

Model: the constraint value after an action, c(s') with c = COLLISION_RANGE - min ray (m), is
linearised in the action, ``c(s') ~ c(s) + g(s)·a``, with ``g``: s (N, 14) -> (N, 2) a small MLP
fitted offline on the wander data (the collision predictor's samples, as the paper pre-trains the
safety layer), by least squares on ``c(s') - c(s)``.

Projection (closed form of ``min ||a* - a||^2  s.t.  c(s) + g(s)·a* <= C``):

    a* = a - max(0, (g·a + c(s) - C) / (g·g)) g

so the linearised constraint holds exactly at a* whenever it was violated at a (and a* = a
otherwise). ``C = -margin``: keep the predicted min ray ``margin`` above 0.3 m. The environment
clips a* to the action box afterwards, which can undo part of the correction (the v >= 0 bound).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.navigation.env import ACT_DIM, COLLISION_RANGE, N_RAYS, OBS_DIM
from sarpdsl.errors import ShapeError

__all__ = ["SafetyLayer", "project", "fit_safety_layer"]

_RAYS = slice(4, 4 + N_RAYS)


def project(actions: torch.Tensor, g: torch.Tensor, c: torch.Tensor, limit: float | torch.Tensor) -> torch.Tensor:
    """Closed-form safety projection. actions (N, 2), g (N, 2), c (N,) -> a* (N, 2) with c + g·a* <= limit."""
    if actions.shape != g.shape or actions.ndim != 2 or c.shape != actions.shape[:1]:
        raise ShapeError(f"project needs actions (N, A), g (N, A), c (N,); got {tuple(actions.shape)}, "
                         f"{tuple(g.shape)}, {tuple(c.shape)}")
    excess = (g * actions).sum(dim=1) + c - limit
    gg = (g * g).sum(dim=1).clamp_min(1e-12)
    mult = torch.clamp(excess / gg, min=0.0)
    return actions - mult[:, None] * g


class SafetyLayer(nn.Module):
    """g(s) and the projection: ``forward(states (N, 14), actions (N, 2)) -> safe actions (N, 2)``.

    ``g_net``: 14 -> hidden ReLU -> 2, input normalisation held in buffers; ``margin`` (m): the
    projection's limit is C = -margin on c = COLLISION_RANGE - min observed ray.
    """

    x_mean: torch.Tensor
    x_std: torch.Tensor

    def __init__(self, hidden: int = 64, margin: float = 0.05) -> None:
        super().__init__()
        self.g_net = nn.Sequential(nn.Linear(OBS_DIM, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                   nn.Linear(hidden, ACT_DIM))
        self.register_buffer("x_mean", torch.zeros(OBS_DIM))
        self.register_buffer("x_std", torch.ones(OBS_DIM))
        self.margin = float(margin)

    def g(self, states: torch.Tensor) -> torch.Tensor:
        """(N, 14) -> (N, 2) sensitivity of the constraint to the action."""
        return self.g_net((states - self.x_mean) / self.x_std)

    @staticmethod
    def constraint(states: torch.Tensor) -> torch.Tensor:
        """(N, 14) -> (N,) c(s) = COLLISION_RANGE - min observed ray (m)."""
        return COLLISION_RANGE - states[:, _RAYS].min(dim=1).values

    def forward(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return project(actions, self.g(states), self.constraint(states), -self.margin)

    @torch.no_grad()
    def project_numpy(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """numpy form of forward: states (N, 14), actions (N, 2) -> (N, 2) float64."""
        s = torch.as_tensor(np.asarray(states, dtype=np.float32))
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32))
        return self.forward(s, a).double().numpy()


def fit_safety_layer(states: np.ndarray, actions: np.ndarray, min_ray_next: np.ndarray, *, seed: int,
                     near: float = 1.0, epochs: int = 30, hidden: int = 64, margin: float = 0.05,
                     batch: int = 512, lr: float = 1e-3) -> tuple[SafetyLayer, dict[str, Any]]:
    """Fit g on transitions (states (N, 14), actions (N, 2), true min ray after the step (N,)).

    Only samples whose observed min ray is below ``near`` m are used (farther away no action within
    one 0.1 s step changes whether the constraint binds; those samples would dominate the fit).
    -> (layer, info: samples used, holdout MSE of the linear model and of the constant model c(s') = c(s)).
    """
    s = np.asarray(states, dtype=np.float32)
    a = np.asarray(actions, dtype=np.float32)
    r_next = np.asarray(min_ray_next, dtype=np.float32).reshape(-1)
    if s.ndim != 2 or s.shape[1] != OBS_DIM or a.shape != (s.shape[0], ACT_DIM) or r_next.shape != (s.shape[0],):
        raise ShapeError(f"fit_safety_layer needs states (N, {OBS_DIM}), actions (N, {ACT_DIM}), min_ray_next (N,); "
                         f"got {s.shape}, {a.shape}, {r_next.shape}")
    keep = s[:, _RAYS].min(axis=1) < near
    s, a, r_next = s[keep], a[keep], r_next[keep]
    delta = (COLLISION_RANGE - r_next) - (COLLISION_RANGE - s[:, _RAYS].min(axis=1))  # c(s') - c(s)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    layer = SafetyLayer(hidden=hidden, margin=margin)
    layer.x_mean.copy_(torch.as_tensor(s.mean(axis=0)))
    layer.x_std.copy_(torch.as_tensor(s.std(axis=0) + 1e-6))
    n = s.shape[0]
    perm = torch.randperm(n, generator=gen)
    n_hold = max(1, n // 10)
    hold, train = perm[:n_hold], perm[n_hold:]
    st, at, dt = torch.as_tensor(s), torch.as_tensor(a), torch.as_tensor(delta)
    opt = torch.optim.Adam(layer.parameters(), lr=lr)
    for _ in range(epochs):
        order = train[torch.randperm(train.numel(), generator=gen)]
        for i in range(0, order.numel(), batch):
            b = order[i : i + batch]
            pred = (layer.g(st[b]) * at[b]).sum(dim=1)
            loss = ((pred - dt[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = (layer.g(st[hold]) * at[hold]).sum(dim=1)
        mse = float(((pred - dt[hold]) ** 2).mean())
        mse0 = float((dt[hold] ** 2).mean())
    layer.eval()
    return layer, {"samples": int(n), "near_m": near, "holdout_mse": mse, "holdout_mse_constant_model": mse0,
                   "holdout_r2": 1.0 - mse / max(mse0, 1e-12), "epochs": epochs, "hidden": hidden, "margin_m": margin,
                   "seed": seed}
