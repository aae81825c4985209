"""What every case study shares: progress, timing, model caching, MLP fitting, certify digests
and the report skeleton.

Kept generic (no prosthesis or navigation names): a case study supplies arrays, models and its
own report body; this module supplies the plumbing around them.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from sarpdsl.networks.models import atomic_write_bytes, load_model, mlp, model_hash, save_model

__all__ = [
    "progress",
    "Stopwatch",
    "cpu_seconds",
    "cache_key",
    "load_cached_models",
    "save_cached_models",
    "FitSettings",
    "channel_stats",
    "fold_normalisation",
    "SkipMLP",
    "fit_mlp",
    "subsample",
    "certify_summary",
    "clean_json",
    "provenance_html",
    "write_json_and_html",
]


def progress(msg: str, enabled: bool) -> None:
    """One progress line on stderr (stdout carries only results)."""
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def cpu_seconds() -> float:
    """CPU seconds of this process (``time.process_time``) plus those of its finished, reaped child
    processes (e.g. worker processes that ran part of the job)."""
    ch = os.times()
    return time.process_time() + ch.children_user + ch.children_system


@dataclass
class Stopwatch:
    """Wall and CPU seconds since construction (``time.perf_counter`` / `cpu_seconds`: this
    process and its reaped child processes)."""

    wall0: float = field(default_factory=time.perf_counter)
    cpu0: float = field(default_factory=cpu_seconds)

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.wall0

    @property
    def cpu_s(self) -> float:
        return cpu_seconds() - self.cpu0

    def to_json(self) -> dict[str, float]:
        return {"wall_s": self.wall_s, "cpu_s": self.cpu_s}


# --------------------------------------------------------------------------------------------
# model cache


def cache_key(payload: dict[str, Any], arrays: Iterable[np.ndarray] = ()) -> str:
    """A 16-hex-digit key over a JSON-able ``payload`` (configuration, seed, ...), the bytes of
    ``arrays`` (the training data) and the torch version (a new torch may train differently)."""
    h = hashlib.sha256()
    h.update(json.dumps(payload, sort_keys=True, default=str).encode())
    for arr in arrays:
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(torch.__version__.encode())
    return h.hexdigest()[:16]


def _cache_paths(cache_dir: Path, stem: str, names: Sequence[str]) -> tuple[list[Path], Path]:
    return [cache_dir / f"{name}_{stem}.sarpmodel" for name in names], cache_dir / f"train_{stem}.json"


def load_cached_models(
    cache_dir: str | Path, stem: str, names: Sequence[str]
) -> tuple[list[nn.Sequential], dict[str, Any]] | None:
    """Models ``<name>_<stem>.sarpmodel`` and their info ``train_<stem>.json`` from ``cache_dir``,
    or None when any is missing or a model's hash differs from the one recorded at save time."""
    paths, info_path = _cache_paths(Path(cache_dir), stem, names)
    if not all(p.is_file() for p in paths) or not info_path.is_file():
        return None
    models = [load_model(p) for p in paths]
    info = json.loads(info_path.read_text())
    hashes = info.get("model_hashes", {})
    # caches written before the harness existed recorded ``<name>_hash``
    if any(hashes.get(name, info.get(f"{name}_hash")) != model_hash(m) for name, m in zip(names, models, strict=True)):
        return None
    return models, info


def save_cached_models(cache_dir: str | Path, stem: str, models: dict[str, nn.Module], info: dict[str, Any]) -> None:
    """Save ``models`` (name -> model) and ``info`` (plus each model's hash) atomically into ``cache_dir``."""
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    paths, info_path = _cache_paths(cache, stem, list(models))
    for p, m in zip(paths, models.values(), strict=True):
        save_model(m, p)
    info = dict(info) | {"model_hashes": {name: model_hash(m) for name, m in models.items()}}
    atomic_write_bytes(info_path, json.dumps(clean_json(info), indent=1).encode())


# --------------------------------------------------------------------------------------------
# seeded MLP fitting


