"""Repair inputs: data files, the states / expert-action tensors, option overrides, layer and
eps selection, and per-state targets, each checked with a one-line error naming what is wrong."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import fields, replace
from difflib import get_close_matches
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import DataError, RepairError
from sarpdsl.ir import RepairOptions, SpecIR
from sarpdsl.repairing.metrics import as_tensor

__all__ = ["load_data", "repair_tensors", "merged_options", "EXTRA_KEYS", "linear_layers", "select_layers",
           "eps_vector", "target_tensor"]


def load_data(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A repair data file -> {"states": (N, Ds), optionally "actions": (N, Da), "features": (N, Dz)}.

    ``.npy``: the states array. ``.npz``: arrays named ``states`` (required), ``actions`` (expert
    labels) and ``features`` (true future features). Loaded with ``allow_pickle=False``.
    """
    from sarpdsl.files import load_array

    p = Path(path)
    loaded = load_array(p, "data file")
    out: dict[str, np.ndarray]
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded as z:
            if "states" not in z.files:
                raise DataError(f"{p}: an .npz data file needs an array named `states`; it has {sorted(z.files)}")
            try:
                out = {k: np.asarray(z[k]) for k in ("states", "actions", "features") if k in z.files}
            except ValueError as exc:  # an object array inside the archive
                raise DataError(f"{p}: cannot read data ({exc})") from None
    else:
        out = {"states": np.asarray(loaded)}
    return out


def repair_tensors(spec: SpecIR, data: Any, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
    if isinstance(data, Mapping):
        if "states" not in data:
            raise DataError(f"repair data needs a `states` entry; got keys {sorted(map(str, data))}")
        states, actions = data["states"], data.get("actions")
    else:
        states, actions = data, None
    s = as_tensor("repair states", states, dtype)
    spec.layout.check_batch("repair states", s, spec.layout.state)
    a = None
    if actions is not None:
        a = as_tensor("expert actions", actions, dtype)
        if a.shape[0] != s.shape[0]:
            raise DataError(f"expert actions have {a.shape[0]} rows, but the repair states have {s.shape[0]}")
        spec.layout.check_batch("expert actions", a, spec.layout.action)
    return s, a


def merged_options(base: RepairOptions, overrides: Mapping[str, Any]) -> RepairOptions:
    names = RepairOptions.field_names()
    unknown = [k for k in overrides if k not in names]
    if unknown:
        k = unknown[0]
        close = get_close_matches(k, [*names, *EXTRA_KEYS], n=1)
        hint = f"; did you mean `{close[0]}`?" if close else ""
        raise RepairError(f"unknown repair option `{k}`{hint} (spec options: {', '.join(names)})")
    kw: dict[str, Any] = {}
    for f in fields(RepairOptions):
        if f.name in overrides and overrides[f.name] is not None:
            default = getattr(base, f.name)
            try:
                kw[f.name] = int(overrides[f.name]) if isinstance(default, int) else float(overrides[f.name])
            except (TypeError, ValueError) as exc:
                raise RepairError(f"repair option `{f.name}` must be a number, got {overrides[f.name]!r}") from exc
    opts = replace(base, **kw)
    checks = [
        ("epochs", opts.epochs >= 1, ">= 1"),
        ("outer_iterations", opts.outer_iterations >= 1, ">= 1"),
        ("batch", opts.batch >= 1, ">= 1"),
        ("lr", opts.lr > 0, "> 0"),
        ("mu0", opts.mu0 >= 0, ">= 0"),
        ("beta", opts.beta >= 1, ">= 1"),
        ("eta", opts.eta >= 0, ">= 0"),
        ("mu_max", opts.mu_max >= opts.mu0, ">= mu0"),
        ("tolerance", opts.tolerance >= 0, ">= 0"),
        ("margin", opts.margin >= 0, ">= 0"),
        ("time_budget", opts.time_budget >= 0, ">= 0"),
    ]
    for name, ok, need in checks:
        value = getattr(opts, name)
        if not ok or not math.isfinite(float(value)):
            raise RepairError(f"repair option `{name}` = {value!r} is invalid: it must be finite and {need}")
    return opts


EXTRA_KEYS = ("method", "seed", "layers", "bc_weight", "smooth_weight", "augment", "eps", "augment_copies", "pgd_steps",
               "stop_fraction", "reset_optimizer", "cap_lr_decay", "progress", "checkpoint", "resume", "callback",
               "margins", "weights", "targets")


def linear_layers(policy: nn.Module) -> list[nn.Linear]:
    return [m for m in policy.modules() if isinstance(m, nn.Linear)]


def select_layers(policy: nn.Module, layers: Any) -> list[int]:
    lin = linear_layers(policy)
    if not lin:
        raise RepairError("the policy has no Linear layers to repair")
    if layers is None:
        return list(range(len(lin)))
    out: list[int] = []
    for i in layers:
        if not isinstance(i, int | np.integer) or not -len(lin) <= int(i) < len(lin):
            raise RepairError(f"layer index {i!r} out of range: the policy has {len(lin)} Linear layers (0..{len(lin) - 1})")
        out.append(int(i) % len(lin))
    if not out:
        raise RepairError("`layers` is empty: choose at least one Linear layer to repair")
    return sorted(set(out))


def eps_vector(spec: SpecIR, eps: Any, ds: int) -> torch.Tensor:
    if eps is None:
        dom = next((d for d in spec.domains if d.kind == "around_samples" and d.eps is not None), None)
        if dom is None or dom.eps is None:
            raise RepairError("augmentation needs `eps`: give eps=... or declare an `around samples` certify domain")
        eps = dom.eps
    e = np.asarray(eps, dtype=np.float64)
    if e.ndim == 0:
        e = np.full(ds, float(e))
    if e.shape != (ds,):
        raise RepairError(f"eps has shape {e.shape}, but the state has shape ({ds},)")
    if not np.all(np.isfinite(e)) or np.any(e < 0):
        raise RepairError("eps must be finite and >= 0")
    return torch.as_tensor(e, dtype=torch.float32)


def target_tensor(spec: SpecIR, targets: Any, s: torch.Tensor) -> torch.Tensor | None:
    """targets (N, Da) with finite or all-NaN rows -> a tensor, or None."""
    if targets is None:
        return None
    t = torch.as_tensor(np.asarray(targets, dtype=np.float64), dtype=s.dtype)
    if t.dim() != 2 or t.shape[0] != s.shape[0]:
        raise DataError(f"targets have shape {tuple(t.shape)}, but the repair states have shape {tuple(s.shape)}: "
                        f"expected ({s.shape[0]}, {spec.layout.action.size})")
    spec.layout.check_batch("targets", t, spec.layout.action)
    nan_rows = torch.isnan(t).all(dim=1)
    if not bool((torch.isfinite(t).all(dim=1) | nan_rows).all()):
        raise DataError("every target row must be all finite (a target) or all NaN (keep the original action)")
    return t
