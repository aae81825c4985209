"""The types of one certification chunk and the steps every split mode shares.

`Options` (what the procedure may spend and how it decides), `ChunkTask` (a compiled network,
its plain models and options: what a worker needs), `ItemResult` (one (root box, constraint)
verdict), the per-item bookkeeping (`_Item`, `_Node`), the sound bounder (`_Bounder`: backend
bound plus the `fperror` budget), and falsification of items (`_falsify`, `_root_falsify`),
which `procedure` (the driver), `input_split` and the ReLU-split items all use.
Shapes: boxes are (B, Ds) float64; bounds are (B, R) with R residual rows.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from sarpdsl.certification.alpha import DEFAULT_INTERMEDIATE as ALPHA_INTERMEDIATE
from sarpdsl.certification.alpha import DEFAULT_ITERATIONS as ALPHA_ITERATIONS
from sarpdsl.certification.alpha import DEFAULT_LR as ALPHA_LR
from sarpdsl.certification.alpha import NativeAlphaCrown
from sarpdsl.certification.backend import Backend, NativeCrown, make_backend
from sarpdsl.certification.compiler import CompiledNet
from sarpdsl.certification.falsify import PlainModels, pgd_maximize, verify_states
from sarpdsl.certification.fperror import ErrorModel, decision_margin, device_roundoff
from sarpdsl.ir import Constraint

__all__ = ["Options", "ChunkTask", "ItemResult", "SPLIT_MODES"]

SPLIT_MODES = ("auto", "input", "relu")


@dataclass(frozen=True)
class Options:
    """Procedure settings (all recorded in the certificate's provenance).

    backend: ``auto`` (CROWN ∩ IBP everywhere, alpha-CROWN on undecided root boxes: first on the
    final rows only, on as many boxes as its predicted cost fits in half the time left (in slices,
    re-measured after each), then with the intermediate layers on as many as fit in
    ``falsify_share`` of the time left; MILP at small ReLU nodes) or one of
    ``ibp | crown | alpha-crown | crown-ibp | best | crown-bp | alpha-crown-bp``.
    escalation: the backend ``auto`` applies to undecided root boxes (``alpha-crown``; the library's
    ``alpha-crown-bp`` reproduces the behaviour before the native alpha-CROWN, for comparisons).
    alpha_iterations / alpha_lr / alpha_intermediate: the native alpha-CROWN's projected Adam
    steps on the output rows (the hidden layers get half, rounded up), step size, and whether it
    also tightens the hidden layers' bounds (see alpha.py);
    used by ``auto``'s root escalation, ``alpha-crown`` and ``best`` on piecewise-linear nets.
    time_budget: wall-clock seconds for the whole chunk, counted from the start of `solve_chunk`:
    root bounds, falsification and splitting (0 = bound + one falsification round, no splitting).
    The root bound pass and the first falsification round (``pgd_restarts`` per box) always run,
    so a chunk whose root bounds alone take longer overruns by that; every later step starts only
    if its measured-cost estimate fits in the time left, so the overrun is at most one estimate
    error (plus HiGHS's time-limit granularity).
    falsify_share: share of the time left after the root bounds that root falsification may use.
    milp: ``auto`` (ReLU networks with <= milp_max_unstable unstable ReLUs in a node),
    ``never`` or ``always`` (every ReLU node that reaches the depth limit or is small enough).
    milp_root_unstable / milp_root_share / milp_root_max_boxes: when at most
    ``milp_root_max_boxes`` root boxes of a chunk are undecided, each with at most
    ``milp_root_unstable`` unstable ReLUs (ReLU networks), each first gets one *cutoff* MILP
    ("can any input reach residual -margin?") with up to ``milp_root_share`` of the remaining
    time; on small hard networks this decides far faster than input splitting, which continues
    only if the MILP times out (on a box the MILP could not decide it rarely can, hence the
    large share). Many open boxes go straight to input splitting.
    split: what closes the boxes the root bounds leave open (see `split_mode`): ``auto``
    (ReLU-split branch and bound (`bab.relu_bab`) on ReLU networks with <= ``relu_bab_max_relus``
    ReLUs; otherwise input splitting, without the root cutoff MILP when the input has <=
    ``input_split_max_dim`` dims), ``input`` (the earlier behaviour: root cutoff MILP, then input
    splitting with MILP at small leaves) or ``relu`` (ReLU-split BaB wherever the net is ReLU-only).
    """

    backend: str = "auto"
    margin: float = 1e-6
    time_budget: float = 30.0
    max_depth: int = 40
    max_nodes: int = 20000
    seed: int = 0
    milp: str = "auto"
    milp_max_unstable: int = 24
    milp_time_limit: float = 10.0
    milp_root_unstable: int = 128
    milp_root_share: float = 0.95
    milp_root_max_boxes: int = 4
    pgd_restarts: int = 8
    pgd_steps: int = 30
    pgd_point_budget: int = 4096  # root falsification: restarts per box = clip(budget / open boxes, pgd_restarts, 512)
    falsify_share: float = 0.25  # root falsification beyond the first round may use this share of the time left
    batch: int = 512
    region_cap: int = 64
    semantics: str = "float32"  # the arithmetic HOLDS speaks about: "float32" inference or "float64"
    escalation: str = "alpha-crown"
    alpha_iterations: int = ALPHA_ITERATIONS
    alpha_lr: float = ALPHA_LR
    alpha_intermediate: bool = ALPHA_INTERMEDIATE
    split: str = "auto"
    input_split_max_dim: int = 4
    relu_bab_max_relus: int = 4096


@dataclass
class ChunkTask:
    """Everything a worker needs for one domain: picklable plain data and float64 models."""

    net: CompiledNet
    models: PlainModels
    constraints: tuple[Constraint, ...]
    options: Options
    n_boxes_total: int = 1
    # the same computation compiled with device_rounding=True (ReLU nets): `_Bounder.rows_ub` also bounds
    # it with `NativeCrown(device_rounding=...)`, which is sound for the models as they run with no budget added
    device_net: CompiledNet | None = None


@dataclass
class ItemResult:
    """Outcome for one (root box, constraint). Bounds are on the *residual* (holds iff <= 0)."""

    box: int
    constraint: int
    verdict: str
    upper: float
    worst_row: int
    cex_state: np.ndarray | None
    cex_residual: float
    cex_instance: int
    holds: float
    violated: float
    unknown: float
    # (lower (Ds,), upper (Ds,), verdict, closed_by): closed_by names the method that proved a HOLDS leaf
    # (root:<backend>, input-split, milp, cutoff-milp, relu-bab), "" for other leaves
    leaves: list[tuple[np.ndarray, np.ndarray, str, str]] = field(default_factory=list)
    nodes: int = 0
    milp_calls: int = 0
    bound_s: float = 0.0
    falsify_s: float = 0.0
    split_s: float = 0.0
    # best residual verified at a concrete input (covered dtype) and that input; -inf/None if none
    best_found: float = -math.inf
    best_state: np.ndarray | None = None
    # proved leaves: (split path from the root box, method that closed it, residual bound)
    proofs: list[tuple[str, str, float]] = field(default_factory=list)
    err_inference: float = 0.0  # largest float32-inference error term added to a bound of this item
    err_arith: float = 0.0  # largest float64 bound-arithmetic error term added
    relu_domains: int = 0  # ReLU-split subdomains bounded (bab.py)


@dataclass
class _Item:
    box: int
    constraint: int
    rows: np.ndarray
    root_lower: np.ndarray
    root_upper: np.ndarray
    root_ub: float = math.inf
    verdict: str | None = None
    holds: float = 0.0
    violated: float = 0.0
    leaf_ubs: list[float] = field(default_factory=list)
    leaves: list[tuple[np.ndarray, np.ndarray, str, str]] = field(default_factory=list)
    root_by: str = ""
    relu_domains: int = 0
    cex_state: np.ndarray | None = None
    cex_residual: float = -math.inf
    cex_instance: int = -1
    worst_row: int = -1
    nodes: int = 0
    milp_calls: int = 0
    unknown_leaves: int = 0
    bound_s: float = 0.0
    falsify_s: float = 0.0
    split_s: float = 0.0
    best_found: float = -math.inf
    best_state: np.ndarray | None = None
    proofs: list[tuple[str, str, float]] = field(default_factory=list)
    root_method: str = ""
    err_inference: float = 0.0
    err_arith: float = 0.0


@dataclass(order=True)
class _Node:
    priority: float
    seq: int
    item: int = field(compare=False)
    lower: np.ndarray = field(compare=False)
    upper: np.ndarray = field(compare=False)
    depth: int = field(compare=False)
    ub: float = field(compare=False)
    score: np.ndarray | None = field(compare=False)  # (Ds,) split scores
    row_ub: np.ndarray | None = field(default=None, compare=False)  # (K,) residual bounds of the item's rows
    path: str = field(default="", compare=False)  # split path from the root box, "d:b,d:b,..."


class _Bounder:
    def __init__(self, task: ChunkTask) -> None:
        net, opts = task.net, task.options
        self.net = net
        self.opts = opts
        name = opts.backend
        alpha = {"alpha_iterations": opts.alpha_iterations, "alpha_lr": opts.alpha_lr,
                 "alpha_intermediate": opts.alpha_intermediate}
        self.main: Backend = make_backend("crown-ibp" if name == "auto" else name, **alpha)  # type: ignore[arg-type]
        self.root_extra: Backend | None = None
        # auto's escalation on undecided root boxes, cheapest first: (backend, predicted cost relative to
        # the previous stage); the native alpha-CROWN's intermediate-layer pass runs only if it fits the budget
        self.root_stages: list[tuple[Backend, float]] = []
        if name == "auto":
            first = make_backend(opts.escalation, **(alpha | {"alpha_intermediate": False}))  # type: ignore[arg-type]
            self.root_extra = first
            self.root_stages.append((first, 1.0))
            if opts.alpha_intermediate and isinstance(first, NativeAlphaCrown) and first.applies(net):
                self.root_stages.append((make_backend(opts.escalation, **alpha), first.refine_cost_ratio(net)))  # type: ignore[arg-type]
        m = task.models
        self.errors = ErrorModel(net, m.layout, m.policy, m.predictor, task.constraints, opts.semantics,
                                 refine_above=-decision_margin(opts.margin, net.thresholds))
        self.device_net = task.device_net
        self.device_rows: np.ndarray | None = None
        self.device = NativeCrown(device_rounding=device_roundoff(opts.semantics)) if task.device_net is not None else None

    def rows_ub(
        self, lower: np.ndarray, upper: np.ndarray, extra: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """-> (sound residual upper bounds (B, R), slopes (B, R, Ds) or None, float32 and float64 error terms (B, R))."""
        raw, slopes = self.main.upper_with_slopes(self.net, lower, upper)
        if extra and self.root_extra is not None:
            raw = np.minimum(raw, self.root_extra.upper(self.net, lower, upper))
        res, inf32, arith = self.errors.residual_upper(raw, lower, upper)
        res, inf32, arith = self.device_min(res, lower, upper, inf32, arith)
        return res, slopes, inf32, arith

    def device_min(self, res: np.ndarray, lower: np.ndarray, upper: np.ndarray, inf32: np.ndarray,
                   arith: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The smaller of two sound residual bounds (B, R): ``res`` (with its error terms inf32, arith) and the
        device-rounding CROWN bound, which needs no terms (they read 0 where it is the smaller)."""
        if self.device is None or self.device_net is None:
            return res, inf32, arith
        dev = self.device.upper(self.device_net, lower, upper)  # relu-only: raw outputs are the residuals
        better = dev < res
        self.device_rows = better  # (B, R): where the device bound is the one kept (for the proofs' method names)
        return (np.where(better, dev, res), np.where(better, 0.0, inf32), np.where(better, 0.0, arith))


def _note_errors(it: _Item, inf32: np.ndarray, arith: np.ndarray) -> None:
    """Record the largest error terms added to this item's rows (inf32, arith: (R,) for one box)."""
    it.err_inference = max(it.err_inference, float(np.max(inf32[it.rows])))
    it.err_arith = max(it.err_arith, float(np.max(arith[it.rows])))


def _item_bound(res_ub: np.ndarray, rows: np.ndarray) -> tuple[float, int]:
    vals = res_ub[rows]
    k = int(np.argmax(vals))
    v = float(vals[k])
    return (math.inf if math.isnan(v) else v), int(rows[k])


def _note_found(it: _Item, value: float, state: np.ndarray) -> None:
    if value > it.best_found:
        it.best_found = value
        it.best_state = np.asarray(state, dtype=np.float64).copy()


def _seed(seed: int, box: int, constraint: int, salt: int) -> int:
    return (int(seed) * 1_000_003 + box * 7919 + constraint * 104_729 + salt * 15_485_863) % (2**62)


class _Clock:
    """The chunk's deadline and the measured costs that decide whether a step may still start."""

    def __init__(self, deadline: float, per_box_bound: float) -> None:
        self.deadline = deadline
        self.per_box_bound = per_box_bound
        self.milp_s = 0.0  # wall seconds spent in MILP calls (build + solve)
        self.build_s = 0.0  # largest measured MILP build time (cvxpy model, not interruptible)

    def left(self) -> float:
        return self.deadline - time.perf_counter()


def _falsify(
    task: ChunkTask,
    items: list[_Item],
    idx: list[int],
    lowers: list[np.ndarray],
    uppers: list[np.ndarray],
    fractions: list[float],
    *,
    restarts: int,
    steps: int,
    salt: int,
    samples: int = 64,
) -> list[bool]:
    """Search each box for a violation of its item's constraint; mark verified ones VIOLATED."""
    if not idx:
        return []
    seeds = [_seed(task.options.seed, items[i].box, items[i].constraint, salt) for i in idx]
    xs, _vals = pgd_maximize(
        task.net, [items[i].rows for i in idx], np.stack(lowers), np.stack(uppers), seeds, restarts=restarts, steps=steps,
        samples=samples,
    )
    found = [False] * len(idx)
    # every best point is re-evaluated on the plain models in the covered dtype (cheap next to
    # the search): float32 rounding can violate where the float64 search value is below zero,
    # and the values give `best_found`
    cand = [j for j in range(len(idx)) if items[idx[j]].verdict is None]
    by_con: dict[int, list[int]] = {}
    for j in cand:
        by_con.setdefault(items[idx[j]].constraint, []).append(j)
    for c, js in by_con.items():
        real = verify_states(task.models, task.constraints[c], xs[js])  # (M, K) through the plain models
        for j, r in zip(js, real):
            it = items[idx[j]]
            if it.verdict is not None:
                continue
            k = int(np.argmax(r))
            _note_found(it, float(r[k]), xs[j])
            if float(r[k]) > 0.0:
                it.verdict = "VIOLATED"
                it.cex_state = xs[j].copy()
                it.cex_residual = float(r[k])
                it.cex_instance = k
                it.violated = fractions[j]
                it.leaves.append((lowers[j], uppers[j], "VIOLATED", ""))
                found[j] = True
    return found


def _root_falsify(task: ChunkTask, items: list[_Item], open_idx: list[int], deadline: float) -> None:
    """PGD + sampling on the undecided root boxes, bounded by ``falsify_share`` of the time left.

    Target restarts per box: clip(pgd_point_budget / open boxes, pgd_restarts, 512) (a hard single box
    needs hundreds to reach its global maximum). A first round of ``pgd_restarts`` per box always runs,
    whatever the budget, so easy violations are found at once. Its measured cost predicts the rest:
    groups of boxes then get the target (same seeds as one full call) if it fits before the falsification
    deadline, else as many restarts as fit, else nothing. The clock is checked between groups.
    """
    opts = task.options
    target = int(min(512, max(opts.pgd_restarts, opts.pgd_point_budget // len(open_idx))))
    r0 = max(1, min(opts.pgd_restarts, target))
    now = time.perf_counter()
    stop = now + max(0.0, float(opts.falsify_share)) * max(0.0, deadline - now)

    def run(idx: list[int], restarts: int, salt: int) -> float:
        t0 = time.perf_counter()
        _falsify(task, items, idx, [items[i].root_lower for i in idx], [items[i].root_upper for i in idx],
                 [1.0] * len(idx), restarts=restarts, steps=opts.pgd_steps, salt=salt, samples=max(64, 4 * restarts))
        # wall s per (box x restart); the fixed overhead makes it an overestimate for larger calls
        return (time.perf_counter() - t0) / (len(idx) * restarts)

    # salt 0 is the full-target call (identical to an unbudgeted run), so the first round uses salt 1
    cost = run(open_idx, r0, 0 if r0 == target else 1)
    if r0 == target:
        return
    rest = [i for i in open_idx if items[i].verdict is None]
    pos = 0
    while pos < len(rest):
        n_left = len(rest) - pos
        restarts = min(target, int((stop - time.perf_counter()) / max(cost * n_left, 1e-12)))
        if restarts <= r0:
            break  # no time for more than the first round gave
        g = n_left if n_left <= 4 else math.ceil(n_left / 4)
        grp = [i for i in rest[pos : pos + g] if items[i].verdict is None]
        pos += g
        if grp:
            cost = run(grp, restarts, 0 if restarts == target else 2)
