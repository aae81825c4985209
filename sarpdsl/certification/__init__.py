"""Certification: prove spec constraints over input boxes, or find concrete counterexamples.

    cert = certify(spec, policy, predictor, samples=states)     # -> Certificate
    cert.verdict            # "HOLDS" | "VIOLATED" | "UNKNOWN"
    cert.save("certificate.json")

Pipeline: `compiler` (IR + models -> one float64 layered network of residuals) ->
`procedure` (bound with `backend`, falsify with `falsify`, branch and bound with `milp` at
small leaves) -> `certificate`. `loop.repair_until_certified` feeds counterexamples back to repair.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from fractions import Fraction
from typing import Any, Protocol

import numpy as np
from torch import nn

from sarpdsl.certification.certificate import Certificate, ConstraintResult, combine_verdicts
from sarpdsl.certification.compiler import CompiledNet, compile_constraints, compile_device, compile_spec, oriented_threshold
from sarpdsl.certification.falsify import PlainModels, verify_states
from sarpdsl.certification.fperror import SEMANTICS, device_roundoff, error_model_info
from sarpdsl.certification.guard_proof import TailProof, guard_tail_proof, tail_input_magnitude
from sarpdsl.certification.procedure import SPLIT_MODES, ChunkTask, ItemResult, Options, run_chunk, solve_chunk
from sarpdsl.certification.progress import ChunkProgress, accepts_on_result, start_line
from sarpdsl.certification.queue import InProcessExecutor
from sarpdsl.errors import CertificationError, DataError, check_seed
from sarpdsl.ir import CertifyDomain, Constraint, SpecIR
from sarpdsl.networks.models import model_hash
from sarpdsl.reports.provenance import provenance

__all__ = [
    "certify",
    "Certificate",
    "ConstraintResult",
    "CompiledNet",
    "compile_spec",
    "compile_constraints",
    "repair_until_certified",
    "solve_chunk",
    "run_chunk",
    "Executor",
    "Options",
]


class Executor(Protocol):
    """Anything with ``map(fn, items) -> list`` preserving order (e.g. `queue.DaskExecutor`)."""

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]: ...


def _select_domains(spec: SpecIR, domains: Sequence[str | CertifyDomain] | None) -> list[CertifyDomain]:
    if domains is None:
        if not spec.domains:
            raise CertificationError(
                f"{spec.path}: the spec declares no `certify` domain; add one (e.g. `certify ops: over ... ensure ...`)"
            )
        return list(spec.domains)
    out: list[CertifyDomain] = []
    by_name = {d.name: d for d in spec.domains}
    for d in domains:
        if isinstance(d, CertifyDomain):
            out.append(d)
        elif d in by_name:
            out.append(by_name[d])
        else:
            raise CertificationError(f"unknown certify domain {d!r}; the spec declares: {', '.join(by_name) or 'none'}")
    return out


def _check_samples(spec: SpecIR, samples: np.ndarray | None) -> np.ndarray | None:
    if samples is None:
        return None
    arr = spec.layout.state.flat_rows(np.asarray(samples, dtype=np.float64), "samples", DataError)
    if not np.all(np.isfinite(arr)):
        raise DataError("samples contain NaN or infinite values")
    return arr


def _boxes(domain: CertifyDomain, samples: np.ndarray | None, ds: int) -> tuple[np.ndarray, np.ndarray]:
    if domain.kind == "around_samples" and samples is None:
        raise CertificationError(f"domain `{domain.name}` is `around samples` and needs data samples (samples=...)")
    lo, hi = domain.boxes(samples)
    if lo.ndim != 2 or lo.shape[1] != ds or hi.shape != lo.shape:
        raise CertificationError(f"domain `{domain.name}` boxes have shape {lo.shape}/{hi.shape}, expected (B, {ds})")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise CertificationError(f"domain `{domain.name}` has non-finite box bounds")
    if np.any(lo > hi):
        raise CertificationError(f"domain `{domain.name}` has a box with lower > upper")
    return lo, hi


def _label(net: CompiledNet, row: int) -> str:
    return net.rows[row].label if 0 <= row < len(net.rows) else ""


def certify(
    spec: SpecIR | str | os.PathLike[str],
    policy: nn.Module,
    predictor: nn.Module | None = None,
    *,
    samples: np.ndarray | None = None,
    domains: Sequence[str | CertifyDomain] | None = None,
    backend: str = "auto",
    margin: float = 1e-6,
    time_budget: float = 60.0,
    max_depth: int = 40,
    max_nodes: int = 20000,
    seed: int = 0,
    executor: Executor | None = None,
    progress: bool = False,
    chunk_size: int = 64,
    milp: str = "auto",
    split: str = "auto",
    region_cap: int = 2000,
    policy_path: str | None = None,
    predictor_path: str | None = None,
    semantics: str = "float32",
    alpha_iterations: int | None = None,
    alpha_lr: float | None = None,
    alpha_intermediate: bool | None = None,
    escalation: str | None = None,
    device_bounds: bool = True,
    guard_tail: bool = True,
) -> Certificate:
    """Certify every (constraint, domain) pair of ``spec`` for the given models.

    spec: a `SpecIR`, a path to a ``.sarp`` file or the spec text. policy, predictor: MLPs, as
    ``nn.Sequential`` or as an ``nn.Module`` whose forward chains Linear layers and activations
    (float32 or float64; certification always computes in float64).

    samples: (N, Ds) states (or (N, *state sizes)) for ``around samples`` domains.
    domains: names (or CertifyDomain objects) to certify; default: all of the spec's domains.
    backend: ``auto`` | ``ibp`` | ``crown`` | ``alpha-crown`` | ``crown-ibp`` | ``best`` | ``crown-bp`` |
    ``alpha-crown-bp`` (see backend.py).
    margin: HOLDS requires upper_bound <= threshold - margin. The float error is not left to the
    time_budget: wall-clock seconds for bounding, falsification and splitting together, shared by the
    chunks in proportion to their boxes (each chunk counts from its own start, so with an executor
    running chunks in parallel the wall time is lower). Not covered: compiling the networks, the
    one-off import cost of the first call (torch._dynamo via the library's alpha-CROWN, used on
    sigmoid/tanh nets, several seconds cold) and
    assembling the certificate. The root bound pass (CROWN ∩ IBP and the float error budget) and one
    falsification round of 8 PGD restarts per box always run, even past the budget (without them no
    box gets a verdict); every later step (the root alpha-CROWN escalation, more restarts, a
    branch-and-bound batch, a MILP) starts only if its measured or predicted cost estimate fits
    in the time left, so runs end close to the budget. Running out of time gives UNKNOWN, never a
    different HOLDS/VIOLATED verdict.
    split: how boxes the root bounds leave open are decided: ``auto`` (ReLU-split branch and bound
    with beta-CROWN bounds on ReLU networks, see `certification.bab`; input splitting on others),
    ``input`` (the earlier cutoff MILP + input splitting) or ``relu``.
    executor: ``.map(fn, items)``; None runs chunks in-process. Chunks are ``chunk_size`` root boxes.
    progress: print a start line and, per finished chunk, boxes done and HOLDS/VIOLATED/UNKNOWN so far
    to stderr (see `certification.progress`).
    alpha_iterations / alpha_lr / alpha_intermediate: the native alpha-CROWN's settings (see
    `Options`; None = the defaults chosen in benchmarks/bench_alpha.py). escalation: the backend
    ``auto`` applies to undecided root boxes (default ``alpha-crown``; ``alpha-crown-bp`` = the library's).
    device_bounds: on ReLU networks, also bound a second compilation of the same computation, unfused, with
    CROWN that carries the models' own rounding and its own float64 rounding as per-layer perturbations
    (`backend._DeviceRounding`); every bound is the smaller of the two, both sound. It keeps deep
    compositions (e.g. `predictor_switch`) certifiable, where the error budget added afterwards grows
    with depth. Recorded per domain in the provenance (``device_bounds``).
    guard_tail: action-only constraints that the policy's final clip layers (the exact guard layer) enforce
    for every finite input are proved from those layers' own weights (`certification.guard_proof`, method
    ``guard-tail``; ``guard-tail-box`` where the proof needs the tail input's magnitude on the boxes, e.g. a
    rate-only layer) instead of by the bound engine; False leaves every constraint to the engine.
    Recorded per domain in the provenance (``guard_tail``: the constraints proved so, with their bounds).
    -> `Certificate`. Overall verdict: VIOLATED if any entry is, else UNKNOWN if any, else HOLDS.
    """
    from sarpdsl.language.spec import as_spec
    from sarpdsl.networks.tracing import as_mlp

    spec = as_spec(spec)
    policy = as_mlp(policy, "policy")
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    if not (margin >= 0 and math.isfinite(margin)):
        raise CertificationError(f"margin must be a finite number >= 0, got {margin!r}")
    if time_budget < 0 or max_depth < 0 or max_nodes < 0 or chunk_size < 1:
        raise CertificationError("time_budget, max_depth and max_nodes must be >= 0 and chunk_size >= 1")
    if milp not in ("auto", "never", "always"):
        raise CertificationError(f"milp must be auto, never or always, got {milp!r}")
    if semantics not in SEMANTICS:
        raise CertificationError(f"semantics must be float32 or float64, got {semantics!r}")
    seed = check_seed(seed, CertificationError)
    alpha: dict[str, Any] = {}
    if alpha_iterations is not None:
        if not (isinstance(alpha_iterations, int) and alpha_iterations >= 0):
            raise CertificationError(f"alpha_iterations must be an integer >= 0, got {alpha_iterations!r}")
        alpha["alpha_iterations"] = alpha_iterations
    if alpha_lr is not None:
        if not (math.isfinite(alpha_lr) and alpha_lr > 0):
            raise CertificationError(f"alpha_lr must be a positive number, got {alpha_lr!r}")
        alpha["alpha_lr"] = float(alpha_lr)
    if alpha_intermediate is not None:
        alpha["alpha_intermediate"] = bool(alpha_intermediate)
    if escalation is not None:
        from sarpdsl.certification.backend import BACKENDS

        if escalation not in BACKENDS:
            raise CertificationError(f"unknown escalation backend {escalation!r}; expected one of {', '.join(BACKENDS)}")
        alpha["escalation"] = escalation
    if split not in SPLIT_MODES:
        raise CertificationError(f"split must be one of {', '.join(SPLIT_MODES)}, got {split!r}")
    t_total = time.perf_counter()
    samples_arr = _check_samples(spec, samples)
    doms = _select_domains(spec, domains)
    ds = spec.layout.state.size
    models = PlainModels.of(spec.layout, policy, predictor, semantics)  # the certified net is compiled from these
    # the bound engine's part of each domain: the constraints a guard-tail proof does not settle
    plans: list[tuple[CertifyDomain, tuple[Constraint, ...], CompiledNet | None, np.ndarray, np.ndarray]] = []
    device_nets: list[CompiledNet | None] = []
    tail_proved: list[dict[str, TailProof]] = []
    unit = device_roundoff(semantics)
    for dom in doms:
        cons = tuple(dom.constraints)
        if not cons:
            raise CertificationError(f"domain `{dom.name}` lists no constraints to ensure")
        lo, hi = _boxes(dom, samples_arr, ds)
        thr_of = {c.name: oriented_threshold(c) for c in cons}
        proved: dict[str, TailProof] = {}
        # None without a tail of the proof's shape, or where a box's values may not be finite (the argument needs them)
        mag = tail_input_magnitude(models.policy, lo, hi, unit) if guard_tail else None
        if mag is not None:
            proved = {n: tp for n, tp in guard_tail_proof(spec.layout, models.policy, cons, unit, mag).items()
                      if tp.bound <= -margin and _round_up(tp.bound + thr_of[n], tp.bound, thr_of[n]) <= thr_of[n] - margin}
        tail_proved.append(proved)
        rest = tuple(c for c in cons if c.name not in proved)
        net = compile_constraints(spec.layout, models.policy, models.predictor, rest) if rest else None
        plans.append((dom, rest, net, lo, hi))
        device_nets.append(compile_device(spec.layout, models.policy, models.predictor, rest)
                           if device_bounds and rest else None)
    total_boxes = sum(p[3].shape[0] for p in plans)
    if total_boxes == 0:
        raise CertificationError("no boxes to certify (an `around samples` domain got 0 samples)")
    jobs: list[tuple[Any, ...]] = []
    owners: list[int] = []
    engine_boxes = sum(p[3].shape[0] for p in plans if p[2] is not None)
    for k, (_dom, cons, net, lo, hi) in enumerate(plans):
        if net is None:
            continue
        n = lo.shape[0]
        for start in range(0, n, chunk_size):
            stop = min(n, start + chunk_size)
            opts = Options(
                backend=backend,
                margin=float(margin),
                time_budget=float(time_budget) * (stop - start) / engine_boxes,
                max_depth=int(max_depth),
                max_nodes=int(max_nodes),
                seed=int(seed),
                milp=milp,
                semantics=semantics,
                **alpha,
                split=split,
            )
            task = ChunkTask(net=net, models=models, constraints=cons, options=opts, n_boxes_total=n,
                             device_net=device_nets[k])
            jobs.append((task, lo[start:stop], hi[start:stop], start))
            owners.append(k)
    runner: Executor = executor if executor is not None else InProcessExecutor()
    if progress and jobs:
        names = list(dict.fromkeys(p[0].name for p in plans if p[2] is not None))
        n_cons = sum(len(p[1]) for p in plans)
        print(start_line(engine_boxes, len(jobs), names, n_cons, float(time_budget)), file=sys.stderr, flush=True)
    if not jobs:
        results = []
    elif progress and accepts_on_result(runner):
        tracker = ChunkProgress([j[1].shape[0] for j in jobs])
        with tracker.heartbeat():
            results = runner.map(run_chunk, jobs, on_result=tracker)  # type: ignore[call-arg]
    else:
        results = runner.map(run_chunk, jobs)
        if progress:
            ChunkProgress([sum(j[1].shape[0] for j in jobs)])(0, [r for chunk in results for r in chunk])
    if len(results) != len(jobs):
        raise CertificationError(f"executor returned {len(results)} results for {len(jobs)} chunks")
    per_plan: list[list[ItemResult]] = [[] for _ in plans]
    for k, res in zip(owners, results):
        per_plan[k].extend(res)

    entries: list[ConstraintResult] = []
    regions: list[dict[str, Any]] = []
    all_cex: list[np.ndarray] = []
    timings = {"bound_s": 0.0, "falsify_s": 0.0, "split_s": 0.0}
    for (dom, cons, net, lo, _hi), items, proved in zip(plans, per_plan, tail_proved):
        n_boxes = lo.shape[0]
        for con in dom.constraints:
            if con.name in proved:
                entries.append(_tail_entry(con, dom.name, proved[con.name], models, lo, _hi, float(margin)))
                continue
            ci = next(i for i, c in enumerate(cons) if c is con)  # by identity: constraints hold arrays
            assert net is not None
            mine = sorted((r for r in items if r.constraint == ci), key=lambda r: r.box)
            if len(mine) != n_boxes:
                raise CertificationError(f"internal: {len(mine)} results for {n_boxes} boxes of `{con.name}`")
            thr = net.thresholds[ci]
            verdict = combine_verdicts([r.verdict for r in mine])
            worst = max(mine, key=lambda r: r.upper)
            ub_res = worst.upper
            # round the oriented bound up (never clamp it): the error model left room for this rounding
            upper = _round_up(ub_res + thr, ub_res, thr)
            if verdict == "HOLDS" and not (ub_res <= -margin and upper <= thr - margin):
                raise CertificationError(
                    f"internal inconsistency: `{con.name}` @ {dom.name} HOLDS but its bound {upper!r} exceeds "
                    f"threshold - margin = {thr - margin!r}"
                )
            start = net.constraint_rows[ci][0]
            cex = None
            violated = [r for r in mine if r.verdict == "VIOLATED" and r.cex_state is not None]
            all_cex += [np.asarray(r.cex_state, dtype=np.float64) for r in violated]
            if violated:
                v = max(violated, key=lambda r: r.cex_residual)
                assert v.cex_state is not None
                cex = {
                    "state": v.cex_state.tolist(),
                    "value": v.cex_residual + thr,
                    "instance": _label(net, start + v.cex_instance),
                    "box": v.box,
                }
            best_found = None
            found = [r for r in mine if r.best_state is not None and math.isfinite(r.best_found)]
            if found:
                bf = max(found, key=lambda r: r.best_found)
                assert bf.best_state is not None
                real = verify_states(models, con, bf.best_state[None, :])[0]
                best_found = {
                    "value": bf.best_found + thr,
                    "state": bf.best_state.tolist(),
                    "box": bf.box,
                    "instance": _label(net, start + int(np.argmax(real))),
                }
                if best_found["value"] > upper:
                    raise CertificationError(
                        f"internal inconsistency: `{con.name}` @ {dom.name}: a verified value {best_found['value']!r} "
                        f"exceeds the proven bound {upper!r}"
                    )
            counts = {"total": n_boxes}
            for name in ("HOLDS", "VIOLATED", "UNKNOWN"):
                counts[name.lower()] = sum(1 for r in mine if r.verdict == name)
            fractions = {
                "holds": float(np.mean([r.holds for r in mine])),
                "refuted_at_point": float(np.mean([r.violated for r in mine])),
                "open": float(np.mean([r.unknown for r in mine])),
            }
            if verdict == "HOLDS" and fractions["holds"] != 1.0:  # cross-check of the leaf bookkeeping
                raise CertificationError(
                    f"internal inconsistency: `{con.name}` @ {dom.name} HOLDS but only "
                    f"{fractions['holds']!r} of its volume is proved"
                )
            budget = {
                "max_inference": max(r.err_inference for r in mine),
                "max_arithmetic": max(r.err_arith for r in mine),
                "per_box": [r.err_inference + r.err_arith for r in mine],
            }
            proofs = [
                {
                    "box": r.box,
                    "lower": lo[r.box].tolist(),
                    "upper": _hi[r.box].tolist(),
                    "leaves": [(path, method, bound + thr) for path, method, bound in r.proofs],
                }
                for r in mine
                if r.verdict == "HOLDS"
            ]
            t_con = sum(r.bound_s + r.falsify_s + r.split_s for r in mine)
            for r in mine:
                timings["bound_s"] += r.bound_s
                timings["falsify_s"] += r.falsify_s
                timings["split_s"] += r.split_s
                for leaf_lo, leaf_hi, leaf_verdict, leaf_by in r.leaves:
                    if len(regions) < region_cap:
                        regions.append(
                            {
                                "constraint": con.name,
                                "domain": dom.name,
                                "box": r.box,
                                "lower": np.asarray(leaf_lo).tolist(),
                                "upper": np.asarray(leaf_hi).tolist(),
                                "verdict": leaf_verdict,
                                "closed_by": leaf_by,
                            }
                        )
            entries.append(
                ConstraintResult(
                    name=con.name,
                    domain=dom.name,
                    sense=con.sense,
                    unit=con.unit,
                    source=con.source,
                    verdict=verdict,
                    upper_bound=float(upper),
                    threshold=float(thr),
                    margin=float(margin),
                    worst_instance=_label(net, worst.worst_row),
                    counterexample=cex,
                    boxes=counts,
                    volume_fraction=fractions,
                    time_s=float(t_con),
                    best_found=best_found,
                    error_budget=budget,
                    proofs=proofs,
                )
            )
    timings["total_s"] = time.perf_counter() - t_total
    config = {
        "backend": backend,
        "margin": margin,
        "time_budget": time_budget,
        "max_depth": max_depth,
        "max_nodes": max_nodes,
        "seed": seed,
        "milp": milp,
        "semantics": semantics,
        "device_bounds": [net is not None for net in device_nets],
        "guard_tail": bool(guard_tail),
        "alpha": {k: getattr(Options, k) for k in ("escalation", "alpha_iterations", "alpha_lr", "alpha_intermediate")}
        | alpha,
        "split": split,
        "chunk_size": chunk_size,
        "executor": type(runner).__name__,
        "domains": [
            {"name": d.name, "kind": d.kind, "boxes": int(lo.shape[0]),
             "network": net.describe() if net is not None else "none (every constraint proved from the guard tail)",
             "guard_tail": {n: tp.to_json() for n, tp in proved.items()}}
            for (d, _c, net, lo, _h), proved in zip(plans, tail_proved)
        ],
        "volume_weighting": "root boxes weighted equally; a bisection leaf at depth d covers 2^-d of its root box",
    }
    return Certificate(
        spec={"path": spec.path, "sha256": hashlib.sha256(spec.source.encode()).hexdigest()},
        models={
            "policy": {"sha256": model_hash(policy), "path": policy_path},
            "predictor": None if predictor is None else {"sha256": model_hash(predictor), "path": predictor_path},
        },
        backend=_backend_label(backend, milp),
        margin=float(margin),
        seed=int(seed),
        constraints=entries,
        regions=regions,
        timings=timings,
        provenance=provenance(config),
        dtype=semantics,
        error_model=error_model_info(semantics),
        box_counterexamples=np.stack(all_cex) if all_cex else np.zeros((0, ds)),
    )


def _tail_entry(con: Constraint, domain: str, tp: TailProof, models: PlainModels, lo: np.ndarray, hi: np.ndarray,
                margin: float) -> ConstraintResult:
    """The HOLDS entry of a constraint the policy's guard tail proves for every finite input (`guard_proof`),
    cross-checked at the (N, Ds) boxes' centres."""
    thr = oriented_threshold(con)
    upper = _round_up(tp.bound + thr, tp.bound, thr)
    centres = (lo + hi) / 2.0
    real = verify_states(models, con, centres)  # (N, K) residuals through the models as they run
    k = int(np.argmax(real.max(axis=1)))
    if not float(real.max()) <= tp.bound:
        raise CertificationError(f"internal inconsistency: `{con.name}` @ {domain}: a verified residual "
                                 f"{float(real.max())!r} exceeds the guard tail's proven bound {tp.bound!r}")
    n = lo.shape[0]
    return ConstraintResult(
        name=con.name, domain=domain, sense=con.sense, unit=con.unit, source=con.source, verdict="HOLDS",
        upper_bound=float(upper), threshold=float(thr), margin=margin,
        worst_instance="every instance (proved from the policy's guard tail for "
                       + ("every state of these boxes)" if tp.box_dependent else "any finite input)"),
        counterexample=None, boxes={"total": n, "holds": n, "violated": 0, "unknown": 0},
        volume_fraction={"holds": 1.0, "refuted_at_point": 0.0, "open": 0.0}, time_s=0.0,
        best_found={"value": float(real[k].max()) + thr, "state": centres[k].tolist(), "box": k,
                    "instance": f"row {int(np.argmax(real[k]))}"},
        error_budget={"max_inference": 0.0, "max_arithmetic": 0.0, "per_box": [0.0] * n},
        proofs=[{"box": b, "lower": lo[b].tolist(), "upper": hi[b].tolist(), "leaves": [("", tp.method, upper)]}
                for b in range(n)])


def _round_up(value: float, a: float, b: float) -> float:
    """The smallest float >= a + b (exactly), given value = fl(a + b): a sound upper bound on the sum."""
    if not math.isfinite(value):
        return value
    return value if Fraction(value) >= Fraction(a) + Fraction(b) else math.nextafter(value, math.inf)


def _backend_label(backend: str, milp: str) -> str:
    base = "auto: crown∩ibp, alpha-crown on open root boxes" if backend == "auto" else backend
    return f"{base}; milp={milp} (cvxpy+HiGHS, ReLU nets)"


def __getattr__(name: str) -> Any:
    if name == "repair_until_certified":  # lazy: the loop imports the repair engine
        from sarpdsl.certification.loop import repair_until_certified
        return repair_until_certified
    raise AttributeError(f"module 'sarpdsl.certification' has no attribute {name!r}")
