"""Guard-tail proofs: action constraints that hold for *every* input because the policy ends in a
clip network (the exact guard layer of `sarpdsl.repairing.guard_layer`, or any tail of that shape),
proved from the tail's own weights in the models' float arithmetic.

A bound engine sees the guard layer as more ReLUs; where the clips are unstable its relaxation, and
the rounding it must carry through the whole network, can leave ``|Δa| <= r`` UNKNOWN although the
layer enforces it by construction. This module proves such constraints from the tail alone, for any
finite values entering it. Only the weights that run are read (the float32 copies under float32
semantics), nothing is assumed about how they were built, and a tail of another shape gets no proof
(the constraint then goes to the bound engine as before).

**The tail.** The policy's last modules are ``ReLU, A, ReLU, B`` (*no box stage*) or
``ReLU, A, ReLU, B, ReLU, C, ReLU, D`` (*box stage*), preceded by any Linear, with:

* stage two ``s = relu(A u + α)`` on ``u = relu(.) >= 0``: a row of ``A`` with no positive entry gives
  ``s_k`` in ``[0, max(0, α_k)]`` *in float arithmetic*: the products are <= 0 and rounding is monotone,
  so no partial sum exceeds ``α_k``. Other rows give no bound (and no proof through them);
* ``p = B s + β`` (Dp,): for rows j, j' the exact range of ``p_j - p_j'`` over the box of ``s`` is an
  interval sum, and the float result differs from the exact one by at most
  ``D_j = γ_{n_j+1} (Σ_k |B_jk| s̄_k + |β_j|) + n_j η`` (``n_j`` non-zeros, ``η`` the underflow unit);
* box stage: ``w = relu(C relu(p) + γ)`` and ``a = D w + δ`` where each row of ``D`` is ``-1`` at one unit
  ``w_i`` whose row of ``C`` is ``-1`` at one ``p_j``: ``a_t = f_t(p_j) = (δ_t - γ_i) + clip(p_j, 0, γ_i)``,
  monotone and 1-Lipschitz, computed with at most ``E_t = γ_2 (γ_i + |δ_t| + γ_i)`` of rounding;
  without it, ``a_t = p_t``.

Then every entry lies in ``[δ_t - γ_i - E_t, δ_t + E_t]`` whatever ``p`` is, and for two entries
``f_t(p) - f_t'(p')`` lies in ``(δ_t - γ_i) - (δ_t' - γ_i') + [min(0, L) - |γ_i - γ_i'|, max(0, U) + |γ_i - γ_i'|]``
with ``[L, U]`` the range of ``p_j - p_j'`` widened by ``D_j + D_j'`` (the clip cannot widen a difference).
The interval sums are exact (rationals). A constraint is covered when every row of its polyhedral
form ``G a <= h`` (`guard_layer.constraint_rows`) reads one entry or the difference of two.

**Finite inputs.** The argument needs the tail's inputs finite (``0 · inf`` is NaN): on each root box
a magnitude bound ``|x| <= (|W| |x| + |b|)(1 + γ_{n+1}) + n η`` per Linear must stay below 1e30 (float32
overflows at 3.4e38). Boxes where it does not are left to the bound engine.

**Box-dependent proofs** (``guard-tail-box``). A stage-two unit that reads its input with a positive weight
(the chain head of a series without a box bound) is unbounded for arbitrary inputs, and so is the rounding
of every running sum through it: in float32 a rate-only layer can break its rate on huge inputs. Given a
bound ``U`` on the tail's input over the certified boxes (`tail_input_magnitude`, the magnitude bound above),
such a unit lies in ``[0, (|A| U + |α|)(1 + γ_{n+1}) + n η]``, and the constraints that need it are proved for
those boxes only.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.certificate import GUARD_TAIL_BOX_METHOD, GUARD_TAIL_METHOD
from sarpdsl.certification.fperror_interval import gamma, underflow_eta
from sarpdsl.ir import Constraint, Layout
from sarpdsl.repairing.guard_layer import constraint_rows

__all__ = ["TailProof", "guard_tail_proof", "finite_boxes", "tail_input_magnitude", "GUARD_TAIL_METHOD",
           "GUARD_TAIL_BOX_METHOD"]


FINITE_LIMIT = 1e30  # magnitude bound below which float32 (max 3.4e38) cannot overflow in the next layer


@dataclass(frozen=True)
class TailProof:
    """Proven bounds of one constraint from the policy's tail: ``bound`` >= max over its rows of
    ``G a - h`` (the oriented residual) for every finite input (``box_dependent``: for every input of the
    boxes whose tail-input magnitude was given); ``rows`` the number of rows."""

    constraint: str
    bound: float
    rows: int
    box_stage: bool
    box_dependent: bool = False  # True: needs the magnitude of the tail's input on the certified boxes

    @property
    def method(self) -> str:
        return GUARD_TAIL_BOX_METHOD if self.box_dependent else GUARD_TAIL_METHOD

    def to_json(self) -> dict[str, Any]:
        return {"constraint": self.constraint, "bound": self.bound, "rows": self.rows, "box_stage": self.box_stage,
                "box_dependent": self.box_dependent}


def _linear(m: nn.Module) -> tuple[np.ndarray, np.ndarray] | None:
    if not isinstance(m, nn.Linear):
        return None
    w = m.weight.detach().to(torch.float64).numpy()
    b = m.bias.detach().to(torch.float64).numpy() if m.bias is not None else np.zeros(w.shape[0])
    return w, b


def _tail(mods: list[nn.Module]) -> tuple[list[tuple[np.ndarray, np.ndarray]], bool] | None:
    """The tail's Linears after the first ReLU ([A, B] or [A, B, C, D]) and whether it has the box stage."""
    for n_lin, box in ((4, True), (2, False)):
        k = 2 * n_lin + 1  # Linear, then (ReLU, Linear) n_lin times
        if len(mods) < k:
            continue
        seg = mods[-k:]
        if not all(isinstance(m, nn.ReLU) for m in seg[1::2]):
            continue
        lins = [_linear(m) for m in seg[0::2]]
        if any(x is None for x in lins):
            continue
        return [x for x in lins[1:] if x is not None], box
    return None


