"""auto_LiRPA's CROWN and α-CROWN next to sarpdsl's native engines, same graph and same boxes as bench_alpha.py.

auto_LiRPA is NOT a dependency of sarpdsl and sarpdsl never imports it: this comparison script
alone puts a local auto_LiRPA source tree (and the two small packages it needs beyond sarpdsl's
venv, appdirs and graphviz) on ``sys.path``. If it cannot be imported the script says why on
stderr and exits 0 without writing anything. One way to get it (what the recorded run used)::

    git clone https://github.com/Verified-Intelligence/auto_LiRPA /tmp/auto_lirpa_src
    .venv/bin/pip install --target /tmp/alirpa_deps --no-deps appdirs graphviz
    .venv/bin/python benchmarks/bench_alpha_autolirpa.py --auto-lirpa /tmp/auto_lirpa_src /tmp/alirpa_deps

Graph and boxes: bench_alpha.graph / bench_alpha.boxes (the prosthesis full-observation graph,
120 force outputs, ± (0.05 limb, 1.0 force) boxes around validation states). The compiled
layered net (float64) becomes an nn.Module (a mixed identity/ReLU layer is two Linear maps,
the ReLU on one, concatenated), checked equal to ``CompiledNet.raw`` on sampled points.

Engines, each one batched call per box set after a 2-box warm-up, upper bounds only (what
``certify`` asks for): sarpdsl native CROWN, native α-CROWN (defaults), auto_LiRPA ``CROWN``,
auto_LiRPA ``alpha-CROWN`` with its default optimize_bound_args (20 iterations, lr 0.5, decay
0.98, keep_best) and with the iteration count matched to ours. Recorded per engine: wall and CPU
seconds, load, mean and max upper bound in force units, rows proved, difference to native
CROWN, soundness against sampled maxima (64 boxes). Our CROWN against auto_LiRPA's CROWN is the
cross-check (equal to ~1e-9).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_alpha import Timer, _load, boxes, graph, jsonable, sampled_max, summary  # noqa: E402

from sarpdsl.certification.alpha import (  # noqa: E402
    DEFAULT_INTERMEDIATE,
    DEFAULT_ITERATIONS,
    DEFAULT_LR,
    NativeAlphaCrown,
)
from sarpdsl.certification.backend import NativeCrown  # noqa: E402
from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU, CompiledNet  # noqa: E402
from sarpdsl.reports.provenance import provenance  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "bench_alpha_autolirpa.json"


class _Block(nn.Module):
    """One layer: identity neurons first, then ReLU neurons (the compiler sorts them so), as two Linear maps."""

    def __init__(self, weight: np.ndarray, bias: np.ndarray, n_identity: int, n_relu: int) -> None:
        super().__init__()
        self.n_identity, self.n_relu = n_identity, n_relu
        self.lin_id = self._linear(weight[:n_identity], bias[:n_identity]) if n_identity else None
        self.lin_relu = self._linear(weight[n_identity:], bias[n_identity:]) if n_relu else None
        self.relu = nn.ReLU()

    @staticmethod
    def _linear(w: np.ndarray, b: np.ndarray) -> nn.Linear:
        lin = nn.Linear(w.shape[1], w.shape[0]).double()
        with torch.no_grad():
            lin.weight.copy_(torch.from_numpy(w))
            lin.bias.copy_(torch.from_numpy(b))
        lin.requires_grad_(False)
        return lin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.lin_relu is None:
            assert self.lin_id is not None
            return self.lin_id(x)
        if self.lin_id is None:
            return self.relu(self.lin_relu(x))
        return torch.cat([self.lin_id(x), self.relu(self.lin_relu(x))], dim=1)


def as_module(net: CompiledNet) -> nn.Sequential:
    """The relu-only compiled net (B, Ds) -> raw outputs (B, R) as plain torch modules auto_LiRPA can trace."""
    blocks = []
    for lay in net.layers:
        codes = [c for c, _ in lay.groups()]
        if not set(codes) <= {ACT_IDENTITY, ACT_RELU} or codes != sorted(codes):
            raise SystemExit(f"bench_alpha_autolirpa: layer groups {lay.groups()} are not identity-then-ReLU")
        n_id = int(np.sum(lay.act == ACT_IDENTITY))
        blocks.append(_Block(lay.weight, lay.bias, n_id, lay.out_dim - n_id))
    return nn.Sequential(*blocks).double().eval()


def import_auto_lirpa(paths: list[Path]) -> Any:
    for p in reversed(paths):
        sys.path.insert(0, str(p))
    return importlib.import_module("auto_LiRPA")


@contextlib.contextmanager
def _default_float64() -> Iterator[None]:
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


class AutoLirpa:
    """auto_LiRPA bounds of the module's outputs over boxes; upper bounds only."""

    def __init__(self, lirpa: Any, module: nn.Module, in_dim: int, method: str, opt_args: dict[str, Any] | None) -> None:
        self.lirpa, self.method = lirpa, method
        with _default_float64():
            self.model = lirpa.BoundedModule(module, torch.zeros(1, in_dim, dtype=torch.float64), device="cpu",
                                             bound_opts={"optimize_bound_args": opt_args or {}, "verbosity": 0})

    def upper(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        with _default_float64():  # auto_LiRPA makes some tensors (its best-bound buffers) in the default dtype
            return self._upper(lo, hi)

    def _upper(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        lo_t, hi_t = torch.from_numpy(lo), torch.from_numpy(hi)
        ptb = self.lirpa.PerturbationLpNorm(norm=float("inf"), x_L=lo_t, x_U=hi_t)
        x = self.lirpa.BoundedTensor((lo_t + hi_t) / 2, ptb)
        if self.method == "CROWN":
            with torch.no_grad():
                _, ub = self.model.compute_bounds(x=(x,), method="CROWN", bound_lower=False, bound_upper=True)
        else:
            _, ub = self.model.compute_bounds(x=(x,), method=self.method, bound_lower=False, bound_upper=True)
        return ub.detach().to(torch.float64).numpy().copy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--auto-lirpa", type=Path, nargs="+", default=[Path("/tmp/auto_lirpa_src"), Path("/tmp/alirpa_deps")],
                    help="directories put on sys.path to import auto_LiRPA (its source tree, its extra packages)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="training seed of the models and sampling seed")
    ap.add_argument("--cache-dir", type=Path, default=ROOT / "runs" / "models")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64])
    ap.add_argument("--alpha-sizes", type=int, nargs="+", default=[64],
                    help="box counts at which auto_LiRPA's alpha-CROWN runs (its cost: minutes at 64)")
    ap.add_argument("--extra-iterations", type=int, nargs="*", default=[10],
                    help="auto_LiRPA alpha-CROWN also at these iteration counts (default: 10, our former default)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    try:
        lirpa = import_auto_lirpa(args.auto_lirpa)
    except Exception as exc:  # any import failure means: skip, and say why
        print(f"bench_alpha_autolirpa: skipped, auto_LiRPA is not importable from {[str(p) for p in args.auto_lirpa]}: "
              f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 0
    torch.set_num_threads(args.threads)
    spec, net, meta = graph(args.cache_dir, args.seed)
    thr = net.thresholds[0]
    module = as_module(net)
    probe = torch.from_numpy(np.random.default_rng(args.seed).normal(size=(256, net.in_dim)))
    with torch.no_grad():
        module_err = float((module(probe) - net.raw(probe)).abs().max())
    if module_err > 1e-9:
        raise SystemExit(f"bench_alpha_autolirpa: the torch module differs from the compiled net by {module_err}")
    src = Path(lirpa.__file__).resolve().parent.parent
    report: dict[str, Any] = {
        "benchmark": "bench_alpha_autolirpa",
        "graph": meta,
        "units": "bounds in force units: raw output + threshold (49.9); proved = bound <= 49.9 - 1e-6",
        "auto_lirpa": {"version": lirpa.__version__, "source": str(src),
                       "note": "local source tree on sys.path for this comparison only; not a sarpdsl dependency"},
        "module_max_abs_diff_vs_compiled": module_err,
        "machine": {"torch_threads": torch.get_num_threads(), "load_start": _load()},
        "provenance": provenance({"seed": args.seed, "threads": args.threads, "sizes": args.sizes,
                                  "alpha_defaults": {"iterations": DEFAULT_ITERATIONS,
                                                     "intermediate_iterations": NativeAlphaCrown().intermediate_iterations,
                                                     "lr": DEFAULT_LR,
                                                     "intermediate": DEFAULT_INTERMEDIATE}}),
        "command": " ".join([".venv/bin/python", "benchmarks/bench_alpha_autolirpa.py", *sys.argv[1:]]),
        "sizes": {},
    }
    for n in args.sizes:
        lo, hi, how = boxes(spec, n)
        smax = sampled_max(net, lo, hi, 2000, args.seed) if n <= 64 else None
        entry: dict[str, Any] = {"boxes": n, "centres": how, "engines": {}}
        engines: list[tuple[str, Any]] = [
            ("crown (native)", NativeCrown()),
            (f"alpha-crown (native defaults: {DEFAULT_ITERATIONS} it final, {NativeAlphaCrown().intermediate_iterations} "
             f"it hidden, lr {DEFAULT_LR}, intermediate)", NativeAlphaCrown()),
            ("auto_LiRPA CROWN", AutoLirpa(lirpa, module, net.in_dim, "CROWN", None)),
        ]
        if n in args.alpha_sizes:
            engines.append(("auto_LiRPA alpha-CROWN (defaults: 20 it, lr 0.5)",
                            AutoLirpa(lirpa, module, net.in_dim, "alpha-CROWN", None)))
            for it in args.extra_iterations:
                engines.append((f"auto_LiRPA alpha-CROWN ({it} it, lr 0.5)",
                                AutoLirpa(lirpa, module, net.in_dim, "alpha-CROWN", {"iteration": it})))
        crown = None
        for name, be in engines:
            print(f"[{n} boxes] {name} (load {_load()}) ...", file=sys.stderr, flush=True)
            if isinstance(be, AutoLirpa):
                be.upper(lo[:2], hi[:2])
                with Timer() as t:
                    ub = be.upper(lo, hi)
            else:
                be.upper(net, lo[:2], hi[:2])
                with Timer() as t:
                    ub = be.upper(net, lo, hi)
            if crown is None:
                crown = ub
            e = t.record() | summary(ub, thr, crown, smax)
            entry["engines"][name] = e
            print(f"  wall {t.wall:.1f}s cpu {t.cpu:.1f}s mean {e['mean_upper']:.4f} max {e['max_upper']:.4f} "
                  f"max above crown {e['max_above_crown']:.2e}", file=sys.stderr, flush=True)
            if name == "auto_LiRPA CROWN":
                d = np.abs(ub - crown)
                entry["crown_cross_check"] = {"max_abs_diff": float(d.max()),
                                              "max_rel_diff": float(np.max(d / (1 + np.abs(crown))))}
        res_path = args.out
        report["sizes"][str(n)] = entry
        report["machine"]["load_end"] = _load()
        tmp = res_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(jsonable(report), indent=2, allow_nan=False))  # after each size: partial results survive
        tmp.replace(res_path)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
