"""The repair-certify loop: repair, certify, add counterexamples to the repair set, repeat.

Each round repairs the *original* policy (so the result stays close to it; the paper's
minimal-deviation repair) on the growing repair set, certifies the repaired policy, and
adds every verified counterexample (one per violated root box and constraint) and,
optionally, points sampled from UNKNOWN regions and states from an ``extra_states`` callback
(e.g. closed-loop states where the repaired policy breaks the spec). It stops when every
(constraint, domain) HOLDS, when the round or time budget is spent, or when a round finds
nothing new to add.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.certificate import Certificate
from sarpdsl.errors import DataError
from sarpdsl.ir import SpecIR

__all__ = ["LoopResult", "repair_until_certified"]


@dataclass
class LoopResult:
    """``policy``: the last repaired policy; ``certificate``: its certificate; ``certified``: all HOLDS.

    ``history``: one dict per round with keys round, repair_set, added_counterexamples,
    added_unknown_samples, added_extra_states, holds, violated, unknown, verdict, repair_safe,
    repair_s, certify_s.
    """

    policy: nn.Module
    certificate: Certificate
    certified: bool
    rounds: int
    stop_reason: str
    history: list[dict[str, Any]] = field(default_factory=list)
    repair_result: Any = None
    repair_states: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "certified": self.certified,
            "rounds": self.rounds,
            "stop_reason": self.stop_reason,
            "history": self.history,
            "certificate": self.certificate.to_json(),
        }


def _split_data(data: Any) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]]:
    if isinstance(data, Mapping):
        if "states" not in data:
            raise DataError(f"repair data needs a `states` entry; got keys {sorted(map(str, data))}")
        extra = {k: v for k, v in data.items() if k not in ("states", "actions")}
        if extra:
            raise DataError(f"repair_until_certified supports `states` and `actions` data only; got also {sorted(extra)}")
        actions = data.get("actions")
        return (
            np.asarray(data["states"], dtype=np.float64),
            None if actions is None else np.asarray(actions, dtype=np.float64),
            {},
        )
    return np.asarray(data, dtype=np.float64), None, {}


def _sample_regions(cert: Certificate, per_region: int, rng: np.random.Generator) -> np.ndarray:
    pts = []
    for r in cert.regions:
        if r.get("verdict") != "UNKNOWN":
            continue
        lo = np.asarray(r["lower"], dtype=np.float64)
        hi = np.asarray(r["upper"], dtype=np.float64)
        pts.append(lo + (hi - lo) * rng.random((per_region, lo.size)))
    return np.concatenate(pts, 0) if pts else np.zeros((0, 0))


def repair_until_certified(
    spec: SpecIR | str | os.PathLike[str],
    policy: nn.Module,
    predictor: nn.Module | None,
    data: Any,
    *,
    samples: np.ndarray | None = None,
    rounds: int = 5,
    sample_unknown: bool = False,
    unknown_per_region: int = 4,
    seed: int = 0,
    certify_options: Mapping[str, Any] | None = None,
    repair_fn: Callable[..., Any] | None = None,
    extra_states: Callable[[nn.Module], np.ndarray] | None = None,
    time_budget: float | None = None,
    progress: bool = False,
    **repair_options: Any,
) -> LoopResult:
    """Repair and certify until every domain is certified or ``rounds`` rounds are spent.

    data: repair states (N, Ds) or {"states": (N, Ds), "actions": (N, Da)}; counterexamples
    added to a data set with expert actions are labelled with the *original* policy's action.
    samples: states for ``around samples`` certify domains (passed to `certify`).
    certify_options: keyword arguments for `certify` (backend, margin, time_budget, ...).
    progress: one stderr line per round (and the default repair engine's progress bar).
    repair_fn: the repair engine (default `sarpdsl.repairing.sarp.repair`), called as
    ``repair_fn(spec, policy, predictor, data, seed=..., **repair_options)`` and returning an
    object with ``.policy`` and ``.safe``.
    extra_states: called with each uncertified round's repaired policy; the (M, Ds) states it
    returns are added to the repair set with the counterexamples (M = 0 adds nothing).
    time_budget: wall-clock seconds; no new round starts once they are spent (None: no limit).
    """
    from sarpdsl.certification import certify
    from sarpdsl.language.spec import as_spec
    from sarpdsl.networks.tracing import as_mlp

    spec = as_spec(spec)
    policy = as_mlp(policy, "policy")
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    if rounds < 1:
        raise DataError(f"rounds must be >= 1, got {rounds}")
    if repair_fn is None:
        from sarpdsl.repairing.sarp import repair as default_repair
        repair_fn = default_repair
        repair_options.setdefault("progress", progress)  # the engine's own progress bar follows ours
    run_repair: Callable[..., Any] = repair_fn
    states, actions, _ = _split_data(data)
    ds = spec.layout.state.size
    if states.ndim != 2 or states.shape[1] != ds:
        raise DataError(f"repair states have shape {states.shape}, expected (N, {ds})")
    copt = dict(certify_options or {})
    copt.setdefault("seed", seed)
    rng = np.random.default_rng(seed)
    history: list[dict[str, Any]] = []
    cert: Certificate | None = None
    result: Any = None
    stop_reason = "round budget spent"
    t_start = time.perf_counter()
    r = 0
    for r in range(1, rounds + 1):
        t0 = time.perf_counter()
        round_data: Any = states if actions is None else {"states": states, "actions": actions}
        result = run_repair(spec, policy, predictor, round_data, seed=seed + r - 1, **repair_options)
        t1 = time.perf_counter()
        cert = certify(spec, result.policy, predictor, samples=samples, **copt)
        t2 = time.perf_counter()
        counts = {v: sum(1 for c in cert.constraints if c.verdict == v) for v in ("HOLDS", "VIOLATED", "UNKNOWN")}
        entry: dict[str, Any] = {
            "round": r,
            "repair_set": int(states.shape[0]),
            "holds": counts["HOLDS"],
            "violated": counts["VIOLATED"],
            "unknown": counts["UNKNOWN"],
            "verdict": cert.verdict,
            "repair_safe": bool(getattr(result, "safe", False)),
            "repair_s": t1 - t0,
            "certify_s": t2 - t1,
            "added_counterexamples": 0,
            "added_unknown_samples": 0,
            "added_extra_states": 0,
        }
        history.append(entry)
        if progress:
            print(f"round {r}: {cert.verdict} ({counts}), repair set {states.shape[0]}", file=sys.stderr)
        if cert.all_hold:
            stop_reason = "certified"
            break
        if r == rounds:
            break
        if time_budget is not None and time.perf_counter() - t_start >= time_budget:
            stop_reason = "time budget spent"
            break
        new = cert.box_counterexamples
        if new.shape[0] == 0:
            new = cert.counterexamples()
        added_unknown = 0
        if sample_unknown:
            extra = _sample_regions(cert, unknown_per_region, rng)
            if extra.size:
                added_unknown = extra.shape[0]
                new = np.concatenate([new.reshape(-1, ds), extra], 0)
        new = new.reshape(-1, ds)
        entry["added_counterexamples"] = int(new.shape[0] - added_unknown)
        entry["added_unknown_samples"] = int(added_unknown)
        if extra_states is not None:
            extra_s = np.asarray(extra_states(result.policy), dtype=np.float64).reshape(-1, ds)
            entry["added_extra_states"] = int(extra_s.shape[0])
            new = np.concatenate([new, extra_s], 0)
        if new.shape[0] == 0:
            stop_reason = "nothing to add (UNKNOWN without counterexamples; try sample_unknown=True or a larger budget)"
            break
        states = np.concatenate([states, new], 0)
        if actions is not None:
            with torch.no_grad():
                p0 = next(iter(policy.parameters()))
                a_new = policy(torch.from_numpy(new).to(p0.dtype)).detach().cpu().numpy().astype(np.float64)
            actions = np.concatenate([actions, a_new], 0)
    assert cert is not None and result is not None
    return LoopResult(
        policy=result.policy,
        certificate=cert,
        certified=cert.all_hold,
        rounds=r,
        stop_reason=stop_reason,
        history=history,
        repair_result=result,
        repair_states=states,
    )
