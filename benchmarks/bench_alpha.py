"""α-CROWN benchmark: native α-CROWN against native CROWN and the library's α-CROWN, on the prosthesis graph.

Graph: the prosthesis full-observation case (specs/prosthesis_pressure_full.sarp): BC policy
80 -> 512 -> 512 -> 30 composed with the predictor 110 -> 256 -> 256 -> 240, the 120 predicted
forces as outputs, compiled by sarpdsl.certification.compiler (float64; the real `certify` code
path). Models: `casestudies.prosthesis.train_models("full", seed, quick=False)` (the demo's
full-scale models), cached in ``--cache-dir`` (trained there if absent, about 20 s).
Boxes: the spec's own domain, ± (0.05 limb, 1.0 force) around validation states: 64 evenly
spaced validation states, and 1024 (all 861 validation states, then 163 evenly spaced ones
again: the validation split has only 861 windows).

Parts (all in one run, one JSON):

* ``engines``: wall and CPU seconds of one batched call (after a 2-box warm-up), mean and max
  upper bound in force units (raw output + the 49.9 threshold), rows and boxes proved
  (bound <= 49.9 - 1e-6), the largest excess over CROWN per output, and soundness against
  sampled maxima (2,000 points per box, a third box vertices) for: native CROWN, native
  α-CROWN (final layer only, defaults with ``intermediate``, and the former 10 / 10-step defaults
  at 64 boxes), the
  library's α-CROWN (64 boxes; at 1024 too with ``--library-1024``) and the library's CROWN
  (64 boxes); box counts from ``--sizes`` (default 64 and 1024);
* ``sweep``: iterations x learning rate of the native α-CROWN on the first 16 of the 64 boxes
  (the measurement behind the defaults; in-sample on those boxes);
* ``split_sweep``: steps on the final rows x steps on the intermediate layers (lr 0.5) on 16
  boxes held out from the 64-box set (validation states between its states): the measurement
  behind the split defaults;
* ``load``: native CROWN with its default chunking (5 boxes per call on this graph) against a
  1.5 GB chunk (53 boxes), and native α-CROWN, each with and without a competing busy-loop
  process spawned for the duration of that measurement;
* ``chunks``: native CROWN on the 64 boxes at 1, 5, 16, 32 and 64 boxes per chunk, two
  interleaved rounds, and native α-CROWN on 16 of them at 16, 4 and 1 boxes per chunk (what the
  default chunk sizes rest on).

    .venv/bin/python benchmarks/bench_alpha.py [--threads 2] [--parts engines sweep load] [--skip-1024]
        [--sizes 64 1024] [--library-1024] [--out FILE]

auto_LiRPA (not a dependency) is compared on the same graph and boxes by bench_alpha_autolirpa.py.

The machine is shared: every entry records os.getloadavg() before and after, and CPU seconds
(time.process_time, all threads of this process) next to wall seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sarpdsl.casestudies.prosthesis import load_windows, train_models  # noqa: E402
from sarpdsl.certification.alpha import (  # noqa: E402
    DEFAULT_INTERMEDIATE,
    DEFAULT_ITERATIONS,
    DEFAULT_LR,
    NativeAlphaCrown,
)
from sarpdsl.certification.backend import Backend, BoundPropagationBackend, NativeCrown  # noqa: E402
from sarpdsl.certification.compiler import CompiledNet, compile_spec  # noqa: E402
from sarpdsl.language.spec import load_spec  # noqa: E402
from sarpdsl.networks.models import model_hash  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_alpha.json"
MARGIN = 1e-6


class Timer:
    def __enter__(self) -> Timer:
        self.load_before = _load()
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self.w
        self.cpu = time.process_time() - self.c
        self.load_after = _load()

    def record(self) -> dict[str, Any]:
        return {"wall_s": round(self.wall, 3), "cpu_s": round(self.cpu, 3), "load_before": self.load_before,
                "load_after": self.load_after}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _busy(stop_at: float) -> None:  # the competing CPU load: one spinning process
    x = 0
    while time.time() < stop_at:
        x += 1


class BusyLoop:
    """A busy-loop child process for the duration of a ``with`` block (at most ``limit_s``)."""

    def __init__(self, limit_s: float = 900.0) -> None:
        self.limit_s = limit_s

    def __enter__(self) -> BusyLoop:
        ctx = mp.get_context("spawn")
        self.proc = ctx.Process(target=_busy, args=(time.time() + self.limit_s,), daemon=True)
        self.proc.start()
        time.sleep(0.5)
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.terminate()
        self.proc.join(5)


def graph(cache_dir: Path, seed: int) -> tuple[Any, CompiledNet, dict[str, Any]]:
    spec = load_spec(ROOT / "specs" / "prosthesis_pressure_full.sarp")
    policy, predictor, info = train_models("full", seed, False, cache_dir=cache_dir)
    net = compile_spec(spec, policy, predictor)
    meta = {"network": net.describe(), "relu_neurons": net.n_relu(), "outputs": net.out_dim,
            "threshold": net.thresholds[0], "train_seed": seed, "models_from_cache": bool(info.get("from_cache")),
            "policy_sha256": model_hash(policy), "predictor_sha256": model_hash(predictor)}
    return spec, net, meta


def boxes(spec: Any, n: int) -> tuple[np.ndarray, np.ndarray, str]:
    val = load_windows("validation", "full").states.astype(np.float64)
    if n <= val.shape[0]:
        idx = np.linspace(0, val.shape[0] - 1, n).round().astype(int)
        how = f"{n} evenly spaced validation states"
    else:
        extra = np.linspace(0, val.shape[0] - 1, n - val.shape[0]).round().astype(int)
        idx = np.concatenate([np.arange(val.shape[0]), extra])
        how = f"all {val.shape[0]} validation states + {extra.size} evenly spaced ones again"
    lo, hi = spec.domains[0].boxes(val[idx])
    return lo, hi, how


def sampled_max(net: CompiledNet, lo: np.ndarray, hi: np.ndarray, per_box: int, seed: int) -> np.ndarray:
    """(B, R) max raw output over per_box points per box (1/3 vertices, the rest uniform)."""
    rng = np.random.default_rng(seed)
    out = np.empty((lo.shape[0], net.out_dim))
    with torch.no_grad():
        for b in range(lo.shape[0]):
            u = rng.random((per_box, lo.shape[1]))
            u[: per_box // 3] = u[: per_box // 3] < 0.5
            x = lo[b] + (hi[b] - lo[b]) * u
            out[b] = net.raw(torch.from_numpy(x)).amax(0).numpy()
    return out


def measure(be: Backend, net: CompiledNet, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, Timer]:
    be.upper(net, lo[:2], hi[:2])  # warm-up: imports, caches
    with Timer() as t:
        ub = be.upper(net, lo, hi)
    return ub, t


def summary(ub: np.ndarray, thr: float, crown: np.ndarray | None, smax: np.ndarray | None) -> dict[str, Any]:
    force = ub + thr
    out: dict[str, Any] = {
        "mean_upper": float(np.mean(force)),
        "max_upper": float(np.max(force)),
        "rows_proved": int(np.sum(ub <= -MARGIN)),
        "boxes_proved": int(np.sum(np.all(ub <= -MARGIN, axis=1))),
    }
    if crown is not None:
        d = ub - crown
        out |= {"mean_minus_crown": float(np.mean(d)), "max_above_crown": float(np.max(d)),
                "rows_above_crown": int(np.sum(d > 1e-9 * (1 + np.abs(crown)))),
                "min_minus_crown": float(np.min(d))}
    if smax is not None:
        out["sound_vs_samples"] = bool(np.all(ub >= smax - 1e-9 * (1 + np.abs(smax))))
        out["mean_gap_to_samples"] = float(np.mean(ub - smax))
    return out


def part_engines(spec: Any, net: CompiledNet, args: argparse.Namespace) -> dict[str, Any]:
    thr = net.thresholds[0]
    res: dict[str, Any] = {}
    sizes = [n for n in args.sizes if not (args.skip_1024 and n == 1024)]
    for n in sizes:
        lo, hi, how = boxes(spec, n)
        smax = sampled_max(net, lo, hi, 2000, args.seed) if n == 64 else None
        entry: dict[str, Any] = {"boxes": n, "centres": how, "engines": {}}
        if smax is not None:
            entry["sampled_max"] = {"mean": float(np.mean(smax + thr)), "max": float(np.max(smax + thr)),
                                    "points_per_box": 2000}
        engines: list[tuple[str, Backend]] = [
            ("crown (native)", NativeCrown()),
            (f"alpha-crown (native, {DEFAULT_ITERATIONS} it, lr {DEFAULT_LR}, final layer only)",
             NativeAlphaCrown(intermediate=False)),
            (f"alpha-crown (native defaults: {DEFAULT_ITERATIONS} it final, {_default_hidden_steps()} it hidden, "
             f"lr {DEFAULT_LR}, intermediate)", NativeAlphaCrown()),
            ("alpha-crown (native, 10 it final, 10 it hidden: the former defaults; 64 boxes only)",
             NativeAlphaCrown(iterations=10, intermediate_iterations=10)),
        ]
        if n == 64 or args.library_1024:
            engines += [("alpha-crown-bp (library)", BoundPropagationBackend("alpha-crown"))]
        if n == 64:
            engines += [("crown-bp (library)", BoundPropagationBackend("crown"))]
        crown = None
        for name, be in engines:
            if n == 1024 and ("64 boxes only" in name or ("intermediate" in name and args.skip_1024_intermediate)
                              or ("final layer only" in name and args.skip_1024_final_only)):
                continue
            print(f"[engines] {n} boxes: {name} (load {_load()}) ...", flush=True)
            ub, t = measure(be, net, lo, hi)
            if crown is None:
                crown = ub
            entry["engines"][name] = t.record() | summary(ub, thr, crown, smax)
            e = entry["engines"][name]
            print(f"  wall {t.wall:.1f}s cpu {t.cpu:.1f}s mean {e['mean_upper']:.3f} max {e['max_upper']:.3f} "
                  f"max above crown {e['max_above_crown']:.4f}", flush=True)
        res[str(n)] = entry
    return res


def _default_hidden_steps() -> int:
    return NativeAlphaCrown().intermediate_iterations


def part_sweep(spec: Any, net: CompiledNet, args: argparse.Namespace) -> dict[str, Any]:
    thr = net.thresholds[0]
    lo, hi, _ = boxes(spec, 64)
    lo, hi = lo[:16], hi[:16]
    crown = NativeCrown().upper(net, lo, hi)
    rows = []
    for inter in (False, True):
        for it in (5, 10, 20, 40):
            for lr in (0.05, 0.1, 0.25, 0.5, 1.0):
                if inter and (it == 40 or lr in (0.05, 0.25)):
                    continue  # the intermediate variant costs ~3x: a coarser grid
                be = NativeAlphaCrown(iterations=it, lr=lr, intermediate=inter)
                with Timer() as t:
                    ub = be.upper(net, lo, hi)
                s = summary(ub, thr, crown, None)
                rows.append({"iterations": it, "lr": lr, "intermediate": inter} | t.record() | s)
                print(f"[sweep] it {it:3d} lr {lr:5.2f} inter {inter}: mean {s['mean_upper']:.4f} "
                      f"cpu {t.cpu:.1f}s wall {t.wall:.1f}s", flush=True)
    return {"boxes": 16, "centres": "the first 16 of the 64-box set (in-sample for the defaults)",
            "crown_mean_upper": float(np.mean(crown + thr)), "lr_decay": 0.98, "rows": rows}


def heldout_boxes(spec: Any, n: int) -> tuple[np.ndarray, np.ndarray, str]:
    """n boxes around validation states that are NOT among the 64-box set (midpoints between its indices)."""
    val = load_windows("validation", "full").states.astype(np.float64)
    idx64 = np.linspace(0, val.shape[0] - 1, 64).round().astype(int)
    mids = (idx64[:-1] + idx64[1:]) // 2
    idx = mids[np.linspace(0, mids.size - 1, n).round().astype(int)]
    assert not np.isin(idx, idx64).any()
    lo, hi = spec.domains[0].boxes(val[idx])
    return lo, hi, f"{n} validation states between those of the 64-box set (held out from it)"


def part_split_sweep(spec: Any, net: CompiledNet, args: argparse.Namespace) -> dict[str, Any]:
    """Final-row steps x intermediate-layer steps (lr 0.5) on 16 boxes held out from the 64-box set."""
    thr = net.thresholds[0]
    lo, hi, how = heldout_boxes(spec, 16)
    crown = NativeCrown().upper(net, lo, hi)
    NativeAlphaCrown().upper(net, lo[:1], hi[:1])
    rows = []
    for inter_it in (5, 10, 15, 20):
        for final_it in (10, 20, 30, 40):
            be = NativeAlphaCrown(iterations=final_it, intermediate_iterations=inter_it)
            with Timer() as t:
                ub = be.upper(net, lo, hi)
            s = summary(ub, thr, crown, None)
            rows.append({"iterations": final_it, "intermediate_iterations": inter_it, "lr": be.lr} | t.record() | s)
            print(f"[split_sweep] final {final_it:3d} intermediate {inter_it:3d}: mean {s['mean_upper']:.4f} "
                  f"cpu {t.cpu:.1f}s wall {t.wall:.1f}s", flush=True)
    return {"boxes": 16, "centres": how, "crown_mean_upper": float(np.mean(crown + thr)), "rows": rows}


def part_load(spec: Any, net: CompiledNet, args: argparse.Namespace) -> dict[str, Any]:
    lo, hi, how = boxes(spec, 64)
    engines: list[tuple[str, Backend]] = [
        ("crown, default chunk", NativeCrown()),
        ("crown, 1.5 GB chunk", NativeCrown(max_bytes=1_500_000_000)),
        ("alpha-crown (native, defaults)", NativeAlphaCrown()),
    ]
    out: dict[str, Any] = {"boxes": 64, "centres": how, "busy_loop": "one spawned process spinning in Python for the "
                           "duration of each 'busy' measurement (on top of whatever else runs on the machine)",
                           "runs": []}
    for name, be in engines:
        chunk = be.chunk_boxes(net) if isinstance(be, (NativeCrown, NativeAlphaCrown)) else None
        for busy in (False, True):
            be.upper(net, lo[:2], hi[:2])
            if busy:
                with BusyLoop():
                    with Timer() as t:
                        be.upper(net, lo, hi)
            else:
                with Timer() as t:
                    be.upper(net, lo, hi)
            out["runs"].append({"engine": name, "chunk_boxes": chunk, "busy_loop": busy} | t.record())
            print(f"[load] {name} busy={busy}: wall {t.wall:.1f}s cpu {t.cpu:.1f}s load {t.load_after}", flush=True)
    return out


def part_chunks(spec: Any, net: CompiledNet, args: argparse.Namespace) -> dict[str, Any]:
    lo, hi, how = boxes(spec, 64)
    width = max(lay.out_dim for lay in net.layers)
    NativeCrown().upper(net, lo[:2], hi[:2])
    rows = []
    for _round in range(2):
        for k in (1, 5, 16, 32, 64):
            be = NativeCrown(max_bytes=k * 80 * width * width)
            with Timer() as t:
                be.upper(net, lo, hi)
            rows.append({"chunk_boxes": be.chunk_boxes(net)} | t.record())
            print(f"[chunks] {be.chunk_boxes(net)} boxes per chunk: wall {t.wall:.1f}s cpu {t.cpu:.1f}s", flush=True)
    alpha_rows = []
    per_box = NativeAlphaCrown(memory_bytes=1_500_000_000)
    per_box_bytes = per_box.memory_bytes // per_box.chunk_boxes(net) + 1
    NativeAlphaCrown().upper(net, lo[:1], hi[:1])
    for k in (16, 4, 1):
        be_a = NativeAlphaCrown(memory_bytes=k * per_box_bytes)
        with Timer() as t:
            ub = be_a.upper(net, lo[:16], hi[:16])
        alpha_rows.append({"chunk_boxes": be_a.chunk_boxes(net), "mean_upper": float(np.mean(ub) + net.thresholds[0])}
                          | t.record())
        print(f"[chunks] alpha-crown {be_a.chunk_boxes(net)} boxes per chunk: wall {t.wall:.1f}s cpu {t.cpu:.1f}s", flush=True)
    return {"boxes": 64, "centres": how, "engine": "native CROWN", "rows": rows,
            "alpha": {"boxes": 16, "engine": "native alpha-CROWN, defaults", "default_chunk_boxes":
                      NativeAlphaCrown().chunk_boxes(net), "rows": alpha_rows}}


def jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="training seed of the models and sampling seed")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / "runs" / "models")
    ap.add_argument("--parts", nargs="+", default=["engines", "sweep", "load"])
    ap.add_argument("--skip-1024", action="store_true", help="only the 64-box set in the engines part")
    ap.add_argument("--skip-1024-intermediate", action="store_true",
                    help="no intermediate-layer alpha-CROWN at 1024 boxes (too slow on a busy machine)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 1024], help="box counts of the engines part")
    ap.add_argument("--library-1024", action="store_true",
                    help="also run the library's alpha-CROWN at 1024 boxes (slow: minutes of CPU)")
    ap.add_argument("--skip-1024-final-only", action="store_true",
                    help="no final-layer-only alpha-CROWN at 1024 boxes")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    spec, net, meta = graph(args.cache_dir, args.seed)
    report: dict[str, Any] = {
        "benchmark": "bench_alpha",
        "graph": meta | {"boxes": "spec domain `local`: ± 0.05 on limb channels, ± 1.0 on force channels, all 10 steps"},
        "units": "bounds in force units: raw output + threshold (49.9 = 50 - margin 0.1); proved = bound <= 49.9 - 1e-6",
        "machine": {"nproc": os.cpu_count(), "torch_threads": torch.get_num_threads(), "load_start": _load()},
        "provenance": provenance({"seed": args.seed, "threads": args.threads, "parts": args.parts,
                                  "alpha_defaults": {"iterations": DEFAULT_ITERATIONS,
                                                     "intermediate_iterations": _default_hidden_steps(), "lr": DEFAULT_LR,
                                                     "intermediate": DEFAULT_INTERMEDIATE}}),
        "command": " ".join([".venv/bin/python", "benchmarks/bench_alpha.py", *sys.argv[1:]]),
        "auto_lirpa": "not run here (not a dependency): see benchmarks/bench_alpha_autolirpa.py and "
                      "results/bench_alpha_autolirpa.json for auto_LiRPA on this graph and these boxes",
    }
    t0, c0 = time.perf_counter(), time.process_time()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for part, fn in (("engines", part_engines), ("sweep", part_sweep), ("split_sweep", part_split_sweep),
                     ("load", part_load), ("chunks", part_chunks)):
        if part in args.parts:
            report[part] = fn(spec, net, args)
            report["total_wall_s"] = time.perf_counter() - t0
            report["total_cpu_s"] = time.process_time() - c0
            report["machine"]["load_end"] = _load()
            report["parts_done"] = [p for p in args.parts if p in report]
            tmp = args.out.with_suffix(".tmp")  # after every part: a long run keeps what it measured
            tmp.write_text(json.dumps(jsonable(report), indent=2, allow_nan=False))
            tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
