"""Sound bounds on the *values* a float32 (or float64) ReLU policy computes, and the residual bounds they give.

The error budgets of `fperror` bound |computed - exact| and add it to an exact-arithmetic bound. A
guard layer defeats that near its bounds: its box clip ``h - relu((h - l) - relu(x - l))`` keeps the
computed plan inside [l, h] whatever the error of x, but the budget of its running sums still
counts that error. This module bounds the computed values directly, by interval propagation in
which each affine map's interval is widened by its own rounding (any summation order, FMA or not):

    fl(W x + b) in [lo_e - rho, hi_e + rho],  rho = gamma_{k+1} (|W| mag(x) + |b|) + (k+1) eta,

(k the row's number of nonzero weights: a zero weight contributes an exact 0 to any summation),

with [lo_e, hi_e] the exact interval of W x + b over the input interval, plus one exact rule: when
every product w_ij x_j of a row is <= 0 on the interval (w_ij = 0 counts), the computed row is
<= b_i exactly, because rounding is monotone and b_i is representable: every partial sum that
contains b_i stays <= b_i and every other partial sum stays <= 0. Likewise >= b_i when every
product is >= 0. ReLU is exact. So the clip's last two maps give ``relu((h - l) - r) <= h - l``
and ``h - relu(.) <= h`` with no widening, and the lower bound loses only the rounding of one
subtraction: the computed plan stays within about 1e-5 of [l, h].

Every interval contains both the exact and the computed value (the widening only grows it), so a
residual bound from it holds for the exact model and for the model run in the covered precision.
Only affine and ReLU steps have a rule, and only while no bound exceeds the float32 range;
`policy_value_bounds` returns None otherwise.
Shapes: boxes (B, Ds) float64; bounds (B, n) float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from sarpdsl.certification.compiler import ACT_RELU
from sarpdsl.certification.fperror_interval import (
    ETA32,
    ETA64,
    FLOAT32_SAFE_MAX,
    U32,
    U64,
    _Affine,
    _mm,
    _Step,
    gamma,
    residual_columns,
)
from sarpdsl.ir import Constraint, Layout
from sarpdsl.ir.affine import affine_in_action

__all__ = ["ValueBounds", "policy_value_bounds", "action_affine_residuals", "residual_value_upper"]

# float64 evaluation of the interval products: sums of up to n terms, rounded outwards by this
# relative amount of the magnitude sum (>> n 2^-53 for the widths here)
_F64_REL = 1e-12


@dataclass(frozen=True)
class _ValueAffine:
    """One affine step with what the value rule needs of its weights, computed once."""

    aff: _Affine
    wpos: torch.Tensor  # max(W, 0).T (n, m)
    wneg: torch.Tensor  # min(W, 0).T (n, m)
    g: np.ndarray  # (m,) gamma_{k+1} of each row, k its nonzero weights
    eta_k: np.ndarray  # (m,) (k + 1) eta


class ValueBounds:
    """Sound value bounds of one plain ReLU model in float32 (or float64) inference (module docstring);
    `of` returns None when the model has a step without a value rule."""

    def __init__(self, steps: list[_ValueAffine | None], float32: bool) -> None:
        self.steps = steps  # None: a ReLU
        self.float32 = float32

    @staticmethod
    def of(steps: list[_Step], float32: bool = True) -> ValueBounds | None:
        u, eta = (U32, ETA32) if float32 else (U64, ETA64)
        out: list[_ValueAffine | None] = []
        for st in steps:
            if st.affine is not None:
                aff = st.affine
                # a row with k nonzero weights sums k products and the bias: gamma_{k+1}, not gamma_{n+1}
                k = (aff.wt != 0.0).sum(dim=0).numpy()  # (m,)
                out.append(_ValueAffine(aff, aff.wt.clamp(min=0.0), aff.wt.clamp(max=0.0),
                                        np.array([gamma(int(ki) + 1, u) for ki in k]), (k + 1) * eta))
            elif st.code == ACT_RELU:
                out.append(None)
            else:
                return None
        return ValueBounds(out, float32)

    def __call__(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) (B, Da) bounding every value the model computes on the boxes (B, Ds) (the state
        rounded to the covered precision first), or None where float32 may overflow."""
        u, eta = (U32, ETA32) if self.float32 else (U64, ETA64)
        mag_s = np.maximum(np.abs(lower), np.abs(upper))
        lo, hi = lower - (u * mag_s + eta), upper + (u * mag_s + eta)  # the state's own rounding
        for st in self.steps:
            if st is None:  # ReLU is exact
                lo, hi = np.maximum(lo, 0.0), np.maximum(hi, 0.0)
            else:
                aff = st.aff
                lo_e = _mm(lo, st.wpos) + _mm(hi, st.wneg) + aff.bias
                hi_e = _mm(hi, st.wpos) + _mm(lo, st.wneg) + aff.bias
                msum = _mm(np.maximum(np.abs(lo), np.abs(hi)), aff.wabst) + aff.babs
                rho = st.g * msum + st.eta_k + _F64_REL * msum
                # every product <= 0 on the box (exactly 0 where w = 0): the computed row is <= b
                up_pos = _mm(np.maximum(hi, 0.0), st.wpos) + _mm(np.minimum(lo, 0.0), st.wneg)
                lo_neg = _mm(np.minimum(lo, 0.0), st.wpos) + _mm(np.maximum(hi, 0.0), st.wneg)
                new_hi = np.where(up_pos == 0.0, np.minimum(hi_e + rho, aff.bias), hi_e + rho)
                new_lo = np.where(lo_neg == 0.0, np.maximum(lo_e - rho, aff.bias), lo_e - rho)
                lo, hi = new_lo, new_hi
            if self.float32 and not float(np.maximum(np.abs(lo), np.abs(hi)).max(initial=0.0)) <= FLOAT32_SAFE_MAX:
                return None  # float32 may overflow (0 * inf is no longer 0): no rule
        return lo, hi


