"""Native α-CROWN for piecewise-linear layered nets (identity and ReLU neurons), batched over boxes.

CROWN bounds a linear function of the outputs by substituting, layer by layer from the back,
a linear relaxation of every ReLU: above by the chord ``u (z - l) / (u - l)``, below by
``α z`` for any α in [0, 1]. CROWN fixes α (0 or 1, whichever is tighter in area); α-CROWN
treats α as free parameters and minimises the bound itself by projected gradient descent.

Here every *bounded row* has its own α: one per (box, output row, direction, unstable ReLU).
A lower bound on f is computed as minus an upper bound on -f, so upper and lower bounds are
rows of one batch with separate α (the library `bound_propagation` shares one α per neuron
across all outputs and both directions, which is why its α-CROWN can end up looser than
CROWN on some outputs). Per row the bound is a function of that row's α alone, so the summed
bound is minimised jointly with Adam, batched as large GEMMs over boxes x rows.

* α starts at CROWN's adaptive choice, so iteration 0 is CROWN's bound (with the same
  intermediate bounds, CROWN ∩ IBP from `NativeCrown`);
* after each projected Adam step (α clipped to [0, 1]) the bound is re-evaluated and the best
  value per row over all iterations is kept; the result is finally intersected with CROWN's
  (∩ IBP) output bounds, so it is never looser than CROWN on any row;
* ``intermediate=True`` first tightens the hidden layers front to back: each unstable ReLU's
  pre-activation lower and upper bounds become rows with their own α over the earlier layers,
  optimised the same way and intersected with the previous bounds (a neuron proved stable
  stops being relaxed); the final rows are then optimised over the tightened relaxations.

Every value computed is a valid bound for any α in [0, 1], so soundness does not depend on
the optimiser converging. Boxes are processed in chunks sized from a byte budget
(``memory_bytes``, which caps the memory of the α tensors, their Adam moments and autograd).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from sarpdsl.certification.backend import CHUNK_BYTES, Backend, NativeCrown, _per_box_indices, _sanitize
from sarpdsl.certification.compiler import ACT_RELU, CompiledNet
from sarpdsl.errors import CertificationError, ShapeError

__all__ = ["NativeAlphaCrown", "DEFAULT_ITERATIONS", "DEFAULT_LR", "DEFAULT_INTERMEDIATE", "DEFAULT_MEMORY_BYTES"]

# chosen by measurement on the prosthesis full-observation graph: lr 0.5 is best at every iteration
# count and the intermediate layers give most of the gain (bench_alpha_sweep.json: 5 steps with them
# beat 40 without); steps on the final rows are cheap next to the hidden layers' (bench_alpha_split_sweep.json,
# 16 held-out boxes: 30 final / 15 hidden steps 0.015 tighter than 10 / 10 for ~1.6x the CPU; 10 / 10 was
# 0.008 looser than auto_LiRPA's alpha-CROWN (20 steps) on the 64-box set, bench_alpha_autolirpa.json)
DEFAULT_ITERATIONS = 30
DEFAULT_LR = 0.5
DEFAULT_LR_DECAY = 0.98
DEFAULT_INTERMEDIATE = True
# ~4 boxes per chunk on the prosthesis graph (many on small nets): measured under load, chunks of 16
# boxes cost 1.6x the CPU of single boxes (padding to the chunk's largest unstable sets), 4 boxes 1.3x
# (benchmarks/results/bench_alpha_64.json, "chunks" -> "alpha")
DEFAULT_MEMORY_BYTES = 256_000_000
# bytes per (box, row, neuron) entry of one backward pass: α, its gradient and two Adam moments,
# and the tensors autograd keeps per layer (coefficients, clamped parts, relaxed products)
_BYTES_PER_ENTRY = 8 * 11


@dataclass
class _Layer:
    """One hidden layer's relaxation in one chunk of boxes, in per-box compressed coordinates.

    Stable inactive ReLUs are dropped (their output is 0). Each box keeps its unstable ReLUs
    first (``qu`` columns, padded), then its live stable neurons (active ReLUs and identity
    neurons, slope 1, padded): ``cols`` (B, q) neuron indices; padding has ``valid`` False
    and contributes exactly 0 (its weights, biases and slopes are zeroed).
    ``slope_up``/``icpt_up`` (B, qu): the chord of the unstable ReLUs; ``alpha0`` (B, qu):
    CROWN's adaptive lower slope there (1 if u >= -l else 0); ``bias`` (B, q): the layer's
    bias at ``cols``; ``weight`` (B, q, q_prev): the layer's weight restricted to ``cols`` and
    the previous layer's ``cols`` (all inputs for the first layer).
    """

    cols: torch.Tensor
    valid: torch.Tensor
    qu: int
    slope_up: torch.Tensor
    icpt_up: torch.Tensor
    alpha0: torch.Tensor
    bias: torch.Tensor
    weight: torch.Tensor

    @staticmethod
    def build(
        ws: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], bounds: list[tuple[torch.Tensor, torch.Tensor]], k: int
    ) -> list[_Layer]:
        """The compressed relaxations of hidden layers 0 .. k-1 from their pre-activation bounds (each (B, n_j))."""
        out: list[_Layer] = []
        prev_cols: torch.Tensor | None = None
        prev_valid: torch.Tensor | None = None
        for j in range(k):
            w, b, relu = ws[j]
            lb, ub = bounds[j]
            unstable = relu & (lb < 0) & (ub > 0)
            live = ~(relu & (ub <= 0)) & ~unstable
            u_idx, u_ok = _per_box_indices(unstable)
            a_idx, a_ok = _per_box_indices(live)
            cols = torch.cat([u_idx, a_idx], 1)
            valid = torch.cat([u_ok, a_ok], 1)
            zero = torch.zeros((), dtype=lb.dtype)
            lu, uu = torch.gather(lb, 1, u_idx), torch.gather(ub, 1, u_idx)
            su = torch.where(u_ok, uu / torch.where(u_ok, uu - lu, torch.ones_like(uu)), zero)
            cu = torch.where(u_ok, -su * lu, zero)
            alpha0 = torch.where(u_ok, (uu >= -lu).to(lb.dtype), zero)
            bias = torch.where(valid, b[cols], zero)
            if prev_cols is None:
                wc = w[cols]  # (B, q, Ds)
            else:
                assert prev_valid is not None
                wc = w[cols.unsqueeze(2), prev_cols.unsqueeze(1)] * prev_valid.unsqueeze(1)
            wc = wc * valid.unsqueeze(2)
            out.append(_Layer(cols, valid, int(u_idx.shape[1]), su, cu, alpha0, bias, wc))
            prev_cols, prev_valid = cols, valid
        return out


def _backward_work(net: CompiledNet) -> tuple[int, int]:
    """Backward-pass work of one bound (rows x widths crossed): (through the output rows, through the hidden
    layers' ReLUs in both directions)."""
    widths = [lay.out_dim for lay in net.layers]
    final = net.out_dim * sum(widths[:-1])
    inter = sum(2 * int(np.sum(net.layers[k].act == ACT_RELU)) * sum(widths[:k]) for k in range(1, len(widths) - 1))
    return final, inter


class NativeAlphaCrown(Backend):
    """α-CROWN with per-row, per-direction slopes for identity/ReLU nets; other nets use ``fallback``.

    iterations: projected Adam steps on the final rows (0 gives CROWN); intermediate_iterations:
    the same for the hidden layers' bounds (default: half of ``iterations``, rounded up); lr: Adam step size on α (decayed by
    ``lr_decay`` per step); intermediate: also optimise every hidden layer's bounds (about
    2-3x the cost, and most of the gain); memory_bytes: budget for one chunk of boxes (the
    chunk size is derived from it; at least one box is always processed); search_dtype: precision of the search
    for α (float32 halves its cost; the reported bound is always re-evaluated in float64 at
    the slopes found, and any slopes in [0, 1] give a sound bound); intersect_crown: take the
    elementwise best with CROWN ∩ IBP (off only to test the engine on its own).
    """

    name = "alpha-crown"

    def __init__(
        self,
        *,
        iterations: int = DEFAULT_ITERATIONS,
        intermediate_iterations: int | None = None,
        lr: float = DEFAULT_LR,
        lr_decay: float = DEFAULT_LR_DECAY,
        intermediate: bool = DEFAULT_INTERMEDIATE,
        memory_bytes: int = DEFAULT_MEMORY_BYTES,
        search_dtype: torch.dtype = torch.float32,
        intersect_crown: bool = True,
        fallback: Backend | None = None,
    ) -> None:
        if not (isinstance(iterations, int) and iterations >= 0):
            raise CertificationError(f"alpha-CROWN iterations must be an integer >= 0, got {iterations!r}")
        if intermediate_iterations is None:
            intermediate_iterations = (iterations + 1) // 2
        if not (isinstance(intermediate_iterations, int) and intermediate_iterations >= 0):
            raise CertificationError(
                f"alpha-CROWN intermediate iterations must be an integer >= 0, got {intermediate_iterations!r}"
            )
        if not (math.isfinite(lr) and lr > 0):
            raise CertificationError(f"alpha-CROWN learning rate must be a positive number, got {lr!r}")
        if not (math.isfinite(lr_decay) and 0 < lr_decay <= 1):
            raise CertificationError(f"alpha-CROWN lr decay must be in (0, 1], got {lr_decay!r}")
        if not memory_bytes > 0:
            raise CertificationError(f"alpha-CROWN memory budget must be positive, got {memory_bytes!r}")
        self.iterations = iterations
        self.intermediate_iterations = intermediate_iterations
        self.lr = float(lr)
        self.lr_decay = float(lr_decay)
        self.intermediate = bool(intermediate)
        self.memory_bytes = int(memory_bytes)
        if search_dtype not in (torch.float32, torch.float64):
            raise CertificationError(f"alpha-CROWN search dtype must be float32 or float64, got {search_dtype!r}")
        self.search_dtype = search_dtype
        self.intersect_crown = bool(intersect_crown)
        self.fallback = fallback
        self.crown = NativeCrown(max_bytes=min(memory_bytes, CHUNK_BYTES))

    @staticmethod
    def applies(net: CompiledNet) -> bool:
        return net.relu_only

    def _fallback(self) -> Backend:
        if self.fallback is None:
            from sarpdsl.certification.backend import BoundPropagationBackend

            self.fallback = BoundPropagationBackend("alpha-crown")
        return self.fallback

    def upper(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        return self.upper_with_slopes(net, lower, upper)[0]

    def upper_with_slopes(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        if not self.applies(net):
            return self._fallback().upper_with_slopes(net, lower, upper)
        _, ub, slopes = self.bounds(net, lower, upper, want_lower=False)
        assert ub is not None
        return ub, slopes

    def bounds(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray, *, want_lower: bool = True, want_upper: bool = True
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """Sound bounds on the raw outputs over boxes ``[lower[b], upper[b]]`` (each (B, Ds)).

        -> (lower bounds (B, R) or None, upper bounds (B, R) or None, input slopes (B, R, Ds) of
        the best linear upper bound, or None without ``want_upper``).
        """
        if not self.applies(net):
            raise CertificationError("the native alpha-CROWN needs a network of identity and ReLU neurons only")
        if not (want_lower or want_upper):
            raise CertificationError("alpha-CROWN: ask for the lower or the upper bound (or both)")
        lower = np.ascontiguousarray(lower, dtype=np.float64)
        upper = np.ascontiguousarray(upper, dtype=np.float64)
        if lower.ndim != 2 or lower.shape[1] != net.in_dim or upper.shape != lower.shape:
            raise ShapeError(
                f"box bounds have shapes {lower.shape} and {upper.shape}, the network expects (B, {net.in_dim}) for both"
            )
        lbs, ubs, sls = [], [], []
        step = self.chunk_boxes(net, want_lower and want_upper)
        for i in range(0, lower.shape[0], step):
            lb, ub, sl = self._chunk(net, lower[i : i + step], upper[i : i + step], want_lower, want_upper)
            lbs.append(lb)
            ubs.append(ub)
            sls.append(sl)
        n = lower.shape[0]
        r = net.out_dim

        def cat(parts: list[np.ndarray | None], shape: tuple[int, ...]) -> np.ndarray | None:
            if not parts:
                return np.zeros(shape)
            if any(p is None for p in parts):
                return None
            return np.concatenate(parts, 0)  # type: ignore[arg-type]

        return (
            cat(lbs, (n, r)) if want_lower else None,
            cat(ubs, (n, r)) if want_upper else None,
            cat(sls, (n, r, net.in_dim)) if want_upper else None,
        )

    def chunk_boxes(self, net: CompiledNet, both: bool = False) -> int:
        """Boxes per chunk: the largest backward pass (rows x sum of widths it crosses) fits ``memory_bytes``."""
        widths = [lay.out_dim for lay in net.layers]
        cost = (2 if both else 1) * net.out_dim * sum(widths[:-1])
        if self.intermediate:
            for k in range(1, len(widths) - 1):
                n_relu = int(np.sum(net.layers[k].act == ACT_RELU))
                cost = max(cost, 2 * n_relu * sum(widths[:k]))
        return max(1, int(self.memory_bytes // (_BYTES_PER_ENTRY * max(cost, 1))))

    def refine_cost_ratio(self, net: CompiledNet) -> float:
        """Predicted cost of this engine with ``intermediate`` over the same engine without it (>= 1).

        From the backward-pass work (rows x widths crossed): the hidden layers' ReLUs (both
        directions) against the output rows; an overestimate where they are mostly stable.
        """
        final, inter = _backward_work(net)
        return float(1.0 + inter / max(final, 1))

    def cost_over_crown(self, net: CompiledNet) -> float:
        """Predicted per-box cost of this engine over one CROWN pass (>= 1), from the backward-pass work
        (rows x widths crossed): its own CROWN pass, then ``iterations`` forward and backward passes
        through the output rows (and, with ``intermediate``, the hidden layers' ReLUs)."""
        final, inter = _backward_work(net)
        crown = max(final + inter, 1)
        steps = 2 * self.iterations * (final + (inter if self.intermediate else 0))
        return float(1.0 + steps / crown)

    # ---- one chunk ----------------------------------------------------------------------------
    def _chunk(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray, want_lower: bool, want_upper: bool
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        pre = self.crown.all_bounds(net, lower, upper)  # CROWN ∩ IBP, every layer (the last: outputs)
        ws = self.crown._weights(net)
        lo = torch.from_numpy(lower)
        hi = torch.from_numpy(upper)
        c, r = (lo + hi) / 2, (hi - lo) / 2
        nb = lower.shape[0]
        bounds = [(torch.from_numpy(lb).clone(), torch.from_numpy(ub).clone()) for lb, ub in pre]
        n_hidden = len(ws) - 1
        if self.intermediate:
            for k in range(1, n_hidden):
                lb_k, ub_k = bounds[k]
                idx, valid = _per_box_indices(ws[k][2] & (lb_k < 0) & (ub_k > 0))
                if idx.shape[1] == 0:
                    continue
                ones = torch.ones(idx.shape, dtype=torch.float64)
                best, _ = self._optimise(ws, _Layer.build(ws, bounds, k), k, torch.cat([idx, idx], 1),
                                         torch.cat([ones, -ones], 1), c, r, want_slopes=False,
                                         iterations=self.intermediate_iterations)
                q = idx.shape[1]
                inf = torch.full_like(best[:, :q], math.inf)
                # padding repeats a real row (its bound is sound for that row too); masked anyway
                bounds[k] = (
                    lb_k.scatter_reduce(1, idx, torch.where(valid, -best[:, q:], -inf), reduce="amax", include_self=True),
                    ub_k.scatter_reduce(1, idx, torch.where(valid, best[:, :q], inf), reduce="amin", include_self=True),
                )
        layers = _Layer.build(ws, bounds, n_hidden)
        n_out = ws[-1][0].shape[0]
        out_rows = torch.arange(n_out).unsqueeze(0).expand(nb, -1)
        parts, signs = [], []
        if want_upper:
            parts.append(out_rows)
            signs.append(torch.ones(nb, n_out, dtype=torch.float64))
        if want_lower:
            parts.append(out_rows)
            signs.append(-torch.ones(nb, n_out, dtype=torch.float64))
        best, lam = self._optimise(ws, layers, n_hidden, torch.cat(parts, 1), torch.cat(signs, 1), c, r,
                                   want_slopes=want_upper, iterations=self.iterations)
        crown_lb, crown_ub = bounds[-1]
        if not self.intersect_crown:  # tests: α-CROWN's own bound
            crown_lb, crown_ub = torch.full_like(crown_lb, -math.inf), torch.full_like(crown_ub, math.inf)
        relu_out = ws[-1][2]
        ub_np = lb_np = sl_np = None
        if want_upper:
            ub = torch.minimum(best[:, :n_out], crown_ub)
            ub = torch.where(relu_out, ub.clamp(min=0.0), ub)
            ub_np = _sanitize(ub)
            assert lam is not None
            sl_np = lam[:, :n_out].numpy().copy()
        if want_lower:
            lb = torch.maximum(-best[:, -n_out:], crown_lb)
            lb = torch.where(relu_out, lb.clamp(min=0.0), lb)
            lb_np = -_sanitize(-lb)
        return lb_np, ub_np, sl_np

    def _optimise(
        self,
        ws: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
        layers: list[_Layer],
        k: int,
        rows: torch.Tensor,
        sign: torch.Tensor,
        c: torch.Tensor,
        r: torch.Tensor,
        *,
        want_slopes: bool,
        iterations: int,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Minimise upper bounds of ``sign * z_k[rows]`` (z_k: layer k's pre-activations) over α.

        rows (B, m) long, sign (B, m) of ±1 -> (best bound (B, m), input slopes (B, m, Ds) of the
        best iterate, or None). The α of every (box, row, unstable ReLU of layer j) is separate:
        tensors (B, m, qu_j), started at CROWN's choice.
        """
        nb, m = rows.shape
        w, b, _ = ws[k]
        if k == 0:  # one affine map (the compiler folded every ReLU away): its range is exact, nothing to optimise
            lam0 = w[rows] * sign.unsqueeze(-1)
        else:
            prev = layers[k - 1]
            lam0 = w[rows.unsqueeze(2), prev.cols.unsqueeze(1)] * (prev.valid.unsqueeze(1) * sign.unsqueeze(-1))
        const0 = b[rows] * sign
        opt = [j for j in range(k) if layers[j].qu > 0]
        alphas = [lay.alpha0.unsqueeze(1).expand(nb, m, -1) for lay in layers]
        if opt and iterations > 0:
            found = self._search(layers, [alphas[j] for j in opt], opt, lam0, const0, c, r, iterations)
            for j, a in zip(opt, found):
                alphas[j] = a
        # the reported bound: float64, at the best slopes found (sound for any slopes in [0, 1])
        with torch.no_grad():
            bound, lam = _backward(layers, alphas, lam0, const0, c, r)
        bound = torch.where(torch.isfinite(bound), bound, torch.full_like(bound, math.inf))
        return bound, (lam if want_slopes else None)

    def _search(
        self,
        layers: list[_Layer],
        start: list[torch.Tensor],
        opt: list[int],
        lam0: torch.Tensor,
        const0: torch.Tensor,
        c: torch.Tensor,
        r: torch.Tensor,
        iterations: int,
    ) -> list[torch.Tensor]:
        """Projected Adam on α of the layers ``opt`` from ``start`` (each (B, m, qu_j)), in ``search_dtype``.

        -> per layer, the α of the iterate with the lowest bound, per row (iteration 0 included).
        """
        dt = self.search_dtype
        lays = [_Layer(lay.cols, lay.valid, lay.qu, *(x.to(dt) for x in (lay.slope_up, lay.icpt_up, lay.alpha0,
                                                                          lay.bias, lay.weight))) for lay in layers]
        lam0, const0, c, r = (x.to(dt) for x in (lam0, const0, c, r))
        alphas: list[torch.Tensor] = [lay.alpha0.unsqueeze(1).expand(lam0.shape[0], lam0.shape[1], -1) for lay in lays]
        for j, a in zip(opt, start):
            alphas[j] = a.to(dt).clone()
        best_alpha = [alphas[j].clone() for j in opt]
        best = torch.full(const0.shape, math.inf, dtype=dt)
        moments = [(torch.zeros_like(alphas[j]), torch.zeros_like(alphas[j])) for j in opt]
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        for t in range(iterations + 1):
            track = t < iterations
            for j in opt:
                alphas[j].requires_grad_(track)
            with torch.set_grad_enabled(track):
                bound, _ = _backward(lays, alphas, lam0, const0, c, r)
            with torch.no_grad():
                better = (bound < best).unsqueeze(-1)
                best = torch.where(better.squeeze(-1), bound, best)
                for q, j in enumerate(opt):
                    best_alpha[q] = torch.where(better, alphas[j].detach(), best_alpha[q])
            if not track:
                break
            grads = torch.autograd.grad(bound.sum(), [alphas[j] for j in opt])
            lr = self.lr * self.lr_decay**t
            with torch.no_grad():
                for q, (j, g) in enumerate(zip(opt, grads)):
                    m1, m2 = moments[q]
                    m1.mul_(beta1).add_(g, alpha=1 - beta1)
                    m2.mul_(beta2).addcmul_(g, g, value=1 - beta2)
                    step = (m1 / (1 - beta1 ** (t + 1))) / ((m2 / (1 - beta2 ** (t + 1))).sqrt_().add_(eps))
                    alphas[j] = alphas[j].detach().sub_(step.mul_(lr)).clamp_(0.0, 1.0)
        return [a.to(torch.float64) for a in best_alpha]


def _backward(
    layers: list[_Layer],
    alphas: list[torch.Tensor],
    lam: torch.Tensor,
    const: torch.Tensor,
    c: torch.Tensor,
    r: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Upper bound of ``lam . h_{k-1} + const`` over the boxes (center c, radius r, each (B, Ds)) for slopes α.

    lam (B, m, q_{k-1}) in the compressed coordinates of the last layer in ``layers``, const (B, m)
    -> (bound (B, m), input coefficients (B, m, Ds)). At each layer the unstable columns'
    positive part takes the chord and the negative part the line α z; live stable columns
    have slope 1. Sound for any α in [0, 1].
    """
    for j in range(len(layers) - 1, -1, -1):
        lay = layers[j]
        qu = lay.qu
        lam_s = lam[..., qu:]
        const = const + torch.bmm(lam_s, lay.bias[:, qu:].unsqueeze(-1)).squeeze(-1)
        nxt = torch.bmm(lam_s, lay.weight[:, qu:])
        if qu:
            lam_u = lam[..., :qu]
            coef = lam_u * torch.where(lam_u > 0, lay.slope_up.unsqueeze(1), alphas[j])
            const = const + torch.bmm(lam_u.clamp(min=0.0), lay.icpt_up.unsqueeze(-1)).squeeze(-1)
            const = const + torch.bmm(coef, lay.bias[:, :qu].unsqueeze(-1)).squeeze(-1)
            nxt = torch.baddbmm(nxt, coef, lay.weight[:, :qu])
        lam = nxt
    bound = const + torch.bmm(lam, c.unsqueeze(-1)).squeeze(-1) + torch.bmm(lam.abs(), r.unsqueeze(-1)).squeeze(-1)
    return bound, lam
