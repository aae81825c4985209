"""Scoring a prosthesis case: per-window signals and their digest, the Table II row, which constraints
each window meets through the predictor, feasibility witnesses and E_witnessed, which plan a predictor
switch plays, one split's score block, and the report's digests of the eval split and the certificate."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.prosthesis.data import (
    Q,
    Windows,
)
from sarpdsl.casestudies.prosthesis.settings import (
    FEASIBILITY_OPTIONS,
    FEASIBILITY_QUICK,
    GUARD_ANKLE_RANGE,
    GUARD_ANKLE_RATE,
)

__all__ = ["case_signals", "signal_summary", "table_row", "constraint_safe", "witness_search", "witness_scores",
           "switch_usage", "split_block", "eval_digest", "EVAL_DIGEST_KEYS", "verdict_keys"]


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
    force and plan rate, the share (%) of windows whose prediction reaches 50 or whose plan
    changes by more than 5 deg in one step (both constraints are shown for every case), the
    planned ankle range, and the share (%) of windows whose whole plan is inside the guards of
    the guarded specs (ankle within `GUARD_ANKLE_RANGE`, |Δankle| <= `GUARD_ANKLE_RATE`)."""
    lo, hi = GUARD_ANKLE_RANGE
    inside = (sig["ankle"].min(axis=1) >= lo) & (sig["ankle"].max(axis=1) <= hi) & (sig["max_rate"] <= GUARD_ANKLE_RATE)
    return {
        "max_predicted_force": float(sig["max_force"].max()),
        "pct_windows_force_ge_50": 100.0 * float(np.mean(sig["max_force"] >= 50.0)),
        "max_plan_rate": float(sig["max_rate"].max()),
        "pct_windows_plan_rate_gt_5": 100.0 * float(np.mean(sig["max_rate"] > 5.0)),
        "ankle_min": float(sig["ankle"].min()),
        "ankle_max": float(sig["ankle"].max()),
        "pct_windows_inside_guards": 100.0 * float(np.mean(inside)),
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




def constraint_safe(spec: Any, policy: nn.Module, predictor: nn.Module, states: np.ndarray) -> dict[str, np.ndarray]:
    """Per repair constraint of ``spec``, which of the (N, Ds) ``states`` satisfy it with the
    policy's plan according to the predictor: {constraint name: (N,) bool, "all": (N,) bool}
    (a chained constraint appears both per part, ``name.1``, and as ``name``)."""
    from sarpdsl.networks.compose import joint_forward
    from sarpdsl.repairing.metrics import safe_mask
    from sarpdsl.repairing.penalty import compile_penalty

    pen = compile_penalty(spec)
    with torch.no_grad():
        x = joint_forward(spec.layout, policy, predictor, torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)))
        r = pen.residuals(x)
    out = {name: safe_mask(r[:, sl], 0.0).numpy() for name, sl in pen.slices.items()}
    for name in list(out):  # a chain `a <= x <= b` compiles to parts `name.1`, `name.2`: also their conjunction
        if "." in name:
            base = name.rsplit(".", 1)[0]
            out[base] = out[name] & out.get(base, np.ones_like(out[name]))
    out["all"] = safe_mask(r, 0.0).numpy()
    return out


