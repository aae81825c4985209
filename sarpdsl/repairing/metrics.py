"""The paper's repair metrics, on any split (repair set, validation, a user's own walk).

A sample is *safe* when every scalar residual of every repair constraint is <= ``tolerance``
(the SafetyCheck). With ``A`` the (N, Da) actions and ``Z`` the (N, Dz) predicted features
of a policy on the split (``_b`` original, ``_a`` repaired), the keys of `evaluate` are:

* ``n``: number of samples; ``n_unsafe_before`` / ``n_unsafe_after``;
* ``safe_pct_before`` / ``safe_pct_after``: 100 * (#safe) / n;
* ``E`` (efficacy): 100 * #(unsafe before and safe after) / #(unsafe before); None when no
  sample was unsafe before;
* ``newly_unsafe``: #(safe before and unsafe after) (must be 0 on the repair set);
* ``RC_action``: relative change of the actions, 100 * ||A_a - A_b||_F / ||A_b||_F over all samples;
* ``RC_feature``: the same for the predicted features Z (None without a predictor);
* ``RC_signals``: {signal name: RC of that action/feature signal} (e.g. ``pressure``, ``ankle``);
* ``RC_constraints``: {constraint name: RC of its constrained quantity (N, K_c)};
* ``SE_action``: side effect on actions: relative change of the mean squared error against the
  expert actions over the originally *safe* samples,
  100 * (MSE(A_a, A*) - MSE(A_b, A*)) / MSE(A_b, A*); None without expert labels or safe samples;
* ``SE_state``: the same for predicted features against the true future features Z*;
* ``constraints``: {name: {"safe_pct_before", "safe_pct_after", "max_residual_before", "max_residual_after"}};
* ``max_residual_before`` / ``max_residual_after``: the largest residual over all samples;
* ``tolerance``.

Keys are stable (other modules and reports read them). Percentages are in [0, 100] (RC, SE
are signed/unbounded percentages).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import DataError
from sarpdsl.ir import SpecIR
from sarpdsl.networks.compose import check_models
from sarpdsl.networks.models import model_dtype
from sarpdsl.repairing.penalty import compile_penalty

__all__ = ["evaluate", "as_tensor", "safe_mask"]


def as_tensor(what: str, value: Any, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Array-like (N, D) -> finite float tensor (N, D) of ``dtype``, or DataError naming ``what``.

    The numbers follow `sarpdsl.files.real_array`: real, finite and within ``dtype``'s range.
    """
    from sarpdsl.files import real_array

    if isinstance(value, torch.Tensor):
        if value.is_complex() or value.dtype == torch.bool:
            name = str(value.dtype).removeprefix("torch.")
            raise DataError(f"{what} have dtype {name}, expected real numbers (integers or floats)")
        value = value.detach().cpu().double().numpy()
    fits: type[np.floating] = np.float32 if dtype == torch.float32 else np.float16 if dtype == torch.float16 else np.float64
    arr = real_array(value, what, fits)
    if arr.ndim != 2:
        raise DataError(f"{what} must be a 2-D array (N, D), got shape {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise DataError(f"{what} is empty (shape {tuple(arr.shape)})")
    return torch.from_numpy(arr).to(dtype)


@torch.no_grad()
def _forward(spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, s: torch.Tensor, batch: int) -> torch.Tensor:
    from sarpdsl.networks.compose import joint_forward
    outs = [joint_forward(spec.layout, policy, predictor, s[i : i + batch]) for i in range(0, s.shape[0], batch)]
    return torch.cat(outs, dim=0)


def safe_mask(residuals: torch.Tensor, tolerance: float) -> torch.Tensor:
    """(N, C) residuals -> (N,) bool: every residual <= tolerance."""
    if residuals.shape[1] == 0:
        return torch.ones(residuals.shape[0], dtype=torch.bool)
    return (residuals <= tolerance).all(dim=1)


def _rel_change(after: torch.Tensor, before: torch.Tensor) -> float:
    den = float(torch.linalg.norm(before.double()))
    num = float(torch.linalg.norm((after - before).double()))
    if den == 0.0:
        return 0.0 if num == 0.0 else float("inf")
    return 100.0 * num / den


def _se(pred_a: torch.Tensor, pred_b: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float | None:
    if int(mask.sum()) == 0:
        return None
    mse_b = float(((pred_b[mask] - target[mask]).double() ** 2).mean())
    mse_a = float(((pred_a[mask] - target[mask]).double() ** 2).mean())
    if mse_b == 0.0:
        return 0.0 if mse_a == 0.0 else float("inf")
    return 100.0 * (mse_a - mse_b) / mse_b


def evaluate(
    spec: SpecIR,
    original_policy: nn.Module,
    repaired_policy: nn.Module,
    predictor: nn.Module | None,
    states: Any,
    expert_actions: Any = None,
    true_features: Any = None,
    *,
    tolerance: float = 0.0,
    batch: int = 8192,
) -> dict[str, Any]:
    """Paper metrics of a repair on one split. states: (N, Ds); expert_actions: (N, Da); true_features: (N, Dz).

    See the module docstring for every key.
    """
    check_models(spec.layout, original_policy, predictor)
    check_models(spec.layout, repaired_policy, predictor)
    lay = spec.layout
    dtype = model_dtype(repaired_policy)  # float32 or float64 (a policy.double() or a float64 ONNX file)
    if model_dtype(original_policy) != dtype:
        original_policy = copy.deepcopy(original_policy).to(dtype)
    if predictor is not None and model_dtype(predictor) != dtype:
        predictor = copy.deepcopy(predictor).to(dtype)  # evaluated in the policy's precision
    s = as_tensor("states", states, dtype)
    lay.check_batch("states", s, lay.state)
    pen = compile_penalty(spec)
    xb = _forward(spec, original_policy, predictor, s, batch)
    xa = _forward(spec, repaired_policy, predictor, s, batch)
    rb, ra = pen.residuals(xb), pen.residuals(xa)
    safe_b, safe_a = safe_mask(rb, tolerance), safe_mask(ra, tolerance)
    n = s.shape[0]
    unsafe_b = ~safe_b
    n_unsafe_b = int(unsafe_b.sum())
    a_sl = slice(lay.action_offset, lay.action_offset + lay.action.size)
    z_sl = slice(lay.feature_offset, lay.joint_dim)

    out: dict[str, Any] = {
        "n": n,
        "tolerance": float(tolerance),
        "n_unsafe_before": n_unsafe_b,
        "n_unsafe_after": int((~safe_a).sum()),
        "safe_pct_before": 100.0 * float(safe_b.sum()) / n,
        "safe_pct_after": 100.0 * float(safe_a.sum()) / n,
        "E": (100.0 * float((unsafe_b & safe_a).sum()) / n_unsafe_b) if n_unsafe_b else None,
        "newly_unsafe": int((safe_b & ~safe_a).sum()),
        "max_residual_before": float(rb.max()) if rb.numel() else None,
        "max_residual_after": float(ra.max()) if ra.numel() else None,
        "RC_action": _rel_change(xa[:, a_sl], xb[:, a_sl]),
        "RC_feature": _rel_change(xa[:, z_sl], xb[:, z_sl]) if lay.has_predictor else None,
    }
    rc_sig: dict[str, float] = {}
    for name, sig in spec.signals.items():
        if sig.role == "state":
            continue
        idx = torch.from_numpy(np.asarray(sig.index, dtype=np.int64).reshape(-1).copy())
        rc_sig[name] = _rel_change(xa.index_select(1, idx), xb.index_select(1, idx))
    out["RC_signals"] = rc_sig
    out["RC_constraints"] = {
        c.name: _rel_change(c.quantity.evaluate(xa), c.quantity.evaluate(xb)) for c in spec.constraints
    }
    per: dict[str, dict[str, float]] = {}
    for name, sl in pen.slices.items():
        rbc, rac = rb[:, sl], ra[:, sl]
        per[name] = {
            "safe_pct_before": 100.0 * float(safe_mask(rbc, tolerance).sum()) / n,
            "safe_pct_after": 100.0 * float(safe_mask(rac, tolerance).sum()) / n,
            "max_residual_before": float(rbc.max()),
            "max_residual_after": float(rac.max()),
        }
    out["constraints"] = per

    out["SE_action"] = None
    if expert_actions is not None:
        a_star = as_tensor("expert actions", expert_actions, dtype)
        if a_star.shape[0] != n:
            raise DataError(f"expert actions have {a_star.shape[0]} rows, but states have {n}")
        lay.check_batch("expert actions", a_star, lay.action)
        out["SE_action"] = _se(xa[:, a_sl], xb[:, a_sl], a_star, safe_b)
    out["SE_state"] = None
    if true_features is not None:
        if lay.feature is None:
            raise DataError("true features were given, but the spec declares no feature tensor")
        z_star = as_tensor("true features", true_features, dtype)
        if z_star.shape[0] != n:
            raise DataError(f"true features have {z_star.shape[0]} rows, but states have {n}")
        lay.check_batch("true features", z_star, lay.feature)
        out["SE_state"] = _se(xa[:, z_sl], xb[:, z_sl], z_star, safe_b)
    return out

