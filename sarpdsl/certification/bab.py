"""Branch and bound over ReLU splits, with the split constraints inside the bound (beta-CROWN style).

A *target* is one raw output row ``r`` of a ReLU-only `CompiledNet` over one input box
[lo, hi] (each (Ds,)); it is *closed* when ``post_r(raw_r(x)) <= -margin`` is proved for every x
in the box. A *subdomain* is the box together with a sign assignment for some hidden ReLUs
(``split`` = +1: pre-activation z >= 0, -1: z <= 0); the two children of a subdomain cover it
(they overlap only on z = 0), so proving every leaf proves the target.

Bounding one subdomain (all batched over subdomains, torch float64):

1. **intermediate bounds** l <= z <= u of every hidden layer, recomputed under the split:
   layer 0 exactly (interval of an affine map of the box); layer k >= 1 by CROWN through
   layers 0..k-1 with their relaxations *fixed by the splits* (active: identity, inactive: 0),
   intersected with IBP and with the parent's bounds (valid for the child: it is a subset);
   then each split neuron's bounds are clamped to its sign (l := max(l, 0) for active,
   u := min(u, 0) for inactive). A neuron with l > u proves the subdomain empty (closed);
2. **the output bound** by CROWN with optimised lower ReLU slopes alpha in [0, 1] (alpha-CROWN)
   and one Lagrange multiplier beta >= 0 per split neuron: for x in the subdomain
   ``f(x) <= f(x) + sum_j beta_j sigma_j z_j(x) <= ub(alpha, beta)`` (sigma_j z_j >= 0 there), so
   every alpha in [0, 1] and beta >= 0 gives a sound bound (weak duality); alpha and beta are
   optimised by projected Adam on the sum of the bounds, keeping each subdomain's best;
   children start from their parent's alpha and beta (the new split's beta at 0);
3. **branching** (filtered smart branching): the ``branch_candidates`` unstable, unsplit ReLUs with
   the largest intercept score ``max(a_j, 0) * (-u_j l_j / (u_j - l_j))`` (a_j: the bound's
   coefficient on relu(z_j), i.e. the bound's loss from the triangle relaxation's intercept;
   BaBSR-like; ties broken by |a_j| (u_j - l_j)) each get a one-pass estimate of both children's
   bounds; the candidate with the smallest worse child is split;
4. **falsification**: the maximiser of each subdomain's linear bound over the box (a vertex) is
   evaluated on the compiled network; the highest-bound subdomains also get a PGD search in a
   small box around it (``falsify`` callback: the procedure's PGD falsifier, re-verified on
   the plain models).

Best-first: each round bounds the children of the open subdomains with the largest bounds, as
many as the measured cost per child says fit before the deadline. A child's bound is never
looser than its parent's (the minimum is kept), so no leaf is looser than the root CROWN bound.
Float64 throughout; every residual bound gets the procedure's float error terms for the target's
box (``error_terms``, see `fperror`), so a closed target is closed for the covered float
semantics. The exact LP at affine leaves rests on the solver's tolerance, like the MILP, which
the certification margin absorbs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from sarpdsl.certification.compiler import ACT_RELU, POST_SIGMOID, POST_TANH, CompiledNet
from sarpdsl.errors import CertificationError

__all__ = ["BabOptions", "BabTarget", "BabResult", "relu_bab", "bab_bounds"]

_PASS_ELEMENTS = 16_000_000  # largest (subdomains x 2 width x width) coefficient tensor of one pass (128 MB)
_STORE_BYTES = 1_000_000_000  # open subdomains kept at most (their split, bounds, alpha, beta)
_EMPTY_TOL = 1e-9  # l > u + tol (relative) proves a subdomain empty; a smaller overlap is kept (conservative)


@dataclass(frozen=True)
class BabOptions:
    """ReLU branch-and-bound settings.

    batch: most subdomains split per round (each gives two children);
    alpha_iters / beta_iters: Adam steps on alpha at the root / on alpha and beta per round;
    lr_alpha / lr_beta: Adam step sizes; max_domains: cap on stored open subdomains (also capped to
    about 1 GB of subdomain state, and each pass to about 128 MB of coefficients, on wide nets);
    falsify_top: subdomains per round that get a PGD search around their bound's maximiser;
    branch_candidates: neurons per subdomain whose children are estimated before choosing (1: plain intercept score).
    """

    batch: int = 256
    alpha_iters: int = 30
    beta_iters: int = 20
    lr_alpha: float = 0.1
    lr_beta: float = 0.05
    max_domains: int = 200_000
    falsify_top: int = 8
    branch_candidates: int = 1


@dataclass
class BabTarget:
    """One output row ``row`` over the box [lower, upper] (each (Ds,)); ``group``: targets that stop together."""

    lower: np.ndarray
    upper: np.ndarray
    row: int
    group: int
    root_ub: float = math.inf  # a sound residual upper bound already known (e.g. the procedure's root bound)


@dataclass
class BabResult:
    """``status``: HOLDS | VIOLATED | UNKNOWN; ``upper``: sound residual upper bound over the box
    (max over the open leaves, or the proved leaves' max when HOLDS); ``best_found``: the largest
    compiled residual seen at a concrete input (-inf if none evaluated)."""

    status: str
    upper: float
    best_found: float = -math.inf
    domains: int = 0
    max_depth: int = 0
    stuck: int = 0
    open_domains: int = 0
    lp_leaves: int = 0  # affine subdomains closed (or refuted) by an exact LP


class _Net:
    """Torch float64 view of a ReLU-only CompiledNet: hidden layers 0..H-1, output layer H."""

    def __init__(self, net: CompiledNet) -> None:
        if not net.relu_only:
            raise CertificationError("ReLU branch and bound needs a network of identity and ReLU neurons only")
        self.net = net
        self.ws = [torch.from_numpy(lay.weight) for lay in net.layers]
        self.bs = [torch.from_numpy(lay.bias) for lay in net.layers]
        self.relu = [torch.from_numpy(lay.act == ACT_RELU) for lay in net.layers]
        self.hidden = len(net.layers) - 1
        self.widths = [lay.out_dim for lay in net.layers[:-1]]
        self.post_kind = net.post_kind
        self.post_scale = net.post_scale
        self.post_offset = net.post_offset

    def post(self, rows: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """Monotone post-map of raw values (B,) at rows (B,) -> residuals (B,)."""
        kind = self.post_kind[rows]
        out = raw.astype(np.float64).copy()
        with np.errstate(over="ignore", invalid="ignore"):
            sig = self.post_scale[rows] / (1.0 + np.exp(-raw)) + self.post_offset[rows]
            tnh = self.post_scale[rows] * np.tanh(raw) + self.post_offset[rows]
        out = np.where(kind == POST_SIGMOID, sig, out)
        out = np.where(kind == POST_TANH, tnh, out)
        out[np.isnan(out)] = np.inf
        return out


@dataclass
class _Domains:
    """A batch of subdomains (N of them). Per hidden layer j: split (N, n_j) int8, lb/ub (N, n_j),
    alpha/beta (N, n_j). ``bound``: raw upper bound (N,); ``branch``: chosen (layer, neuron) (N, 2)."""

    tgt: torch.Tensor
    depth: torch.Tensor
    split: list[torch.Tensor]
    lb: list[torch.Tensor]
    ub: list[torch.Tensor]
    alpha: list[torch.Tensor]
    beta: list[torch.Tensor]
    bound: torch.Tensor
    branch: torch.Tensor = field(default_factory=lambda: torch.zeros((0, 2), dtype=torch.long))

    def __len__(self) -> int:
        return int(self.tgt.shape[0])

    def take(self, idx: torch.Tensor) -> _Domains:
        return _Domains(self.tgt[idx], self.depth[idx], [s[idx] for s in self.split], [x[idx] for x in self.lb],
                        [x[idx] for x in self.ub], [x[idx] for x in self.alpha], [x[idx] for x in self.beta],
                        self.bound[idx], self.branch[idx])

    @staticmethod
    def cat(parts: list[_Domains]) -> _Domains:
        nonempty = [p for p in parts if len(p)]
        if len(nonempty) <= 1:
            return nonempty[0] if nonempty else parts[0]
        parts = nonempty
        h = len(parts[0].split)
        return _Domains(
            torch.cat([p.tgt for p in parts]), torch.cat([p.depth for p in parts]),
            [torch.cat([p.split[j] for p in parts]) for j in range(h)], [torch.cat([p.lb[j] for p in parts]) for j in range(h)],
            [torch.cat([p.ub[j] for p in parts]) for j in range(h)], [torch.cat([p.alpha[j] for p in parts]) for j in range(h)],
            [torch.cat([p.beta[j] for p in parts]) for j in range(h)], torch.cat([p.bound for p in parts]),
            torch.cat([p.branch for p in parts]),
        )


_T4 = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def _relax(lb: torch.Tensor, ub: torch.Tensor, relu: torch.Tensor) -> _T4:
    """ReLU relaxation on [lb, ub] (each (N, n)): -> (slope_up, icpt_up, adaptive slope_lo, unstable mask).

    slope_lo * z <= relu(z) <= slope_up * z + icpt_up; identity neurons and stable ReLUs are exact.
    """
    unstable = relu & (lb < 0) & (ub > 0)
    inactive = relu & (ub <= 0)
    one = torch.ones_like(lb)
    zero = torch.zeros_like(lb)
    denom = torch.where(unstable, ub - lb, one)
    su = torch.where(unstable, ub / denom, torch.where(inactive, zero, one))
    cu = torch.where(unstable, -su * lb, zero)
    sl = torch.where(unstable, (ub >= -lb).to(lb.dtype), torch.where(inactive, zero, one))
    return su, cu, sl, unstable


def _backward(
    nn_: _Net,
    k: int,
    lam: torch.Tensor,
    relax: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    centre: torch.Tensor,
    radius: torch.Tensor,
    beta_terms: list[torch.Tensor] | None = None,
    keep_h: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """Upper bounds of ``lam @ z_k`` over the relaxed subdomains.

    lam: (N, m, n_k) coefficients on layer k's pre-activations; relax[j] = (slope_up, icpt_up,
    slope_lo), each (N, n_j), for j < k; beta_terms[j] (N, n_j): beta_j * sigma_j added to the
    coefficients on z_j; centre, radius: (N, Ds) of the boxes.
    -> (upper (N, m), input coefficients (N, m, Ds), per-layer coefficients on relu(z_j) (N, m, n_j) if keep_h).
    """
    const = lam @ nn_.bs[k]  # (N, m)
    hs: list[torch.Tensor] = []
    for j in range(k - 1, -1, -1):
        a = lam @ nn_.ws[j + 1]  # (N, m, n_j) coefficients on h_j
        if keep_h:
            hs.append(a)
        su, cu, sl = relax[j]
        pos = a.clamp(min=0.0)
        const = const + torch.bmm(pos, cu.unsqueeze(-1)).squeeze(-1)
        lam = a * sl.unsqueeze(1) + pos * (su - sl).unsqueeze(1)  # = pos * su + neg * sl
        if beta_terms is not None:
            lam = lam + beta_terms[j].unsqueeze(1)
        const = const + lam @ nn_.bs[j]
    ax = lam @ nn_.ws[0]  # (N, m, Ds)
    upper = const + (ax @ centre.unsqueeze(-1)).squeeze(-1) + (ax.abs() @ radius.unsqueeze(-1)).squeeze(-1)
    hs.reverse()
    return upper, ax, hs


def _intermediate(
    nn_: _Net, centre: torch.Tensor, radius: torch.Tensor, split: list[torch.Tensor],
    plb: list[torch.Tensor] | None, pub: list[torch.Tensor] | None, start: int = 0,
) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """Hidden pre-activation bounds under the splits -> (lb list, ub list, empty (N,) bool).

    Layers < ``start`` keep the parent's bounds (only clamped by the splits); the parent's
    bounds (plb/pub) are intersected in everywhere.
    """
    n = centre.shape[0]
    lbs: list[torch.Tensor] = []
    ubs: list[torch.Tensor] = []
    relax: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    empty = torch.zeros(n, dtype=torch.bool)
    for k in range(nn_.hidden):
        if plb is not None and pub is not None and k < start:
            lb, ub = plb[k].clone(), pub[k].clone()
        elif k == 0:
            mid = centre @ nn_.ws[0].T + nn_.bs[0]
            rad = radius @ nn_.ws[0].abs().T
            lb, ub = mid - rad, mid + rad
        else:
            pl, pu = lbs[-1], ubs[-1]
            rl = nn_.relu[k - 1]
            hl = torch.where(rl, pl.clamp(min=0.0), pl)
            hu = torch.where(rl, pu.clamp(min=0.0), pu)
            hc, hr = (hl + hu) / 2, (hu - hl) / 2
            mid = hc @ nn_.ws[k].T + nn_.bs[k]
            rad = hr @ nn_.ws[k].abs().T
            lb, ub = mid - rad, mid + rad
            if plb is not None and pub is not None:
                lb = torch.maximum(lb, plb[k])
                ub = torch.minimum(ub, pub[k])
            # CROWN only where it can matter: unsplit ReLUs that are still unstable (a stable neuron's
            # relaxation is exact whatever its bounds)
            idx = _indices(nn_.relu[k] & (lb < 0) & (ub > 0) & (split[k] == 0))
            q = idx.shape[1]
            if q:
                lam_u = torch.zeros((n, q, nn_.widths[k]), dtype=torch.float64).scatter_(2, idx.unsqueeze(2), 1.0)
                lam = torch.cat([lam_u, -lam_u], 1)
                up, _, _ = _backward(nn_, k, lam, relax, centre, radius)
                # padding repeats a real neuron of the same subdomain: every written value is a sound bound of its neuron
                ub = ub.scatter(1, idx, torch.minimum(ub.gather(1, idx), up[:, :q]))
                lb = lb.scatter(1, idx, torch.maximum(lb.gather(1, idx), -up[:, q:]))
        if plb is not None and pub is not None:
            lb = torch.maximum(lb, plb[k])
            ub = torch.minimum(ub, pub[k])
        s = split[k]
        lb = torch.where(s > 0, lb.clamp(min=0.0), lb)
        ub = torch.where(s < 0, ub.clamp(max=0.0), ub)
        empty |= (lb > ub + _EMPTY_TOL * (1.0 + lb.abs() + ub.abs())).any(1)
        lbs.append(lb)
        ubs.append(ub)
        su, cu, sl, _ = _relax(lb, ub, nn_.relu[k])
        relax.append((su, cu, sl))
    return lbs, ubs, empty


def _indices(mask: torch.Tensor) -> torch.Tensor:
    """mask (N, n) bool -> (N, Q) indices of each row's True columns, Q = the largest count.

    Rows with fewer than Q repeat their first True column (column 0 if none).
    """
    counts = mask.sum(1)
    q = int(counts.max()) if mask.numel() else 0
    if q == 0:
        return torch.zeros((mask.shape[0], 0), dtype=torch.long)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :q]
    valid = torch.arange(q).unsqueeze(0) < counts.unsqueeze(1)
    return torch.where(valid, order, order[:, :1])


def _optimise(
    nn_: _Net, d: _Domains, centre: torch.Tensor, radius: torch.Tensor, iters: int, opts: BabOptions, rows: torch.Tensor,
    deadline: float = math.inf,
) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """Optimise alpha (and beta where splits exist) for the output rows; updates d.alpha/d.beta in place.

    The steps stop early at ``deadline`` (perf_counter seconds): every iterate is a sound bound, so
    the best one so far is kept.

    -> (best raw upper bounds (N,), input coefficients at the best (N, Ds), coefficients on relu(z_j) (N, n_j)).
    """
    h = nn_.hidden
    len(d)
    fixed = [_relax(d.lb[j], d.ub[j], nn_.relu[j]) for j in range(h)]
    lam0 = torch.nn.functional.one_hot(rows, nn_.net.out_dim).to(torch.float64).unsqueeze(1)  # (N, 1, R)
    has_split = any(bool((s != 0).any()) for s in d.split)

    def evaluate(alpha: list[torch.Tensor], beta: list[torch.Tensor] | None, keep_h: bool):  # type: ignore[no-untyped-def]
        relax = []
        for j in range(h):
            su, cu, sl, unst = fixed[j]
            relax.append((su, cu, torch.where(unst, alpha[j], sl)))
        bt = None
        if beta is not None:
            bt = [beta[j] * d.split[j].to(torch.float64) for j in range(h)]
        up, ax, hs = _backward(nn_, h, lam0, relax, centre, radius, bt, keep_h)
        return up[:, 0], ax[:, 0], [x[:, 0] for x in hs]

    with torch.no_grad():
        best, best_ax, _ = evaluate(d.alpha, d.beta if has_split else None, False)
    best_alpha = [a.clone() for a in d.alpha]
    best_beta = [b.clone() for b in d.beta]
    if iters > 0:
        alpha = [a.clone().requires_grad_(True) for a in d.alpha]
        beta = [b.clone().requires_grad_(True) for b in d.beta]
        params = alpha + (beta if has_split else [])
        lrs = [opts.lr_alpha] * len(alpha) + [opts.lr_beta] * (len(beta) if has_split else 0)
        optim = _Adam(params, lrs)
        for _ in range(iters):
            if time.perf_counter() >= deadline:
                break
            up, ax, _ = evaluate(alpha, beta if has_split else None, False)
            better = up.detach() < best
            if bool(better.any()):
                best = torch.where(better, up.detach(), best)
                best_ax = torch.where(better.unsqueeze(1), ax.detach(), best_ax)
                for j in range(h):
                    best_alpha[j] = torch.where(better.unsqueeze(1), alpha[j].detach(), best_alpha[j])
                    best_beta[j] = torch.where(better.unsqueeze(1), beta[j].detach(), best_beta[j])
            loss = torch.where(torch.isfinite(up), up, torch.zeros_like(up)).sum()
            grads = torch.autograd.grad(loss, params, allow_unused=True)
            optim.step(grads)
            with torch.no_grad():
                for a in alpha:
                    a.nan_to_num_(nan=0.5).clamp_(0.0, 1.0)
                for b in beta:
                    b.nan_to_num_(nan=0.0).clamp_(min=0.0)
        up, ax, _ = evaluate([a.detach() for a in alpha], [b.detach() for b in beta] if has_split else None, False)
        better = up < best
        best = torch.where(better, up, best)
        best_ax = torch.where(better.unsqueeze(1), ax, best_ax)
        for j in range(h):
            best_alpha[j] = torch.where(better.unsqueeze(1), alpha[j].detach(), best_alpha[j])
            best_beta[j] = torch.where(better.unsqueeze(1), beta[j].detach(), best_beta[j])
    d.alpha = best_alpha
    d.beta = best_beta
    with torch.no_grad():
        _, _, hs = evaluate(best_alpha, best_beta if has_split else None, True)
    return best, best_ax, hs


class _Adam:
    """Adam (Kingma & Ba) on a list of tensors, in place; written out to avoid torch.optim's import cost."""

    def __init__(self, params: list[torch.Tensor], lrs: list[float], betas: tuple[float, float] = (0.9, 0.999)) -> None:
        self.params, self.lrs, self.betas = params, lrs, betas
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    def step(self, grads: tuple[torch.Tensor | None, ...]) -> None:
        self.t += 1
        b1, b2 = self.betas
        keep = [k for k, g in enumerate(grads) if g is not None]
        if not keep:
            return
        ps = [self.params[k] for k in keep]
        ms = [self.m[k] for k in keep]
        vs = [self.v[k] for k in keep]
        gs = [torch.nan_to_num(grads[k], nan=0.0, posinf=0.0, neginf=0.0) for k in keep]  # type: ignore[arg-type]
        with torch.no_grad():
            # multi-tensor ops (as torch.optim uses): one call per step for all layers
            torch._foreach_mul_(ms, b1)
            torch._foreach_add_(ms, gs, alpha=1 - b1)
            torch._foreach_mul_(vs, b2)
            torch._foreach_addcmul_(vs, gs, gs, value=1 - b2)
            denom = torch._foreach_sqrt(torch._foreach_div(vs, 1 - b2**self.t))
            torch._foreach_add_(denom, 1e-8)
            torch._foreach_addcdiv_(ps, ms, denom, [-self.lrs[k] / (1 - b1**self.t) for k in keep])