def _up(x: Fraction) -> float:
    """The smallest float >= x."""
    f = float(x)
    return f if Fraction(f) >= x else float(np.nextafter(f, np.inf))


class _Tail:
    """The tail's exact ranges (rationals) and float error radii, in the models' unit roundoff."""

    def __init__(self, lins: list[tuple[np.ndarray, np.ndarray]], box: bool, u: float, eta: float,
                 input_magnitude: np.ndarray | None = None) -> None:
        (a_w, a_b), (b_w, b_b) = lins[0], lins[1]
        if input_magnitude is None:
            other = np.full(a_w.shape[0], np.inf)
        else:  # |relu(fl(A u + alpha))| <= (|A| U + |alpha|)(1 + gamma_{n+1}) + n eta for 0 <= u <= U
            n_in = int(a_w.shape[1])
            other = ((np.abs(a_w) @ input_magnitude + np.abs(a_b)) * (1 + gamma(n_in + 1, u)) * (1 + 1e-12)
                     + n_in * eta)
        # (Ds2,) s in [0, s_hi]: rows with no positive entry are bounded by their bias alone
        self.s_hi = np.where(np.all(a_w <= 0.0, axis=1), np.maximum(a_b, 0.0), other)
        self.b_w, self.b_b = b_w, b_b
        nnz = (b_w != 0.0).sum(axis=1)
        with np.errstate(invalid="ignore"):
            mag = np.where(b_w != 0.0, np.abs(b_w) * self.s_hi[None, :], 0.0).sum(axis=1) + np.abs(b_b)
        self.d = np.array([gamma(int(n) + 1, u) * m * (1 + 1e-12) + int(n) * eta for n, m in zip(nnz, mag)])
        self.box = box
        da = b_w.shape[0] if not box else lins[3][0].shape[0]
        self.j = np.arange(da)  # the p row each output reads
        # with the box stage a_t = lo_c + clip(p_j, 0, width) (lo_c exact, rational) up to err; without, a_t = p_t
        self.lo_c: list[Fraction | None] = [None] * da
        self.width = np.zeros(da)
        self.err = np.zeros(da)
        self.ok = np.ones(da, dtype=bool)
        if box:
            (c_w, c_b), (d_w, d_b) = lins[2], lins[3]
            for t in range(da):
                i = self._single_minus_one(d_w[t])
                j = None if i is None else self._single_minus_one(c_w[i])
                if i is None or j is None or not c_b[i] >= 0.0:
                    self.ok[t] = False
                    continue
                self.j[t] = j
                self.width[t] = c_b[i]
                self.lo_c[t] = Fraction(float(d_b[t])) - Fraction(float(c_b[i]))
                self.err[t] = gamma(2, u) * (2.0 * c_b[i] + abs(d_b[t])) * (1 + 1e-12)

    @staticmethod
    def _single_minus_one(row: np.ndarray) -> int | None:
        nz = np.flatnonzero(row)
        return int(nz[0]) if nz.size == 1 and row[nz[0]] == -1.0 else None

    def _p_range(self, rows: tuple[int, ...], signs: tuple[int, ...]) -> tuple[Fraction, Fraction] | None:
        """Exact [min, max] of sum_r sign_r p_r (the real read-out, without its rounding) over s in [0, s_hi]
        (None if unbounded)."""
        cols = np.unique(np.concatenate([np.flatnonzero(self.b_w[r]) for r in rows]))
        lo = hi = sum((sg * Fraction(float(self.b_b[r])) for r, sg in zip(rows, signs)), Fraction(0))
        for k in cols:
            coef = sum((sg * Fraction(float(self.b_w[r, k])) for r, sg in zip(rows, signs)), Fraction(0))
            if coef == 0:
                continue
            if not np.isfinite(self.s_hi[k]):
                return None
            v = coef * Fraction(float(self.s_hi[k]))
            lo += min(v, Fraction(0))
            hi += max(v, Fraction(0))
        return lo, hi

    def entry(self, t: int) -> tuple[Fraction, Fraction] | None:
        """[lo, hi] of output t (float result included)."""
        if not self.ok[t]:
            return None
        if not self.box:
            r = self._p_range((t,), (1,))
            return None if r is None or not np.isfinite(self.d[t]) else (r[0] - Fraction(self.d[t]), r[1] + Fraction(self.d[t]))
        lo_c = self.lo_c[t]
        assert lo_c is not None
        e = Fraction(float(self.err[t]))
        return lo_c - e, lo_c + Fraction(float(self.width[t])) + e

    def pair(self, t: int, s: int) -> tuple[Fraction, Fraction] | None:
        """[lo, hi] of output t minus output s (float results included)."""
        if not (self.ok[t] and self.ok[s]):
            return None
        j, k = int(self.j[t]), int(self.j[s])
        dp = self._p_range((j, k), (1, -1))
        if dp is None or not (np.isfinite(self.d[j]) and np.isfinite(self.d[k])):
            return None
        dd = Fraction(float(self.d[j])) + Fraction(float(self.d[k]))
        lo, hi = dp[0] - dd, dp[1] + dd
        if not self.box:
            return lo, hi
        lo_t, lo_s = self.lo_c[t], self.lo_c[s]
        assert lo_t is not None and lo_s is not None
        wt, ws = Fraction(float(self.width[t])), Fraction(float(self.width[s]))
        base, dw = lo_t - lo_s, abs(wt - ws)
        lip = (base + min(lo, Fraction(0)) - dw, base + max(hi, Fraction(0)) + dw)  # the clips cannot widen it
        rng = (lo_t - lo_s - ws, lo_t + wt - lo_s)  # each entry inside its own clip range
        e = Fraction(float(self.err[t])) + Fraction(float(self.err[s]))
        return max(lip[0], rng[0]) - e, min(lip[1], rng[1]) + e


