"""The prosthesis walks: loading, windowing, train holdout, warps, sensor noise and certify boxes.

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
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from sarpdsl.errors import DataError, ShapeError

__all__ = [
    "H", "Q", "CHANNELS", "LIMB_CHANNELS", "FORCE_CHANNELS", "DATA_DIR", "Observation", "Walk", "Windows",
    "load_walk", "window_walk", "load_windows", "split_holdout",
    "split_tune_heldout", "TUNE_FRAC", "head_walk", "warp_walk", "sensor_noise", "state_channels",
    "state_eps", "CERTIFY_EPS_SCALE", "certify_eps", "certify_domains", "predictor_inputs", "check_observation",
]

H = 10  # history length (state steps)
Q = 30  # horizon (action steps and predicted steps)
CHANNELS = ("femur", "dfemur", "tibia", "dtibia", "force1", "force2", "force3", "force4")
LIMB_CHANNELS = CHANNELS[:4]
FORCE_CHANNELS = CHANNELS[4:]
DATA_DIR = Path(__file__).resolve().parents[2] / "data" / "prosthesis"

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
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a .npy data file")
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
        raise DataError(f"{d}: {'is a file, expected a' if d.exists() else 'no such'} data directory")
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
        big = np.abs(arr) > np.finfo(np.float32).max  # the walk is read as float32: these would become inf
        if big.any():
            row = int(np.argwhere(big)[0][0])
            raise DataError(f"{d / name}: {int(big.sum())} values beyond float32's range (|x| up to "
                            f"{float(np.abs(arr).max()):.3g}, first at row {row}); the models run in float32")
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


def check_observation(observation: str) -> Observation:
    if observation not in ("full", "partial"):
        raise DataError(f"observation must be 'full' or 'partial', got {observation!r}")
    return observation  # type: ignore[return-value]


def state_channels(observation: Observation) -> int:
    return 8 if observation == "full" else 4


def window_walk(walk: Walk, observation: Observation = "full") -> Windows:
    """Cut a walk into H = 10 / Q = 30 windows (vectorised; see the module docstring)."""
    observation = check_observation(observation)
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


TUNE_FRAC = 0.5


def split_tune_heldout(windows: Windows, tune_frac: float = TUNE_FRAC) -> tuple[Windows, Windows]:
    """The honest protocol's split of the validation windows by *time*: (tune, heldout).

    ``tune`` = windows lying entirely in the first ``tune_frac`` of the rows (may be looked at
    while choosing the recipe); ``heldout`` = windows starting after that cut (never looked at
    while tuning). Windows straddling the cut are in neither, so no row is shared. On the
    shipped validation walk (900 rows): 411 tune and 411 held-out windows.
    """
    tune, heldout = split_holdout(windows, 1.0 - tune_frac)
    return tune, heldout


def head_walk(walk: Walk, frac: float) -> Walk:
    """The first ``round(frac * rows)`` rows of a walk, as a walk of its own (0 < frac <= 1).

    ``head_walk(validation, TUNE_FRAC)`` is the tuning part of the validation walk: its windows are
    exactly the ``tune`` windows of `split_tune_heldout`, and it shares no row with the held-out ones.
    """
    if not 0.0 < frac <= 1.0:
        raise DataError(f"head_walk: frac must be in (0, 1], got {frac}")
    n = round(walk.rows * frac)
    if n < H + Q:
        raise DataError(f"head_walk: {n} rows of {walk.split!r} are fewer than one window ({H + Q} rows)")
    return Walk(split=f"{walk.split}[:{n}]", ankle=walk.ankle[:n], limbs=walk.limbs[:n], forces=walk.forces[:n],
                source=walk.source)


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
    eps = state_eps(eps8, observation)
    doms = [dataclasses.replace(d, eps=eps) for d in spec.domains if d.kind == "around_samples"]
    if not doms:
        raise DataError(f"{spec.path}: no `certify ... around samples` domain to certify around states")
    if doms[0].eps is not None and doms[0].eps.shape != (spec.layout.state.size,):
        raise ShapeError(f"certify eps has shape {doms[0].eps.shape}, the state has {spec.layout.state.size} dims")
    return doms



def predictor_inputs(windows: Windows, actions: np.ndarray | None = None) -> np.ndarray:
    """concat(state, action): (N, 10*C + 30). ``actions`` defaults to the expert actions."""
    a = windows.actions if actions is None else actions
    return np.concatenate([windows.states, a], axis=1).astype(np.float32)

