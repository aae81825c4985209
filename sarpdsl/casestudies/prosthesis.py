"""The lower-leg prosthesis case study on real walking-gait data (the paper's real-world case).

Data (``sarpdsl/data/prosthesis/``, see its README.md): three aligned arrays per split, one
row per time step of one walk:

* ``dankle_<split>.npy``        (T, 1): ankle angle, degrees;
* ``dfemur_dtibia_<split>.npy`` (T, 4): femur angle, femur velocity, tibia angle, tibia
  velocity (each z-scored within its split by the data's publisher);
* ``force_<split>.npy``         (T, 4): four insole force sensors, raw units (the bound is 50).

Windowing (history ``H = 10``, horizon ``Q = 30``). For a walk of T rows there are
``N = T - H - Q + 1`` windows; window ``i`` (``i = 0 .. N-1``) uses

* state   = rows ``i .. i+H-1`` (10 past steps, oldest first) of the observed channels,
  flattened row-major: ``state[t*C + ch]`` is channel ``ch`` at row ``i + t``;
  channels (full observation, C = 8) ``femur, dfemur, tibia, dtibia, force1..force4``;
  partial observation (C = 4): the four limb channels only;
* action  = ankle angle at rows ``i+H .. i+H+Q-1`` (the next 30 steps), shape (30,);
* feature = rows ``i+H .. i+H+Q-1`` of all 8 channels (the true future the predictive model
  must predict), flattened row-major: ``feature[t*8 + ch]``, shape (240,).

So the first action step is the row right after the last state row: no overlap, no gap.
This matches ``docs/ARCHITECTURE.md`` (``state obs[t=10, ch=8|4]``, ``action ankle[t=30]``,
``feature pred[t=30, ch=8]``, predictor input ``concat(state, action)``).

Models: a behaviour-cloning policy (state -> 30 ankle angles, 2 x 512 ReLU) and a predictive
model (concat(state, action) -> 240 future channel values). Both are trained with Adam and
validation-based early stopping on a held-out *tail of the train split* (the official
validation split is never used for training or model selection; it is kept for evaluation).
Input/output normalisation is folded into the first/last Linear layers, so the saved models
are plain MLPs on raw units (degrees, raw force units), which is what the specs talk about.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.prosthesis_settings import DEFAULT_SETTINGS, QUICK_REPAIR, CaseSettings
from sarpdsl.errors import DataError, ShapeError
from sarpdsl.networks.models import load_model, mlp, model_hash, save_model

__all__ = [
    "H",
    "Q",
    "CHANNELS",
    "LIMB_CHANNELS",
    "FORCE_CHANNELS",
    "DATA_DIR",
    "Observation",
    "Walk",
    "Windows",
    "TrainConfig",
    "load_walk",
    "window_walk",
    "load_windows",
    "sensor_noise",
    "warp_walk",
    "state_eps",
    "CERTIFY_EPS_SCALE",
    "certify_eps",
    "certify_domains",
    "split_holdout",
    "fit_mlp",
    "train_policy",
    "train_predictor",
    "train_models",
    "predictor_accuracy",
    "policy_accuracy",
    "PDGains",
    "closed_loop_replay",
    "CASES",
    "CASE_OBSERVATION",
    "PAPER_E",
    "CaseSettings",
    "DEFAULT_SETTINGS",
    "spec_path",
    "case_signals",
    "signal_summary",
    "table_row",
    "run_case",
    "run_demo",
]

H = 10  # history length (state steps)
Q = 30  # horizon (action steps and predicted steps)
CHANNELS = ("femur", "dfemur", "tibia", "dtibia", "force1", "force2", "force3", "force4")
LIMB_CHANNELS = CHANNELS[:4]
FORCE_CHANNELS = CHANNELS[4:]
DATA_DIR = Path(__file__).resolve().parent.parent / "data" / "prosthesis"

Observation = Literal["full", "partial"]


# --------------------------------------------------------------------------------------------
# data


@dataclass(frozen=True, eq=False)
class Walk:
    """One split of the walk: ``ankle`` (T,), ``limbs`` (T, 4), ``forces`` (T, 4), float32."""

    split: str
    ankle: np.ndarray
    limbs: np.ndarray
    forces: np.ndarray
    source: str

    @property
    def rows(self) -> int:
        return int(self.ankle.shape[0])

    @property
    def channels(self) -> np.ndarray:
        """(T, 8): ``femur, dfemur, tibia, dtibia, force1..force4`` per row."""
        return np.concatenate([self.limbs, self.forces], axis=1)


def _load_array(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: no such data file")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:  # object arrays need pickles: refuse them
        raise DataError(f"{path}: not a plain numeric .npy array (refusing pickled data): {exc}") from exc
    except Exception as exc:
        raise DataError(f"{path}: unreadable .npy file: {exc}") from exc
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        raise DataError(f"{path}: expected a numeric array, got dtype {getattr(arr, 'dtype', type(arr))}")
    return arr


def load_walk(split: str = "train", data_dir: str | Path | None = None) -> Walk:
    """Load and validate one split (``train``, ``validation``, or e.g. ``test`` for a user's walk).

    Files: ``dankle_<split>.npy`` (T, 1) or (T,), ``dfemur_dtibia_<split>.npy`` (T, 4),
    ``force_<split>.npy`` (T, 4). Raises `DataError` on a missing file, a wrong column count,
    mismatched row counts, non-finite values or fewer than ``H + Q`` rows.
    """
    d = Path(data_dir) if data_dir is not None else DATA_DIR
    if not d.is_dir():
        raise DataError(f"{d}: no such data directory")
    ankle = _load_array(d / f"dankle_{split}.npy")
    limbs = _load_array(d / f"dfemur_dtibia_{split}.npy")
    forces = _load_array(d / f"force_{split}.npy")
    if ankle.ndim == 2 and ankle.shape[1] == 1:
        ankle = ankle[:, 0]
    if ankle.ndim != 1:
        raise DataError(f"{d / f'dankle_{split}.npy'}: expected shape (T, 1) (ankle angle in degrees), got {ankle.shape}")
    for name, arr in ((f"dfemur_dtibia_{split}.npy", limbs), (f"force_{split}.npy", forces)):
        if arr.ndim != 2 or arr.shape[1] != 4:
            raise DataError(f"{d / name}: expected shape (T, 4), got {arr.shape}")
    t = ankle.shape[0]
    if limbs.shape[0] != t or forces.shape[0] != t:
        raise DataError(
            f"{d}: split `{split}` has mismatched row counts: dankle {ankle.shape[0]}, "
            f"dfemur_dtibia {limbs.shape[0]}, force {forces.shape[0]} (all must be the same walk, one row per step)"
        )
    for name, arr in ((f"dankle_{split}.npy", ankle), (f"dfemur_dtibia_{split}.npy", limbs), (f"force_{split}.npy", forces)):
        bad = ~np.isfinite(arr)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DataError(f"{d / name}: {int(bad.sum())} non-finite values (first at row {row})")
    if t < H + Q:
        raise DataError(f"{d}: split `{split}` has {t} rows, but one window needs H + Q = {H + Q} rows")
    return Walk(
        split=split,
        ankle=np.ascontiguousarray(ankle, dtype=np.float32),
        limbs=np.ascontiguousarray(limbs, dtype=np.float32),
        forces=np.ascontiguousarray(forces, dtype=np.float32),
        source=str(d),
    )


@dataclass(frozen=True, eq=False)
class Windows:
    """Windowed samples of one walk (see the module docstring for which rows go where).

    ``states`` (N, 10*C) with C = 8 (full) or 4 (partial); ``actions`` (N, 30) expert ankle
    angles; ``features`` (N, 240) true future channels; ``start`` (N,) the row of each
    window's oldest state step; ``last_ankle`` (N,) the ankle angle at the last state row
    (``start + H - 1``), i.e. the angle the prosthesis is at when it acts. All float32.
    """

    split: str
    observation: Observation
    states: np.ndarray
    actions: np.ndarray
    features: np.ndarray
    start: np.ndarray
    last_ankle: np.ndarray

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.states.shape[1])

    def subset(self, idx: np.ndarray | slice) -> Windows:
        return Windows(
            self.split, self.observation, self.states[idx], self.actions[idx], self.features[idx],
            self.start[idx], self.last_ankle[idx],
        )

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(states, actions, features) as float32 torch tensors."""
        return torch.from_numpy(self.states), torch.from_numpy(self.actions), torch.from_numpy(self.features)


def _check_observation(observation: str) -> Observation:
    if observation not in ("full", "partial"):
        raise DataError(f"observation must be 'full' or 'partial', got {observation!r}")
    return observation  # type: ignore[return-value]


def state_channels(observation: Observation) -> int:
    return 8 if observation == "full" else 4


def window_walk(walk: Walk, observation: Observation = "full") -> Windows:
    """Cut a walk into H = 10 / Q = 30 windows (vectorised; see the module docstring)."""
    observation = _check_observation(observation)
    ch = walk.channels  # (T, 8)
    n = walk.rows - H - Q + 1
    start = np.arange(n)
    hist = start[:, None] + np.arange(H)[None, :]  # (N, H) rows of the state
    fut = start[:, None] + H + np.arange(Q)[None, :]  # (N, Q) rows of the action / future
    c = state_channels(observation)
    states = ch[hist][:, :, :c].reshape(n, H * c)
    actions = walk.ankle[fut]
    features = ch[fut].reshape(n, Q * 8)
    last_ankle = walk.ankle[start + H - 1]
    return Windows(
        split=walk.split,
        observation=observation,
        states=np.ascontiguousarray(states, dtype=np.float32),
        actions=np.ascontiguousarray(actions, dtype=np.float32),
        features=np.ascontiguousarray(features, dtype=np.float32),
        start=start.astype(np.int64),
        last_ankle=np.ascontiguousarray(last_ankle, dtype=np.float32),
    )


def load_windows(split: str = "train", observation: Observation = "full", data_dir: str | Path | None = None) -> Windows:
    """`load_walk` + `window_walk`. The shipped data give N = 961 (train) and 861 (validation)."""
    return window_walk(load_walk(split, data_dir), observation)


def split_holdout(windows: Windows, holdout_frac: float = 0.2) -> tuple[Windows, Windows]:
    """Split train windows into (fit, holdout) by *time*: holdout = windows starting in the last
    ``holdout_frac`` of the rows; fit = windows lying entirely before that cut. The windows that
    straddle the cut are dropped, so no fit window shares a row with a holdout window."""
    if not 0.0 < holdout_frac < 1.0:
        raise DataError(f"holdout_frac must be in (0, 1), got {holdout_frac}")
    rows = int(windows.start.max()) + H + Q
    cut = round(rows * (1.0 - holdout_frac))
    fit = np.flatnonzero(windows.start + H + Q - 1 < cut)
    hold = np.flatnonzero(windows.start >= cut)
    if fit.size < 2 or hold.size < 2:
        raise DataError(f"too few windows ({len(windows)}) to split off a holdout of {holdout_frac:.0%}")
    return windows.subset(fit), windows.subset(hold)


def warp_walk(walk: Walk, speed: float = 1.0, force_scale: float = 1.0) -> Walk:
    """A plausible variation of a recorded walk, for enlarging a *repair* set (never for scoring).

    ``speed`` > 1 walks faster: row k of the result is the recording at time ``k * speed``
    (linear interpolation, so the stride is 1/speed as long); ``force_scale`` multiplies the
    insole forces (a heavier or lighter step). Limb channels keep their z-scored units.
    """
    if not (0.25 <= speed <= 4.0) or not (0.0 < force_scale <= 4.0):
        raise DataError(f"warp_walk: speed must be in [0.25, 4] and force_scale in (0, 4], got {speed}, {force_scale}")
    t_src = np.arange(walk.rows, dtype=np.float64)
    t_new = np.arange(0.0, walk.rows - 1, speed)

    def interp(a: np.ndarray) -> np.ndarray:
        if a.ndim == 1:
            return np.interp(t_new, t_src, a).astype(np.float32)
        return np.stack([np.interp(t_new, t_src, a[:, k]) for k in range(a.shape[1])], axis=1).astype(np.float32)

    return Walk(
        split=f"{walk.split}~speed{speed:g}~force{force_scale:g}",
        ankle=interp(walk.ankle),
        limbs=interp(walk.limbs),
        forces=interp(walk.forces) * np.float32(force_scale),
        source=walk.source,
    )


def sensor_noise(walk: Walk) -> np.ndarray:
    """Per-channel sensor-noise estimate (8,), in each channel's units (limbs: z-units, forces: raw).

    The high-frequency residual ``r_t = x_t - (x_{t-1} + x_{t+1}) / 2`` of white noise with std
    sigma has std ``sigma * sqrt(1.5)``; a locally linear signal contributes nothing, so
    ``std(r) / sqrt(1.5)`` estimates sigma. Real curvature (heel strike) also contributes, so
    the estimate errs on the large side, which is the conservative side for certification.
    """
    x = walk.channels.astype(np.float64)
    r = x[1:-1] - 0.5 * (x[:-2] + x[2:])
    return np.asarray(r.std(axis=0) / math.sqrt(1.5))


def state_eps(noise: np.ndarray, observation: Observation, scale: float = 1.0) -> np.ndarray:
    """Broadcast a per-channel noise level (8,) to a per-state-dim box half-width (10*C,)."""
    c = state_channels(observation)
    return np.tile(scale * np.asarray(noise, dtype=np.float64)[:c], H)


# Certification boxes are ± CERTIFY_EPS_SCALE x (estimated sensor-noise std) per channel, at every
# history step: a state the sensors could plausibly have reported instead of the recorded one.
CERTIFY_EPS_SCALE = 1.0


def certify_eps(noise: np.ndarray, scale: float = CERTIFY_EPS_SCALE) -> np.ndarray:
    """Per-channel certification half-width (8,): ``scale * noise`` rounded *up* to 3 significant
    digits (so the printed eps is the eps used, and it never falls below the noise estimate)."""
    v = scale * np.asarray(noise, dtype=np.float64)
    if v.shape != (8,) or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise DataError(f"certify_eps: expected 8 finite non-negative noise levels, got {v!r}")
    mag = np.where(v > 0, 10.0 ** (np.floor(np.log10(np.where(v > 0, v, 1.0))) - 2), 1.0)
    return np.ceil(v / mag - 1e-9) * mag


def certify_domains(spec: Any, eps8: np.ndarray, observation: Observation) -> list[Any]:
    """The spec's ``around samples`` domains with their eps replaced by ``eps8`` (8,) tiled over
    the 10 history steps (the spec's own eps is a placeholder; the demo's eps comes from the data)."""
    import dataclasses

    eps = state_eps(eps8, observation)
    doms = [dataclasses.replace(d, eps=eps) for d in spec.domains if d.kind == "around_samples"]
    if not doms:
        raise DataError(f"{spec.path}: no `certify ... around samples` domain to certify around states")
    if doms[0].eps is not None and doms[0].eps.shape != (spec.layout.state.size,):
        raise ShapeError(f"certify eps has shape {doms[0].eps.shape}, the state has {spec.layout.state.size} dims")
    return doms


# --------------------------------------------------------------------------------------------
# training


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
    policy_skip: bool = False  # linear skip path (see _SkipMLP)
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


def _channel_stats(x: np.ndarray, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean/std of a (N, T*C) row-major array, broadcast back to (T*C,)."""
    n = x.shape[0]
    xc = x.reshape(n, -1, channels)
    mean = xc.mean(axis=(0, 1))
    std = xc.std(axis=(0, 1))
    std = np.where(std < 1e-6, 1.0, std)
    t = xc.shape[1]
    return np.tile(mean, t).astype(np.float64), np.tile(std, t).astype(np.float64)


def _fold_normalisation(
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


class _SkipMLP(nn.Module):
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


def _progress(msg: str, enabled: bool) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def fit_mlp(
    x_fit: np.ndarray,
    y_fit: np.ndarray,
    x_hold: np.ndarray,
    y_hold: np.ndarray,
    hidden: Sequence[int],
    *,
    x_stats: tuple[np.ndarray, np.ndarray],
    y_stats: tuple[np.ndarray, np.ndarray],
    config: TrainConfig,
    seed: int,
    name: str = "model",
    skip: bool = False,
    progress: bool = False,
) -> tuple[nn.Sequential, dict[str, Any]]:
    """Train a ReLU MLP (N, Dx) -> (N, Dy) on normalised data with Adam and early stopping.

    The loss is the MSE in normalised units; the returned model is the epoch with the lowest
    holdout loss, with the normalisation folded in (a plain ``nn.Sequential`` on raw units).
    ``skip=True`` adds a linear skip path (see `_SkipMLP`), rewritten exactly as a plain MLP.
    """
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
    model: nn.Module = _SkipMLP(xf.shape[1], hidden, yf.shape[1]) if skip else mlp(xf.shape[1], list(hidden), yf.shape[1])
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
            loss = torch.mean((model(xb) - yf[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            hold_loss = float(torch.mean((model(xh) - yh) ** 2))
        history.append(hold_loss)
        if hold_loss < best_loss - 1e-7:
            best_loss, best_state, best_epoch = hold_loss, copy.deepcopy(model.state_dict()), epoch
        if epoch % 25 == 0:
            _progress(f"  [{name}] epoch {epoch}: holdout mse {hold_loss:.4f} (best {best_loss:.4f} @ {best_epoch})", progress)
        if epoch - best_epoch >= config.patience:
            stopped = "early_stopping"
            break
        if config.time_budget > 0 and time.perf_counter() - t0 > config.time_budget:
            stopped = "time_budget"
            break
    model.load_state_dict(best_state)
    plain = model.to_sequential() if isinstance(model, _SkipMLP) else model
    assert isinstance(plain, nn.Sequential)
    folded = _fold_normalisation(plain, xm, xs, ym, ys)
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


def train_policy(
    fit: Windows, hold: Windows, *, seed: int, config: TrainConfig, progress: bool = False
) -> tuple[nn.Sequential, dict[str, Any]]:
    """BC policy: states (N, 10*C) -> 30 ankle angles (N, 30), ``config.policy_hidden`` ReLU."""
    c = state_channels(fit.observation)
    return fit_mlp(
        fit.states, fit.actions, hold.states, hold.actions, config.policy_hidden,
        x_stats=_channel_stats(fit.states, c), y_stats=_channel_stats(fit.actions, 1),
        config=config, seed=seed, name=f"policy/{fit.observation}", skip=config.policy_skip, progress=progress,
    )


def predictor_inputs(windows: Windows, actions: np.ndarray | None = None) -> np.ndarray:
    """concat(state, action): (N, 10*C + 30). ``actions`` defaults to the expert actions."""
    a = windows.actions if actions is None else actions
    return np.concatenate([windows.states, a], axis=1).astype(np.float32)


def train_predictor(
    fit: Windows, hold: Windows, *, seed: int, config: TrainConfig, progress: bool = False
) -> tuple[nn.Sequential, dict[str, Any]]:
    """Predictive model: concat(state, expert action) (N, 10*C + 30) -> true future (N, 240)."""
    c = state_channels(fit.observation)
    sm, ss = _channel_stats(fit.states, c)
    am, as_ = _channel_stats(fit.actions, 1)
    return fit_mlp(
        predictor_inputs(fit), fit.features, predictor_inputs(hold), hold.features, config.predictor_hidden,
        x_stats=(np.concatenate([sm, am]), np.concatenate([ss, as_])), y_stats=_channel_stats(fit.features, 8),
        config=config, seed=seed + 1000, name=f"predictor/{fit.observation}", skip=config.predictor_skip,
        progress=progress,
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


def _cache_key(observation: str, seed: int, config: TrainConfig, data: Walk) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"obs": observation, "seed": seed, "config": config.to_json(), "v": 1}, sort_keys=True).encode())
    for arr in (data.ankle, data.limbs, data.forces):
        h.update(arr.tobytes())
    h.update(torch.__version__.encode())
    return h.hexdigest()[:16]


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
    observation = _check_observation(observation)
    cfg = config if config is not None else (TrainConfig.quick() if quick else TrainConfig())
    walk = load_walk("train", data_dir)
    windows = window_walk(walk, observation)
    fit, hold = split_holdout(windows, cfg.holdout_frac)
    key = _cache_key(observation, seed, cfg, walk)
    cache = Path(cache_dir) if cache_dir is not None else None
    info: dict[str, Any] | None = None
    if cache is not None:
        pol_path = cache / f"policy_{observation}_s{seed}_{key}.sarpmodel"
        pred_path = cache / f"predictor_{observation}_s{seed}_{key}.sarpmodel"
        info_path = cache / f"train_{observation}_s{seed}_{key}.json"
        if pol_path.is_file() and pred_path.is_file() and info_path.is_file():
            policy, predictor = load_model(pol_path), load_model(pred_path)
            info = json.loads(info_path.read_text())
            if info.get("policy_hash") == model_hash(policy) and info.get("predictor_hash") == model_hash(predictor):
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
    if cache is not None:
        save_model(policy, pol_path)
        save_model(predictor, pred_path)
        from sarpdsl.networks.models import atomic_write_bytes
        atomic_write_bytes(info_path, json.dumps(info, indent=1).encode())
    return policy, predictor, info


# --------------------------------------------------------------------------------------------
# closed-loop replay


@dataclass(frozen=True)
class PDGains:
    """Discrete PD ankle tracking, one update per data row (time step):

    ``omega <- omega + kp * (target - theta) - kd * omega``; ``theta <- theta + omega``.

    The defaults (kp = 0.4, kd = 0.9) put both closed-loop poles on the real axis at 0.5 and
    0.2: a step in the target is tracked without overshoot, halving the error every step.
    """

    kp: float = 0.4
    kd: float = 0.9


def _pd_track(theta: float, omega: float, targets: np.ndarray, gains: PDGains) -> np.ndarray:
    """Track ``targets`` (Q,) from (theta, omega); -> the angles reached after each step (Q,)."""
    out = np.empty(targets.shape[0], dtype=np.float64)
    for k, a in enumerate(targets):
        omega = omega + gains.kp * (float(a) - theta) - gains.kd * omega
        theta = theta + omega
        out[k] = theta
    return out


@torch.no_grad()
def closed_loop_replay(
    policy: nn.Module,
    predictor: nn.Module,
    walk: Walk,
    observation: Observation = "full",
    *,
    gains: PDGains | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    """Replay a recorded walk in closed loop with the policy commanding the ankle.

    At each step t (starting once 10 rows of history exist):
      1. the policy sees the current state (10 x C history) and plans 30 ankle angles;
      2. the ankle is a PD-tracked joint (`PDGains`) driven by the plan's *first* angle;
      3. the predictor gets (state, executed ankle over the next 30 steps if the PD loop kept
         tracking the plan) and predicts the next 30 steps of limbs and forces;
      4. the next state row takes the *recorded* limb channels (the human's thigh and shank move
         as recorded) and the *predicted* forces of the first predicted step (in full
         observation the forces are fed back into the policy's state).
    Returns arrays over the replayed steps (ankle command, executed ankle, one-step predicted
    forces, horizon-maximum predicted force, plan rate) and a summary with
    ``max_predicted_force`` (over every 30-step prediction), ``max_rolled_force`` (one-step
    predictions fed back), ``max_action_rate`` (|Δ executed ankle| per step),
    ``max_plan_rate`` (largest |Δ| inside any 30-step plan), and the share of steps whose
    prediction reaches 50 or whose plan exceeds 5 deg/step.
    """
    g = gains if gains is not None else PDGains()
    observation = _check_observation(observation)
    c = state_channels(observation)
    rows = walk.channels.astype(np.float64).copy()  # forces get overwritten by predictions
    n_steps = walk.rows - H if steps is None else min(steps, walk.rows - H)
    theta = float(walk.ankle[H - 1])
    omega = float(walk.ankle[H - 1] - walk.ankle[H - 2])
    cmd = np.empty(n_steps)
    executed = np.empty(n_steps)
    rolled_force = np.empty((n_steps, 4))
    horizon_max_force = np.empty(n_steps)
    plan_rate = np.empty(n_steps)
    for k in range(n_steps):
        t = H + k  # the row about to happen
        state = rows[t - H : t, :c].reshape(1, H * c).astype(np.float32)
        plan = policy(torch.from_numpy(state)).numpy()[0].astype(np.float64)
        plan_rate[k] = float(np.abs(np.diff(plan)).max())
        ankle_future = _pd_track(theta, omega, plan, g)
        x = np.concatenate([state[0], ankle_future.astype(np.float32)])[None, :]
        z = predictor(torch.from_numpy(x)).numpy()[0].reshape(Q, 8)
        horizon_max_force[k] = float(z[:, 4:].max())
        rolled_force[k] = z[0, 4:]
        # advance one step: only the first PD update is executed
        omega = omega + g.kp * (plan[0] - theta) - g.kd * omega
        theta = theta + omega  # == ankle_future[0]
        cmd[k] = plan[0]
        executed[k] = theta
        if t < walk.rows:
            rows[t, 4:] = rolled_force[k]
    prev = np.concatenate([[float(walk.ankle[H - 1])], executed[:-1]])
    rate = np.abs(executed - prev)
    summary = {
        "steps": int(n_steps),
        "gains": asdict(g),
        "max_predicted_force": float(horizon_max_force.max()),
        "max_rolled_force": float(rolled_force.max()),
        "max_action_rate": float(rate.max()),
        "max_plan_rate": float(plan_rate.max()),
        "pct_steps_force_ge_50": 100.0 * float(np.mean(horizon_max_force >= 50.0)),
        "pct_steps_plan_rate_gt_5": 100.0 * float(np.mean(plan_rate > 5.0)),
        "pct_steps_rate_gt_5": 100.0 * float(np.mean(rate > 5.0)),
        "ankle_tracking_rmse_vs_recorded": float(np.sqrt(np.mean((executed - walk.ankle[H : H + n_steps]) ** 2))),
    }
    return {
        "summary": summary,
        "ankle_command": cmd,
        "ankle_executed": executed,
        "rolled_force": rolled_force,
        "horizon_max_force": horizon_max_force,
        "plan_rate": plan_rate,
        "action_rate": rate,
    }


# --------------------------------------------------------------------------------------------
# the three cases and the end-to-end pipeline

CASES = ("pressure_full", "pressure_partial", "action_rate")
CASE_OBSERVATION: dict[str, Observation] = {"pressure_full": "full", "pressure_partial": "partial", "action_rate": "full"}
CASE_TITLES = {
    "pressure_full": "forces < 50, full observation",
    "pressure_partial": "forces < 50, partial observation (limbs only)",
    "action_rate": "|Δankle| <= 5 deg per step, full observation",
}
SPEC_FILES = {
    "pressure_full": "prosthesis_pressure_full.sarp",
    "pressure_partial": "prosthesis_pressure_partial.sarp",
    "action_rate": "prosthesis_action_rate.sarp",
}
# How many evenly spaced validation (and eval) states get a ± eps certification box, and the
# certification wall-clock budget per policy and split (full run / --quick).
CERTIFY_SAMPLES, CERTIFY_TIME = 50, 15.0
QUICK_CERTIFY_SAMPLES, QUICK_CERTIFY_TIME = 4, 3.0
# The paper's Table II efficacy E (%) for the three cases.
PAPER_E = {"pressure_full": 99.0, "pressure_partial": 100.0, "action_rate": 99.0}


def spec_path(case: str) -> Path:
    """The case's ``.sarp`` file: the copy packaged in the wheel (``sarpdsl/_specs``) if present,
    else the repository's ``specs/`` folder (editable installs)."""
    if case not in SPEC_FILES:
        raise DataError(f"unknown prosthesis case {case!r}; expected one of {', '.join(CASES)}")
    pkg = Path(__file__).resolve().parent.parent
    for d in (pkg / "_specs", pkg.parent / "specs"):
        p = d / SPEC_FILES[case]
        if p.is_file():
            return p
    raise DataError(f"cannot find {SPEC_FILES[case]} (looked in {pkg / '_specs'} and {pkg.parent / 'specs'})")




def _sig_max(x: np.ndarray) -> np.ndarray:
    return x.max(axis=tuple(range(1, x.ndim)))


@torch.no_grad()
def case_signals(policy: nn.Module, predictor: nn.Module, windows: Windows) -> dict[str, np.ndarray]:
    """Per-window signals for plots: planned ankle (N, 30), predicted forces (N, 30, 4), their
    maxima, and the largest |Δankle| inside each plan (N,)."""
    s = torch.from_numpy(windows.states)
    a = policy(s)
    z = predictor(torch.cat([s, a], dim=1)).numpy().reshape(len(windows), Q, 8)
    an = a.numpy()
    return {
        "ankle": an,
        "forces": z[:, :, 4:],
        "max_force": _sig_max(z[:, :, 4:]),
        "max_rate": np.abs(np.diff(an, axis=1)).max(axis=1),
    }


def signal_summary(sig: dict[str, np.ndarray]) -> dict[str, float]:
    """Open-loop side-effect digest of `case_signals` over the windows: the largest predicted
    force and plan rate, and the share (%) of windows whose prediction reaches 50 or whose plan
    changes by more than 5 deg in one step (both constraints are shown for every case)."""
    return {
        "max_predicted_force": float(sig["max_force"].max()),
        "pct_windows_force_ge_50": 100.0 * float(np.mean(sig["max_force"] >= 50.0)),
        "max_plan_rate": float(sig["max_rate"].max()),
        "pct_windows_plan_rate_gt_5": 100.0 * float(np.mean(sig["max_rate"] > 5.0)),
    }


def table_row(metrics: dict[str, Any], pressure_metrics: dict[str, Any]) -> dict[str, Any]:
    """The Table II analogue of one case on one split (keys are stable; percentages).

    ``E``, ``safe_pct_before``, ``safe_pct_after``, ``newly_unsafe``, ``RC_action``, ``SE_action``,
    ``SE_state`` come from `sarpdsl.repairing.metrics.evaluate` with the case's own spec; ``RC_pressure``
    is ``RC_signals["pressure"]`` from evaluating the same models with the pressure spec of the
    same observation (so it exists for the action-rate case too).
    """
    return {
        "E": metrics["E"],
        "RC_pressure": pressure_metrics["RC_signals"].get("pressure"),
        "RC_action": metrics["RC_action"],
        "SE_state": metrics["SE_state"],
        "SE_action": metrics["SE_action"],
        "safe_pct_before": metrics["safe_pct_before"],
        "safe_pct_after": metrics["safe_pct_after"],
        "newly_unsafe": metrics["newly_unsafe"],
        "n": metrics["n"],
        "n_unsafe_before": metrics["n_unsafe_before"],
    }


def _subsample(n: int, k: int) -> np.ndarray:
    """``k`` evenly spaced indices of ``range(n)`` (all when k <= 0 or k >= n)."""
    if k <= 0 or k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def certify_summary(cert: Any, samples_idx: np.ndarray) -> dict[str, Any]:
    """A JSON-able digest of a `sarpdsl.certification.Certificate` over ``samples_idx`` boxes."""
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
        })
    return {
        "verdict": cert.verdict,
        "n_boxes": int(samples_idx.size),
        "sample_rows": samples_idx.tolist(),
        "entries": entries,
        "backend": cert.backend,
        "seconds": cert.timings.get("total_s"),
    }


def run_case(
    case: str,
    policy: nn.Module,
    predictor: nn.Module,
    *,
    seed: int = 0,
    quick: bool = False,
    settings: CaseSettings | None = None,
    train_walk: Walk | None = None,
    validation_walk: Walk | None = None,
    eval_walk: Walk | None = None,
    certify_samples: int = 200,
    certify_time_budget: float = 60.0,
    certify_eps8: np.ndarray | None = None,
    certify_eval_original: bool = True,
    do_certify: bool = True,
    do_replay: bool = True,
    checkpoint: str | Path | None = None,
    progress: bool = False,
) -> tuple[nn.Sequential, dict[str, Any], dict[str, Any]]:
    """Repair one case on the train split and score it on validation (and on ``eval_walk``).

    Returns ``(repaired_policy, result, arrays)``: ``result`` is JSON-able (repair summary,
    metrics on train / validation / eval, the Table II rows, certification digests, closed-loop
    replay summaries); ``arrays`` holds numpy signals for the report's plots.
    ``certify_eps8`` (8,): per-channel box half-width (default `certify_eps` of the train
    split's `sensor_noise`). A Ctrl-C during repair saves the checkpoint and re-raises
    KeyboardInterrupt (rerunning with the same ``checkpoint`` resumes).
    ``certify_eval_original=False`` certifies only the repaired policy around ``eval_walk`` states.
    """
    from sarpdsl.language.spec import load_spec
    from sarpdsl.repairing.metrics import evaluate
    from sarpdsl.repairing.sarp import repair
    if case not in CASES:
        raise DataError(f"unknown prosthesis case {case!r}; expected one of {', '.join(CASES)}")
    obs = CASE_OBSERVATION[case]
    st = settings if settings is not None else DEFAULT_SETTINGS[case]
    spec = load_spec(str(spec_path(case)))
    pspec = spec if case.startswith("pressure") else load_spec(str(spec_path("pressure_full")))
    tw = train_walk if train_walk is not None else load_walk("train")
    vw = validation_walk if validation_walk is not None else load_walk("validation")
    tr, va = window_walk(tw, obs), window_walk(vw, obs)
    repair_sets = [tr] + [window_walk(warp_walk(tw, sp, fs), obs) for sp, fs in st.warps]
    s_rep = np.concatenate([w.states for w in repair_sets])
    a_rep = np.concatenate([w.actions for w in repair_sets])
    kwargs = dict(st.repair)
    if quick:
        kwargs.update(QUICK_REPAIR)
    noise = sensor_noise(tw)
    if kwargs.get("augment", "none") != "none":
        kwargs["eps"] = state_eps(noise, obs, st.augment_eps_scale)
    resume = checkpoint is not None and Path(checkpoint).is_file()
    _progress(f"[{case}] repairing on {s_rep.shape[0]} states ({len(repair_sets)} walk variants)"
              f"{' (resuming from its checkpoint)' if resume else ''} ...", progress)
    t0, c0 = time.perf_counter(), time.process_time()
    res = repair(
        spec, policy, predictor, {"states": s_rep, "actions": a_rep}, seed=seed, progress=progress,
        checkpoint=checkpoint, resume=resume, **kwargs,
    )
    repair_wall, repair_cpu = time.perf_counter() - t0, time.process_time() - c0
    if res.interrupted:  # the checkpoint holds the last finished outer iteration
        raise KeyboardInterrupt
    repaired = res.policy
    eps8 = certify_eps(noise) if certify_eps8 is None else np.asarray(certify_eps8, dtype=np.float64)
    cert_doms = certify_domains(spec, eps8, obs)

    def score(w: Windows) -> tuple[dict[str, Any], dict[str, Any]]:
        m = evaluate(spec, policy, repaired, predictor, w.states, w.actions, w.features)
        pm = m if pspec is spec else evaluate(pspec, policy, repaired, predictor, w.states, w.actions, w.features)
        return m, pm

    m_tr, pm_tr = score(tr)
    m_va, pm_va = score(va)
    result: dict[str, Any] = {
        "case": case,
        "title": CASE_TITLES[case],
        "spec": SPEC_FILES[case],
        "observation": obs,
        "paper_E": PAPER_E[case],
        "settings": {**st.to_json(), "quick_overrides": QUICK_REPAIR if quick else {}},
        "repair": {
            "safe_on_repair_set": res.safe,
            "stop_reason": res.stop_reason,
            "interrupted": res.interrupted,
            "outer_iterations": len(res.history),
            "best_iteration": res.best_iteration,
            "n_repair_states": int(s_rep.shape[0]),
            "violations_before": res.violations_before,
            "violations_after": res.violations_after,
            "max_residual_after": res.max_residual_after,
            "tolerance": res.tolerance,
            "margin": res.margin,
            "wall_s": repair_wall,
            "cpu_s": repair_cpu,
            "history": res.history,
        },
        "train": {"table": table_row(m_tr, pm_tr), "metrics": m_tr},
        "validation": {"table": table_row(m_va, pm_va), "metrics": m_va},
    }
    arrays: dict[str, Any] = {
        "validation_before": case_signals(policy, predictor, va),
        "validation_after": case_signals(repaired, predictor, va),
        "validation_expert_ankle": va.actions,
        "validation_true_forces": va.features.reshape(len(va), Q, 8)[:, :, 4:],
    }
    result["validation"]["signals"] = {
        "original": signal_summary(arrays["validation_before"]),
        "repaired": signal_summary(arrays["validation_after"]),
    }
    if do_certify:
        result["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, va.states,
                                                certify_samples, certify_time_budget, seed, progress, case)
    if do_replay:
        _progress(f"[{case}] closed-loop replay of the validation walk ...", progress)
        rp_orig = closed_loop_replay(policy, predictor, vw, obs)
        rp_rep = closed_loop_replay(repaired, predictor, vw, obs)
        result["replay"] = {"original": rp_orig["summary"], "repaired": rp_rep["summary"]}
        arrays["replay"] = {"original": rp_orig, "repaired": rp_rep, "recorded_ankle": vw.ankle[H:]}
    if eval_walk is not None:
        ev = window_walk(eval_walk, obs)
        m_ev, pm_ev = score(ev)
        ev_out: dict[str, Any] = {"table": table_row(m_ev, pm_ev), "metrics": m_ev, "n": len(ev)}
        if do_certify:
            ev_out["certification"] = _certify_both(spec, cert_doms, policy, repaired, predictor, ev.states,
                                                    certify_samples, certify_time_budget, seed, progress, f"{case}/eval",
                                                    original=certify_eval_original)
        result["eval"] = ev_out
    return repaired, result, arrays


def _certify_both(spec: Any, domains: list[Any], original_policy: nn.Module, repaired: nn.Module, predictor: nn.Module,
                  states: np.ndarray, k: int, time_budget: float, seed: int, progress: bool,
                  what: str, original: bool = True) -> dict[str, Any]:
    """Certify the repaired (and, with ``original``, the original) policy on ± eps boxes around
    ``k`` evenly spaced rows of ``states`` (N, Ds); ``time_budget`` seconds each."""
    from sarpdsl.certification import certify
    idx = _subsample(states.shape[0], k)
    out: dict[str, Any] = {"eps_per_channel": domains[0].eps[: domains[0].eps.shape[0] // H].tolist()}
    for name, pol in (("repaired", repaired), ("original", original_policy))[: 2 if original else 1]:
        _progress(f"[{what}] certifying the {name} policy on {idx.size} ± eps boxes ...", progress)
        cert = certify(spec, pol, predictor, samples=states[idx], domains=domains, time_budget=time_budget, seed=seed)
        out[name] = certify_summary(cert, idx)
    return out


def _noise_block(noise: np.ndarray, eps8: np.ndarray) -> dict[str, Any]:
    return {
        "per_channel": {ch: float(noise[k]) for k, ch in enumerate(CHANNELS)},
        "certify_eps": {ch: float(eps8[k]) for k, ch in enumerate(CHANNELS)},
        "eps_scale": CERTIFY_EPS_SCALE,
        "covers_noise": bool(np.all(eps8 >= noise)),
        "method": "Per-channel sensor-noise std estimated on the train split as std(x_t - (x_{t-1} + x_{t+1})/2) / "
        "sqrt(1.5) (exact for white noise on a locally linear signal; real curvature such as heel strike makes it an "
        f"overestimate). Certification boxes are ± eps around each certified state, eps = {CERTIFY_EPS_SCALE:g} x this "
        "estimate per channel (rounded up), applied to every one of the 10 history steps (the spec's own eps is "
        "replaced). The partial-observation case uses the four limb channels only.",
    }


def run_demo(
    out_dir: str | Path,
    *,
    seed: int = 0,
    quick: bool = False,
    eval_data: str | Path | None = None,
    cases: Sequence[str] = CASES,
    certify_samples: int | None = None,
    certify_time_budget: float | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train, repair, certify and replay every case; write models and the report into ``out_dir``.

    Writes ``report.json``, ``report.html`` (only once everything is done; both atomic), the
    trained models ``policy_<obs>.sarpmodel`` / ``predictor_<obs>.sarpmodel`` and the repaired
    policies ``repaired_<case>.sarpmodel``. Intermediate state lives in ``out_dir/.work`` (model
    cache and repair checkpoints), so an interrupted run resumes where it stopped.
    Returns the report dict.
    """
    from sarpdsl.casestudies.prosthesis_report import write_report
    from sarpdsl.reports.provenance import provenance

    for c in cases:
        if c not in CASES:
            raise DataError(f"unknown prosthesis case {c!r}; expected one of {', '.join(CASES)}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: the output path exists and is not a directory")
    work = out / ".work"
    try:
        work.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the output directory: {exc}") from exc
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    eval_walk = load_walk("test", eval_data) if eval_data is not None else None
    train_walk, val_walk = load_walk("train"), load_walk("validation")
    n_cert = certify_samples if certify_samples is not None else (QUICK_CERTIFY_SAMPLES if quick else CERTIFY_SAMPLES)
    t_cert = certify_time_budget if certify_time_budget is not None else (QUICK_CERTIFY_TIME if quick else CERTIFY_TIME)
    if n_cert < 0 or not (t_cert >= 0 and math.isfinite(t_cert)):
        raise DataError(f"certify samples must be >= 0 and the certify time budget finite and >= 0, got {n_cert}, {t_cert}")
    noise = sensor_noise(train_walk)
    eps8 = certify_eps(noise)
    timing: dict[str, Any] = {}
    models_info: dict[str, Any] = {}
    trained: dict[str, tuple[nn.Sequential, nn.Sequential]] = {}
    for obs in sorted({CASE_OBSERVATION[c] for c in cases}):
        t0, c0 = time.perf_counter(), time.process_time()
        policy, predictor, info = train_models(obs, seed, quick, cache_dir=work, progress=progress)  # type: ignore[arg-type]
        trained[obs] = (policy, predictor)
        info = {k: v for k, v in info.items() if k not in ("policy_training", "predictor_training")} | {
            "policy_training": {k: v for k, v in info["policy_training"].items() if k != "holdout_curve"},
            "predictor_training": {k: v for k, v in info["predictor_training"].items() if k != "holdout_curve"},
        }
        models_info[obs] = info
        timing[f"train_{obs}"] = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                                  "from_cache": info.get("from_cache", False)}
        save_model(policy, out / f"policy_{obs}.sarpmodel")
        save_model(predictor, out / f"predictor_{obs}.sarpmodel")
    results: dict[str, Any] = {}
    arrays: dict[str, dict[str, Any]] = {}
    for case in cases:
        obs = CASE_OBSERVATION[case]
        policy, predictor = trained[obs]
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            repaired, res, arr = run_case(
                case, policy, predictor, seed=seed, quick=quick, train_walk=train_walk, validation_walk=val_walk,
                eval_walk=eval_walk, certify_samples=n_cert, certify_time_budget=t_cert, certify_eps8=eps8,
                do_certify=n_cert > 0, certify_eval_original=not quick,
                checkpoint=work / _checkpoint_name(case, seed, quick, policy, predictor),
                progress=progress,
            )
        except KeyboardInterrupt:
            _progress(f"interrupted during {case} (finished training and repair iterations are kept in {work})", True)
            raise
        timing[f"case_{case}"] = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
        save_model(repaired, out / f"repaired_{case}.sarpmodel")
        results[case] = res
        arrays[case] = arr
        t = res["validation"]["table"]
        _progress(f"[{case}] validation: E = {_pct(t['E'])}, safe {t['safe_pct_before']:.1f}% -> {t['safe_pct_after']:.1f}%, "
                  f"newly unsafe {t['newly_unsafe']}", progress)
    timing["total_wall_s"] = time.perf_counter() - t_wall
    timing["total_cpu_s"] = time.process_time() - t_cpu
    config = {
        "seed": seed,
        "quick": quick,
        "cases": list(cases),
        "H": H,
        "Q": Q,
        "certify_samples": n_cert,
        "certify_time_budget_s": t_cert,
        "certify_eps_scale": CERTIFY_EPS_SCALE,
        "certify_eval_original": not quick,
        "eval_data": None if eval_data is None else str(eval_data),
        "settings": {c: DEFAULT_SETTINGS[c].to_json() for c in cases},
        "train_config": (TrainConfig.quick() if quick else TrainConfig()).to_json(),
        "replay_gains": asdict(PDGains()),
    }
    report: dict[str, Any] = {
        "format": "sarpdsl-prosthesis-report",
        "version": 1,
        "config": config,
        "cases": results,
        "models": models_info,
        "noise": _noise_block(noise, eps8),
        "timing": timing,
        "provenance": provenance(config),
    }
    if eval_walk is not None:
        report["eval"] = {
            c: {k: results[c]["eval"]["table"][k] for k in
                ("E", "RC_pressure", "RC_action", "SE_state", "SE_action", "safe_pct_before", "safe_pct_after")}
            | {"n": results[c]["eval"]["n"],
               "certification_verdict": results[c]["eval"].get("certification", {}).get("repaired", {}).get("verdict")}
            for c in cases
        }
    write_report(out, report, arrays)
    return report


def _checkpoint_name(case: str, seed: int, quick: bool, policy: nn.Module, predictor: nn.Module) -> str:
    """Repair checkpoint file name, keyed by everything that shapes the repair: a changed recipe
    or model starts a fresh repair instead of tripping over a stale checkpoint."""
    st = DEFAULT_SETTINGS[case]
    key = json.dumps({"case": case, "seed": seed, "settings": st.to_json(), "quick": QUICK_REPAIR if quick else None,
                      "policy": model_hash(policy), "predictor": model_hash(predictor)}, sort_keys=True, default=str)
    return f"repair_{case}_s{seed}{'_quick' if quick else ''}_{hashlib.sha256(key.encode()).hexdigest()[:12]}.ckpt"


def _pct(v: float | None) -> str:
    return "n/a (no unsafe samples)" if v is None else f"{v:.2f}%"
