"""Repair wall and CPU time against sample count and policy width, and the prosthesis target.

Part 1, scaling (synthetic, prosthesis-shaped): the real spec ``specs/prosthesis_pressure_full.sarp``
(state obs[t=10, ch=8] = 80, action ankle[t=30] = 30, predicted pred[t=30, ch=8] = 240,
predictor input 110, 120 scalar constraints ``pressure < 50 margin 0.1``), gait-like synthetic
states (phase-shifted sinusoids plus noise, forces in raw sensor units), a random policy
80 -> W -> W -> 30 for W in --widths and a random predictor 110 -> 256 -> 256 -> 240 whose
force outputs are calibrated (on held-out calibration states) so that about 30% of the states
violate the constraint under the original policy. Repair with the built-in default options
(mu0 5, beta 5, eta 0.001, epochs 10, lr 1e-3, batch 128) plus the case study's safety margin
(``--margin``, default 3.0 force units, as `DEFAULT_SETTINGS["pressure_full"]`; without a margin
the late iterations oscillate around the boundary, see the JSON's ``no_margin`` row) for N in
--sizes; sizes >= 100k use fewer epochs per outer iteration (``--big-epochs``, recorded per row),
and every scaling run has a time budget (``--budget``; a run it cuts short says so in
``stop_reason``). ``time_to_first_safe_s`` is when the SafetyCheck (every residual <= 0) first
passed; the run then continues until every sample is ``stop_fraction * margin`` inside the
bound. One more row per width at N = ``--augment-n`` adds the case study's PGD augmentation
(eps = 2x the synthetic sensor noise) to show its cost.

Part 2, the target: the real prosthesis full-observation pressure case
(`sarpdsl.casestudies.prosthesis.run_case("pressure_full", ...)` with the case study's default
settings, models from ``train_models(observation="full", seed)`` cached under runs/model-cache),
repaired on the train split to a full SafetyCheck; target <= 60 s of repair wall time on 2 cores.

    .venv/bin/python benchmarks/bench_repair.py [--sizes 1000 10000 100000] [--widths 128 512]
        [--target-seeds 0 1 2] [--threads 2] [--budget 300] [--skip-scaling] [--skip-target] [--out FILE]

Writes benchmarks/results/bench_repair.json (atomically): wall and CPU seconds per run, the
machine (nproc, torch threads, load average before/after each run: the box is shared),
versions, seeds and the full configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "bench_repair.json"
SPEC = ROOT / "specs" / "prosthesis_pressure_full.sarp"
sys.path.insert(0, str(ROOT))


def _log(msg: str) -> None:
    print(f"[bench_repair {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ----------------------------------------------------------------------------- synthetic problem


def gait_states(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 80) gait-like windows obs[t=10, ch=8], row-major: 4 z-scored limb channels, 4 forces in [0, ~100]."""
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1))
    speed = rng.uniform(0.05, 0.12, size=(n, 1)) * 2 * np.pi  # gait phase advance per step
    t = np.arange(10)[None, :]
    ph = phase + speed * t  # (n, 10)
    limbs = np.stack([np.sin(ph + k * 0.7) * rng.uniform(0.8, 1.2, size=(n, 1)) for k in range(4)], axis=-1)
    forces = np.stack([45 * np.clip(np.sin(ph + 1.5 + k * 0.4), 0, None) * rng.uniform(0.7, 1.2, size=(n, 1))
                       for k in range(4)], axis=-1)
    obs = np.concatenate([limbs, forces], axis=-1) + rng.normal(scale=[0.05] * 4 + [1.0] * 4, size=(n, 10, 8))
    return obs.reshape(n, 80).astype(np.float32)


def synthetic_models(width: int, seed: int, calib: np.ndarray) -> tuple[nn.Sequential, nn.Sequential]:
    """Policy 80 -> W -> W -> 30 (degrees), predictor 110 -> 256 -> 256 -> 240 calibrated on ``calib`` states.

    The predictor's force rows (channels 5..8 of every step) are rescaled so that the force
    outputs have mean 35 and std 8 over the calibration set and about 30% of the calibration
    states exceed 50 somewhere.
    """
    from sarpdsl.networks.models import mlp
    torch.manual_seed(seed)
    policy = mlp(80, [width, width], 30)
    with torch.no_grad():
        policy[-1].weight.mul_(20.0)  # ankle angles of a few tens of degrees
    predictor = mlp(110, [256, 256], 240)
    with torch.no_grad():
        s = torch.from_numpy(calib)
        # input normalisation folded into the first layer (as a trained model would have it): every
        # input, state channel or ankle angle in degrees, contributes O(1) pre-activations
        inp = torch.cat([s, policy(s)], dim=1)
        predictor[0].weight.div_(inp.std(dim=0).clamp_min(1e-3))
        predictor[0].bias.sub_(predictor[0].weight @ inp.mean(dim=0))
        z = predictor(torch.cat([s, policy(s)], dim=1))
        force_cols = torch.tensor([t * 8 + c for t in range(30) for c in range(4, 8)])
        zf = z[:, force_cols]
        mean, std = zf.mean(dim=0), zf.std(dim=0).clamp_min(1e-6)
        last = predictor[-1]
        scale = 8.0 / std
        last.weight[force_cols] *= scale[:, None]
        last.bias[force_cols] = (last.bias[force_cols] - mean) * scale + 35.0
        zf = predictor(torch.cat([s, policy(s)], dim=1))[:, force_cols]
        peak = zf.max(dim=1).values
        shift = 49.9 - float(torch.quantile(peak, 0.7))  # 30% of the states peak above 49.9
        last.bias[force_cols] += shift
    policy.eval()
    predictor.eval()
    return policy, predictor