def _candidates(nn_: _Net, d: _Domains, hs: list[torch.Tensor], k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Top-k unsplit unstable ReLUs per subdomain by intercept score -> (layer (N, k), neuron (N, k), valid (N, k))."""
    scores = []
    for j in range(nn_.hidden):
        lb, ub = d.lb[j], d.ub[j]
        unstable = nn_.relu[j] & (lb < 0) & (ub > 0) & (d.split[j] == 0)
        a = hs[j]
        width = torch.where(unstable, ub - lb, torch.ones_like(lb))
        icpt = a.clamp(min=0.0) * (-ub * lb / width)
        sc = icpt + 1e-4 * a.abs() * width
        scores.append(torch.where(unstable, sc, torch.full_like(sc, -1.0)))
    allsc = torch.cat(scores, 1)
    k = min(k, allsc.shape[1])
    top_sc, top = allsc.topk(k, dim=1)
    valid = top_sc >= 0
    offsets = np.cumsum([0, *nn_.widths])
    layer = torch.from_numpy(np.searchsorted(offsets, top.numpy(), side="right") - 1).to(torch.long)
    neuron = top - torch.from_numpy(offsets).to(torch.long)[layer.clamp(max=nn_.hidden - 1)]
    return layer, neuron, valid


def _choose_branch(
    nn_: _Net, d: _Domains, hs: list[torch.Tensor], centre: torch.Tensor, radius: torch.Tensor, rows: torch.Tensor, k: int,
) -> torch.Tensor:
    """(N, 2) (layer, neuron) to split next; layer -1 where no unstable unsplit ReLU is left.

    Filtered smart branching: of the top-k candidates by intercept score, pick the one whose worse
    child has the smallest bound, each child bounded once with the parent's alpha, beta and
    intermediate bounds and the candidate's relaxation fixed to its sign (a cheap estimate).
    """
    layer, neuron, valid = _candidates(nn_, d, hs, k)
    n, kk = layer.shape
    if kk == 0:
        return torch.full((n, 2), -1, dtype=torch.long)
    if kk > 1 and bool(valid[:, 1:].any()):
        reps = 2 * kk
        relax = []
        for j in range(nn_.hidden):
            su, cu, sl, unst = _relax(d.lb[j], d.ub[j], nn_.relu[j])
            sl = torch.where(unst, d.alpha[j], sl)
            su, cu, sl = (x.repeat(reps, 1) for x in (su, cu, sl))
            for v in range(reps):
                c, sign = v % kk, 1.0 if v < kk else 0.0
                m = (layer[:, c] == j) & valid[:, c]
                idx = torch.nonzero(m).squeeze(1)
                if idx.numel():
                    rr = v * n + idx
                    nn_idx = neuron[idx, c]
                    su[rr, nn_idx] = sign
                    sl[rr, nn_idx] = sign
                    cu[rr, nn_idx] = 0.0
            relax.append((su, cu, sl))
        bt = [(d.beta[j] * d.split[j].to(torch.float64)).repeat(reps, 1) for j in range(nn_.hidden)]
        lam0 = torch.nn.functional.one_hot(rows, nn_.net.out_dim).to(torch.float64).unsqueeze(1).repeat(reps, 1, 1)
        with torch.no_grad():
            up, _, _ = _backward(nn_, nn_.hidden, lam0, relax, centre.repeat(reps, 1), radius.repeat(reps, 1), bt)
        est = up[:, 0].reshape(2, kk, n).amax(0).T  # (N, k): the worse child per candidate
        est = torch.where(valid, est, torch.full_like(est, math.inf))
        pick = est.argmin(1)
    else:
        pick = torch.zeros(n, dtype=torch.long)
    ar = torch.arange(n)
    out_layer = torch.where(valid[ar, pick], layer[ar, pick], torch.full((n,), -1, dtype=torch.long))
    return torch.stack([out_layer, neuron[ar, pick]], 1)


def _bound_domains(
    nn_: _Net, d: _Domains, lo_t: torch.Tensor, hi_t: torch.Tensor, rows_t: torch.Tensor, iters: int, opts: BabOptions,
    start: int, parent: bool, deadline: float = math.inf,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bound the subdomains ``d`` in place (bounds, branch choice) -> (raw bounds (N,), empty (N,), maximisers (N, Ds))."""
    lo, hi = lo_t[d.tgt], hi_t[d.tgt]
    centre, radius = (lo + hi) / 2, (hi - lo) / 2
    rows = rows_t[d.tgt]
    with torch.no_grad():
        lbs, ubs, empty = _intermediate(nn_, centre, radius, d.split, d.lb if parent else None, d.ub if parent else None,
                                        start)
    d.lb, d.ub = lbs, ubs
    if not parent:  # start from CROWN's adaptive lower slopes
        d.alpha = [_relax(lbs[j], ubs[j], nn_.relu[j])[2] for j in range(nn_.hidden)]
    raw, ax, hs = _optimise(nn_, d, centre, radius, iters, opts, rows, deadline)
    relu_out = nn_.relu[-1][rows]
    raw = torch.where(relu_out, raw.clamp(min=0.0), raw)
    raw = torch.where(torch.isfinite(raw), raw, torch.full_like(raw, math.inf))
    if parent:
        raw = torch.minimum(raw, d.bound)  # the parent's bound holds on the child too
    raw = torch.where(empty, torch.full_like(raw, -math.inf), raw)
    d.bound = raw
    d.branch = _choose_branch(nn_, d, hs, centre, radius, rows, opts.branch_candidates)
    x_star = centre + torch.sign(ax) * radius
    return raw, empty, x_star


def _lp_leaf(nn_: _Net, d: _Domains, k: int, lo: np.ndarray, hi: np.ndarray, row: int) -> tuple[str, float, np.ndarray | None]:
    """Exact bound of a *stuck* subdomain k of ``d`` (every ReLU stable or split): the net is affine there.

    With the activation pattern fixed, z_j(x) = A_j x + c_j for every layer; the subdomain is the box
    with sigma_j z_j(x) >= 0 at the split neurons, and the output row is affine: one LP (scipy's HiGHS).
    -> ("empty" | "optimal" | "failed", raw upper bound (optimum + 1e-9 (1 + |optimum|) slack for the
    solver's tolerances, inf if failed), maximiser (Ds,) or None).
    """
    from scipy.optimize import linprog

    a_mat = nn_.ws[0].numpy()
    c_vec = nn_.bs[0].numpy()
    a_ub: list[np.ndarray] = []
    b_ub: list[np.ndarray] = []
    for j in range(nn_.hidden):
        split = d.split[j][k].numpy()
        sel = np.flatnonzero(split != 0)
        if sel.size:
            sg = split[sel].astype(np.float64)[:, None]
            a_ub.append(-sg * a_mat[sel])  # sigma z >= 0  <=>  -sigma A x <= sigma c
            b_ub.append(sg[:, 0] * c_vec[sel])
        relu = nn_.relu[j].numpy()
        lb, ub = d.lb[j][k].numpy(), d.ub[j][k].numpy()
        on = (~relu) | (lb >= 0) | (split > 0)
        on &= ~(relu & ((ub <= 0) | (split < 0)))
        a_mat = nn_.ws[j + 1].numpy() @ (on[:, None] * a_mat)
        c_vec = nn_.ws[j + 1].numpy() @ (on * c_vec) + nn_.bs[j + 1].numpy()
    obj = a_mat[row]
    res = linprog(-obj, A_ub=np.concatenate(a_ub) if a_ub else None, b_ub=np.concatenate(b_ub) if b_ub else None,
                  bounds=list(zip(lo.tolist(), hi.tolist())), method="highs",
                  options={"primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9})
    if res.status == 2:
        return "empty", -math.inf, None
    if res.status != 0 or res.x is None:
        return "failed", math.inf, None
    val = float(-res.fun + c_vec[row])
    return "optimal", val + 1e-9 * (1.0 + abs(val)), np.clip(np.asarray(res.x, dtype=np.float64), lo, hi)


def bab_bounds(net: CompiledNet, lower: np.ndarray, upper: np.ndarray, row: int, splits: list[np.ndarray],
               *, opts: BabOptions | None = None, iters: int = 30) -> tuple[float, bool]:
    """Sound raw upper bound of output ``row`` over the box [lower, upper] restricted by fixed ``splits``.

    splits[j] (n_j,) int in {-1, 0, +1} per hidden layer. -> (raw upper bound, proved empty).
    For tests and diagnostics; `relu_bab` is the search.
    """
    nn_ = _Net(net)
    o = opts or BabOptions()
    lo_t = torch.from_numpy(np.asarray(lower, dtype=np.float64)[None])
    hi_t = torch.from_numpy(np.asarray(upper, dtype=np.float64)[None])
    d = _root_domains(nn_, 1)
    d.split = [torch.from_numpy(np.asarray(s, dtype=np.int8)[None]) for s in splits]
    raw, empty, _ = _bound_domains(nn_, d, lo_t, hi_t, torch.tensor([row]), iters, o, 0, False)
    return float(raw[0]), bool(empty[0])


def _root_domains(nn_: _Net, n: int) -> _Domains:
    z = [torch.zeros((n, w), dtype=torch.float64) for w in nn_.widths]
    return _Domains(
        torch.arange(n), torch.zeros(n, dtype=torch.long), [torch.zeros((n, w), dtype=torch.int8) for w in nn_.widths],
        [x.clone() for x in z], [x.clone() for x in z], [x.clone() for x in z], [x.clone() for x in z],
        torch.full((n,), math.inf, dtype=torch.float64),
    )


def relu_bab(
    net: CompiledNet,
    targets: list[BabTarget],
    deadline: float,
    *,
    margin: float,
    on_candidate: Callable[[int, np.ndarray], bool],
    falsify: Callable[[list[int], np.ndarray, np.ndarray], list[bool]] | None = None,
    opts: BabOptions | None = None,
    error_terms: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[BabResult]:
    """Best-first ReLU-split branch and bound on every target until all are decided or ``deadline``.

    on_candidate(target, x (Ds,)) -> True if x is a verified violation (the target's group stops);
    it is called for subdomain maximisers whose compiled residual is > 0.
    falsify(target indices, lowers (M, Ds), uppers (M, Ds)) -> per-box verified-violation flags
    (PGD around the maximisers of the highest-bound subdomains; a True stops that target's group).
    error_terms: (raw shift (T,), residual shift (T,)) per target, from
    `fperror.ErrorModel.shift_terms` over the target's box: every residual bound is then
    ``post(raw + raw shift) + residual shift``, sound for the covered float semantics (the terms
    depend on the box only, and every subdomain lies in its target's box). None: exact post-map.
    -> one `BabResult` per target.
    """
    o = opts or BabOptions()
    nn_ = _Net(net)
    nt = len(targets)
    results = [BabResult("UNKNOWN", float(t.root_ub)) for t in targets]
    if nt == 0:
        return results
    if nn_.hidden == 0 or time.perf_counter() >= deadline:  # affine net (CROWN is exact) or no time at all
        return results
    lo_t = torch.from_numpy(np.stack([np.asarray(t.lower, np.float64) for t in targets]))
    hi_t = torch.from_numpy(np.stack([np.asarray(t.upper, np.float64) for t in targets]))
    rows_np = np.array([t.row for t in targets], dtype=np.int64)
    rows_t = torch.from_numpy(rows_np)
    groups = np.array([t.group for t in targets])
    stopped = np.zeros(nt, dtype=bool)  # violated (the whole group)
    closed_ub = np.full(nt, -math.inf)  # max residual bound over proved leaves
    best_found = np.full(nt, -math.inf)
    n_domains = np.zeros(nt, dtype=np.int64)
    max_depth = np.zeros(nt, dtype=np.int64)
    stuck_ub = np.full(nt, -math.inf)
    stuck = np.zeros(nt, dtype=np.int64)
    lp_leaves = np.zeros(nt, dtype=np.int64)
    root_res = np.array([t.root_ub for t in targets], dtype=np.float64)

    raw_shift = np.zeros(nt) if error_terms is None else np.asarray(error_terms[0], np.float64).reshape(nt)
    res_shift = np.zeros(nt) if error_terms is None else np.asarray(error_terms[1], np.float64).reshape(nt)

    def residual(tg: np.ndarray, raw: np.ndarray) -> np.ndarray:
        """Sound residual bounds (M,) from raw bounds (M,) of targets tg (M,)."""
        out = nn_.post(rows_np[tg], raw + raw_shift[tg]) + res_shift[tg]
        return np.where(np.isnan(out), math.inf, out)

    def check_points(tg: np.ndarray, xs: np.ndarray) -> None:
        """Evaluate the compiled residual at xs (M, Ds) for targets tg (M,); hand positives to on_candidate."""
        if tg.size == 0:
            return
        with torch.no_grad():
            res = net.residuals(torch.from_numpy(xs)).numpy()
        vals = res[np.arange(tg.size), rows_np[tg]]
        for t, v, x in zip(tg.tolist(), vals.tolist(), xs):
            best_found[t] = max(best_found[t], v)
            if v > 0.0 and not stopped[t] and on_candidate(t, x.copy()):
                stopped[groups == groups[t]] = True

    t_round = time.perf_counter()
    # memory caps: the intermediate-bound pass holds (subdomains, 2 x width, width) float64 coefficients,
    # and every stored subdomain ~5 float64 values per hidden neuron
    width = max(nn_.widths)
    per_pass = max(1, int(_PASS_ELEMENTS // (2 * width * width)))
    max_domains = int(min(o.max_domains, max(1000, _STORE_BYTES // (41 * sum(nn_.widths)))))
    parts = []
    for i in range(0, nt, per_pass):
        part = _root_domains(nn_, min(nt, i + per_pass) - i)
        part.tgt = part.tgt + i
        parts.append(part)
    raws, empties, xss = [], [], []
    for part in parts:
        if time.perf_counter() >= deadline:  # the root pass alone can outlast a budget on deep nets
            return results
        r_, e_, x_ = _bound_domains(nn_, part, lo_t, hi_t, rows_t, o.alpha_iters, o, 0, False, deadline)
        raws.append(r_)
        empties.append(e_)
        xss.append(x_)
    root = _Domains.cat(parts)
    raw, empty, xs = torch.cat(raws), torch.cat(empties), torch.cat(xss)
    n_domains += 1
    res = np.minimum(residual(np.arange(nt), raw.numpy()), root_res)
    check_points(np.arange(nt), xs.numpy())
    keep = np.ones(nt, dtype=bool)
    for t in range(nt):
        if bool(empty[t]) or res[t] <= -margin:
            closed_ub[t] = max(closed_ub[t], res[t]) if not bool(empty[t]) else closed_ub[t]
            keep[t] = False
    keep &= ~stopped
    open_d = root.take(torch.from_numpy(np.flatnonzero(keep)))
    cost_per_child = (time.perf_counter() - t_round) / max(1, nt)  # the root pass ran more iterations: an overestimate
    seq = 0
    while len(open_d) and time.perf_counter() < deadline:
        live = torch.from_numpy(~stopped[open_d.tgt.numpy()])
        if not bool(live.all()):
            open_d = open_d.take(torch.nonzero(live).squeeze(1))
            if not len(open_d):
                break
        # domains without a branchable neuron are affine pieces: one exact LP each; left open if it fails
        nob = open_d.branch[:, 0] < 0
        if bool(nob.any()):
            sd = open_d.take(torch.nonzero(nob).squeeze(1))
            for k, (t, b) in enumerate(zip(sd.tgt.tolist(), sd.bound.tolist())):
                if stopped[t] or time.perf_counter() >= deadline:
                    stuck[t] += 1
                    stuck_ub[t] = max(stuck_ub[t], float(residual(np.array([t]), np.array([b]))[0]))
                    continue
                status, lp_raw, x_lp = _lp_leaf(nn_, sd, k, lo_t[t].numpy(), hi_t[t].numpy(), int(rows_np[t]))
                lp_raw = min(lp_raw, b)
                if nn_.relu[-1][int(rows_np[t])]:
                    lp_raw = max(lp_raw, 0.0)
                r_lp = float(residual(np.array([t]), np.array([lp_raw]))[0])
                lp_leaves[t] += 1
                if x_lp is not None:
                    check_points(np.array([t]), x_lp[None])
                if status == "empty":
                    continue
                if r_lp <= -margin:
                    closed_ub[t] = max(closed_ub[t], r_lp)
                    continue
                stuck[t] += 1
                stuck_ub[t] = max(stuck_ub[t], r_lp)
            open_d = open_d.take(torch.nonzero(~nob).squeeze(1))
            if not len(open_d):
                break
        left = deadline - time.perf_counter()
        n_pick = int(min(o.batch, per_pass // 2 or 1, len(open_d), left / max(2.0 * cost_per_child, 1e-9)))
        if n_pick < 1:
            break
        t_round = time.perf_counter()
        order = torch.argsort(open_d.bound, descending=True)
        pick, rest = order[:n_pick], order[n_pick:]
        parents = open_d.take(pick)
        open_d = open_d.take(rest)
        kids = _Domains.cat([parents, parents.take(torch.arange(len(parents)))])
        kids = _Domains(kids.tgt, kids.depth + 1, [s.clone() for s in kids.split], kids.lb, kids.ub,
                        [a.clone() for a in kids.alpha], [b.clone() for b in kids.beta], kids.bound, kids.branch)
        n_p = len(parents)
        sign = torch.cat([torch.ones(n_p, dtype=torch.int8), -torch.ones(n_p, dtype=torch.int8)])
        layer, neuron = kids.branch[:, 0], kids.branch[:, 1]
        ar = torch.arange(len(kids))
        for j in range(nn_.hidden):
            m = layer == j
            if bool(m.any()):
                kids.split[j][ar[m], neuron[m]] = sign[m]
                kids.beta[j][ar[m], neuron[m]] = 0.0
        start = int(layer.min()) + 1  # layers up to the split layer keep the parent's bounds (then clamped)
        raw, empty, xs = _bound_domains(nn_, kids, lo_t, hi_t, rows_t, o.beta_iters, o, start, True, deadline)
        tg = kids.tgt.numpy()
        np.add.at(n_domains, tg, 1)
        np.maximum.at(max_depth, tg, kids.depth.numpy())
        res = residual(tg, raw.numpy())
        check_points(tg, xs.numpy())
        done = empty.numpy() | (res <= -margin)
        for t, r, e in zip(tg[done].tolist(), res[done].tolist(), empty.numpy()[done].tolist()):
            if not e:
                closed_ub[t] = max(closed_ub[t], r)
        still = ~done & ~stopped[tg]
        if falsify is not None and o.falsify_top > 0 and bool(still.any()):
            cand = np.flatnonzero(still)
            top = cand[np.argsort(-res[cand])[: o.falsify_top]]
            x_top = xs.numpy()[top]
            lo_np, hi_np = lo_t.numpy()[tg[top]], hi_t.numpy()[tg[top]]
            w = 0.05 * (hi_np - lo_np)
            flo, fhi = np.maximum(lo_np, x_top - w), np.minimum(hi_np, x_top + w)
            found = falsify(tg[top].tolist(), flo, fhi)
            for t, f in zip(tg[top].tolist(), found):
                if f:
                    stopped[groups == groups[t]] = True
            still &= ~stopped[tg]
        seq += 1
        open_d = _Domains.cat([open_d, kids.take(torch.from_numpy(np.flatnonzero(still)))])
        cost_per_child = (time.perf_counter() - t_round) / len(kids)
        if len(open_d) > max_domains:
            break
    # summarise: open leaves (never proved) keep their bounds; a target with none left HOLDS
    open_tg = open_d.tgt.numpy()
    open_res = residual(open_tg, open_d.bound.numpy()) if open_tg.size else np.zeros(0)
    for t in range(nt):
        r = results[t]
        r.best_found = float(best_found[t])
        r.domains = int(n_domains[t])
        r.max_depth = int(max_depth[t])
        r.stuck = int(stuck[t])
        r.lp_leaves = int(lp_leaves[t])
        mine = open_res[open_tg == t]
        r.open_domains = int(mine.size)
        if stopped[t]:
            r.status = "VIOLATED" if bool(np.any(groups[stopped] == groups[t])) else "UNKNOWN"
            r.upper = float(root_res[t])
            continue
        worst_open = float(mine.max()) if mine.size else -math.inf
        worst = max(worst_open, float(stuck_ub[t]), float(closed_ub[t]))
        r.upper = float(min(root_res[t], worst)) if math.isfinite(worst) else float(min(root_res[t], -margin))
        if mine.size == 0 and stuck[t] == 0:
            r.status = "HOLDS"
            r.upper = float(closed_ub[t]) if math.isfinite(closed_ub[t]) else float(min(root_res[t], -margin))
    return results