def guard_tail_proof(layout: Layout, policy: nn.Module, constraints: list[Constraint] | tuple[Constraint, ...],
                     unit_roundoff: float, input_magnitude: np.ndarray | None = None) -> dict[str, TailProof]:
    """Constraint name -> `TailProof` for the ``constraints`` the policy's tail proves for every finite
    input (module docstring). ``policy``: the ``nn.Sequential`` as it runs (its dtype's weights);
    ``unit_roundoff``: the models' unit roundoff (2^-24 for float32). ``input_magnitude``: a bound on the
    tail's input (the outputs of its first ReLU) over the certified boxes (`tail_input_magnitude`); with it,
    constraints that need it (e.g. the steps of a rate-only layer, whose chain head is unbounded) are
    proved for those boxes only (``box_dependent``). Constraints the tail cannot prove are left out."""
    if not isinstance(policy, nn.Sequential):
        return {}
    mods = list(policy)
    if not all(isinstance(m, (nn.Linear, nn.ReLU)) for m in mods):
        return {}
    found = _tail(mods)
    if found is None:
        return {}
    lins, box = found
    eta = underflow_eta(unit_roundoff)
    if input_magnitude is not None:
        free = guard_tail_proof(layout, policy, constraints, unit_roundoff)  # what needs no box
        if not (input_magnitude.shape == (lins[0][0].shape[1],) and np.all(np.isfinite(input_magnitude))):
            return free
    tail = _Tail(lins, box, unit_roundoff, eta, input_magnitude)
    da = layout.action.size
    if tail.j.size != da:
        return {}
    out: dict[str, TailProof] = {}
    for c in constraints:
        rows = constraint_rows(c, layout)
        if rows is None:
            continue
        g, h = rows
        worst: Fraction | None = None
        for gm, hm in zip(g, h):
            nz = np.flatnonzero(gm)
            if nz.size == 1:
                r = tail.entry(int(nz[0]))
                coef = Fraction(float(gm[nz[0]]))
            elif nz.size == 2 and gm[nz[0]] == -gm[nz[1]]:
                r = tail.pair(int(nz[0]), int(nz[1]))
                coef = Fraction(float(gm[nz[0]]))
            else:
                r = None
                coef = Fraction(0)
            if r is None or not np.isfinite(hm):
                worst = None
                break
            val = (coef * r[1] if coef > 0 else coef * r[0]) - Fraction(float(hm))
            worst = val if worst is None else max(worst, val)
        if worst is not None:
            out[c.name] = TailProof(c.name, _up(worst), int(g.shape[0]), box)
    if input_magnitude is not None:  # a constraint proved without the boxes keeps that (stronger) proof
        out = {n: free.get(n) or TailProof(n, tp.bound, tp.rows, tp.box_stage, box_dependent=True)
               for n, tp in out.items()}
    return out


