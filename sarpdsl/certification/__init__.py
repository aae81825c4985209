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
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from torch import nn

from sarpdsl.certification.certificate import Certificate, ConstraintResult, combine_verdicts
from sarpdsl.certification.compiler import CompiledNet, compile_constraints, compile_spec
from sarpdsl.certification.falsify import PlainModels
from sarpdsl.certification.procedure import SPLIT_MODES, ChunkTask, ItemResult, Options, run_chunk, solve_chunk
from sarpdsl.errors import CertificationError, DataError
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


class _LocalMap:
    def __init__(self, progress: bool) -> None:
        self.progress = progress

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        out = []
        for k, item in enumerate(items):
            out.append(fn(item))
            if self.progress:
                print(f"  certify: chunk {k + 1}/{len(items)} done", file=sys.stderr, flush=True)
        return out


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
    arr = np.asarray(samples, dtype=np.float64)
    ds = spec.layout.state.size
    if arr.ndim >= 2 and arr.shape[1:] == tuple(spec.layout.state.sizes):
        arr = arr.reshape(arr.shape[0], -1)
    if arr.ndim != 2 or arr.shape[1] != ds:
        raise DataError(
            f"samples have shape {tuple(np.shape(samples))}, but state `{spec.layout.state.name}`"
            f"{spec.layout.state.shape_str()} needs (N, {ds}) or (N, {', '.join(map(str, spec.layout.state.sizes))})"
        )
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
    spec: SpecIR,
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
) -> Certificate:
    """Certify every (constraint, domain) pair of ``spec`` for the given models.

    samples: (N, Ds) states (or (N, *state sizes)) for ``around samples`` domains.
    domains: names (or CertifyDomain objects) to certify; default: all of the spec's domains.
    backend: ``auto`` | ``ibp`` | ``crown`` | ``alpha-crown`` | ``crown-ibp`` | ``best`` (see backend.py).
    margin: HOLDS requires upper_bound <= threshold - margin (absorbs float64 and solver round-off).
    time_budget: wall-clock seconds for bounding, falsification and splitting together, shared by the
    chunks in proportion to their boxes (each chunk counts from its own start, so with an executor
    running chunks in parallel the wall time is lower). Not covered: compiling the networks, the
    one-off import cost of the first call (torch._dynamo via alpha-CROWN, several seconds cold) and
    assembling the certificate. The root bound pass and one falsification round of 8 PGD restarts
    per box always run, even past the budget (without them no box gets a verdict); every later step
    (more restarts, a branch-and-bound batch, a MILP) starts only if its measured cost estimate fits
    in the time left, so runs end close to the budget. Running out of time gives UNKNOWN, never a
    different HOLDS/VIOLATED verdict.
    split: how boxes the root bounds leave open are decided: ``auto`` (ReLU-split branch and bound
    with beta-CROWN bounds on ReLU networks, see `certification.bab`; input splitting on others),
    ``input`` (the earlier cutoff MILP + input splitting) or ``relu``.
    executor: ``.map(fn, items)``; None runs chunks in-process. Chunks are ``chunk_size`` root boxes.
    -> `Certificate`. Overall verdict: VIOLATED if any entry is, else UNKNOWN if any, else HOLDS.
    """
    if not (margin >= 0 and math.isfinite(margin)):
        raise CertificationError(f"margin must be a finite number >= 0, got {margin!r}")
    if time_budget < 0 or max_depth < 0 or max_nodes < 0 or chunk_size < 1:
        raise CertificationError("time_budget, max_depth and max_nodes must be >= 0 and chunk_size >= 1")
    if milp not in ("auto", "never", "always"):
        raise CertificationError(f"milp must be auto, never or always, got {milp!r}")
    if split not in SPLIT_MODES:
        raise CertificationError(f"split must be one of {', '.join(SPLIT_MODES)}, got {split!r}")
    t_total = time.perf_counter()
    samples_arr = _check_samples(spec, samples)
    doms = _select_domains(spec, domains)
    ds = spec.layout.state.size
    models = PlainModels.of(spec.layout, policy, predictor)
    plans: list[tuple[CertifyDomain, tuple[Constraint, ...], CompiledNet, np.ndarray, np.ndarray]] = []
    for dom in doms:
        cons = tuple(dom.constraints)
        if not cons:
            raise CertificationError(f"domain `{dom.name}` lists no constraints to ensure")
        net = compile_constraints(spec.layout, models.policy, models.predictor, cons)
        lo, hi = _boxes(dom, samples_arr, ds)
        plans.append((dom, cons, net, lo, hi))
    total_boxes = sum(p[3].shape[0] for p in plans)
    if total_boxes == 0:
        raise CertificationError("no boxes to certify (an `around samples` domain got 0 samples)")
    jobs: list[tuple[Any, ...]] = []
    owners: list[int] = []
    for k, (_dom, cons, net, lo, hi) in enumerate(plans):
        n = lo.shape[0]
        for start in range(0, n, chunk_size):
            stop = min(n, start + chunk_size)
            opts = Options(
                backend=backend,
                margin=float(margin),
                time_budget=float(time_budget) * (stop - start) / total_boxes,
                max_depth=int(max_depth),
                max_nodes=int(max_nodes),
                seed=int(seed),
                milp=milp,
                split=split,
            )
            task = ChunkTask(net=net, models=models, constraints=cons, options=opts, n_boxes_total=n)
            jobs.append((task, lo[start:stop], hi[start:stop], start))
            owners.append(k)
    runner: Executor = executor if executor is not None else _LocalMap(progress)
    results = runner.map(run_chunk, jobs)
    if len(results) != len(jobs):
        raise CertificationError(f"executor returned {len(results)} results for {len(jobs)} chunks")
    per_plan: list[list[ItemResult]] = [[] for _ in plans]
    for k, res in zip(owners, results):
        per_plan[k].extend(res)

    entries: list[ConstraintResult] = []
    regions: list[dict[str, Any]] = []
    all_cex: list[np.ndarray] = []
    timings = {"bound_s": 0.0, "falsify_s": 0.0, "split_s": 0.0}
    for (dom, cons, net, lo, _hi), items in zip(plans, per_plan):
        n_boxes = lo.shape[0]
        for ci, con in enumerate(cons):
            mine = sorted((r for r in items if r.constraint == ci), key=lambda r: r.box)
            if len(mine) != n_boxes:
                raise CertificationError(f"internal: {len(mine)} results for {n_boxes} boxes of `{con.name}`")
            thr = net.thresholds[ci]
            verdict = combine_verdicts([r.verdict for r in mine])
            worst = max(mine, key=lambda r: r.upper)
            ub_res = worst.upper
            upper = ub_res + thr
            if verdict == "HOLDS" and not upper <= thr - margin:
                upper = min(upper, thr - margin)  # ub_res <= -margin already; this only absorbs one rounding
            cex = None
            violated = [r for r in mine if r.verdict == "VIOLATED" and r.cex_state is not None]
            all_cex += [np.asarray(r.cex_state, dtype=np.float64) for r in violated]
            if violated:
                v = max(violated, key=lambda r: r.cex_residual)
                assert v.cex_state is not None
                start = net.constraint_rows[ci][0]
                cex = {
                    "state": v.cex_state.tolist(),
                    "value": v.cex_residual + thr,
                    "instance": _label(net, start + v.cex_instance),
                    "box": v.box,
                }
            counts = {"total": n_boxes}
            for name in ("HOLDS", "VIOLATED", "UNKNOWN"):
                counts[name.lower()] = sum(1 for r in mine if r.verdict == name)
            fractions = {
                "holds": float(np.mean([r.holds for r in mine])),
                "violated": float(np.mean([r.violated for r in mine])),
                "unknown": float(np.mean([r.unknown for r in mine])),
            }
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
        "split": split,
        "chunk_size": chunk_size,
        "executor": type(runner).__name__,
        "domains": [
            {"name": d.name, "kind": d.kind, "boxes": int(lo.shape[0]), "network": net.describe()}
            for d, _c, net, lo, _h in plans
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
        box_counterexamples=np.stack(all_cex) if all_cex else np.zeros((0, ds)),
    )


def _backend_label(backend: str, milp: str) -> str:
    base = "auto: crown∩ibp, alpha-crown on open root boxes" if backend == "auto" else backend
    return f"{base}; milp={milp} (cvxpy+HiGHS, ReLU nets)"


def __getattr__(name: str) -> Any:
    if name == "repair_until_certified":  # lazy: the loop imports the repair engine
        from sarpdsl.certification.loop import repair_until_certified
        return repair_until_certified
    raise AttributeError(f"module 'sarpdsl.certification' has no attribute {name!r}")
