"""The prosthesis demo (`run_demo`): train the models, run every case (`case.run_case`) in worker
processes side by side, and write the report."""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.harness import Stopwatch
from sarpdsl.casestudies.harness import progress as _progress
from sarpdsl.casestudies.prosthesis.case import repair_fallback, run_case
from sarpdsl.casestudies.prosthesis.data import (
    CERTIFY_EPS_SCALE,
    CHANNELS,
    H,
    Q,
    certify_eps,
    load_walk,
    sensor_noise,
)
from sarpdsl.casestudies.prosthesis.models import TrainConfig, train_models
from sarpdsl.casestudies.prosthesis.replay import PDGains
from sarpdsl.casestudies.prosthesis.report import write_report
from sarpdsl.casestudies.prosthesis.scoring import eval_digest
from sarpdsl.casestudies.prosthesis.settings import (
    CASE_OBSERVATION,
    CASES,
    CERTIFY_SAMPLES,
    CERTIFY_TIME,
    DEFAULT_VARIANT,
    DEMO_WORKERS,
    FEASIBILITY_OPTIONS,
    FEASIBILITY_QUICK,
    GUARD_ANKLE_RANGE,
    GUARD_ANKLE_RATE,
    QUICK_CERTIFY_SAMPLES,
    QUICK_CERTIFY_TIME,
    QUICK_REPAIR,
    VARIANT_SETTINGS,
    check_variant,
    loop_settings,
)
from sarpdsl.errors import DataError
from sarpdsl.networks.models import model_hash, save_model

