"""IR residual -> linear inequalities in the joint vector x, for the provable QP repair.

A constraint holds iff every entry of its residual (shape (K,)) is <= 0. The QP can only
use constraints whose feasible set is convex, i.e. residuals that are *convex* piecewise
linear in x. Such a residual is a maximum of affine pieces,

    r_k(x) = max_p ( C[p, k, :] @ x + c[p, k] ),

so ``r_k(x) <= 0`` is exactly the set of linear inequalities ``C[p, k] @ x + c[p, k] <= 0``
for every piece p. This module walks the IR (Gather, Const, Linear, Abs, Reduce) and
computes those pieces, tracking curvature:

* affine  (one piece; convex and concave),
* convex  (value = max over pieces: ``|e|``, ``max(...)``, sums of those with c >= 0),
* concave (value = min over pieces: ``min(...)``, negated convex terms).

Standard encodings: ``|e| <= c`` -> ``e <= c`` and ``-e <= c``; ``max(e) <= c`` -> one
inequality per element; ``min(e) >= c`` likewise; ``sum`` and linear maps stay affine.
Non-convex forms (``|e| >= c``, ``min(...) <= c``, ``max(...) >= c``, a convex term
added to a concave one) raise `RepairError` naming the constraint, its span and why.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from sarpdsl.errors import RepairError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Linear, Reduce

__all__ = ["PLForm", "EncodedRows", "encode_expr", "encode_constraints", "MAX_PIECES"]

Curvature = Literal["affine", "convex", "concave"]

# Pieces per scalar instance. Sums of |.| multiply piece counts (2^n for n terms), so cap them.
MAX_PIECES = 256
# Dense coefficient entries (pieces x instances x joint dim) per constraint.
MAX_ENTRIES = 50_000_000


class _NotConvex(Exception):
    """Internal: carries the reason a sub-expression has no convex encoding."""


@dataclass(frozen=True)
class PLForm:
    """A piecewise-linear function of x with per-sample shape S.

    ``coef``: (P, *S, D), ``offset``: (P, *S). Its value at x (D,) is
    ``max_p`` (convex), ``min_p`` (concave) or the single piece (affine, P == 1) of
    ``coef[p] @ x + offset[p]``.
    """

    coef: np.ndarray
    offset: np.ndarray
    curvature: Curvature

    @property
    def pieces(self) -> int:
        return int(self.coef.shape[0])

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.offset.shape[1:])

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """x: (N, D) -> (N, *S) value (for consistency checks against the IR)."""
        vals = np.einsum("p...d,nd->np...", self.coef, x) + self.offset[None]
        if self.curvature == "concave":
            return vals.min(axis=1)
        return vals.max(axis=1)

    def negate(self) -> PLForm:
        flip: dict[Curvature, Curvature] = {"affine": "affine", "convex": "concave", "concave": "convex"}
        return PLForm(-self.coef, -self.offset, flip[self.curvature])

    def scale(self, c: float) -> PLForm:
        if c < 0:
            return PLForm(self.coef * (-c), self.offset * (-c), self.curvature).negate()
        return PLForm(self.coef * c, self.offset * c, self.curvature)

    def broadcast(self, shape: tuple[int, ...]) -> PLForm:
        """Broadcast the per-sample shape to ``shape`` (numpy rules, trailing dims aligned)."""
        s = self.shape
        if s == shape:
            return self
        lead = (1,) * (len(shape) - len(s))
        p, d = self.coef.shape[0], self.coef.shape[-1]
        coef = np.broadcast_to(self.coef.reshape((p, *lead, *s, d)), (p, *shape, d))
        off = np.broadcast_to(self.offset.reshape((p, *lead, *s)), (p, *shape))
        return PLForm(coef, off, self.curvature)


def _combine_curvature(a: Curvature, b: Curvature) -> Curvature | None:
    if a == "affine":
        return b
    if b == "affine" or a == b:
        return a
    return None


def _add(a: PLForm, b: PLForm, expr: Expr) -> PLForm:
    curv = _combine_curvature(a.curvature, b.curvature)
    if curv is None:
        raise _NotConvex(
            f"`{expr}` adds a convex term (|e|, max(...)) to a concave one (min(...), -|e|, -max(...)); "
            "the sum is neither convex nor concave"
        )
    pieces = a.pieces * b.pieces
    if pieces > MAX_PIECES:
        raise _NotConvex(f"`{expr}` needs {pieces} linear pieces per instance (more than {MAX_PIECES})")
    # Max (min) of a sum of maxes (mins) = max (min) over all piece combinations.
    coef = (a.coef[:, None] + b.coef[None, :]).reshape((pieces, *a.coef.shape[1:]))
    off = (a.offset[:, None] + b.offset[None, :]).reshape((pieces, *a.offset.shape[1:]))
    return PLForm(coef, off, curv)


def encode_expr(expr: Expr, joint_dim: int) -> PLForm:
    """Encode an IR expression as a `PLForm` over the joint vector of size ``joint_dim``.

    Raises `RepairError` (via the caller) for sub-expressions with no convex/concave encoding.
    """
    if isinstance(expr, Gather):
        idx = np.asarray(expr.index, dtype=np.int64)
        coef = np.zeros((1, *idx.shape, joint_dim))
        flat = coef.reshape(-1, joint_dim)
        flat[np.arange(idx.size), idx.reshape(-1)] = 1.0
        return PLForm(coef, np.zeros((1, *idx.shape)), "affine")
    if isinstance(expr, Const):
        return PLForm(np.zeros((1, joint_dim)), np.full((1,), float(expr.value)), "affine")
    if isinstance(expr, Linear):
        shape = tuple(expr.shape)
        out = PLForm(np.zeros((1, *shape, joint_dim)), np.full((1, *shape), float(expr.offset)), "affine")
        for c, term in expr.terms:
            out = _add(out, encode_expr(term, joint_dim).scale(float(c)).broadcast(shape), expr)
        return out
    if isinstance(expr, Abs):
        arg = encode_expr(expr.arg, joint_dim)
        if arg.curvature != "affine":
            raise _NotConvex(f"`{expr}` takes |.| of the non-linear expression `{expr.arg}`, which is not convex")
        # |e| = max(e, -e)
        return PLForm(np.concatenate([arg.coef, -arg.coef]), np.concatenate([arg.offset, -arg.offset]), "convex")
    if isinstance(expr, Reduce):
        arg = encode_expr(expr.arg, joint_dim)
        n = arg.shape[-1]
        if expr.op == "sum":
            out = PLForm(arg.coef[..., 0, :], arg.offset[..., 0], arg.curvature)
            for j in range(1, n):
                out = _add(out, PLForm(arg.coef[..., j, :], arg.offset[..., j], arg.curvature), expr)
            return out
        want: Curvature = "convex" if expr.op == "max" else "concave"
        if arg.curvature not in ("affine", want):
            raise _NotConvex(f"`{expr}` takes {expr.op}(...) of `{expr.arg}`, whose curvature is {arg.curvature}")
        pieces = arg.pieces * n
        if pieces > MAX_PIECES:
            raise _NotConvex(f"`{expr}` needs {pieces} linear pieces per instance (more than {MAX_PIECES})")
        # max over the last axis of a max over pieces = max over (piece, element) pairs.
        coef = np.moveaxis(arg.coef, -2, 1).reshape((pieces, *arg.shape[:-1], joint_dim))
        off = np.moveaxis(arg.offset, -1, 1).reshape((pieces, *arg.shape[:-1]))
        return PLForm(coef, off, want)
    raise _NotConvex(f"`{expr}` is an IR node of type {type(expr).__name__}, which the QP encoder does not know")


@dataclass(frozen=True)
class EncodedRows:
    """All repair constraints as R linear rows in x: row r holds iff ``coef[r] @ x + offset[r] <= 0``.

    ``coef``: (R, D); ``offset``: (R,); ``constraint``: (R,) index into ``names``;
    ``instance``: (R,) the scalar instance k of that constraint; ``piece``: (R,) which
    linear piece. ``labels[c][k]`` names instance k of constraint c for reports.
    """

    coef: np.ndarray
    offset: np.ndarray
    constraint: np.ndarray
    instance: np.ndarray
    piece: np.ndarray
    names: tuple[str, ...]
    labels: tuple[tuple[str, ...], ...]

    @property
    def rows(self) -> int:
        return int(self.offset.shape[0])

    def row_label(self, r: int) -> str:
        c, k = int(self.constraint[r]), int(self.instance[r])
        labels = self.labels[c]
        inst = labels[k] if k < len(labels) else f"k={k}"
        return f"{self.names[c]}[{inst}]"


def encode_constraint(con: Constraint, joint_dim: int) -> PLForm:
    """Encode one constraint's residual (shape (K,)) as a convex `PLForm`, or raise `RepairError`."""
    why = "the QP needs every repair constraint to be convex (piecewise linear) in the action and feature"
    try:
        form = encode_expr(con.residual, joint_dim)
    except _NotConvex as exc:
        raise RepairError(
            f"constraint `{con.name}` at {con.span} cannot be encoded for QP repair: {exc}. {why}; "
            "use method='sarp' for this spec, or rewrite the constraint"
        ) from None
    if form.curvature == "concave":
        raise RepairError(
            f"constraint `{con.name}` at {con.span} is not convex: its residual `{con.residual}` is concave, so the "
            "constraint holds on a union of half-spaces (this is what `|e| >= c`, `min(...) <= c` and `max(...) >= c` "
            f"mean) and a convex QP cannot express it. {why}; use method='sarp' for this spec"
        )
    entries = form.coef.size
    if entries > MAX_ENTRIES:
        raise RepairError(
            f"constraint `{con.name}` at {con.span} expands to {form.pieces} pieces x {form.shape} instances x "
            f"{joint_dim} joint dims = {entries} coefficients (limit {MAX_ENTRIES}); too large for QP repair"
        )
    return form