def _magnitudes(policy: nn.Module, lo: np.ndarray, hi: np.ndarray, unit_roundoff: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """Magnitude bounds of the policy's float values on the boxes ``[lo, hi]`` (N, Ds): (N,) bool (all below
    `FINITE_LIMIT`, so none is inf or NaN) and, per Linear, (N, out) bounds on its outputs."""
    eta = underflow_eta(unit_roundoff)
    mag = np.maximum(np.abs(lo), np.abs(hi)) * (1 + unit_roundoff)  # the input's rounding to the model dtype
    ok = np.all(np.isfinite(mag), axis=1) & np.all(mag < FINITE_LIMIT, axis=1)
    per: list[np.ndarray] = []
    for m in policy.modules():
        if isinstance(m, nn.Linear):
            w, b = _linear(m)  # type: ignore[misc]
            n = int(w.shape[1])
            mag = (mag @ np.abs(w).T + np.abs(b)) * (1 + gamma(n + 1, unit_roundoff)) * (1 + 1e-12) + n * eta
            ok &= np.all(mag < FINITE_LIMIT, axis=1)
            mag = np.minimum(mag, FINITE_LIMIT)  # rows already failed keep finite arithmetic
            per.append(mag)
    return ok, per


def finite_boxes(policy: nn.Module, lo: np.ndarray, hi: np.ndarray, unit_roundoff: float) -> np.ndarray:
    """(N,) bool: the policy's float values stay below `FINITE_LIMIT` in magnitude on every box
    ``[lo, hi]`` (N, Ds) (so none is inf or NaN)."""
    return _magnitudes(policy, lo, hi, unit_roundoff)[0]


def tail_input_magnitude(policy: nn.Module, lo: np.ndarray, hi: np.ndarray, unit_roundoff: float) -> np.ndarray | None:
    """A bound (n_u,) on the tail's input (the outputs of its first ReLU) over all boxes ``[lo, hi]`` (N, Ds), or
    None (no tail of the proof's shape, or a box without finite values)."""
    if not isinstance(policy, nn.Sequential):
        return None
    found = _tail(list(policy))
    if found is None:
        return None
    ok, per = _magnitudes(policy, lo, hi, unit_roundoff)
    if not ok.all() or len(per) < len(found[0]) + 1:
        return None
    return np.asarray(per[-(len(found[0]) + 1)].max(axis=0))  # the Linear just before the tail's first ReLU
