"""Bound backends: sound upper bounds on a `CompiledNet`'s raw outputs over batches of boxes.

This is the ONLY module that imports ``bound_propagation`` (GPL-3.0, PyPI 0.4.x). Another
engine plugs in by subclassing `Backend` (one method, `upper`).

Methods:
  * ``ibp``          interval bound propagation;
  * ``crown``        CROWN with ``adaptive_relu=True`` (the lower ReLU slope is 0 or 1,
                     whichever is tighter; this matches auto_LiRPA's CROWN); intermediate
                     bounds are CROWN bounds intersected with IBP (done by the library);
  * ``alpha-crown``  alpha-CROWN (optimised lower ReLU slopes); on piecewise-linear nets the
                     native `alpha.NativeAlphaCrown` (one slope per output row, direction and
                     unstable ReLU; never looser than CROWN), else the library's (sigmoid/tanh);
  * ``best``         elementwise minimum of IBP, CROWN and alpha-CROWN (each is sound,
                     so the minimum is; the library's alpha-CROWN can come out looser than CROWN).
  * ``crown-ibp``    the cheap default of the procedure: min(CROWN, IBP);
  * ``crown-bp``     the library's CROWN even where the native one applies (for cross-checks);
  * ``alpha-crown-bp`` the library's alpha-CROWN even where the native one applies (cross-checks).

On piecewise-linear networks (identity and ReLU neurons only) ``crown`` runs `NativeCrown`,
a batched implementation of the same CROWN (adaptive lower ReLU slope, intermediate bounds
CROWN ∩ IBP) that bounds only the ReLUs that can be unstable and the requested outputs, in
large float64 GEMMs: about 10x faster than the library on wide nets. Its bounds are checked
against the library's and against dense sampling in the soundness tests. Tanh/sigmoid nets
always use the library.

All computation is float64. NaN or infinite bounds are replaced by +inf (never trusted).
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU, ACT_SIGMOID, ACT_TANH, CompiledNet, Layer
from sarpdsl.certification.fperror_interval import FLOAT32_SAFE_MAX, U64, gamma, underflow_eta
from sarpdsl.errors import BackendError, CertificationError

__all__ = [
    "Backend",
    "BoundPropagationBackend",
    "NativeCrown",
    "BestOfBackend",
    "make_backend",
    "preactivation_bounds",
    "BACKENDS",
]

BACKENDS = ("ibp", "crown", "alpha-crown", "crown-ibp", "best", "crown-bp", "alpha-crown-bp")
# memory budget of one chunk of boxes in NativeCrown: 2e6 / width^2 boxes (5 on the 592-wide prosthesis
# graph), as before. Measured under load ~17 on 2 cores (benchmarks/bench_alpha.py, part load): larger
# chunks cost more CPU and wall time, not less (the per-box unstable sets are padded to the chunk's largest)
CHUNK_BYTES = 160_000_000


def _import_bp():  # type: ignore[no-untyped-def]
    try:
        import bound_propagation as bp
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise BackendError("the bound-propagation package is not installed: pip install 'sarpdsl[certify]'") from exc
    logging.getLogger("bound_propagation").setLevel(logging.ERROR)
    return bp


class Backend(ABC):
    """Sound upper bounds on raw outputs. ``lower``, ``upper``: (B, Ds) float64 -> (B, R) float64."""

    name: str = "backend"

    @abstractmethod
    def upper(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray) -> np.ndarray: ...

    def upper_with_slopes(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Like `upper`, plus (B, R, Ds) input slopes of a linear upper bound if the method has them."""
        return self.upper(net, lower, upper), None


def _act_module(code: int) -> nn.Module:
    return {ACT_IDENTITY: nn.Identity, ACT_RELU: nn.ReLU, ACT_TANH: nn.Tanh, ACT_SIGMOID: nn.Sigmoid}[code]()


def _torch_model(layers: list[Layer], *, last_linear_only: bool = False) -> nn.Sequential:
    """The layered net as a float64 nn.Sequential of modules bound_propagation knows.

    Mixed activation layers become ``Parallel(act_1, act_2, ..., split_size=[n_1, n_2, ...])``.
    ``last_linear_only``: stop after the last layer's affine map (pre-activations).
    """
    bp = _import_bp()
    mods: list[nn.Module] = []
    for i, lay in enumerate(layers):
        lin = nn.Linear(lay.in_dim, lay.out_dim).double()
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(lay.weight))
            lin.bias.copy_(torch.from_numpy(lay.bias))
        lin.requires_grad_(False)
        mods.append(lin)
        if last_linear_only and i == len(layers) - 1:
            break
        groups = lay.groups()
        if len(groups) == 1:
            if groups[0][0] != ACT_IDENTITY:
                mods.append(_act_module(groups[0][0]))
        else:
            mods.append(bp.Parallel(*[_act_module(c) for c, _ in groups], split_size=[n for _, n in groups]))
    return nn.Sequential(*mods)


def _sanitize(ub: torch.Tensor) -> np.ndarray:
    out = ub.detach().to(torch.float64).cpu().numpy().copy()
    out[~np.isfinite(out)] = np.inf
    return out


