"""Bound backends: sound upper bounds on a `CompiledNet`'s raw outputs over batches of boxes.

This is the ONLY module that imports ``bound_propagation`` (GPL-3.0, PyPI 0.4.x). Another
engine plugs in by subclassing `Backend` (one method, `upper`).

Methods:
  * ``ibp``          interval bound propagation;
  * ``crown``        CROWN with ``adaptive_relu=True`` (the lower ReLU slope is 0 or 1,
                     whichever is tighter; this matches auto_LiRPA's CROWN); intermediate
                     bounds are CROWN bounds intersected with IBP (done by the library);
  * ``alpha-crown``  alpha-CROWN (optimised lower ReLU slopes and sigmoid tangents);
  * ``best``         elementwise minimum of IBP, CROWN and alpha-CROWN (each is sound,
                     so the minimum is; alpha-CROWN can come out looser than CROWN).
  * ``crown-ibp``    the cheap default of the procedure: min(CROWN, IBP).

All computation is float64. NaN or infinite bounds are replaced by +inf (never trusted).
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod

import numpy as np
import torch
from torch import nn

from ..errors import BackendError, CertificationError
from .compiler import ACT_IDENTITY, ACT_RELU, ACT_SIGMOID, ACT_TANH, CompiledNet, Layer

__all__ = ["Backend", "BoundPropagationBackend", "BestOfBackend", "make_backend", "preactivation_bounds", "BACKENDS"]

BACKENDS = ("ibp", "crown", "alpha-crown", "crown-ibp", "best")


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


def make_backend(name: str) -> Backend:
    """``ibp | crown | alpha-crown | crown-ibp | best`` -> a Backend."""
    if name in ("ibp", "crown", "alpha-crown"):
        return BoundPropagationBackend(name)
    if name == "crown-ibp":
        return BestOfBackend([BoundPropagationBackend("crown"), BoundPropagationBackend("ibp")], "crown-ibp")
    if name == "best":
        return BestOfBackend(
            [BoundPropagationBackend("crown"), BoundPropagationBackend("alpha-crown"), BoundPropagationBackend("ibp")],
            "best",
        )
    raise CertificationError(f"unknown backend {name!r}; expected one of {', '.join(BACKENDS)}")


def preactivation_bounds(
    net: CompiledNet, lower: np.ndarray, upper: np.ndarray, *, method: str = "crown"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sound pre-activation bounds of every layer, CROWN ∩ IBP (or IBP only with method="ibp").

    lower, upper: (B, Ds) -> [(lb, ub) each (B, n_l)] for l = 0 .. L-1 (the last entry bounds the raw outputs).
    Intermediate layers' bounds are propagated layer by layer (each prefix network bounded separately).
    """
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