def witness_search(spec: Any, predictor: nn.Module, states: np.ndarray, expert_actions: np.ndarray | None,
                   policy: nn.Module, seed: int, quick: bool, aims: dict[str, float] | None = None,
                   options: dict[str, Any] | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Feasibility witnesses (`sarpdsl.feasibility`, with ``aims`` if given; ``options`` override the
    demo's search options outside --quick) at the (M, Ds) ``states``:
    -> (witnessed (M,) bool, witness actions (M, Da) with NaN rows where none was found, summary)."""
    from sarpdsl import feasibility

    da = spec.layout.action.size
    if states.shape[0] == 0:
        return np.zeros(0, dtype=bool), np.zeros((0, da)), {"n": 0}
    res = feasibility(spec, predictor, states, policy=policy, expert_actions=expert_actions, seed=seed, aims=aims,
                      **(FEASIBILITY_QUICK if quick else FEASIBILITY_OPTIONS | (options or {})))
    summary = res.summary() | {"wall_s": res.info.get("wall_s"), "cpu_s": res.info.get("cpu_s")}
    return np.asarray(res.witnessed, dtype=bool), np.asarray(res.witness, dtype=np.float64), summary


def split_block(spec: Any, pspec: Any, policy: nn.Module, repaired: nn.Module, predictor: nn.Module, w: Windows,
                 witnessed: np.ndarray | None,
                 layer_witnessed: np.ndarray | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Scores of one split: (JSON block, plot arrays). ``witnessed`` (N,) bool: a feasibility
    witness exists at the window's state (None: not searched); ``layer_witnessed`` (N,) bool: a
    witness inside the guard layer's bounds exists (only when the layer enforces margins inside
    the spec's guards): adds ``E_layer_witnessed``, ``layer_witnessed_pct``, ``n_layer_witnessed``."""
    from sarpdsl.repairing.metrics import evaluate

    m = evaluate(spec, policy, repaired, predictor, w.states, w.actions, w.features)
    pm = m if pspec is spec else evaluate(pspec, policy, repaired, predictor, w.states, w.actions, w.features)
    before, after = case_signals(policy, predictor, w), case_signals(repaired, predictor, w)
    block: dict[str, Any] = {
        "n": len(w),
        "table": table_row(m, pm),
        "metrics": m,
        "E": m["E"],
        "signals": {"original": signal_summary(before), "repaired": signal_summary(after)},
    }
    if pspec is not spec:  # the pressure limit alone, for comparison with the paper's E
        block["E_pressure_only"] = pm["E"]
    safe_before = constraint_safe(spec, policy, predictor, w.states)["all"]
    safe_after = constraint_safe(spec, repaired, predictor, w.states)["all"]
    block.update(witness_scores(safe_before, safe_after, witnessed))
    if layer_witnessed is not None:
        lw = witness_scores(safe_before, safe_after, layer_witnessed)
        block.update({"E_layer_witnessed": lw["E_witnessed"], "layer_witnessed_pct": lw["witnessed_pct"],
                      "n_layer_witnessed": lw["n_witnessed"]})
    return block, {"before": before, "after": after}


def switch_usage(g: np.ndarray) -> dict[str, float]:
    """Which plan a predictor switch plays, from its gate (N,) at N windows
    (`sarpdsl.certification.switch.switch_gate`), % of them: the primary's (gate 0), the fallback's
    (gate 1), or a mix on the ramp."""
    n = max(int(g.size), 1)
    return {"primary_pct": 100.0 * float(np.sum(g <= 0.0)) / n, "fallback_pct": 100.0 * float(np.sum(g >= 1.0)) / n,
            "ramp_pct": 100.0 * float(np.sum((g > 0.0) & (g < 1.0))) / n}


def witness_scores(safe_before: np.ndarray, safe_after: np.ndarray, witnessed: np.ndarray | None) -> dict[str, Any]:
    """``E_witnessed``: % of the unsafe-before windows *with a witness* that are safe after repair;
    ``witnessed_pct``: % of the unsafe-before windows that have a witness (what any repair can
    reach through this predictor); ``safe_after_unwitnessed_pct``: % of the unsafe-before windows
    *without* a witness that are safe after repair (0 unless the search missed a witness).
    All None when undefined (no unsafe window, or no search)."""
    unsafe = ~safe_before
    out: dict[str, Any] = {"n_unsafe_before": int(unsafe.sum()), "n_witnessed": None, "E_witnessed": None,
                           "witnessed_pct": None, "safe_after_unwitnessed_pct": None}
    if witnessed is None or not unsafe.any():
        return out
    w = unsafe & witnessed
    nw = ~witnessed & unsafe
    out["n_witnessed"] = int(w.sum())
    out["witnessed_pct"] = 100.0 * float(w.sum()) / float(unsafe.sum())
    if w.any():
        out["E_witnessed"] = 100.0 * float((w & safe_after).sum()) / float(w.sum())
    if nw.any():
        out["safe_after_unwitnessed_pct"] = 100.0 * float((nw & safe_after).sum()) / float(nw.sum())
    return out


EVAL_DIGEST_KEYS = ("E", "RC_pressure", "RC_action", "SE_state", "SE_action", "safe_pct_before", "safe_pct_after")


def eval_digest(block: dict[str, Any]) -> dict[str, Any]:
    """``eval.<case>`` of the report: the Table II keys, witnessed efficacy, both policies'
    signals and the repaired policy's certificate verdict with box counts."""
    out = {k: block["table"][k] for k in EVAL_DIGEST_KEYS} | {"n": block["n"]}
    for k in ("E_witnessed", "witnessed_pct", "n_witnessed", "n_unsafe_before", "safe_after_unwitnessed_pct",
              "E_pressure_only", "signals", "certification_verdict", "certification_boxes"):
        out[k] = block.get(k)
    for k in ("E_layer_witnessed", "layer_witnessed_pct", "n_layer_witnessed",  # only with a layer at margins
              "switch_usage"):  # only with a predictor switch
        if k in block:
            out[k] = block[k]
    return out


def verdict_keys(cert: dict[str, Any]) -> dict[str, Any]:
    """``certification_verdict`` (of the repaired policy) and its box counts summed over constraints."""
    rep = cert["repaired"]
    boxes = {k: sum(int(e["boxes"].get(k, 0)) for e in rep["entries"]) for k in ("holds", "violated", "unknown", "total")}
    # a box HOLDS only if every constraint holds on it; the per-constraint sums are what is reported
    return {"certification_verdict": rep["verdict"], "certification_boxes": boxes | {"n_boxes": rep["n_boxes"]}}