def encode_constraints(constraints: tuple[Constraint, ...] | list[Constraint], joint_dim: int) -> EncodedRows:
    """Encode every constraint's residual into linear rows over the joint vector (see `EncodedRows`)."""
    coefs: list[np.ndarray] = []
    offs: list[np.ndarray] = []
    cidx: list[np.ndarray] = []
    kidx: list[np.ndarray] = []
    pidx: list[np.ndarray] = []
    for ci, con in enumerate(constraints):
        form = encode_constraint(con, joint_dim)
        p, k = form.pieces, form.shape[0]
        coefs.append(np.ascontiguousarray(form.coef).reshape(p * k, joint_dim))
        offs.append(np.ascontiguousarray(form.offset).reshape(p * k))
        cidx.append(np.full(p * k, ci, dtype=np.int64))
        kidx.append(np.tile(np.arange(k, dtype=np.int64), p))
        pidx.append(np.repeat(np.arange(p, dtype=np.int64), k))
    if not coefs:
        raise RepairError("the spec has no repair constraints, so there is nothing for QP repair to enforce")
    return EncodedRows(
        coef=np.concatenate(coefs),
        offset=np.concatenate(offs),
        constraint=np.concatenate(cidx),
        instance=np.concatenate(kidx),
        piece=np.concatenate(pidx),
        names=tuple(c.name for c in constraints),
        labels=tuple(tuple(c.labels) for c in constraints),
    )
