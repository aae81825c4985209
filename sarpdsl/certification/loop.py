"""The repair-certify loop: repair, certify, add counterexamples to the repair set, repeat.

Each round repairs the *original* policy (so the result stays close to it; the paper's
minimal-deviation repair) on the growing repair set, certifies the repaired policy, and
adds every verified counterexample (one per violated root box and constraint) and,
optionally, points sampled from UNKNOWN regions and states from a ``feedback`` callback
(e.g. closed-loop states where the repaired policy breaks the spec). It stops when every (constraint, domain)
HOLDS, when the round budget or the time budget is spent, or when a round finds nothing new
to add. With ``warm_start=True`` every round after the first continues from the previous
round's repair (its policy, multipliers and penalty weight; the distance terms still compare
with the original policy) with ``warm_options`` (e.g. fewer outer iterations): the repair set
grows by a few states per round, so a round need not start again from the original.
With ``checkpoint`` the loop state (repair set, history, the last repaired policy and
its certificate) is written atomically after every round, and ``resume=True`` continues after
the last completed round. Ctrl-C during a round returns the last completed round's result
with ``stop_reason="interrupted"`` (or re-raises when no round has completed).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.certificate import Certificate
from sarpdsl.errors import DataError, RepairError, check_seed
from sarpdsl.ir import SpecIR

__all__ = ["LoopResult", "repair_until_certified"]


@dataclass
class LoopResult:
    """``policy``: the last repaired policy (with ``compose``: the policy composed from it, which is what the
    certificate covers); ``certificate``: its certificate; ``certified``: all HOLDS.

    ``rounds``: rounds run (repair + certify each). ``history``: one dict per round with keys
    round, repair_set (states repaired on), added_counterexamples, added_unknown_samples,
    added_feedback_states, added_states (their sum: what the next round adds), holds / violated / unknown (counts of
    (constraint, domain) entries), verdict, boxes ({total, holds, violated, unknown} summed over
    the entries: with one constraint, the root boxes), repair_safe, repair_s, certify_s, time_s.
    """

    policy: nn.Module
    certificate: Certificate
    certified: bool
    rounds: int
    stop_reason: str
    history: list[dict[str, Any]] = field(default_factory=list)
    repair_result: Any = None
    repair_states: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        """The loop without the certificate: certified, rounds, stop_reason, history."""
        return {"certified": self.certified, "rounds": self.rounds, "stop_reason": self.stop_reason,
                "history": self.history}

    def to_json(self) -> dict[str, Any]:
        return {**self.summary(), "certificate": self.certificate.to_json()}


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
    spec: SpecIR,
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
    progress: bool = False,
    time_budget: float | None = None,
    feedback: Callable[[nn.Module], Any] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
    warm_start: bool = False,
    warm_options: Mapping[str, Any] | None = None,
    compose: Callable[[nn.Module], nn.Module] | None = None,
    compose_key: str = "",
    **repair_options: Any,
) -> LoopResult:
    """Repair and certify until every domain is certified or ``rounds`` rounds are spent.

    data: repair states (N, Ds) or {"states": (N, Ds), "actions": (N, Da)}; counterexamples
    added to a data set with expert actions are labelled with the *original* policy's action.
    samples: states for ``around samples`` certify domains (passed to `certify`).
    certify_options: keyword arguments for `certify` (backend, margin, time_budget, ...).
    repair_fn: the repair engine (default `sarpdsl.repairing.sarp.repair`), called as
    ``repair_fn(spec, policy, predictor, data, seed=..., **repair_options)`` and returning an
    object with ``.policy`` and ``.safe``. A ``targets`` repair option (one row per initial
    repair state) is padded with NaN rows (no target) for the states the loop adds.
    time_budget: seconds for the whole loop; no new round starts after it (a round is not cut).
    A wall-clock budget makes the number of rounds depend on machine load: for reproducible
    results give ``rounds`` and use ``time_budget`` only as a safety cap (``stop_reason`` says
    "time budget spent" when it cut the loop).
    warm_start / warm_options: rounds after the first pass ``warm_start=<previous round's
    result>`` and ``warm_options`` (overriding ``repair_options``) to the repair engine.
    feedback: ``feedback(repaired_policy) -> states (M, Ds)`` after each round's certification,
    e.g. the closed-loop replay states where the repaired policy violates the spec; they join
    the repair set like counterexamples (``added_feedback_states``), and a round that is
    certified but has feedback states goes on (``certified`` still reports the certificate).
    compose: ``compose(repaired_policy) -> the policy that runs`` (e.g. a `predictor_switch` of the repair
    and a fixed fallback): each round certifies it and passes it to ``feedback`` in place of the repair,
    so the counterexamples of the policy that runs go back into the repair set. The result's
    ``policy`` is then the composed policy of the last round (``repair_result.policy`` the repair).
    ``compose_key`` names what compose builds (it enters the checkpoint's loop key).
    checkpoint / resume: see the module docstring; a checkpoint of a different loop (spec,
    models, data or options changed) is refused. progress: one line per round on stderr.
    """
    from sarpdsl.certification import certify
    from sarpdsl.language.spec import as_spec
    from sarpdsl.networks.tracing import as_mlp

    spec = as_spec(spec)
    policy = as_mlp(policy, "policy")
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    if rounds < 1:
        raise DataError(f"rounds must be >= 1, got {rounds}")
    own_repair = repair_fn is None
    if repair_fn is None:
        from sarpdsl.repairing.sarp import repair as default_repair
        repair_fn = default_repair
    run_repair: Callable[..., Any] = repair_fn
    seed = check_seed(seed, RepairError)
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
    ckpt = None if checkpoint is None else os.fspath(checkpoint)
    if resume and ckpt is None:
        raise DataError("resume=True needs a checkpoint path")
    key = _loop_key(spec, policy, predictor, states, actions, samples, rounds, sample_unknown, unknown_per_region, seed,
                    sorted(copt.items()), sorted((k, _digest(v)) for k, v in repair_options.items() if k != "progress"),
                    *((("warm", sorted(dict(warm_options or {}).items())),) if warm_start else ()),
                    *((("compose", compose_key),) if compose is not None else ()))
    start_round, finished, r = 1, False, 0
    last_policy: nn.Module | None = None
    running: nn.Module | None = None  # the policy that runs (composed) of the last round
    if resume and ckpt is not None and os.path.isfile(ckpt):
        from sarpdsl.repairing.checkpoint import load_checkpoint

        body = load_checkpoint(ckpt, "repair-certify loop checkpoint")
        if body.get("loop_key") != key:
            raise RepairError(f"{ckpt}: the checkpoint belongs to a different repair-certify loop "
                              "(spec, models, data or options changed); delete it or run without resume")
        states = body["states"].numpy()
        actions = None if body["actions"] is None else body["actions"].numpy()
        history = json.loads(body["history"])
        r = int(body["round"])
        start_round = r + 1
        stop_reason = str(body["stop_reason"])
        finished = bool(body["finished"])
        rng.bit_generator.state = json.loads(body["rng"])
        # the repaired policy carries the guard layers: rebuild their shape here; the checkpoint's state
        # dict then sets every weight and bias, including the bounds a guard_margin layer moved inwards
        if repair_options.get("guard_layer"):
            from sarpdsl.repairing.guard_layer import DEFAULT_GUARD_SLACK, action_guard, guarded_copy

            guard = action_guard(spec, float(repair_options.get("guard_slack", DEFAULT_GUARD_SLACK)),
                                 rate_floor=repair_options.get("guard_rate_floor"))
            last_policy = guarded_copy(policy, guard)
        else:
            last_policy = copy.deepcopy(policy)
        last_policy.load_state_dict(body["policy"])
        cert = Certificate.from_json(json.loads(body["certificate"]))
        result = _Resumed(last_policy, bool(history[-1]["repair_safe"]) if history else False,
                          json.loads(body["lambdas"]) if body.get("lambdas") else None, body.get("mu"))

    def save(finished_now: bool) -> None:
        if ckpt is None or result is None or cert is None:
            return
        from sarpdsl.repairing.checkpoint import save_checkpoint

        save_checkpoint(ckpt, {
            "loop_key": key, "round": r, "states": torch.from_numpy(np.ascontiguousarray(states)),
            "actions": None if actions is None else torch.from_numpy(np.ascontiguousarray(actions)),
            "history": json.dumps(history), "stop_reason": stop_reason, "finished": finished_now,
            "rng": json.dumps(rng.bit_generator.state),
            "policy": {k: v.detach().clone() for k, v in result.policy.state_dict().items()},
            "lambdas": json.dumps(getattr(result, "lambdas", None) or None), "mu": getattr(result, "mu", None),
            "certificate": json.dumps(cert.to_json()),
        })

    for r in range(start_round, rounds + 1):
        if finished:
            r -= 1
            break
        if time_budget is not None and history and time.perf_counter() - t_start > time_budget:
            r -= 1
            stop_reason = "time budget spent"
            break
        t0 = time.perf_counter()
        round_data: Any = states if actions is None else {"states": states, "actions": actions}
        try:
            round_kw: dict[str, Any] = {"progress": progress} if own_repair else {}  # the default repair's own bar
            if repair_options.get("targets") is not None:  # added states have no target: NaN rows keep π_orig
                t = np.asarray(repair_options["targets"], dtype=np.float64)
                pad = np.full((states.shape[0] - t.shape[0], *t.shape[1:]), np.nan)
                round_kw["targets"] = np.concatenate([t, pad], 0)
            opts = {k: v for k, v in repair_options.items() if k not in round_kw}
            if warm_start and result is not None:  # continue from the previous round's repair
                opts |= dict(warm_options or {})
                opts["warm_start"] = result
            new_result = run_repair(spec, policy, predictor, round_data, seed=seed + r - 1, **round_kw, **opts)
            if getattr(new_result, "interrupted", False):
                raise KeyboardInterrupt
            t1 = time.perf_counter()
            runs = new_result.policy if compose is None else compose(new_result.policy)
            new_cert = certify(spec, runs, predictor, samples=samples, **copt)
        except KeyboardInterrupt:
            if result is None:
                raise
            r -= 1
            stop_reason = "interrupted"
            break
        result, cert, running = new_result, new_cert, runs
        t2 = time.perf_counter()
        counts = {v: sum(1 for c in cert.constraints if c.verdict == v) for v in ("HOLDS", "VIOLATED", "UNKNOWN")}
        boxes = {k: int(sum(int(c.boxes.get(k, 0)) for c in cert.constraints))
                 for k in ("total", "holds", "violated", "unknown")}
        entry: dict[str, Any] = {
            "round": r,
            "repair_set": int(states.shape[0]),
            "holds": counts["HOLDS"],
            "violated": counts["VIOLATED"],
            "unknown": counts["UNKNOWN"],
            "verdict": cert.verdict,
            "boxes": boxes,
            "repair_safe": bool(getattr(result, "safe", False)),
            "repair_s": t1 - t0,
            "certify_s": t2 - t1,
            "time_s": t2 - t0,
            "added_counterexamples": 0,
            "added_unknown_samples": 0,
            "added_feedback_states": 0,
            "added_states": 0,
        }
        history.append(entry)
        if progress:
            import sys

            print(f"round {r}: {cert.verdict} (entries {counts}, boxes {boxes['holds']}/{boxes['total']} hold), "
                  f"repair set {states.shape[0]}, {t2 - t0:.1f} s", file=sys.stderr)
        fed = np.zeros((0, ds))
        if feedback is not None:
            fed = np.asarray(feedback(running), dtype=np.float64).reshape(-1, ds)
        if cert.all_hold and fed.shape[0] == 0:
            stop_reason = "certified"
            save(True)
            break
        if r == rounds:
            stop_reason = "round budget spent"
            save(True)
            break
        entry["added_feedback_states"] = int(fed.shape[0])  # only what a next round repairs on
        new = cert.box_counterexamples.reshape(-1, ds) if not cert.all_hold else np.zeros((0, ds))
        if new.shape[0] == 0 and not cert.all_hold:
            new = cert.counterexamples().reshape(-1, ds)
        new = np.concatenate([new, fed], 0)
        added_unknown = 0
        if sample_unknown:
            extra = _sample_regions(cert, unknown_per_region, rng)
            if extra.size:
                added_unknown = extra.shape[0]
                new = np.concatenate([new.reshape(-1, ds), extra], 0)
        new = new.reshape(-1, ds)
        entry["added_counterexamples"] = int(new.shape[0] - added_unknown - fed.shape[0])
        entry["added_unknown_samples"] = int(added_unknown)
        entry["added_states"] = int(new.shape[0])
        if new.shape[0] == 0:
            stop_reason = "nothing to add (UNKNOWN without counterexamples; try sample_unknown=True or a larger budget)"
            save(True)
            break
        states = np.concatenate([states, new], 0)
        if actions is not None:
            with torch.no_grad():
                p0 = next(iter(policy.parameters()))
                a_new = policy(torch.from_numpy(new).to(p0.dtype)).detach().cpu().numpy().astype(np.float64)
            actions = np.concatenate([actions, a_new], 0)
        save(False)
    assert cert is not None and result is not None
    if running is None:  # resumed from a finished checkpoint: rebuild what runs
        running = result.policy if compose is None else compose(result.policy)
    return LoopResult(
        policy=running,
        certificate=cert,
        certified=cert.all_hold,
        rounds=len(history),
        stop_reason=stop_reason,
        history=history,
        repair_result=result,
        repair_states=states,
    )


@dataclass
class _Resumed:
    """The repaired policy of the last completed round, restored from a loop checkpoint."""

    policy: nn.Module
    safe: bool
    lambdas: dict[str, list[float]] | None = None
    mu: float | None = None


def _loop_key(spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, states: np.ndarray,
              actions: np.ndarray | None, samples: np.ndarray | None, *rest: Any) -> str:
    """A hash of everything the loop's outcome depends on (the checkpoint's identity)."""
    from sarpdsl.networks.models import model_hash

    h = hashlib.sha256(spec.source.encode())
    h.update(model_hash(policy).encode())  # type: ignore[arg-type]
    h.update((model_hash(predictor) if predictor is not None else "none").encode())  # type: ignore[arg-type]
    for arr in (states, actions, samples):
        h.update(b"none" if arr is None else np.ascontiguousarray(np.asarray(arr, dtype=np.float64)).tobytes())
    h.update(json.dumps([repr(x) for x in rest], sort_keys=True).encode())
    return h.hexdigest()


def _digest(v: Any) -> Any:
    """Arrays by content hash (their repr elides entries), everything else as is."""
    if isinstance(v, np.ndarray | torch.Tensor):
        arr = np.ascontiguousarray(np.asarray(v, dtype=np.float64))
        return "sha256:" + hashlib.sha256(arr.tobytes()).hexdigest() + str(arr.shape)
    return v
