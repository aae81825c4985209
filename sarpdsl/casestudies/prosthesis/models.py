"""Prosthesis models: the behaviour-cloning policy and the predictive model, trained on the train split.

Models: a behaviour-cloning policy (state -> 30 ankle angles, 2 x 512 ReLU) and a predictive
model (concat(state, action) -> 240 future channel values). Both are trained with Adam and
validation-based early stopping on a held-out *tail of the train split* (the official
validation split is never used for training or model selection; it is kept for evaluation).
Input/output normalisation is folded into the first/last Linear layers, so the saved models
are plain MLPs on raw units (degrees, raw force units), which is what the specs talk about.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.harness import cache_key, channel_stats, fit_mlp, load_cached_models, save_cached_models
from sarpdsl.casestudies.harness import progress as _progress
from sarpdsl.casestudies.prosthesis.data import (
    CHANNELS,
    DATA_DIR,
    FORCE_CHANNELS,
    LIMB_CHANNELS,
    Observation,
    Q,
    Windows,
    check_observation,
    load_walk,
    predictor_inputs,
    split_holdout,
    state_channels,
    window_walk,
)
from sarpdsl.networks.models import model_hash

__all__ = ["TrainConfig", "train_policy", "train_predictor", "train_models", "predictor_accuracy", "policy_accuracy"]

@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (defaults = the demo's full-scale setting)."""

    policy_hidden: tuple[int, ...] = (512, 512)
    predictor_hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    batch: int = 64
    max_epochs: int = 400
    patience: int = 30  # epochs without holdout improvement before stopping
    weight_decay: float = 1e-5
    input_noise: float = 0.0  # std of Gaussian noise added to normalised inputs while training
    policy_skip: bool = False  # linear skip path (see harness.SkipMLP)
    predictor_skip: bool = False
    holdout_frac: float = 0.2
    time_budget: float = 0.0  # seconds per model; 0 = no limit

    @classmethod
    def quick(cls) -> TrainConfig:
        """A small-scale setting for CI (same architectures, far fewer epochs)."""
        return cls(max_epochs=25, patience=8)

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["policy_hidden"] = list(self.policy_hidden)
        d["predictor_hidden"] = list(self.predictor_hidden)
        return d




def train_policy(
    fit: Windows, hold: Windows, *, seed: int, config: TrainConfig, progress: bool = False
) -> tuple[nn.Sequential, dict[str, Any]]:
    """BC policy: states (N, 10*C) -> 30 ankle angles (N, 30), ``config.policy_hidden`` ReLU."""
    c = state_channels(fit.observation)
    return fit_mlp(
        fit.states, fit.actions, hold.states, hold.actions, config.policy_hidden,
        x_stats=channel_stats(fit.states, c), y_stats=channel_stats(fit.actions, 1),
        config=config, seed=seed, name=f"policy/{fit.observation}", skip=config.policy_skip, show_progress=progress,
    )



def train_predictor(
    fit: Windows, hold: Windows, *, seed: int, config: TrainConfig, progress: bool = False
) -> tuple[nn.Sequential, dict[str, Any]]:
    """Predictive model: concat(state, expert action) (N, 10*C + 30) -> true future (N, 240)."""
    c = state_channels(fit.observation)
    sm, ss = channel_stats(fit.states, c)
    am, as_ = channel_stats(fit.actions, 1)
    return fit_mlp(
        predictor_inputs(fit), fit.features, predictor_inputs(hold), hold.features, config.predictor_hidden,
        x_stats=(np.concatenate([sm, am]), np.concatenate([ss, as_])), y_stats=channel_stats(fit.features, 8),
        config=config, seed=seed + 1000, name=f"predictor/{fit.observation}", skip=config.predictor_skip,
        show_progress=progress,
    )


def _mse_report(pred: np.ndarray, target: np.ndarray, channels: Sequence[str]) -> dict[str, Any]:
    """MSE vs target variance per channel and per group; ``r2 = 1 - mse/var``."""
    n = pred.shape[0]
    c = len(channels)
    p = pred.reshape(n, -1, c).astype(np.float64)
    t = target.reshape(n, -1, c).astype(np.float64)
    per: dict[str, Any] = {}
    for k, name in enumerate(channels):
        mse = float(np.mean((p[:, :, k] - t[:, :, k]) ** 2))
        var = float(np.var(t[:, :, k]))
        per[name] = {"mse": mse, "var": var, "r2": 1.0 - mse / var if var > 0 else float("nan")}
    return per


def _group(per: dict[str, Any], names: Sequence[str]) -> dict[str, float]:
    mse = float(np.mean([per[n]["mse"] for n in names]))
    var = float(np.mean([per[n]["var"] for n in names]))
    return {"mse": mse, "var": var, "r2": 1.0 - mse / var if var > 0 else float("nan")}