def _chunk_size(layers: list[Layer], n_out: int, method: str) -> int:
    # CROWN keeps (B, width, width) relaxation matrices; keep them near 200 MB.
    width = max([lay.out_dim for lay in layers] + [n_out, 1])
    per_box = 8.0 * width * width * (6 if method == "alpha-crown" else 3)
    return int(max(1, min(4096, 2e8 // per_box)))


class BoundPropagationBackend(Backend):
    """IBP / CROWN / alpha-CROWN from ``bound_propagation``."""

    def __init__(self, method: str = "crown", *, alpha_iterations: int = 20, alpha_lr: float = 0.05) -> None:
        if method not in ("ibp", "crown", "alpha-crown"):
            raise CertificationError(f"unknown bound method {method!r}; expected ibp, crown or alpha-crown")
        self.method = method
        self.name = method
        self.alpha_iterations = alpha_iterations
        self.alpha_lr = alpha_lr

    def _bound_model(self, net: CompiledNet, depth: int | None) -> object:
        # cached on the net itself (never keyed by id(): a recycled id would reuse another net's model)
        key = ("bp", self.method, depth)
        model = net._torch_cache.get(key)  # type: ignore[call-overload]
        if model is None:
            layers = net.layers if depth is None else net.layers[: depth + 1]
            bp = _import_bp()
            factory = bp.BoundModelFactory(
                adaptive_relu=True,
                alpha_iterations=self.alpha_iterations,
                alpha_optimizer_params={"lr": self.alpha_lr, "betas": (0.5, 0.99)},
            )
            model = factory.build(_torch_model(layers, last_linear_only=depth is not None))
            net._torch_cache[key] = model  # type: ignore[index]
        return model

    def _run(
        self, model: object, lower: np.ndarray, upper: np.ndarray, *, want_lower: bool, slopes: bool
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        bp = _import_bp()
        lo = torch.from_numpy(np.ascontiguousarray(lower, dtype=np.float64))
        hi = torch.from_numpy(np.ascontiguousarray(upper, dtype=np.float64))
        region = bp.HyperRectangle(lo, hi)
        slope = None
        try:
            if self.method == "ibp":
                with torch.no_grad():
                    ib = model.ibp(region)  # type: ignore[attr-defined]
                lb_t, ub_t = ib.lower, ib.upper
            else:
                alpha = self.method == "alpha-crown"
                if alpha:
                    lin = model.crown(region, bound_lower=want_lower, bound_upper=True, alpha=True)  # type: ignore[attr-defined]
                else:
                    with torch.no_grad():
                        lin = model.crown(region, bound_lower=want_lower, bound_upper=True)  # type: ignore[attr-defined]
                with torch.no_grad():
                    ib = lin.concretize()
                lb_t, ub_t = ib.lower, ib.upper
                if slopes:
                    slope = lin.upper[0].detach().cpu().numpy().copy()
        except (RuntimeError, AssertionError, ValueError, IndexError) as exc:
            raise BackendError(f"bound_propagation {self.method} failed: {type(exc).__name__}: {exc}") from exc
        ub = _sanitize(ub_t)
        lb = None
        if want_lower:
            lb = -_sanitize(-lb_t)
        return ub, lb, slope

    def upper(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        return self.upper_with_slopes(net, lower, upper)[0]

    def upper_with_slopes(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        model = self._bound_model(net, None)
        step = _chunk_size(net.layers, net.out_dim, self.method)
        ubs, sls = [], []
        for i in range(0, lower.shape[0], step):
            ub, _, sl = self._run(model, lower[i : i + step], upper[i : i + step], want_lower=False, slopes=True)
            ubs.append(ub)
            sls.append(sl)
        ub_all = np.concatenate(ubs, 0) if ubs else np.zeros((0, net.out_dim))
        if any(s is None for s in sls) or not sls:
            return ub_all, None
        return ub_all, np.concatenate(sls, 0)  # type: ignore[arg-type]

    def interval(self, net: CompiledNet, depth: int, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sound (lb, ub), each (B, n_depth), on the pre-activations of layer ``depth``."""
        layers = net.layers[: depth + 1]
        model = self._bound_model(net, depth)
        step = _chunk_size(layers, layers[-1].out_dim, self.method)
        lbs, ubs = [], []
        for i in range(0, lower.shape[0], step):
            ub, lb, _ = self._run(model, lower[i : i + step], upper[i : i + step], want_lower=True, slopes=False)
            assert lb is not None
            lbs.append(lb)
            ubs.append(ub)
        return np.concatenate(lbs, 0), np.concatenate(ubs, 0)


class BestOfBackend(Backend):
    """Elementwise minimum of several sound backends."""

    def __init__(self, members: list[Backend], name: str) -> None:
        self.members = members
        self.name = name

    def upper(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        return self.upper_with_slopes(net, lower, upper)[0]

    def upper_with_slopes(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        best: np.ndarray | None = None
        slopes: np.ndarray | None = None
        for m in self.members:
            ub, sl = m.upper_with_slopes(net, lower, upper)
            best = ub if best is None else np.minimum(best, ub)
            if slopes is None and sl is not None:
                slopes = sl
        assert best is not None
        return best, slopes


def make_backend(name: str, *, alpha_iterations: int | None = None, alpha_lr: float | None = None,
                 alpha_intermediate: bool = False) -> Backend:
    """``ibp | crown | alpha-crown | crown-ibp | best | crown-bp | alpha-crown-bp`` -> a Backend.

    ``alpha_*``: settings of the native alpha-CROWN (``alpha-crown``, ``best``); None = its defaults.
    """
    if name in ("alpha-crown", "best"):
        from sarpdsl.certification.alpha import NativeAlphaCrown  # alpha imports this module

        kw: dict[str, object] = {"intermediate": alpha_intermediate}
        if alpha_iterations is not None:
            kw["iterations"] = alpha_iterations
        if alpha_lr is not None:
            kw["lr"] = alpha_lr
        if name == "alpha-crown":
            return NativeAlphaCrown(fallback=BoundPropagationBackend("alpha-crown"), **kw)  # type: ignore[arg-type]
        # the native alpha-CROWN already includes CROWN ∩ IBP; other nets take the minimum of the library's
        lib = BestOfBackend([NativeCrown(), BoundPropagationBackend("alpha-crown"), BoundPropagationBackend("ibp")], "best")
        best = NativeAlphaCrown(fallback=lib, **kw)  # type: ignore[arg-type]
        best.name = "best"
        return best
    if name == "ibp":
        return BoundPropagationBackend(name)
    if name == "alpha-crown-bp":
        return BoundPropagationBackend("alpha-crown")
    if name == "crown":
        return NativeCrown()
    if name == "crown-bp":
        return BoundPropagationBackend("crown")
    if name == "crown-ibp":
        return BestOfBackend([NativeCrown(), BoundPropagationBackend("ibp")], "crown-ibp")
    raise CertificationError(f"unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")


def preactivation_bounds(
    net: CompiledNet, lower: np.ndarray, upper: np.ndarray, *, method: str = "crown"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sound pre-activation bounds of every layer, CROWN ∩ IBP (or IBP only with method="ibp").

    lower, upper: (B, Ds) -> [(lb, ub) each (B, n_l)] for l = 0 .. L-1 (the last entry bounds the raw outputs).
    Intermediate layers' bounds are propagated layer by layer (each prefix network bounded separately;
    on piecewise-linear nets `NativeCrown` computes all layers in one pass).
    """
    if method != "ibp" and NativeCrown.applies(net):
        return NativeCrown().all_bounds(net, lower, upper)
    ibp = BoundPropagationBackend("ibp")
    out: list[tuple[np.ndarray, np.ndarray]] = []
    crown = BoundPropagationBackend("crown") if method != "ibp" else None
    for depth in range(len(net.layers)):
        lb, ub = ibp.interval(net, depth, lower, upper)
        if crown is not None:
            clb, cub = crown.interval(net, depth, lower, upper)
            lb, ub = np.maximum(lb, clb), np.minimum(ub, cub)
        out.append((lb, ub))
    return out


class NativeCrown(Backend):
    """CROWN for piecewise-linear layered nets (identity/ReLU neurons), batched over boxes.

    The same relaxation as the library's CROWN with ``adaptive_relu=True``: an unstable ReLU
    with pre-activation bounds l < 0 < u is bounded above by u (z - l) / (u - l) and below by
    z if u >= -l, else 0. Intermediate bounds are CROWN ∩ IBP, computed front to back (IBP is
    re-propagated from the tightened bounds, so they are never looser than the library's).
    Only ReLUs that IBP cannot prove stable in some box of the batch get a CROWN pass (a
    stable ReLU's relaxation does not depend on its exact bounds). Other nets fall back to
    the library (``fallback``).
    """

    name = "crown"

    def __init__(self, fallback: Backend | None = None, *, max_bytes: int = CHUNK_BYTES,
                 device_rounding: float | None = None) -> None:
        self.fallback = fallback
        self.max_bytes = max_bytes  # memory budget of one chunk of boxes (see CHUNK_BYTES)
        # unit roundoff of the models' arithmetic (2^-24: float32): bounds are then rigorous for the models as
        # they run in it, on a net compiled with device_rounding=True (see `_DeviceRounding`)
        self.device_rounding = device_rounding

    @staticmethod
    def applies(net: CompiledNet) -> bool:
        return net.relu_only

    def _fallback(self) -> Backend:
        if self.fallback is None:
            self.fallback = BoundPropagationBackend("crown")
        return self.fallback

    def _device(self, net: CompiledNet) -> _DeviceRounding | None:
        if self.device_rounding is None:
            return None
        if any(lay.rounded is None or lay.state_copy is None or lay.folded is None for lay in net.layers):
            raise CertificationError("device rounding needs a network compiled with device_rounding=True")
        return _DeviceRounding(net, float(self.device_rounding))

    def upper(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        return self.upper_with_slopes(net, lower, upper)[0]

    def upper_with_slopes(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        if not self.applies(net):
            return self._fallback().upper_with_slopes(net, lower, upper)
        ubs, sls = [], []
        for lo, hi in self._chunks(net, lower, upper):
            _, ub, sl = self._run(net, lo, hi, all_layers=False)
            ubs.append(ub)
            sls.append(sl)
        if not ubs:
            return np.zeros((0, net.out_dim)), np.zeros((0, net.out_dim, net.in_dim))
        return np.concatenate(ubs, 0), np.concatenate(sls, 0)

    def all_bounds(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Sound (lb, ub), each (B, n_l), on every layer's pre-activations (the last: raw outputs' pre-activations)."""
        if not self.applies(net):
            raise CertificationError("NativeCrown needs a network of identity and ReLU neurons only")
        parts: list[list[tuple[np.ndarray, np.ndarray]]] = []
        for lo, hi in self._chunks(net, lower, upper):
            pre, _, _ = self._run(net, lo, hi, all_layers=True)
            parts.append(pre)
        if not parts:
            return [(np.zeros((0, lay.out_dim)), np.zeros((0, lay.out_dim))) for lay in net.layers]
        return [
            (np.concatenate([p[k][0] for p in parts], 0), np.concatenate([p[k][1] for p in parts], 0))
            for k in range(len(net.layers))
        ]

    def _chunks(self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray):  # type: ignore[no-untyped-def]
        lower = np.ascontiguousarray(lower, dtype=np.float64)
        upper = np.ascontiguousarray(upper, dtype=np.float64)
        step = self.chunk_boxes(net)
        for i in range(0, lower.shape[0], step):
            yield lower[i : i + step], upper[i : i + step]

    def chunk_boxes(self, net: CompiledNet) -> int:
        """Boxes per chunk: about 10 live (B, width, width) float64 tensors in a backward pass fit ``max_bytes``."""
        width = max([lay.out_dim for lay in net.layers] + [net.in_dim, 1])
        return max(1, int(self.max_bytes // (80 * width * width)))

    def _weights(self, net: CompiledNet) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        key = ("native", "weights")
        cached = net._torch_cache.get(key)  # type: ignore[call-overload]
        if cached is None:
            cached = [
                (torch.from_numpy(lay.weight), torch.from_numpy(lay.bias), torch.from_numpy(lay.act == ACT_RELU))
                for lay in net.layers
            ]
            net._torch_cache[key] = cached  # type: ignore[index]
        return cached  # type: ignore[return-value]

    def _run(
        self, net: CompiledNet, lower: np.ndarray, upper: np.ndarray, *, all_layers: bool
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
        """-> (per-layer pre-activation bounds if all_layers, raw-output upper bounds (B, R), slopes (B, R, Ds))."""
        ws = self._weights(net)
        dev = self._device(net)
        with torch.no_grad():
            lo = torch.from_numpy(lower)
            hi = torch.from_numpy(upper)
            c, r = (lo + hi) / 2, (hi - lo) / 2
            if dev is not None:  # the rounded centre and radius still enclose the box
                r = r + 4.0 * U64 * torch.maximum(lo.abs(), hi.abs())
            n_layers = len(ws)
            pre: list[tuple[torch.Tensor, torch.Tensor]] = []
            relax: list[_Relax] = []
            out_ub = out_sl = None
            for k, (w, b, relu) in enumerate(ws):
                # IBP from the (tightened) bounds of the previous layer: exact for the first layer
                if k == 0:
                    hl, hu = lo, hi
                else:
                    pl, pu = pre[-1]
                    prelu = ws[k - 1][2]
                    hl = torch.where(prelu, pl.clamp(min=0.0), pl)
                    hu = torch.where(prelu, pu.clamp(min=0.0), pu)
                hc, hr = (hl + hu) / 2, (hu - hl) / 2
                if dev is not None:
                    hr = hr + 4.0 * U64 * torch.maximum(hl.abs(), hu.abs())
                    dev.layer(k, hl, hu)
                lb = hc @ w.T + b
                zr = hr @ w.abs().T
                lb, ub = lb - zr, lb + zr
                if dev is not None:  # the device's rounding and this sum's own (both in dev.rho[k])
                    lb, ub = lb - dev.rho[k], ub + dev.rho[k]
                last = k == n_layers - 1
                if k > 0:
                    if last:
                        rows = torch.arange(w.shape[0]).unsqueeze(0).expand(lb.shape[0], -1)
                    else:
                        rows = _per_box_indices(relu & (lb < 0) & (ub > 0))[0]
                    if rows.shape[1]:
                        both = all_layers or not last
                        cub, clb, sl = self._backward(ws, relax, c, r, k, rows, both, dev)
                        # every computed entry is a sound bound of the row it is indexed by (padding repeats real rows)
                        ub.scatter_(1, rows, torch.minimum(ub.gather(1, rows), cub))
                        if clb is not None:
                            lb.scatter_(1, rows, torch.maximum(lb.gather(1, rows), clb))
                        if last:
                            out_sl = sl
                elif last:
                    out_sl = w.expand(lo.shape[0], -1, -1).clone()
                pre.append((lb, ub))
                if dev is not None:
                    dev.bounded(lb, ub)
                if not last:
                    relax.append(_Relax.of(lb, ub, relu, slack=dev is not None))
                else:
                    out_ub = torch.where(relu, ub.clamp(min=0.0), ub)
            assert out_ub is not None and out_sl is not None
            if dev is not None:  # where a computed value may overflow, the rounding model (and any bound) fails
                over = dev.may_overflow(lo, hi)
                if bool(over.any()):
                    out_ub = torch.where(over.unsqueeze(1), torch.full_like(out_ub, math.inf), out_ub)
                    pre = [(torch.where(over.unsqueeze(1), torch.full_like(lb_, -math.inf), lb_),
                            torch.where(over.unsqueeze(1), torch.full_like(ub_, math.inf), ub_)) for lb_, ub_ in pre]
            pre_np = [(_sanitize(-lb_) * -1.0, _sanitize(ub_)) for lb_, ub_ in pre] if all_layers else []
            return pre_np, _sanitize(out_ub), out_sl.numpy().copy()

    @staticmethod
    def _backward(
        ws: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
        relax: list[_Relax],
        c: torch.Tensor,
        r: torch.Tensor,
        k: int,
        rows: torch.Tensor,
        both: bool,
        dev: _DeviceRounding | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """CROWN bounds on the pre-activations of layer k at per-box rows ``rows`` (B, m).

        With ``dev``, every layer's pre-activation j carries a perturbation |delta_j| <= dev.rho[j]
        (the device's rounding plus this pass's own float64 rounding at step j): a coefficient e on
        z_j adds |e| rho_j, bounded through the triangle inequality where e is a sum of parts; the
        running constants and the final concretisation add their own rounding.

        -> (upper (B, m), lower (B, m) or None, input slopes of the upper bound (B, m, Ds)).
        Coefficients lam (B, m, n_j) are pushed back layer by layer: a stable or identity
        neuron scales its column by its fixed slope; only the per-box unstable ReLUs need the
        sign-dependent choice between the upper and the lower relaxation. The upper-bound and
        lower-bound coefficients share one tensor until an unstable ReLU separates them.
        """
        w, b, _ = ws[k]
        nb, m = rows.shape
        const_u = b[rows]
        const_l = const_u.clone() if both else None
        lam_u = lam_l = torch.empty(0)
        shared = True
        # device mode: the perturbation terms (B, m) of the upper and lower bound, and the constants' rounding
        noise_u = noise_l = dev.rho[k].gather(1, rows) if dev is not None else None
        for j in range(k - 1, -1, -1):
            rx = relax[j]
            wj, bj, _ = ws[j]
            first = j == k - 1
            corr_u = corr_l = None
            if 2 * rx.idx.shape[1] > wj.shape[0]:
                # most neurons unstable: relax every column directly (two products instead of three)
                if first:  # the same rows in every box (typical for wide boxes): keep them (m, n), unbatched
                    lam0_u = lam0_l = w[rows[0]] if bool((rows == rows[:1]).all()) else w[rows]
                else:
                    lam0_u, lam0_l = lam_u, lam_l
                term = (dev.rho[j], dev.zmag[j]) if dev is not None else None
                lam_u, const_u, n_u = _relaxed_step(lam0_u, rx, wj, bj, const_u, upper=True, terms=term)
                if const_l is not None:
                    lam_l, const_l, n_l = _relaxed_step(lam0_l, rx, wj, bj, const_l, upper=False, terms=term)
                if noise_u is not None and noise_l is not None and n_u is not None:
                    noise_u = noise_u + n_u + 4.0 * U64 * const_u.abs()
                    if const_l is not None and n_l is not None:
                        noise_l = noise_l + n_l + 4.0 * U64 * const_l.abs()
                shared = False
                continue
            if rx.idx.shape[1]:
                if first:
                    lq_u = lq_l = w[rows.unsqueeze(2), rx.idx.unsqueeze(1)]  # (B, m, Q)
                else:
                    lq_u = torch.gather(lam_u, 2, rx.idx.unsqueeze(1).expand(nb, m, -1))
                    lq_l = lq_u if (shared or not both) else torch.gather(lam_l, 2, rx.idx.unsqueeze(1).expand(nb, m, -1))
                if dev is not None and noise_u is not None and noise_l is not None:
                    # the rounded slope difference su - slope_lo moves the relaxed line by <= u |z_j| per unit of lam
                    zq = torch.gather(dev.zmag[j], 1, rx.idx).unsqueeze(-1)  # (B, Q, 1)
                    noise_u = noise_u + 8.0 * U64 * torch.bmm(lq_u.abs(), zq).squeeze(-1)
                    noise_l = noise_l + 8.0 * U64 * torch.bmm(lq_l.abs(), zq).squeeze(-1)
                pos = lq_u.clamp(min=0.0)
                const_u = const_u + torch.bmm(pos, rx.icpt_u.unsqueeze(-1)).squeeze(-1)
                corr_u = pos * rx.dslope_u.unsqueeze(1)
                if const_l is not None:
                    neg = lq_l.clamp(max=0.0)
                    const_l = const_l + torch.bmm(neg, rx.icpt_u.unsqueeze(-1)).squeeze(-1)
                    corr_l = neg * rx.dslope_u.unsqueeze(1)
            sl = rx.slope_lo
            slb = sl * bj  # (B, n_j)
            if dev is not None and noise_u is not None and noise_l is not None:
                # coefficient on z_j: lam * slope_lo (+ corr at the unstable ReLUs); |.| by the triangle inequality
                rho_s = (sl * dev.rho[j]).unsqueeze(-1)  # (B, n_j, 1), slope_lo >= 0
                if first:
                    base = (rho_s.squeeze(-1) @ w.abs().T).gather(1, rows)
                    base_l = base
                else:
                    base = torch.bmm(lam_u.abs(), rho_s).squeeze(-1)
                    base_l = base if (shared or const_l is None) else torch.bmm(lam_l.abs(), rho_s).squeeze(-1)
                noise_u = noise_u + base
                noise_l = noise_l + base_l
                if corr_u is not None:
                    rho_q = torch.gather(dev.rho[j], 1, rx.idx).unsqueeze(-1)  # (B, Q, 1)
                    noise_u = noise_u + torch.bmm(corr_u.abs(), rho_q).squeeze(-1)
                    if corr_l is not None:
                        noise_l = noise_l + torch.bmm(corr_l.abs(), rho_q).squeeze(-1)
            if first:
                if 2 * m > w.shape[0]:  # most rows: multiply the full fixed matrix, then pick rows
                    full = torch.matmul(w, sl.unsqueeze(-1) * wj)  # (B, n_k, n_{j-1})
                    main_u = torch.gather(full, 1, rows.unsqueeze(-1).expand(-1, -1, wj.shape[1]))
                    c_u = torch.gather(slb @ w.T, 1, rows)
                else:
                    lam0 = w[rows]
                    main_u = _scaled_matmul(lam0, sl, wj)
                    c_u = torch.bmm(lam0, slb.unsqueeze(-1)).squeeze(-1)
                main_l, c_l = main_u, c_u
            else:
                main_u = _scaled_matmul(lam_u, sl, wj)
                c_u = torch.bmm(lam_u, slb.unsqueeze(-1)).squeeze(-1)
                if shared or const_l is None:
                    main_l, c_l = main_u, c_u
                else:
                    main_l = _scaled_matmul(lam_l, sl, wj)
                    c_l = torch.bmm(lam_l, slb.unsqueeze(-1)).squeeze(-1)
            const_u = const_u + c_u
            if const_l is not None:
                const_l = const_l + c_l
            if corr_u is not None:
                w_q, b_q = wj[rx.idx], bj[rx.idx]  # (B, Q, n_{j-1}), (B, Q)
                lam_u = main_u + torch.bmm(corr_u, w_q)
                const_u = const_u + torch.bmm(corr_u, b_q.unsqueeze(-1)).squeeze(-1)
                if corr_l is not None and const_l is not None:
                    lam_l = main_l + torch.bmm(corr_l, w_q)
                    const_l = const_l + torch.bmm(corr_l, b_q.unsqueeze(-1)).squeeze(-1)
                shared = False
            else:
                lam_u, lam_l = main_u, main_l
            if noise_u is not None and noise_l is not None:  # the constants' additions this step
                noise_u = noise_u + 4.0 * U64 * const_u.abs()
                if const_l is not None:
                    noise_l = noise_l + 4.0 * U64 * const_l.abs()
        lin_u = torch.bmm(lam_u, c.unsqueeze(-1)).squeeze(-1)
        rad_u = torch.bmm(lam_u.abs(), r.unsqueeze(-1)).squeeze(-1)
        upper = const_u + lin_u + rad_u
        if noise_u is not None:  # + the concretisation's rounding (inner sums of Ds + 2 terms)
            g = gamma(c.shape[1] + 4, U64)
            mag_c = torch.bmm(lam_u.abs(), c.abs().unsqueeze(-1)).squeeze(-1)
            upper = upper + noise_u + g * (const_u.abs() + mag_c + rad_u)
        upper = torch.where(torch.isfinite(upper), upper, torch.full_like(upper, math.inf))
        lower = None
        if const_l is not None:
            lin_l = torch.bmm(lam_l, c.unsqueeze(-1)).squeeze(-1)
            rad_l = torch.bmm(lam_l.abs(), r.unsqueeze(-1)).squeeze(-1)
            lower = const_l + lin_l - rad_l
            if noise_l is not None:
                g = gamma(c.shape[1] + 4, U64)
                mag_c = torch.bmm(lam_l.abs(), c.abs().unsqueeze(-1)).squeeze(-1)
                lower = lower - noise_l - g * (const_l.abs() + mag_c + rad_l)
            lower = torch.where(torch.isfinite(lower), lower, torch.full_like(lower, -math.inf))
        return upper, lower, lam_u


class _DeviceRounding:
    """Per-layer perturbation radii for `NativeCrown` on a net compiled with ``device_rounding=True``.

    The models run in floating point with unit roundoff ``u`` (2^-24 for float32; any summation order).
    A neuron the compiler marks ``rounded`` (n = the inner dimension of the model's sum) then computes
    ``W x' + b + delta`` with |delta| <= gamma_{n+1}(u) (|W| |x'| + |b|) + (n + 1) eta (the bound of
    `fperror`, part 1), where x' are the *computed* inputs: their bounds are this pass's own (rigorous)
    bounds of the previous layer; state copies are read rounded to float32 (|x' - s| <= u |s| + eta, an
    extra |W| (u |s| + eta)); a folded relu(v), relu(-v) carry sums both ReLUs, so its magnitude there
    is at most the carried value's plus twice its rounding. Exact neurons (carries, the residual) get
    no delta. Every layer also gets this pass's own float64 rounding at that step, 3 gamma_{n+16}(2^-53)
    (|W| |h| + |b| + delta): the IBP sum, the backward product through W, the coefficient, bias and
    intercept terms, each bounded by that magnitude times the coefficient CROWN applies to the layer.
    So ``rho[k]`` (B, n_k) bounds the perturbation of layer k's pre-activations, and every bound the
    pass computes is sound for the models as they run, which makes the intermediate bounds (and the
    relaxations built on them) sound too: no error term is left to add afterwards.
    """

    def __init__(self, net: CompiledNet, u: float) -> None:
        self.u = u
        self.eta = underflow_eta(u)
        self.layers = net.layers
        self.rho: list[torch.Tensor] = []
        self.rho_dev: list[torch.Tensor] = []
        self.zmag: list[torch.Tensor] = []
        key = ("device", "abs")
        cached = net._torch_cache.get(key)  # type: ignore[call-overload]
        if cached is None:  # |W|, |b| and each layer's input flags (state copy, folded) do not depend on the boxes
            cached = [(torch.from_numpy(np.abs(lay.weight)), torch.from_numpy(np.abs(lay.bias)),
                       *_input_flags(net.layers, k)) for k, lay in enumerate(net.layers)]
            net._torch_cache[key] = cached  # type: ignore[index]
        self._consts: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = cached  # type: ignore[assignment]

    def layer(self, k: int, hl: torch.Tensor, hu: torch.Tensor) -> None:
        """Radii of layer k from the (rigorous) bounds hl, hu (B, n_in) of its inputs."""
        lay = self.layers[k]
        assert lay.rounded is not None
        w_abs, b_abs, state, folded = self._consts[k]
        mag = torch.maximum(hl.abs(), hu.abs())
        prev = self.rho_dev[k - 1] if k > 0 else torch.zeros_like(mag)
        s_err = torch.where(state, self.u * mag + self.eta, torch.zeros_like(mag))
        mag_dev = mag + s_err + torch.where(folded, 2.0 * prev, torch.zeros_like(prev))
        n = torch.from_numpy(lay.rounded.astype(np.float64))
        rounded = n > 0
        g = torch.where(rounded, (n + 1) * self.u / (1.0 - (n + 1) * self.u), torch.zeros_like(n))
        wt = w_abs.T
        dev = g * (mag_dev @ wt + b_abs) + torch.where(rounded, (n + 1) * self.eta, torch.zeros_like(n))
        dev = dev + torch.where(rounded, s_err @ wt, torch.zeros_like(dev))
        own = 3.0 * gamma(lay.in_dim + 16, U64) * (mag @ wt + b_abs + dev)
        self.rho_dev.append(dev * (1.0 + 1e-10))
        self.rho.append((dev + own) * (1.0 + 1e-10) + 1e-300)

    def bounded(self, lb: torch.Tensor, ub: torch.Tensor) -> None:
        """Record the (rigorous) pre-activation bounds of the next layer, in order."""
        self.zmag.append(torch.maximum(lb.abs(), ub.abs()))

    def may_overflow(self, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """(B,) bool: boxes [lo, hi] (B, Ds) where a value the device computes (the state read in, any layer's
        pre-activation: ``zmag`` bounds the computed ones) may pass float32's range. Always False for roundoffs
        finer than float32's: float64 does not overflow at magnitudes the float64 bounds represent."""
        if self.u < 2.0**-40:
            return torch.zeros(lo.shape[0], dtype=torch.bool)
        top = torch.maximum(lo.abs(), hi.abs()).amax(1)
        for z in self.zmag:
            top = torch.maximum(top, z.amax(1))
        return ~(top <= FLOAT32_SAFE_MAX)  # NaN counts as overflow


def _input_flags(layers: list[Layer], k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Layer k's input columns (n_in,): exact state copies, folded relu-pair carries (the input itself: the state)."""
    if k == 0:
        n_in = layers[0].in_dim
        return torch.ones(n_in, dtype=torch.bool), torch.zeros(n_in, dtype=torch.bool)
    before = layers[k - 1]
    assert before.state_copy is not None and before.folded is not None
    return torch.from_numpy(before.state_copy), torch.from_numpy(before.folded)


def _relaxed_step(
    lam: torch.Tensor, rx: _Relax, w: torch.Tensor, b: torch.Tensor, const: torch.Tensor, *, upper: bool,
    terms: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One backward step through a relaxed layer and its affine map, relaxing every column.

    lam (B, M, n_j), or (M, n_j) when equal for every box -> (lam' (B, M, n_{j-1}), const' (B, M),
    perturbation term (B, M) or None); ``upper`` picks the upper relaxation where lam > 0 (for an upper
    bound) or where lam < 0 (for a lower bound). ``terms`` (device mode): (rho_j, |z_j| bound), each
    (B, n_j): the term is |eff| rho_j plus the rounding of eff itself (8 u |lam| |z_j|).
    """
    su, cu = rx.full_upper()
    nb = su.shape[0]
    part = lam.clamp(min=0.0) if upper else lam.clamp(max=0.0)
    d = (su - rx.slope_lo).unsqueeze(1)
    if lam.dim() == 2:  # shared coefficients: clamp once, one batched buffer
        big_m, n = lam.shape
        const = const + cu @ part.T
        eff = (part.unsqueeze(0) * d).addcmul_(lam.unsqueeze(0).expand(nb, -1, -1), rx.slope_lo.unsqueeze(1))
    else:
        _, big_m, n = lam.shape
        const = const + torch.bmm(part, cu.unsqueeze(-1)).squeeze(-1)
        # eff = lam * slope_lo + part * (slope_up - slope_lo), in place in `part` (one buffer, three passes)
        eff = part.mul_(d).addcmul_(lam, rx.slope_lo.unsqueeze(1))
    const = const + eff @ b
    noise = None
    if terms is not None:
        rho, zmag = terms
        lam_abs = lam.abs() if lam.dim() == 3 else lam.abs().unsqueeze(0).expand(nb, -1, -1)
        noise = (torch.bmm(eff.abs(), rho.unsqueeze(-1)) + 8.0 * U64 * torch.bmm(lam_abs, zmag.unsqueeze(-1))).squeeze(-1)
    return (eff.reshape(-1, n) @ w).reshape(nb, big_m, w.shape[1]), const, noise


def _scaled_matmul(lam: torch.Tensor, scale: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(lam * scale[:, None, :]) @ w for lam (B, M, n), scale (B, n), w (n, p), scaling the smaller operand."""
    nb, big_m, n = lam.shape
    if w.shape[1] < big_m:
        return torch.bmm(lam, scale.unsqueeze(-1) * w)
    return ((lam * scale.unsqueeze(1)).reshape(-1, n) @ w).reshape(nb, big_m, w.shape[1])


def _per_box_indices(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """mask (B, n) bool -> (idx (B, Q), valid (B, Q)): each box's True columns, padded to Q = max count.

    Padding repeats the box's first True column (column 0 if it has none) and is marked invalid.
    """
    counts = mask.sum(1)
    q = int(counts.max().item()) if mask.numel() else 0
    if q == 0:
        return torch.zeros((mask.shape[0], 0), dtype=torch.long), torch.zeros((mask.shape[0], 0), dtype=torch.bool)
    # stable sort puts the True columns first, in order
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :q]
    valid = torch.arange(q).unsqueeze(0) < counts.unsqueeze(1)
    idx = torch.where(valid, order, order[:, :1])
    return idx, valid


@dataclass
class _Relax:
    """One layer's linear relaxation: slope_lo * z <= act(z) <= slope_up * z + icpt_up on [lb, ub].

    ``slope_lo`` (B, n) for every neuron; at the per-box unstable ReLUs ``idx`` (B, Q) also
    ``dslope_u`` = slope_up - slope_lo and ``icpt_up`` (both (B, Q), 0 at padding).
    Elsewhere slope_up = slope_lo and icpt_up = 0.
    """

    slope_lo: torch.Tensor
    idx: torch.Tensor
    dslope_u: torch.Tensor
    icpt_u: torch.Tensor
    slope_up: torch.Tensor
    icpt_up: torch.Tensor

    @staticmethod
    def of(lb: torch.Tensor, ub: torch.Tensor, relu: torch.Tensor, *, slack: bool = False) -> _Relax:
        su, cu, sl = _relu_relaxation(lb, ub, relu)
        unstable = relu & (lb < 0) & (ub > 0)
        if slack:  # the rounded upper line su z + cu stays above relu on [lb, ub] (violation <= 3 u (ub - lb))
            cu = torch.where(unstable, cu + 5.0 * U64 * (ub - lb), cu)
        idx, valid = _per_box_indices(unstable)
        zero = torch.zeros((), dtype=lb.dtype)
        d = torch.where(valid, torch.gather(su - sl, 1, idx), zero)
        icpt = torch.where(valid, torch.gather(cu, 1, idx), zero)
        return _Relax(sl, idx, d, icpt, su, cu)

    def full_upper(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(slope_up, icpt_up), each (B, n), for every neuron."""
        return self.slope_up, self.icpt_up


def _relu_relaxation(lb: torch.Tensor, ub: torch.Tensor, relu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Linear relaxation per neuron (B, n): slope_lo * z <= act(z) <= slope_up * z + icpt_up on [lb, ub]."""
    one = torch.ones_like(lb)
    zero = torch.zeros_like(lb)
    unstable = relu & (lb < 0) & (ub > 0)
    inactive = relu & (ub <= 0)
    denom = torch.where(unstable, ub - lb, one)
    su = torch.where(unstable, ub / denom, torch.where(inactive, zero, one))
    cu = torch.where(unstable, -su * lb, zero)
    sl = torch.where(unstable, (ub >= -lb).to(lb.dtype), torch.where(inactive, zero, one))
    return su, cu, sl
