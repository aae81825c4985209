"""Which IR expressions are affine in the action alone (shared by the guard layer, the
feasibility ceiling and the float32 error budget)."""

from __future__ import annotations

import numpy as np
import torch

from sarpdsl.ir.base import Expr
from sarpdsl.ir.gather import Gather
from sarpdsl.ir.layout import Layout

__all__ = ["reads", "affine_in_action"]


def reads(e: Expr) -> np.ndarray:
    """The sorted flat joint-vector positions (M,) that ``e`` reads."""
    idx = [n.index.reshape(-1) for n in e.walk() if isinstance(n, Gather)]
    return np.unique(np.concatenate(idx)) if idx else np.zeros(0, dtype=np.int64)


def affine_in_action(e: Expr, layout: Layout) -> tuple[np.ndarray, np.ndarray] | None:
    """An expression of shape (K,) that reads only the action -> (c0 (K,), G (K, Da)) with
    ``e(x) = c0 + G a`` if it is affine in the flat action a, else None (checked numerically on
    the unit vectors and 4 random points, in float64)."""
    da, off = layout.action.size, layout.action_offset
    if len(e.shape) != 1:
        return None
    r = reads(e)
    if r.size == 0 or r.min() < off or r.max() >= off + da:
        return None
    x = torch.zeros((da + 1 + 4, layout.joint_dim), dtype=torch.float64)
    x[1 : da + 1, off : off + da] = torch.eye(da, dtype=torch.float64)
    g = torch.Generator().manual_seed(1234)
    x[da + 1 :, off : off + da] = torch.randn((4, da), generator=g, dtype=torch.float64) * 10.0
    v = e.evaluate(x).reshape(x.shape[0], -1)
    c0 = v[0]
    gmat = (v[1 : da + 1] - c0).T  # (K, Da)
    pred = c0 + x[da + 1 :, off : off + da] @ gmat.T
    if not torch.allclose(pred, v[da + 1 :], rtol=1e-9, atol=1e-9 * (1.0 + float(v.abs().max()))):
        return None
    return c0.numpy(), gmat.numpy()
