"""Navigation models: the behavioural-cloning policy and the collision predictor.

* BC policy: state s (N, 14) -> action (v, w) (N, 2), a 2 x 256 ReLU MLP trained with MSE on
  the expert demonstrations (`train_bc_policy`).
* Collision predictor: g(s, a) = concat(s, a) (N, 16) -> softmax (p_no_collision, p_collision)
  (N, 2), one hidden layer of 128 ReLU, trained with cross-entropy (`train_collision_predictor`).
  It reads the commanded (v, w), so repair gets a gradient through the action. The label it
  predicts is chosen by the caller (the pipeline uses "a ray below 0.3 m within k steps").

Both models are returned as plain ``nn.Sequential`` on raw units: the input normalisation
(and, for the policy, the output scaling) is folded into the first/last Linear layer, so the
repair engine, the certification compiler (a 2-class softmax is compiled exactly as a sigmoid
of the logit difference) and ONNX export read them directly.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.harness import train_early_stopping
from sarpdsl.errors import DataError, ShapeError
from sarpdsl.networks.models import mlp

__all__ = [
    "FitConfig",
    "predictor_inputs",
    "train_bc_policy",
    "train_collision_predictor",
    "classification_metrics",
    "collision_probability",
]


@dataclass(frozen=True)
class FitConfig:
    """Training hyper-parameters of one model (Adam, minibatches, early stopping on a holdout)."""

    hidden: tuple[int, ...]
    lr: float = 1e-3
    batch: int = 256
    max_epochs: int = 200
    patience: int = 20
    weight_decay: float = 0.0
    holdout_frac: float = 0.15
    time_budget: float = 0.0  # seconds; 0 = no limit
    input_noise: float = 0.0  # std of Gaussian noise added to the normalised inputs while training

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d


def _stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(axis=0).astype(np.float64)
    std = x.std(axis=0).astype(np.float64)
    return mean, np.where(std < 1e-6, 1.0, std)


def _fold(model: nn.Sequential, x_mean: np.ndarray, x_std: np.ndarray,
          y_mean: np.ndarray | None = None, y_std: np.ndarray | None = None) -> nn.Sequential:
    """Copy of ``model`` whose first Linear absorbs ``(x - m) / s`` and, if given, whose last Linear
    absorbs ``y * s_y + m_y`` (computed in float64, stored as float32)."""
    out = copy.deepcopy(model)
    lin = [m for m in out if isinstance(m, nn.Linear)]
    with torch.no_grad():
        xm, xs = torch.from_numpy(x_mean), torch.from_numpy(x_std)
        w = lin[0].weight.double() / xs[None, :]
        b = lin[0].bias.double() - w @ xm
        lin[0].weight.copy_(w.float())
        lin[0].bias.copy_(b.float())
        if y_mean is not None and y_std is not None:
            ym, ys = torch.from_numpy(y_mean), torch.from_numpy(y_std)
            w = lin[-1].weight.double() * ys[:, None]
            b = lin[-1].bias.double() * ys + ym
            lin[-1].weight.copy_(w.float())
            lin[-1].bias.copy_(b.float())
    out.eval()
    return out


def _split(n: int, frac: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    k = max(1, round(frac * n)) if n > 1 else 0
    return perm[k:], perm[:k]


def _split_groups(groups: np.ndarray, frac: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Holdout by whole groups (episodes), so the holdout is not a near-copy of the fit set."""
    uniq = np.unique(groups)
    if uniq.size < 2:
        return _split(groups.size, frac, seed)
    rng = np.random.default_rng(seed)
    k = max(1, round(frac * uniq.size))
    hold = set(rng.permutation(uniq)[:k].tolist())
    mask = np.array([g in hold for g in groups.tolist()])
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def _check_xy(name: str, x: np.ndarray, y: np.ndarray) -> None:
    if x.ndim != 2 or y.shape[0] != x.shape[0]:
        raise ShapeError(f"{name}: inputs have shape {x.shape} and targets {y.shape}; need (N, D) and (N, ...)")
    if x.shape[0] < 2:
        raise DataError(f"{name}: need at least 2 training samples, got {x.shape[0]}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise DataError(f"{name}: training data contain NaN or infinite values")


def _train_loop(model: nn.Module, loss_fn: Any, xf: torch.Tensor, yf: torch.Tensor, xh: torch.Tensor,
                yh: torch.Tensor, cfg: FitConfig, seed: int, name: str, progress: bool) -> dict[str, Any]:
    """`harness.train_early_stopping` with this study's seed, logging and info keys; an empty
    holdout scores on the fit data instead."""
    t0 = time.perf_counter()
    n_hold = int(xh.shape[0])
    if n_hold == 0:
        xh, yh = xf, yf
    fit = train_early_stopping(model, loss_fn, xf, yf, xh, yh, cfg, torch.Generator().manual_seed(seed), name=name,
                               show_progress=progress, log_every=20, loss_name="holdout loss")
    return {"epochs_run": fit["epochs_run"], "best_epoch": fit["best_epoch"], "stopped_by": fit["stopped_by"],
            "holdout_loss": fit["best_loss"], "seconds": time.perf_counter() - t0, "n_fit": int(xf.shape[0]),
            "n_holdout": n_hold}


def train_bc_policy(states: np.ndarray, actions: np.ndarray, *, seed: int, config: FitConfig,
                    groups: np.ndarray | None = None, progress: bool = False) -> tuple[nn.Sequential, dict[str, Any]]:
    """Behavioural cloning: states (N, Ds) -> expert actions (N, Da), MSE in normalised units.

    ``groups`` (N,): episode ids; the holdout takes whole episodes. -> (policy on raw units, info).
    """
    x = np.asarray(states, dtype=np.float64)
    y = np.asarray(actions, dtype=np.float64)
    _check_xy("BC policy", x, y)
    if y.ndim != 2:
        raise ShapeError(f"BC policy: actions have shape {y.shape}, expected (N, Da)")
    torch.manual_seed(seed)
    fit, hold = _split_groups(np.asarray(groups), config.holdout_frac, seed) if groups is not None else \
        _split(x.shape[0], config.holdout_frac, seed)
    xm, xs = _stats(x[fit])
    ym, ys = _stats(y[fit])

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a.astype(np.float32))

    model = mlp(x.shape[1], list(config.hidden), y.shape[1])
    info = _train_loop(model, lambda p, q: torch.mean((p - q) ** 2), t((x[fit] - xm) / xs), t((y[fit] - ym) / ys),
                       t((x[hold] - xm) / xs), t((y[hold] - ym) / ys), config, seed, "bc policy", progress)
    policy = _fold(model, xm, xs, ym, ys)
    with torch.no_grad():
        pred = policy(t(x[hold] if hold.size else x)).double().numpy()
    target = y[hold] if hold.size else y
    info["holdout_rmse_per_action"] = np.sqrt(np.mean((pred - target) ** 2, axis=0)).tolist()
    info["config"] = config.to_json()
    return policy, info