NOISE = np.array([0.05] * 4 + [1.0] * 4)  # the per-channel noise of `gait_states`


def run_scaling(sizes: list[int], widths: list[int], seed: int, big_epochs: int, budget: float, margin: float,
                augment_n: int, no_margin_row: bool = True) -> list[dict[str, Any]]:
    from sarpdsl.language.spec import load_spec
    from sarpdsl.repairing.sarp import repair, safety_check
    spec = load_spec(str(SPEC))
    rng = np.random.default_rng(seed)
    calib = gait_states(4000, rng)
    pool = gait_states(max(sizes), rng)
    rows: list[dict[str, Any]] = []
    for width in widths:
        policy, predictor = synthetic_models(width, seed, calib)
        plan: list[tuple[int, dict[str, Any], str]] = []
        for n in sizes:
            opts: dict[str, Any] = {"margin": margin, "time_budget": budget}
            note = f"built-in default repair options, margin {margin:g}, time budget {budget:g} s"
            if n >= 100_000 and big_epochs != 10:
                opts.update(epochs=big_epochs)
                note += f"; epochs per outer iteration capped at {big_epochs} (default 10) to keep the run affordable"
            plan.append((n, opts, note))
        if augment_n in sizes:
            eps = np.tile(2.0 * NOISE, 10)
            plan.append((augment_n, {"margin": margin, "augment": "pgd", "eps": eps, "time_budget": budget},
                         f"margin {margin:g} plus PGD augmentation (3 steps, eps = 2x sensor noise), as the case study; "
                         f"time budget {budget:g} s"))
        if no_margin_row and width == widths[0] and sizes:
            plan.append((sizes[0], {"time_budget": budget}, "no_margin: built-in defaults only (margin 0), for comparison"))
        for n, opts, note in plan:
            s = pool[:n]
            before = safety_check(spec, policy, predictor, s)
            _log(f"width {width}, N {n}: {before['violations']} violating states; repairing ({note}) ...")
            load0 = _load()
            t0, c0 = time.perf_counter(), time.process_time()
            res = repair(spec, policy, predictor, s, seed=seed, progress=False, **opts)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            after = safety_check(spec, res.policy, predictor, s)  # independent re-check of the returned policy
            epochs_run = int(res.history[-1]["epochs"]) if res.history else 0  # the time budget may cut the last one short
            first_safe = next((h for h in res.history if h["safe"]), None)
            steps_per_epoch = -(-n // int(res.config["options"]["batch"]))
            row = {
                "n": n, "width": width, "note": note, "options": res.config["options"],
                "augment": res.config["augment"],
                "wall_s": wall, "cpu_s": cpu, "load_avg_before": load0, "load_avg_after": _load(),
                "safe": res.safe, "safety_check_recheck": after["passed"], "stop_reason": res.stop_reason,
                "outer_iterations": len(res.history), "epochs_run": epochs_run,
                "time_to_first_safe_s": None if first_safe is None else first_safe["time"],
                "first_safe_iteration": None if first_safe is None else first_safe["iteration"],
                "steps_per_epoch": steps_per_epoch,
                "wall_per_outer_iteration_s": wall / max(1, len(res.history)),
                "violations_before": res.violations_before, "violations_after": res.violations_after,
                "max_residual_after": res.max_residual_after,
                "RC_action": res.metrics["RC_action"], "E": res.metrics["E"], "newly_unsafe": res.metrics["newly_unsafe"],
            }
            _log(f"  -> safe {res.safe} ({res.stop_reason}) in {wall:.1f} s wall / {cpu:.1f} s CPU, "
                 f"{len(res.history)} outer iterations; first safe at iteration "
                 f"{None if first_safe is None else first_safe['iteration']}")
            rows.append(row)
            _write_partial("scaling", rows)
    return rows


# ----------------------------------------------------------------------------- the real target


def run_target(seeds: list[int]) -> list[dict[str, Any]]:
    from sarpdsl.casestudies import prosthesis as P

    rows: list[dict[str, Any]] = []
    for seed in seeds:
        t0 = time.perf_counter()
        policy, predictor, info = P.train_models(observation="full", seed=seed, cache_dir=ROOT / "runs" / "model-cache")
        train_wall = time.perf_counter() - t0
        _log(f"seed {seed}: models {'from cache' if info.get('from_cache') else f'trained in {train_wall:.0f} s'}; repairing ...")
        load0 = _load()
        t0, c0 = time.perf_counter(), time.process_time()
        _, res, _ = P.run_case("pressure_full", policy, predictor, seed=seed, do_certify=False, do_replay=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = res["repair"]
        row = {
            "seed": seed, "models_from_cache": bool(info.get("from_cache")), "settings": res["settings"],
            "repair_wall_s": r["wall_s"], "repair_cpu_s": r["cpu_s"], "run_case_wall_s": wall, "run_case_cpu_s": cpu,
            "load_avg_before": load0, "load_avg_after": _load(),
            "safe_on_train": r["safe_on_repair_set"], "stop_reason": r["stop_reason"],
            "outer_iterations": r["outer_iterations"], "n_repair_states": r["n_repair_states"],
            "violations_before": r["violations_before"], "violations_after": r["violations_after"],
            "max_residual_after": r["max_residual_after"],
            "target_met": bool(r["safe_on_repair_set"] and r["wall_s"] <= 60.0),
            "train_table": res["train"]["table"], "validation_table": res["validation"]["table"],
        }
        _log(f"  -> safe on train {row['safe_on_train']} in {r['wall_s']:.1f} s wall / {r['cpu_s']:.1f} s CPU; "
             f"validation E {res['validation']['table'].get('E')}")
        rows.append(row)
        _write_partial("target", rows)
    return rows


# ----------------------------------------------------------------------------- output

_BODY: dict[str, Any] = {}
_OUT = [OUT]  # where `_write` writes (--out)


def _write_partial(key: str, rows: list[dict[str, Any]]) -> None:
    _BODY[key] = rows
    _write(_BODY)


def _write(body: dict[str, Any]) -> None:
    from sarpdsl.networks.models import atomic_write_bytes
    from sarpdsl.repairing.result import _jsonable
    _OUT[0].parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(_OUT[0], (json.dumps(_jsonable(body), indent=1, allow_nan=False) + "\n").encode())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--widths", type=int, nargs="+", default=[128, 512])
    ap.add_argument("--seed", type=int, default=0, help="seed of the synthetic scaling problems")
    ap.add_argument("--target-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--big-epochs", type=int, default=2, help="epochs per outer iteration for N >= 100k")
    ap.add_argument("--budget", type=float, default=300.0, help="time budget (s) of every scaling run")
    ap.add_argument("--margin", type=float, default=3.0, help="safety margin of the scaling runs (force units)")
    ap.add_argument("--augment-n", type=int, default=10000, help="N of the extra PGD-augmented row per width")
    ap.add_argument("--out", type=Path, default=OUT, help=f"result JSON (default {OUT.relative_to(ROOT)})")
    ap.add_argument("--skip-no-margin", action="store_true", help="no margin-0 comparison row")
    ap.add_argument("--update", action="store_true",
                    help="keep the sections of an existing --out file that this run does not redo (runs are logged in `runs`)")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-target", action="store_true")
    args = ap.parse_args()
    _OUT[0] = args.out
    torch.set_num_threads(args.threads)

    from sarpdsl.reports.provenance import provenance
    if args.update and _OUT[0].is_file():
        _BODY.update(json.loads(_OUT[0].read_text()))
        _BODY.setdefault("runs", [{"command": _BODY.get("command"), "started": _BODY.get("started"),
                                   "machine": _BODY.get("machine"), "provenance": _BODY.get("provenance"),
                                   "sections": [k for k in ("target", "scaling") if k in _BODY]}])
    sections = [name for name, skip in (("target", args.skip_target), ("scaling", args.skip_scaling)) if not skip]
    _BODY.update({
        "benchmark": "bench_repair",
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "platform": platform.platform(),
                    "processor": platform.processor(), "load_avg_start": _load(),
                    "note": "the 2-core box is shared with other engineers' jobs: wall > CPU when it is busy"},
        "provenance": provenance({"sizes": args.sizes, "widths": args.widths, "seed": args.seed,
                                  "target_seeds": args.target_seeds, "big_epochs": args.big_epochs,
                                  "budget": args.budget, "margin": args.margin,
                                  "augment_n": args.augment_n, "spec": str(SPEC.relative_to(ROOT))}),
        "target_goal": "prosthesis full-observation pressure case repaired to a full SafetyCheck in <= 60 s on 2 cores",
    })
    if "runs" in _BODY:
        _BODY["runs"].append({"command": _BODY["command"], "started": _BODY["started"], "machine": _BODY["machine"],
                              "provenance": _BODY["provenance"], "sections": sections})
    if not args.skip_target:
        run_target(args.target_seeds)
    if not args.skip_scaling:
        run_scaling(args.sizes, args.widths, args.seed, args.big_epochs, args.budget, args.margin, args.augment_n,
                    not args.skip_no_margin)
    _BODY["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    _write(_BODY)
    _log(f"wrote {_OUT[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