def policy_value_bounds(steps: list[_Step], lower: np.ndarray, upper: np.ndarray,
                        float32: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """`ValueBounds` of ``steps`` on the boxes (B, Ds), in one call: (lo, hi) (B, Da), or None when a
    step is neither affine nor ReLU (or float32 may overflow)."""
    vb = ValueBounds.of(steps, float32)
    return None if vb is None else vb(lower, upper)


def action_affine_residuals(layout: Layout, constraints: Sequence[Constraint]) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """The residual rows that are an affine map of the action alone, ``r = c0 + G a``:
    -> [(first residual column, c0 (K,), G (K, Da))], columns in the order of ``constraints``."""
    out: list[tuple[int, np.ndarray, np.ndarray]] = []
    for (col, k), c in zip(residual_columns(constraints), constraints):
        aff = affine_in_action(c.residual, layout)
        if aff is not None and aff[1].shape[0] == k:
            out.append((col, aff[0], aff[1]))
    return out


def residual_value_upper(rows: list[tuple[int, np.ndarray, np.ndarray]], a_lo: np.ndarray, a_hi: np.ndarray,
                         n_rows: int) -> np.ndarray:
    """(B, R) upper bounds on the residuals of ``rows`` for every action in [a_lo, a_hi] (B, Da);
    +inf in the other columns. The residual is a mathematical function of the action, evaluated
    exactly; the float64 products here are rounded outwards (and cover `affine_in_action`'s
    numerical fit, checked to 1e-9)."""
    out = np.full((a_lo.shape[0], n_rows), np.inf)
    mag = np.maximum(np.abs(a_lo), np.abs(a_hi))
    for col, c0, gm in rows:
        gp, gn = np.maximum(gm, 0.0), np.minimum(gm, 0.0)
        ub = c0[None, :] + a_hi @ gp.T + a_lo @ gn.T
        scale = np.abs(c0)[None, :] + mag @ np.abs(gm).T + 1.0
        out[:, col : col + gm.shape[0]] = ub + 1e-8 * scale
    return out