def predictor_accuracy(predictor: nn.Module, windows: Windows, actions: np.ndarray | None = None) -> dict[str, Any]:
    """Predictor accuracy on ``windows`` with expert (or given) actions: validation MSE against the
    variance of the target, per channel and per group (``limbs``: the 4 limb channels, ``forces``:
    the 4 force channels; ``r2 = 1 - mse/var``, 1 is perfect, 0 is no better than the mean)."""
    with torch.no_grad():
        pred = predictor(torch.from_numpy(predictor_inputs(windows, actions))).numpy()
    per = _mse_report(pred, windows.features, CHANNELS)
    force_pred = pred.reshape(len(windows), Q, 8)[:, :, 4:]
    force_true = windows.features.reshape(len(windows), Q, 8)[:, :, 4:]
    return {
        "split": windows.split,
        "n": len(windows),
        "per_channel": per,
        "limbs": _group(per, LIMB_CHANNELS),
        "forces": _group(per, FORCE_CHANNELS),
        "forces_mae": float(np.mean(np.abs(force_pred - force_true))),
        # agreement on the safety question itself: is any true / predicted force >= 50?
        "force50_agreement": float(np.mean((force_pred.max(axis=(1, 2)) >= 50) == (force_true.max(axis=(1, 2)) >= 50))),
    }


def policy_accuracy(policy: nn.Module, windows: Windows) -> dict[str, Any]:
    """BC policy accuracy: MSE (deg^2) of the 30 ankle angles vs the expert, and the target variance."""
    with torch.no_grad():
        pred = policy(torch.from_numpy(windows.states)).numpy().astype(np.float64)
    mse = float(np.mean((pred - windows.actions) ** 2))
    var = float(np.var(windows.actions))
    return {"split": windows.split, "n": len(windows), "mse": mse, "var": var, "r2": 1.0 - mse / var}


def train_models(
    observation: Observation = "full",
    seed: int = 0,
    quick: bool = False,
    *,
    config: TrainConfig | None = None,
    data_dir: str | Path | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = False,
) -> tuple[nn.Sequential, nn.Sequential, dict[str, Any]]:
    """Train (or load from ``cache_dir``) the BC policy and the predictive model for one observation.

    Returns ``(policy, predictor, info)``: policy (N, 10*C) -> (N, 30) ankle angles in degrees;
    predictor (N, 10*C + 30) -> (N, 240) future ``[t=30, ch=8]`` in raw units. ``info`` holds
    the training curves, the configuration, and predictor / policy accuracy on the holdout and
    on the official validation split (evaluation only; it never influences training).
    With ``cache_dir``, models are saved there in the safe format under a key of
    (observation, seed, config, data bytes, torch version) and reused when present.
    """
    observation = check_observation(observation)
    cfg = config if config is not None else (TrainConfig.quick() if quick else TrainConfig())
    walk = load_walk("train", data_dir)
    windows = window_walk(walk, observation)
    fit, hold = split_holdout(windows, cfg.holdout_frac)
    key = cache_key({"obs": observation, "seed": seed, "config": cfg.to_json(), "v": 1},
                    (walk.ankle, walk.limbs, walk.forces))
    stem = f"{observation}_s{seed}_{key}"
    if cache_dir is not None:
        hit = load_cached_models(cache_dir, stem, ("policy", "predictor"))
        if hit is not None:
            (policy, predictor), info = hit
            info["from_cache"] = True
            return policy, predictor, info
    t0 = time.perf_counter()
    _progress(f"training BC policy ({observation} observation, seed {seed}) ...", progress)
    policy, pol_info = train_policy(fit, hold, seed=seed, config=cfg, progress=progress)
    _progress(f"training predictive model ({observation} observation, seed {seed}) ...", progress)
    predictor, pred_info = train_predictor(fit, hold, seed=seed, config=cfg, progress=progress)
    val_dir = Path(data_dir) if data_dir is not None else DATA_DIR
    val = window_walk(load_walk("validation", val_dir), observation) if (val_dir / "dankle_validation.npy").is_file() else None
    info = {
        "observation": observation,
        "seed": seed,
        "quick": quick,
        "config": cfg.to_json(),
        "holdout": f"last {cfg.holdout_frac:.0%} of the train split's rows (windows straddling the cut dropped); "
        "the official validation split is not used for training or model selection",
        "policy_training": pol_info,
        "predictor_training": pred_info,
        "policy_accuracy": {
            "holdout": policy_accuracy(policy, hold),
            **({"validation": policy_accuracy(policy, val)} if val else {}),
        },
        "predictor_accuracy": {
            "holdout": predictor_accuracy(predictor, hold),
            **({"validation": predictor_accuracy(predictor, val)} if val else {}),
        },
        "policy_hash": model_hash(policy),
        "predictor_hash": model_hash(predictor),
        "train_seconds": time.perf_counter() - t0,
        "from_cache": False,
    }
    if cache_dir is not None:
        save_cached_models(cache_dir, stem, {"policy": policy, "predictor": predictor}, info)
    return policy, predictor, info