def predictor_inputs(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """g(s, a) = concat(s, a): (N, Ds) and (N, Da) -> (N, Ds + Da) (the spec's `predictor input = [obs, act]`)."""
    s = np.asarray(states, dtype=np.float64)
    a = np.asarray(actions, dtype=np.float64)
    if s.ndim != 2 or a.ndim != 2 or s.shape[0] != a.shape[0]:
        raise ShapeError(f"predictor inputs: states {s.shape} and actions {a.shape} must be (N, Ds) and (N, Da)")
    return np.concatenate([s, a], axis=1)


def train_collision_predictor(inputs: np.ndarray, labels: np.ndarray, *, seed: int, config: FitConfig,
                              progress: bool = False) -> tuple[nn.Sequential, dict[str, Any]]:
    """Collision classifier: inputs (N, Ds + Da) -> softmax (p_no_collision, p_collision) (N, 2).

    labels (N,): 1 = collision, 0 = none. Cross-entropy with class weights inversely proportional
    to the class frequencies (collisions are rare), so the predictor does not learn "never".
    -> (``nn.Sequential(Linear, ReLU, ..., Linear, Softmax)`` on raw units, info with holdout metrics).
    """
    x = np.asarray(inputs, dtype=np.float64)
    y = np.asarray(labels).astype(np.int64).reshape(-1)
    _check_xy("collision predictor", x, y)
    if not np.all((y == 0) | (y == 1)):
        raise DataError("collision predictor: labels must be 0 (no collision) or 1 (collision)")
    torch.manual_seed(seed)
    fit, hold = _split(x.shape[0], config.holdout_frac, seed)
    xm, xs = _stats(x[fit])
    pos = float(y[fit].mean())
    if pos <= 0.0 or pos >= 1.0:
        raise DataError(f"collision predictor: the training labels are all {round(pos)}; need both classes")
    weight = torch.tensor([0.5 / (1.0 - pos), 0.5 / pos], dtype=torch.float32)
    ce = nn.CrossEntropyLoss(weight=weight)

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a.astype(np.float32))

    logits = mlp(x.shape[1], list(config.hidden), 2)
    info = _train_loop(logits, ce, t((x[fit] - xm) / xs), torch.from_numpy(y[fit]), t((x[hold] - xm) / xs),
                       torch.from_numpy(y[hold]), config, seed, "collision predictor", progress)
    folded = _fold(logits, xm, xs)
    predictor = nn.Sequential(*list(folded), nn.Softmax(dim=-1))
    predictor.eval()
    idx = hold if hold.size else fit
    info["holdout"] = classification_metrics(predictor, x[idx], y[idx])
    info["positive_fraction_fit"] = pos
    info["config"] = config.to_json()
    return predictor, info


@torch.no_grad()
def collision_probability(predictor: nn.Module, inputs: np.ndarray) -> np.ndarray:
    """p_collision (N,) for predictor inputs (N, Ds + Da)."""
    p0 = next(iter(predictor.parameters()))
    out = predictor(torch.from_numpy(np.asarray(inputs, dtype=np.float64)).to(p0.dtype))
    return out[:, 1].double().numpy()


def classification_metrics(predictor: nn.Module, inputs: np.ndarray, labels: np.ndarray,
                           threshold: float = 0.5) -> dict[str, Any]:
    """Accuracy, balanced accuracy, precision and recall of ``p_collision > threshold`` on (N, D) inputs."""
    y = np.asarray(labels).astype(np.int64).reshape(-1)
    if y.shape[0] != np.asarray(inputs).shape[0]:
        raise ShapeError(f"inputs {np.shape(inputs)} and labels {y.shape} disagree on N")
    pred = (collision_probability(predictor, inputs) > threshold).astype(np.int64)
    tp = int(np.sum((pred == 1) & (y == 1)))
    tn = int(np.sum((pred == 0) & (y == 0)))
    fp = int(np.sum((pred == 1) & (y == 0)))
    fn = int(np.sum((pred == 0) & (y == 1)))
    n = max(1, y.size)
    tpr = tp / (tp + fn) if tp + fn else float("nan")
    tnr = tn / (tn + fp) if tn + fp else float("nan")
    return {
        "n": int(y.size),
        "positives": int(tp + fn),
        "accuracy": (tp + tn) / n,
        "balanced_accuracy": 0.5 * (tpr + tnr) if tp + fn and tn + fp else None,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tpr if tp + fn else None,
        "threshold": threshold,
    }