class FitSettings(Protocol):
    """What `fit_mlp` reads from a case study's training configuration."""

    @property
    def lr(self) -> float: ...
    @property
    def batch(self) -> int: ...
    @property
    def max_epochs(self) -> int: ...
    @property
    def patience(self) -> int: ...
    @property
    def weight_decay(self) -> float: ...
    @property
    def input_noise(self) -> float: ...
    @property
    def time_budget(self) -> float: ...


def channel_stats(x: np.ndarray, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean/std of a (N, T*C) row-major array, broadcast back to (T*C,) (float64)."""
    n = x.shape[0]
    xc = x.reshape(n, -1, channels)
    mean = xc.mean(axis=(0, 1))
    std = xc.std(axis=(0, 1))
    std = np.where(std < 1e-6, 1.0, std)
    t = xc.shape[1]
    return np.tile(mean, t).astype(np.float64), np.tile(std, t).astype(np.float64)


def fold_normalisation(
    model: nn.Sequential, x_mean: np.ndarray, x_std: np.ndarray, y_mean: np.ndarray, y_std: np.ndarray
) -> nn.Sequential:
    """Return a copy whose first/last Linear absorb ``x_n = (x - m)/s`` and ``y = y_n * s_y + m_y``,
    so the model runs on raw units. Computed in float64, stored as float32."""
    out = copy.deepcopy(model)
    linears = [m for m in out if isinstance(m, nn.Linear)]
    first, last = linears[0], linears[-1]
    with torch.no_grad():
        xm, xs = torch.from_numpy(x_mean), torch.from_numpy(x_std)
        w = first.weight.double() / xs[None, :]
        b = first.bias.double() - w @ xm
        first.weight.copy_(w.float())
        first.bias.copy_(b.float())
        ym, ys = torch.from_numpy(y_mean), torch.from_numpy(y_std)
        w = last.weight.double() * ys[:, None]
        b = last.bias.double() * ys + ym
        last.weight.copy_(w.float())
        last.bias.copy_(b.float())
    out.eval()
    return out


class SkipMLP(nn.Module):
    """``y = mlp(x) + skip(x)``: a ReLU MLP plus a linear skip path (used while training only).

    `to_sequential` rewrites it *exactly* as a plain ``nn.Sequential`` of Linear/ReLU layers by
    carrying ``relu(x)`` and ``relu(-x)`` through every hidden layer (``x = relu(x) - relu(-x)``,
    and ``relu(relu(x)) = relu(x)``), so saved models stay in the plain-MLP format that repair,
    certification and ONNX export understand. Hidden width grows by ``2 * in_dim``.
    """

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("a skip MLP needs at least one hidden layer")
        self.mlp = mlp(in_dim, list(hidden), out_dim)
        self.skip = nn.Linear(in_dim, out_dim, bias=False)
        nn.init.zeros_(self.skip.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x) + self.skip(x)

    def to_sequential(self) -> nn.Sequential:
        linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
        d = linears[0].in_features
        eye = torch.eye(d)
        layers: list[nn.Module] = []
        with torch.no_grad():
            for k, lin in enumerate(linears):
                if k == 0:
                    w = torch.cat([lin.weight, eye, -eye], dim=0)
                    b = torch.cat([lin.bias, torch.zeros(2 * d)])
                elif k < len(linears) - 1:
                    w = torch.block_diag(lin.weight, torch.eye(2 * d))
                    b = torch.cat([lin.bias, torch.zeros(2 * d)])
                else:
                    w = torch.cat([lin.weight, self.skip.weight, -self.skip.weight], dim=1)
                    b = lin.bias.clone()
                new = nn.Linear(w.shape[1], w.shape[0])
                new.weight.copy_(w)
                new.bias.copy_(b)
                layers.append(new)
                if k < len(linears) - 1:
                    layers.append(nn.ReLU())
        return nn.Sequential(*layers)


def train_early_stopping(
    model: nn.Module,
    loss_fn: Any,
    xf: torch.Tensor,
    yf: torch.Tensor,
    xh: torch.Tensor,
    yh: torch.Tensor,
    config: FitSettings,
    gen: torch.Generator,
    *,
    name: str,
    show_progress: bool,
    log_every: int,
    loss_name: str,
) -> dict[str, Any]:
    """Adam on ``loss_fn(model(x), y)`` over shuffled minibatches of (xf (N, Dx), yf (N, ...)), scored on
    the holdout (xh, yh) after every epoch; stops on ``patience``, ``max_epochs`` or ``time_budget``.

    ``gen`` draws the shuffles and the input noise. The model is left at its best holdout epoch.
    -> {"best_loss", "best_epoch", "epochs_run", "stopped_by", "curve" (holdout loss per epoch)}.
    """
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    best_loss, best_state, best_epoch = math.inf, copy.deepcopy(model.state_dict()), 0
    history: list[float] = []
    t0 = time.perf_counter()
    epoch = 0
    stopped = "max_epochs"
    for epoch in range(1, config.max_epochs + 1):
        model.train()
        perm = torch.randperm(xf.shape[0], generator=gen)
        for k in range(0, xf.shape[0], config.batch):
            idx = perm[k : k + config.batch]
            xb = xf[idx]
            if config.input_noise > 0:
                xb = xb + config.input_noise * torch.randn(xb.shape, generator=gen)
            loss = loss_fn(model(xb), yf[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            hold_loss = float(loss_fn(model(xh), yh))
        history.append(hold_loss)
        if hold_loss < best_loss - 1e-7:
            best_loss, best_state, best_epoch = hold_loss, copy.deepcopy(model.state_dict()), epoch
        if epoch % log_every == 0:
            progress(f"  [{name}] epoch {epoch}: {loss_name} {hold_loss:.4f} (best {best_loss:.4f} @ {best_epoch})",
                     show_progress)
        if epoch - best_epoch >= config.patience:
            stopped = "early_stopping"
            break
        if config.time_budget > 0 and time.perf_counter() - t0 > config.time_budget:
            stopped = "time_budget"
            break
    model.load_state_dict(best_state)
    return {"best_loss": best_loss, "best_epoch": best_epoch, "epochs_run": epoch, "stopped_by": stopped,
            "curve": history}


def fit_mlp(
    x_fit: np.ndarray,
    y_fit: np.ndarray,
    x_hold: np.ndarray,
    y_hold: np.ndarray,
    hidden: Sequence[int],
    *,
    x_stats: tuple[np.ndarray, np.ndarray],
    y_stats: tuple[np.ndarray, np.ndarray],
    config: FitSettings,
    seed: int,
    name: str = "model",
    skip: bool = False,
    show_progress: bool = False,
) -> tuple[nn.Sequential, dict[str, Any]]:
    """Train a ReLU MLP (N, Dx) -> (N, Dy) on normalised data with Adam and early stopping.

    The loss is the MSE in normalised units; the returned model is the epoch with the lowest
    holdout loss, with the normalisation folded in (a plain ``nn.Sequential`` on raw units).
    ``skip=True`` adds a linear skip path (see `SkipMLP`), rewritten exactly as a plain MLP.
    Deterministic for a given ``seed`` (one torch thread).
    """
    from sarpdsl.errors import ShapeError

    if x_fit.shape[0] != y_fit.shape[0] or x_hold.shape[0] != y_hold.shape[0]:
        raise ShapeError(f"{name}: inputs {x_fit.shape}/{x_hold.shape} and targets {y_fit.shape}/{y_hold.shape} disagree on N")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    xm, xs = x_stats
    ym, ys = y_stats

    def norm(a: np.ndarray, m: np.ndarray, s: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(((a.astype(np.float64) - m) / s).astype(np.float32))

    xf, yf = norm(x_fit, xm, xs), norm(y_fit, ym, ys)
    xh, yh = norm(x_hold, xm, xs), norm(y_hold, ym, ys)
    model: nn.Module = SkipMLP(xf.shape[1], hidden, yf.shape[1]) if skip else mlp(xf.shape[1], list(hidden), yf.shape[1])
    t0 = time.perf_counter()
    fit = train_early_stopping(model, lambda p, q: torch.mean((p - q) ** 2), xf, yf, xh, yh, config, gen,
                               name=name, show_progress=show_progress, log_every=25, loss_name="holdout mse")
    best_loss, best_epoch, epoch, stopped, history = (fit["best_loss"], fit["best_epoch"], fit["epochs_run"],
                                                      fit["stopped_by"], fit["curve"])
    plain = model.to_sequential() if isinstance(model, SkipMLP) else model
    if not isinstance(plain, nn.Sequential):  # mlp() builds a Sequential; guard the invariant for mypy
        raise TypeError(f"{name}: expected an nn.Sequential, got {type(plain).__name__}")
    folded = fold_normalisation(plain, xm, xs, ym, ys)
    info = {
        "epochs_run": epoch,
        "best_epoch": best_epoch,
        "stopped_by": stopped,
        "holdout_mse_normalised": best_loss,
        "holdout_curve": history,
        "seconds": time.perf_counter() - t0,
        "n_fit": int(x_fit.shape[0]),
        "n_holdout": int(x_hold.shape[0]),
    }
    return folded, info


# --------------------------------------------------------------------------------------------
# certification digests


def subsample(n: int, k: int) -> np.ndarray:
    """``k`` evenly spaced indices of ``range(n)`` (all when k <= 0 or k >= n)."""
    if k <= 0 or k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def certify_summary(cert: Any, samples_idx: np.ndarray) -> dict[str, Any]:
    """A JSON-able digest of a `sarpdsl.certification.Certificate` over ``samples_idx`` boxes:
    the overall verdict, box counts (HOLDS / VIOLATED / UNKNOWN) per constraint, bounds, the worst
    counterexample, the methods that closed the proof leaves, and which rows of the certified states
    each box was centred on."""
    from sarpdsl.certification.certificate import leaf_methods

    entries = []
    for e in cert.constraints:
        entries.append({
            "constraint": e.name,
            "domain": e.domain,
            "verdict": e.verdict,
            "boxes": dict(e.boxes),
            "upper_bound": e.upper_bound,
            "threshold": e.threshold,
            "worst_instance": e.worst_instance,
            # the worst counterexample: its state (Ds,), value, instance and box (index into sample_rows)
            "counterexample": None if e.counterexample is None else dict(e.counterexample),
            "time_s": e.time_s,
            # proof leaves of the HOLDS boxes per method (e.g. "guard-tail", "root:crown+device")
            "proved_by": leaf_methods(e.proofs),
        })
    return {
        "verdict": cert.verdict,
        "n_boxes": int(samples_idx.size),
        "sample_rows": samples_idx.tolist(),
        "entries": entries,
        "backend": cert.backend,
        "seconds": cert.timings.get("total_s"),
    }


# --------------------------------------------------------------------------------------------
# report skeleton


def clean_json(v: Any) -> Any:
    """JSON-able copy: numpy -> python, non-finite floats -> None."""
    if isinstance(v, dict):
        return {str(k): clean_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [clean_json(x) for x in v]
    if isinstance(v, np.ndarray):
        return clean_json(v.tolist())
    if isinstance(v, np.generic):
        return clean_json(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def provenance_html(provenance: dict[str, Any]) -> str:
    """The report's closing section: the provenance block (versions, configuration, seeds), escaped."""
    from sarpdsl.reports.html import esc

    return "<h2>Provenance</h2><pre>" + esc(json.dumps(provenance, indent=1, default=str)) + "</pre>"


def write_json_and_html(out_dir: str | Path, report: dict[str, Any], html: str,
                        names: tuple[str, str] = ("report.json", "report.html")) -> tuple[Path, Path]:
    """Write ``report`` (cleaned by `clean_json`) and ``html`` atomically into ``out_dir``; -> their paths."""
    out = Path(out_dir)
    js, html_path = out / names[0], out / names[1]
    atomic_write_bytes(js, json.dumps(clean_json(report), indent=1, allow_nan=False).encode())
    atomic_write_bytes(html_path, html.encode("utf-8"))
    return js, html_path