__all__ = ["run_demo", "demo_workers"]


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
    variant: str = DEFAULT_VARIANT,
    loop: bool = True,
    feasibility: bool = True,
    progress: bool = True,
    workers: int | None = None,
) -> dict[str, Any]:
    """Train, repair, certify and replay every case; write models and the report into ``out_dir``.

    ``variant``: ``guarded`` (default: the pressure cases repair against the specs with ankle
    guards) or ``paper`` (the paper's unguarded specs and recipe). ``loop``: each case runs the
    repair-certify loop (`run_case`); ``feasibility``: witnessed efficacy per case.
    ``workers``: processes that run the cases side by side (default `DEMO_WORKERS`; at most one
    per case and per CPU core; 1 runs them one after the other in this process). A case whose recipe
    names a fallback has its fallback repaired in a worker of its own (the case's worker waits for it
    before building the switch). The cases are independent given the trained models, so the report
    is the same up to float rounding of the torch thread count (each worker gets
    ``torch.get_num_threads() // workers`` threads).

    Writes ``report.json``, ``report.html`` (only once everything is done; both atomic), the
    trained models ``policy_<obs>.sarpmodel`` / ``predictor_<obs>.sarpmodel`` and the repaired
    policies ``repaired_<case>.sarpmodel``. Intermediate state lives in ``out_dir/.work`` (model
    cache and repair checkpoints), so an interrupted run resumes where it stopped.
    Returns the report dict.
    """
    from sarpdsl.reports.provenance import provenance

    for c in cases:
        if c not in CASES:
            raise DataError(f"unknown prosthesis case {c!r}; expected one of {', '.join(CASES)}")
    variant = check_variant(variant)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: the output path exists and is not a directory")
    work = out / ".work"
    try:
        work.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"{out}: cannot create the output directory: {exc}") from exc
    total = Stopwatch()
    eval_walk = load_walk("test", eval_data) if eval_data is not None else None
    train_walk, val_walk = load_walk("train"), load_walk("validation")
    n_cert = certify_samples if certify_samples is not None else (QUICK_CERTIFY_SAMPLES if quick else CERTIFY_SAMPLES)
    t_cert = certify_time_budget if certify_time_budget is not None else (QUICK_CERTIFY_TIME if quick else CERTIFY_TIME)
    if n_cert < 0 or not (t_cert >= 0 and math.isfinite(t_cert)):
        raise DataError(f"certify samples must be >= 0 and the certify time budget finite and >= 0, got {n_cert}, {t_cert}")
    n_fallbacks = sum(VARIANT_SETTINGS[variant][c].fallback is not None for c in cases)
    n_workers = demo_workers(workers, len(cases) + n_fallbacks)  # a fallback repair can have a worker of its own
    noise = sensor_noise(train_walk)
    eps8 = certify_eps(noise)
    timing: dict[str, Any] = {}
    models_info: dict[str, Any] = {}
    trained: dict[str, tuple[nn.Sequential, nn.Sequential]] = {}
    for obs in sorted({CASE_OBSERVATION[c] for c in cases}):
        sw = Stopwatch()
        policy, predictor, info = train_models(obs, seed, quick, cache_dir=work, progress=progress)  # type: ignore[arg-type]
        trained[obs] = (policy, predictor)
        info = {k: v for k, v in info.items() if k not in ("policy_training", "predictor_training")} | {
            "policy_training": {k: v for k, v in info["policy_training"].items() if k != "holdout_curve"},
            "predictor_training": {k: v for k, v in info["predictor_training"].items() if k != "holdout_curve"},
        }
        models_info[obs] = info
        timing[f"train_{obs}"] = sw.to_json() | {"from_cache": info.get("from_cache", False)}
        save_model(policy, out / f"policy_{obs}.sarpmodel")
        save_model(predictor, out / f"predictor_{obs}.sarpmodel")
    results: dict[str, Any] = {}
    arrays: dict[str, dict[str, Any]] = {}
    jobs: dict[str, dict[str, Any]] = {}
    for case in cases:
        policy, predictor = trained[CASE_OBSERVATION[case]]
        jobs[case] = dict(
            case=case, policy=policy, predictor=predictor, seed=seed, quick=quick, variant=variant,
            train_walk=train_walk, validation_walk=val_walk, eval_walk=eval_walk, certify_samples=n_cert,
            certify_time_budget=t_cert, certify_eps8=eps8, do_certify=n_cert > 0, certify_eval_original=not quick,
            do_loop=loop, do_feasibility=feasibility,
            checkpoint=work / _checkpoint_name(case, variant, seed, quick, policy, predictor), progress=progress)
        if n_workers > 1 and VARIANT_SETTINGS[variant][case].fallback is not None:
            # the fallback repair needs nothing from the primary's: a worker of its own, started right after the
            # case's (whose worker waits for its result before building the switch)
            jobs[case]["fallback_elsewhere"] = True
            jobs[case + FALLBACK_JOB] = {k: v for k, v in jobs[case].items() if k in _FALLBACK_OPTIONS} | {
                "fallback_job": True}
    threads = max(1, torch.get_num_threads() // n_workers)
    for case, (repaired, res, arr, case_time) in _run_cases(jobs, n_workers, threads, work, progress):
        timing[f"case_{case.replace(':', '_')}"] = case_time
        if case.endswith(FALLBACK_JOB):  # its result is in the case's own (switch.fallback)
            continue
        save_model(repaired, out / f"repaired_{case}.sarpmodel")
        results[case] = res
        arrays[case] = arr
        t = res["validation"]["table"]
        _progress(f"[{case}] validation: E = {_pct(t['E'])}, E_witnessed = {_pct(res['validation']['E_witnessed'])}, "
                  f"safe {t['safe_pct_before']:.1f}% -> {t['safe_pct_after']:.1f}%, newly unsafe {t['newly_unsafe']}; "
                  f"held-out half: E = {_pct(res['heldout']['E'])}, E_witnessed = {_pct(res['heldout']['E_witnessed'])}",
                  progress)
    timing["total_wall_s"] = total.wall_s
    timing["total_cpu_s"] = total.cpu_s  # with the case workers' CPU (reaped child processes)
    timing["workers"] = n_workers
    timing["torch_threads_per_case"] = threads
    config = {
        "seed": seed,
        "quick": quick,
        "variant": variant,
        "loop": loop,
        "feasibility": feasibility,
        "cases": list(cases),
        "workers": n_workers,
        "H": H,
        "Q": Q,
        "certify_samples": n_cert,
        "certify_time_budget_s": t_cert,
        "certify_eps_scale": CERTIFY_EPS_SCALE,
        "certify_eval_original": not quick,
        "eval_data": None if eval_data is None else str(eval_data),
        "settings": {c: VARIANT_SETTINGS[variant][c].to_json() for c in cases},
        "loop_settings": loop_settings(quick),
        "feasibility_options": FEASIBILITY_QUICK if quick else FEASIBILITY_OPTIONS,
        "guards": {"ankle_range_deg": list(GUARD_ANKLE_RANGE), "ankle_rate_deg_per_step": GUARD_ANKLE_RATE},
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
        report["eval"] = {c: eval_digest(results[c]["eval"]) for c in cases}
    write_report(out, report, arrays)
    return report


def demo_workers(workers: int | None, n_cases: int) -> int:
    """How many case worker processes `run_demo` starts: ``workers`` (default `DEMO_WORKERS`),
    at most ``n_cases`` (its jobs: the cases and their fallback repairs) and the number of CPU
    cores, at least 1."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise DataError(f"workers must be an integer >= 1, got {workers!r}")
    want = DEMO_WORKERS if workers is None else workers
    return max(1, min(want, n_cases, os.cpu_count() or 1))


FALLBACK_JOB = ":fallback"
"""Suffix of the job name under which a case's fallback repair runs in a worker of its own."""
_FALLBACK_OPTIONS = frozenset(inspect.signature(repair_fallback).parameters) - {"wait", "poll_s"}
"""The case job's options a fallback job passes on: those of `repair_fallback`, which the case's own call passes too."""


def _case_job(job: dict[str, Any], threads: int | None = None) -> tuple[nn.Module, dict[str, Any], dict[str, Any],
                                                                          dict[str, float]]:
    """`run_case` of one demo case, or (a job named ``<case>:fallback``) `repair_fallback` of it, in a worker process when
    ``threads`` is given (its torch threads) -> (repaired policy, result, arrays, {wall_s, cpu_s} of the job); a fallback
    job's result is the fallback's summary, and it has no arrays."""
    if threads is not None:
        torch.set_num_threads(threads)
    job = dict(job)
    case, policy, predictor = job.pop("case"), job.pop("policy"), job.pop("predictor")
    sw = Stopwatch()
    if job.pop("fallback_job", False):
        variant = job["variant"]
        fb, out = repair_fallback(case, policy, predictor, settings=VARIANT_SETTINGS[variant][case], **job)
        return fb, out, {}, sw.to_json()
    repaired, res, arr = run_case(case, policy, predictor, **job)
    return repaired, res, arr, sw.to_json()


def _run_cases(jobs: dict[str, dict[str, Any]], n_workers: int, threads: int, work: Path,
               progress: bool, job_fn: Callable[..., Any] = _case_job,
               ) -> Iterator[tuple[str, tuple[nn.Sequential, dict[str, Any], dict[str, Any], dict[str, float]]]]:
    """Run every case's `_case_job` (``job_fn``, a module-level function a spawned worker can import), in
    this process (``n_workers`` 1) or in ``n_workers`` spawned worker processes (started in the order
    given: put the longest cases first); yields (case, job output) in the order of ``jobs``. The workers
    ignore Ctrl-C; on Ctrl-C, or SIGTERM under `sarpdsl.interrupts.sigterm_as_interrupt`, this process
    stops them (each repair checkpoint holds its last finished outer iteration; the checkpoints are
    written atomically) and re-raises KeyboardInterrupt."""
    from sarpdsl.interrupts import Terminated, ignore_sigint, terminated

    def interrupted(case: str) -> None:
        _progress(f"interrupted during {case} (finished training and repair iterations are kept in {work})", True)

    if n_workers <= 1:
        for case, job in jobs.items():
            try:
                out = job_fn(job)
            except KeyboardInterrupt:
                interrupted(case)
                raise
            yield case, out
        return
    import multiprocessing
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    n_fb = sum(c.endswith(FALLBACK_JOB) for c in jobs)
    what = f"{len(jobs) - n_fb} cases" + (f" and {n_fb} fallback repair{'s' if n_fb > 1 else ''}" if n_fb else "")
    _progress(f"running {what} in {n_workers} worker processes ({threads} torch thread(s) each)", progress)
    others = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=ignore_sigint)

    def stop_workers() -> None:
        pool.shutdown(wait=False, cancel_futures=True)
        workers = [p for p in multiprocessing.active_children() if p not in others]
        for p in workers:
            p.terminate()
        for p in workers:
            p.join()

    case = next(iter(jobs))
    try:
        futures = {c: pool.submit(job_fn, job, threads) for c, job in jobs.items()}
        # the first failure stops the run, whichever job it is: a case's worker may be waiting for that job's result
        wait(futures.values(), return_when=FIRST_EXCEPTION)
        failed = [c for c in jobs if futures[c].done() and futures[c].exception() is not None]
        done = {}
        for case in failed[:1] + list(jobs):
            done[case] = futures[case].result()
    except KeyboardInterrupt:
        interrupted(case)
        stop_workers()
        raise
    except BaseException:
        stop_workers()  # the other jobs' work would be thrown away (and one may be waiting for the failed job)
        if terminated():  # a SIGTERM to the whole process group: a worker died of it before ours was raised
            interrupted(case)
            raise Terminated("terminated (SIGTERM)") from None
        raise
    pool.shutdown(wait=True)  # reaps the workers: their CPU time counts in the caller's Stopwatch
    yield from done.items()


def _checkpoint_name(case: str, variant: str, seed: int, quick: bool, policy: nn.Module, predictor: nn.Module) -> str:
    """Repair checkpoint file name, keyed by everything that shapes the repair: a changed recipe
    or model starts a fresh repair instead of tripping over a stale checkpoint. Each round of
    the loop appends a hash of its repair set."""
    st = VARIANT_SETTINGS[variant][case]
    key = json.dumps({"case": case, "seed": seed, "settings": st.to_json(), "quick": QUICK_REPAIR if quick else None,
                      "policy": model_hash(policy), "predictor": model_hash(predictor)}, sort_keys=True, default=str)
    return f"repair_{case}_{variant}_s{seed}{'_quick' if quick else ''}_{hashlib.sha256(key.encode()).hexdigest()[:12]}.ckpt"


def _pct(v: float | None) -> str:
    return "n/a (no unsafe samples)" if v is None else f"{v:.2f}%"
