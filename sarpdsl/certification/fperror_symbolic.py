"""Symbolic (linear) float32 error propagation (`sarpdsl.certification.fperror`, part 1b).

Errors as linear forms in rounding symbols through affine maps (exact cancellation), ReLUs that pass,
zero or halve them, and a float64 zonotope of the exact values for the magnitudes. See the section
comment below and the soundness argument in `sarpdsl.certification.fperror`. Shapes: coefficients
are (B, n, K) float64, remainders (B, n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU
from sarpdsl.certification.fperror_interval import (
    ETA32,
    ETA64,
    U32,
    U64,
    _Affine,
    _affine_step,
    _bcast,
    _mm,
    _Step,
    gamma,
    residual_error,
)
from sarpdsl.ir import Abs, Const, Expr, Gather, Linear, Reduce

# ---- symbolic (linear) float32 error propagation ----------------------------------------------
#
# The error of every neuron is carried as ``e = E @ eps + r``: eps are error symbols, each a fixed
# (unknown) number in [-1, 1] per input point (a rounding of one float32 operation divided by its
# bound, or a concretised error), E (B, n, K) their coefficients and |r| <= re (B, n). Affine maps
# act on E exactly (so a difference followed by a running sum cancels), ReLUs whose exact and
# computed pre-activations are both known to be on one side pass or zero the row, and an unstable
# ReLU keeps half its row: relu(x + e) - relu(x) = lam e with lam in [0, 1], = e/2 + (lam - 1/2) e,
# |(lam - 1/2) e| <= |e|/2 goes to the remainder. The magnitudes come from a zonotope of the exact
# values (c + G zeta + r over the box's own symbols zeta), intersected with the float64 IBP.

_ZONO_MAX_COLUMNS = 1024  # value-zonotope symbols (box + one per unstable ReLU); beyond, unstable ReLUs go to the remainder
SYM_MAX_COLUMNS = 640  # error symbols kept per neuron; wider layers concretise into the remainder
SYM_CHUNK = 4  # boxes per symbolic pass (unstable-ReLU symbols are shared by a chunk's boxes)
_REL = 1e-10  # relative inflation covering the float64 rounding of the budget's own sums (K u64 << 1e-10)


def _lmul(wt: torch.Tensor, x: np.ndarray) -> np.ndarray:
    """W @ x for every box: wt = W.T (n, m), x (B, n, K) -> (B, m, K) in float64 (through torch's BLAS)."""
    xt = torch.from_numpy(np.ascontiguousarray(x)).transpose(1, 2)  # (B, K, n)
    return (xt @ wt).transpose(1, 2).numpy()


def _up(v: np.ndarray) -> np.ndarray:
    """v >= 0 rounded up past the float64 rounding of the sums that produced it."""
    return v * (1.0 + _REL) + 1e-300


@dataclass
class _SymErr:
    """e = E @ eps + r, E (B, n, K) over the symbols ``ids`` (K,), |r| <= re (B, n)."""

    coef: np.ndarray
    ids: np.ndarray
    re: np.ndarray

    def bound(self) -> np.ndarray:
        return _up(np.abs(self.coef).sum(2) + self.re) if self.coef.shape[2] else self.re


class _Ids:
    def __init__(self) -> None:
        self.next = 0

    def fresh(self, k: int) -> np.ndarray:
        out = np.arange(self.next, self.next + k)
        self.next += k
        return out


def _align(parts: list[_SymErr]) -> _SymErr:
    """Row-concatenate error vectors over the union of their symbols."""
    ids = np.unique(np.concatenate([p.ids for p in parts])) if parts else np.zeros(0, dtype=np.int64)
    pos = {int(i): k for k, i in enumerate(ids)}
    nb = parts[0].re.shape[0]
    rows = []
    for p in parts:
        m = np.zeros((nb, p.re.shape[1], ids.size))
        if p.ids.size:
            m[:, :, [pos[int(i)] for i in p.ids]] = p.coef
        rows.append(m)
    return _SymErr(np.concatenate(rows, 1), ids, np.concatenate([p.re for p in parts], 1))


def _diag(v: np.ndarray) -> np.ndarray:
    """(B, n) -> (B, n, n) with v on the diagonals."""
    out = np.zeros((*v.shape, v.shape[1]))
    i = np.arange(v.shape[1])
    out[:, i, i] = v
    return out


def _compress(err: _SymErr, ids: _Ids) -> _SymErr:
    """Keep at most SYM_MAX_COLUMNS symbols: one fresh symbol per neuron (or the remainder alone)."""
    if err.coef.shape[2] <= SYM_MAX_COLUMNS:
        return err
    tot = err.bound()
    n = tot.shape[1]
    if n <= SYM_MAX_COLUMNS:
        return _SymErr(_diag(tot), ids.fresh(n), np.zeros_like(tot))
    return _SymErr(np.zeros((*tot.shape, 0)), ids.fresh(0), tot)


@dataclass
class _Zono:
    """Exact values x = c + G zeta + r, zeta in [-1, 1]^Ds the box, |r| <= rv; lo/hi: enclosing bounds."""

    c: np.ndarray
    g: np.ndarray
    rv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def mag(self) -> np.ndarray:
        return np.maximum(np.abs(self.lo), np.abs(self.hi))


def _zono_bounds(c: np.ndarray, g: np.ndarray, rv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rad = _up(np.abs(g).sum(2) + rv + 2.0 * U64 * np.abs(c))
    return c - rad, c + rad


def _zono_affine(z: _Zono, aff: _Affine, ibp: tuple[np.ndarray, np.ndarray]) -> _Zono:
    """W x + b on the zonotope; the float64 products' errors (gamma_{n+2} of |W| |c|, |W| |G| 1, |b|) go to r."""
    n = aff.n
    g64 = gamma(n + 2, U64)
    c = _mm(z.c, aff.wt) + aff.bias
    g = _lmul(aff.wt, z.g)
    rv = _up(_mm(z.rv + g64 * (np.abs(z.c) + np.abs(z.g).sum(2)), aff.wabst) + g64 * aff.babs + (n + 2) * ETA64)
    lo, hi = _zono_bounds(c, g, rv)
    return _Zono(c, g, rv, np.maximum(lo, ibp[0]), np.minimum(hi, ibp[1]))


def _zono_relu(z: _Zono) -> _Zono:
    """relu on the zonotope: relu(x) - lam x lies in [0, max(-lam lo, (1 - lam) hi)] on [lo, hi] for any lam in [0, 1]."""
    lo, hi = z.lo, z.hi
    act = lo >= 0.0
    dead = hi <= 0.0
    unst = ~(act | dead)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(unst, hi / (hi - lo), np.where(act, 1.0, 0.0))
    lam = np.clip(np.nan_to_num(lam, nan=0.0), 0.0, 1.0)
    mu = np.where(unst, 0.5 * np.maximum(-lam * lo, (1.0 - lam) * hi), 0.0)
    c = lam * z.c + mu
    g = lam[:, :, None] * z.g
    rv = _up(lam * z.rv + 2.0 * U64 * (np.abs(c) + np.abs(g).sum(2) + mu))
    cols = np.flatnonzero(unst.any(0))
    if cols.size and g.shape[2] + cols.size <= _ZONO_MAX_COLUMNS:  # DeepZ: one fresh symbol per unstable neuron
        new = np.zeros((*g.shape[:2], cols.size))
        new[:, cols, np.arange(cols.size)] = mu[:, cols]
        g = np.concatenate([g, new], 2)
    else:
        rv = _up(rv + mu)
    rv = np.where(act, z.rv, rv)
    c = np.where(act, z.c, c)
    nlo, nhi = _zono_bounds(c, g, rv)
    return _Zono(c, g, rv, np.maximum(np.maximum(nlo, z.lo), 0.0), np.minimum(nhi, np.maximum(z.hi, 0.0)))


def _relu_error(err: _SymErr, z: _Zono) -> _SymErr:
    """The error of relu(x + e) - relu(x) given the pre-activation's exact bounds z.lo/z.hi and e = err."""
    eb = err.bound()
    live = ~(z.hi + eb <= 0.0)  # else exact and computed pre-activations are both <= 0: outputs 0
    sure = z.lo >= eb  # exact and computed both >= 0: the error passes
    half = live & ~sure  # lam e, lam in [0, 1]: e/2 kept, |e|/2 to the remainder
    scale = np.where(sure, 1.0, np.where(half, 0.5, 0.0))
    extra = np.where(half, 0.5 * np.abs(err.coef).sum(2) if err.coef.shape[2] else 0.0, 0.0)
    return _SymErr(err.coef * scale[:, :, None], err.ids, _up(np.where(live, err.re + extra, 0.0)))


def _sym_steps(steps: list[_Step], z: _Zono, err: _SymErr, ids: _Ids) -> tuple[_Zono, _SymErr]:
    """Float32 inference error through ReLU / affine steps (raises _NotSymbolic on other activations)."""
    for st in steps:
        if st.affine is not None:
            aff = st.affine
            n = aff.n
            e_in = err.bound()
            ibp = _affine_step(z.lo, z.hi, aff, [])
            z_new = _zono_affine(z, aff, ibp)
            rho = gamma(n + 1, U32) * (_mm(z.mag() + e_in, aff.wabst) + aff.babs) + (n + 1) * ETA32
            g64 = gamma(n + 1, U64)
            if err.coef.shape[2]:
                coef = _lmul(aff.wt, err.coef)
                rest = _mm(err.re + g64 * np.abs(err.coef).sum(2), aff.wabst)
            else:
                coef, rest = np.zeros((e_in.shape[0], aff.bias.shape[0], 0)), _mm(err.re, aff.wabst)
            fresh = _up(rest + rho)
            m = fresh.shape[1]
            if m <= SYM_MAX_COLUMNS:  # this layer's roundings (and the remainder) as symbols of their own
                err = _SymErr(np.concatenate([coef, _diag(fresh)], 2), np.concatenate([err.ids, ids.fresh(m)]),
                              np.zeros_like(fresh))
            else:
                err = _SymErr(coef, err.ids, fresh)
            err = _compress(err, ids)
            z = z_new
        elif st.code == ACT_RELU:
            err = _relu_error(err, z)
            z = _zono_relu(z)
        elif st.code == ACT_IDENTITY:
            continue
        else:
            raise _NotSymbolic
    return z, err


class _NotSymbolic(Exception):
    """A step the symbolic propagation has no rule for (the interval budget alone applies)."""


def _sym_affine_expr(e: Expr, dim: int) -> np.ndarray | None:
    """If ``e`` is structurally affine in the joint x (Gather, Const, Linear, sum): its Jacobian
    (*e.shape, dim) (exact: entries are sums of the expression's coefficients), else None."""
    if isinstance(e, Gather):
        out = np.zeros((*e.shape, dim))
        idx = e.index.reshape(-1)
        flat = out.reshape(-1, dim)
        flat[np.arange(idx.size), idx] = 1.0
        return out
    if isinstance(e, Const):
        return np.zeros((dim,))
    if isinstance(e, Linear):
        acc = np.zeros((*e.shape, dim))
        for c, t in e.terms:
            j = _sym_affine_expr(t, dim)
            if j is None:
                return None
            acc = acc + float(c) * j.reshape((1,) * (len(e.shape) - (j.ndim - 1)) + j.shape)
        return acc
    if isinstance(e, Reduce) and e.op == "sum":
        j = _sym_affine_expr(e.arg, dim)
        return None if j is None else j.sum(-2)
    return None


def _sym_residual_error(e: Expr, err_x: _SymErr, flat_bound: np.ndarray) -> np.ndarray:
    """|e(x') - e(x)| bound (B, *e.shape) with the joint error x' - x = E eps + r: affine parts
    use |J E| 1 + |J| re (cancellation kept), |.| keeps its argument's bound, the rest as `residual_error`."""
    nb, dim = flat_bound.shape
    j = _sym_affine_expr(e, dim)
    if j is not None:
        jm = np.broadcast_to(j.reshape((1,) * (len(e.shape) - (j.ndim - 1)) + j.shape), (*e.shape, dim)).reshape(-1, dim)
        out = _mm(err_x.re, torch.from_numpy(np.ascontiguousarray(np.abs(jm).T)))
        if err_x.coef.shape[2]:
            out = out + np.abs(_lmul(torch.from_numpy(np.array(jm.T, order="C")), err_x.coef)).sum(2)
        rows = _up(out)
        return rows.reshape((nb, *e.shape))
    if isinstance(e, Abs):
        return _sym_residual_error(e.arg, err_x, flat_bound)
    if isinstance(e, Linear):
        out = np.zeros((nb, *e.shape))
        for c, t in e.terms:
            out = out + abs(float(c)) * _bcast(_sym_residual_error(t, err_x, flat_bound), e.shape)
        return _up(out)
    if isinstance(e, Reduce):
        inner = _sym_residual_error(e.arg, err_x, flat_bound)
        return _up(inner.sum(-1)) if e.op == "sum" else inner.max(-1)
    return residual_error(e, flat_bound)
