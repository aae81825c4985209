"""The certification procedure for one chunk of root boxes: bound -> falsify -> branch and bound.

For every (root box, constraint) *item*:

1. **bound** all root boxes in one batched backend call; an item whose sound upper bound on
   every residual instance is <= -margin HOLDS;
2. **falsify** the rest: PGD + random/vertex search on the compiled network, each candidate
   re-verified through the plain torch models; a residual > 0 there is a real violation:
   VIOLATED with that concrete input;
3. **split** (``Options.split``, see `split_mode`): on ReLU networks, branch and bound over
   ReLU splits with beta-CROWN bounds (`bab.relu_bab`; the root box becomes one HOLDS leaf when
   every subdomain closes); otherwise (or with ``split="input"``) best-first branch and bound over
   the input dimensions (bisect the dimension with the largest |CROWN slope| x width), bounding
   all open nodes of the chunk in one batch, falsifying the children cheaply, and running the
   exact MILP (ReLU networks) on nodes whose number of unstable ReLUs is small or that reach the
   depth limit;
4. what is left when the node/depth/time budget is spent is UNKNOWN, with the fraction of
   the root box's volume it covers (bisection halves volume, so a node at depth d covers 2^-d).

Every bound is made sound for the covered semantics by `fperror.ErrorModel` (float32 inference
error and the float64 bound computation's own error, per box and row; ``Options.semantics``).
Each proved leaf records its split path from the root box (``"d:b,..."``: bisect dimension d
and keep the lower (b=0) or upper (b=1) half) and the method that closed it, so that
`recheck` can rebuild the same leaves bit for bit and re-prove them independently.

`solve_chunk` is a module-level, picklable function so executors (e.g. Dask) can run chunks
remotely. Seeds are per (root box, constraint) so results do not depend on chunking, except
through the wall-clock ``time_budget`` (set node/depth budgets for exact reproducibility).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sarpdsl.certification.alpha import DEFAULT_INTERMEDIATE as ALPHA_INTERMEDIATE
from sarpdsl.certification.alpha import DEFAULT_ITERATIONS as ALPHA_ITERATIONS
from sarpdsl.certification.alpha import DEFAULT_LR as ALPHA_LR
from sarpdsl.certification.alpha import NativeAlphaCrown
from sarpdsl.certification.bab import BabResult, BabTarget, relu_bab
from sarpdsl.certification.backend import Backend, make_backend, preactivation_bounds
from sarpdsl.certification.compiler import ACT_SIGMOID, ACT_TANH, CompiledNet
from sarpdsl.certification.falsify import PlainModels, pgd_maximize, verify_states
from sarpdsl.certification.fperror import ErrorModel, decision_margin
from sarpdsl.certification.milp import count_unstable, milp_max_rows
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Constraint

__all__ = ["Options", "ChunkTask", "ItemResult", "solve_chunk", "run_chunk", "split_mode", "SPLIT_MODES"]

SPLIT_MODES = ("auto", "input", "relu")


@dataclass(frozen=True)
class Options:
    """Procedure settings (all recorded in the certificate's provenance).

    backend: ``auto`` (CROWN ∩ IBP everywhere, alpha-CROWN on undecided root boxes: first on the
    final rows only, then with the intermediate layers if its predicted cost fits in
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

    def rows_ub(
        self, lower: np.ndarray, upper: np.ndarray, extra: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """-> (sound residual upper bounds (B, R), slopes (B, R, Ds) or None, float32 and float64 error terms (B, R))."""
        raw, slopes = self.main.upper_with_slopes(self.net, lower, upper)
        if extra and self.root_extra is not None:
            raw = np.minimum(raw, self.root_extra.upper(self.net, lower, upper))
        res, inf32, arith = self.errors.residual_upper(raw, lower, upper)
        return res, slopes, inf32, arith


def _note_errors(it: _Item, inf32: np.ndarray, arith: np.ndarray) -> None:
    """Record the largest error terms added to this item's rows (inf32, arith: (R,) for one box)."""
    it.err_inference = max(it.err_inference, float(np.max(inf32[it.rows])))
    it.err_arith = max(it.err_arith, float(np.max(arith[it.rows])))


def _item_bound(res_ub: np.ndarray, rows: np.ndarray) -> tuple[float, int]:
    vals = res_ub[rows]
    k = int(np.argmax(vals))
    v = float(vals[k])
    return (math.inf if math.isnan(v) else v), int(rows[k])


def _split_scores(slopes: np.ndarray | None, row: int, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    width = upper - lower
    if slopes is None:
        return width.copy()
    return np.abs(slopes[row]) * width + 1e-12 * width


def solve_chunk(task: ChunkTask, lower_chunk: np.ndarray, upper_chunk: np.ndarray, box_offset: int = 0) -> list[ItemResult]:
    """Certify every constraint of ``task`` on the root boxes ``[lower_chunk[i], upper_chunk[i]]`` (each (B, Ds)).

    ``box_offset``: global index of the chunk's first box (for seeds and reports).
    -> one `ItemResult` per (box, constraint), box-major.
    """
    opts = task.options
    net = task.net
    margin = decision_margin(opts.margin, task.net.thresholds)  # + room for rounding residual + threshold
    lower_chunk = np.asarray(lower_chunk, dtype=np.float64)
    upper_chunk = np.asarray(upper_chunk, dtype=np.float64)
    nb = lower_chunk.shape[0]
    n_con = len(net.constraint_rows)
    bounder = _Bounder(task)
    _warm_imports(net, opts)
    t_start = time.perf_counter()
    deadline = t_start + max(0.0, float(opts.time_budget))
    items: list[_Item] = []
    for b in range(nb):
        for c in range(n_con):
            start, stop = net.constraint_rows[c]
            items.append(_Item(box_offset + b, c, np.arange(start, stop), lower_chunk[b], upper_chunk[b]))

    # 1. bound every root box in one call
    t0 = time.perf_counter()
    res_ub, slopes, inf32, arith = bounder.rows_ub(lower_chunk, upper_chunk)
    per_box_bound = (time.perf_counter() - t0) / max(1, nb)  # wall s per box of one batched bound call
    root_scores: dict[int, np.ndarray] = {}
    root_rows: dict[int, np.ndarray] = {}
    for i, it in enumerate(items):
        b = i // n_con
        it.root_ub, it.worst_row = _item_bound(res_ub[b], it.rows)
        it.root_method = bounder.main.name
        _note_errors(it, inf32[b], arith[b])
        it.root_by = f"root:{it.root_method}"
        root_rows[i] = res_ub[b][it.rows].copy()
        root_scores[i] = _split_scores(slopes[b] if slopes is not None else None, it.worst_row, it.root_lower, it.root_upper)
    stage_s: float | None = None
    for stage, ratio in bounder.root_stages:
        open_idx = [i for i, it in enumerate(items) if it.root_ub > -margin]
        if not open_idx:
            break
        if stage_s is not None and stage_s * ratio > opts.falsify_share * (deadline - time.perf_counter()):
            break  # the next stage's predicted cost does not fit in the budget: splitting gets the time
        boxes = sorted({i // n_con for i in open_idx})
        t_stage = time.perf_counter()
        extra_raw = stage.upper(net, lower_chunk[boxes], upper_chunk[boxes])
        extra_ub, inf32_x, arith_x = bounder.errors.residual_upper(extra_raw, lower_chunk[boxes], upper_chunk[boxes])
        stage_s = time.perf_counter() - t_stage
        pos = {b: k for k, b in enumerate(boxes)}
        for i in open_idx:
            ub, row = _item_bound(extra_ub[pos[i // n_con]], items[i].rows)
            root_rows[i] = np.minimum(root_rows[i], extra_ub[pos[i // n_con]][items[i].rows])
            _note_errors(items[i], inf32_x[pos[i // n_con]], arith_x[pos[i // n_con]])
            if ub < items[i].root_ub:
                items[i].root_ub, items[i].worst_row = ub, row
                items[i].root_method = f"{bounder.main.name}+{opts.escalation}"
                items[i].root_by = f"root:{items[i].root_method}"
    bound_time = time.perf_counter() - t0
    for it in items:
        it.bound_s = bound_time / max(1, len(items))
        if it.root_ub <= -margin:
            it.verdict = "HOLDS"
            it.holds = 1.0
            it.leaf_ubs.append(it.root_ub)
            it.leaves.append((it.root_lower, it.root_upper, "HOLDS", it.root_by))
            it.proofs.append(("", it.root_method, it.root_ub))
    open_idx = [i for i, it in enumerate(items) if it.verdict is None]

    # 2. falsify the undecided root boxes, within a share of the time left
    t0 = time.perf_counter()
    if open_idx:
        _root_falsify(task, items, open_idx, deadline)
    falsify_time = time.perf_counter() - t0
    for i in open_idx:
        items[i].falsify_s += falsify_time / len(open_idx)

    # 3. branch and bound
    t0 = time.perf_counter()
    open_idx = [i for i in open_idx if items[i].verdict is None]
    mode = split_mode(opts, net)
    if mode == "relu":
        if time.perf_counter() < deadline:  # its first pass bounds every target: no time, no pass
            _relu_bab_items(task, bounder, items, open_idx, deadline, root_rows)
    else:
        _branch_and_bound(task, bounder, items, open_idx, root_scores, deadline, root_rows, per_box_bound,
                          root_cutoff=mode == "input")
    split_time = time.perf_counter() - t0
    for i in open_idx:
        items[i].split_s += split_time / max(1, len(open_idx))

    out: list[ItemResult] = []
    for it in items:
        verdict = it.verdict or "UNKNOWN"
        if verdict == "VIOLATED":
            # the search stopped early, so the leaves do not partition the box: use the root bound
            upper = max(it.root_ub, it.cex_residual)
        else:
            # leaves (proved, unknown and still-open nodes) partition the root box: the best
            # proven bound is the largest leaf bound (never the root bound once split)
            upper = min(it.root_ub, max(it.leaf_ubs)) if it.leaf_ubs else it.root_ub
        if verdict == "HOLDS" and it.holds != 1.0:
            raise CertificationError(
                f"internal: box {it.box} constraint {it.constraint} HOLDS but its proved leaves cover {it.holds!r} of it"
            )
        if it.best_found > upper:
            raise CertificationError(
                f"internal: box {it.box} constraint {it.constraint}: a verified value {it.best_found!r} exceeds "
                f"the proven bound {upper!r}"
            )
        # open = neither proved nor a leaf in which a violating point was found
        unknown = max(0.0, 1.0 - it.holds - it.violated)
        out.append(
            ItemResult(
                box=it.box,
                constraint=it.constraint,
                verdict=verdict,
                upper=float(upper),
                worst_row=it.worst_row,
                cex_state=it.cex_state,
                cex_residual=float(it.cex_residual),
                cex_instance=it.cex_instance,
                holds=it.holds,
                violated=it.violated,
                unknown=unknown,
                leaves=it.leaves[: opts.region_cap],
                nodes=it.nodes,
                milp_calls=it.milp_calls,
                relu_domains=it.relu_domains,
                bound_s=it.bound_s,
                falsify_s=it.falsify_s,
                split_s=it.split_s,
                best_found=float(it.best_found),
                best_state=it.best_state,
                proofs=list(it.proofs) if verdict == "HOLDS" else [],
                err_inference=it.err_inference,
                err_arith=it.err_arith,
            )
        )
    return out


def _warm_imports(net: CompiledNet, opts: Options) -> None:
    """Import the MILP's cvxpy before the chunk's clock starts: a one-off cost (seconds on a loaded
    machine) that `certify` documents as not covered by the time budget, like the other first-call imports."""
    if opts.milp != "never" and net.relu_only and net.n_relu() <= 2048:
        try:
            import cvxpy  # noqa: F401
        except ImportError:  # pragma: no cover - reported by the MILP itself if it is needed
            pass


def run_chunk(args: tuple[Any, ...]) -> list[ItemResult]:
    """``run_chunk((task, lower_chunk, upper_chunk, box_offset))``: the one-argument form executors map over."""
    return solve_chunk(*args)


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


def _note_found(it: _Item, value: float, state: np.ndarray) -> None:
    if value > it.best_found:
        it.best_found = value
        it.best_state = np.asarray(state, dtype=np.float64).copy()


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


def _seed(seed: int, box: int, constraint: int, salt: int) -> int:
    return (int(seed) * 1_000_003 + box * 7919 + constraint * 104_729 + salt * 15_485_863) % (2**62)


def _branch_and_bound(
    task: ChunkTask,
    bounder: _Bounder,
    items: list[_Item],
    open_idx: list[int],
    root_scores: dict[int, np.ndarray],
    deadline: float,
    root_rows: dict[int, np.ndarray],
    per_box_bound: float,
    root_cutoff: bool = True,
) -> None:
    """Best-first input splitting until ``deadline``; no step starts that its cost estimate says cannot finish.

    ``per_box_bound``: measured wall seconds per box of the root bound call, the first estimate of a
    child's cost (bound + cheap falsification + pre-activation bounds for the MILP); later iterations
    use the measured cost per child of the previous one (MILP solves excluded, they have own limits).
    """
    opts = task.options
    net = task.net
    margin = decision_margin(opts.margin, task.net.thresholds)  # + room for rounding residual + threshold
    # pre-activation bounds for the MILP cost a few CROWN passes per batch: only for moderate nets
    use_milp = opts.milp != "never" and net.relu_only and net.n_relu() <= 2048
    clock = _Clock(deadline, per_box_bound)
    heap: list[_Node] = []
    seq = 0
    for i in open_idx:
        it = items[i]
        heapq.heappush(heap, _Node(-it.root_ub, seq, i, it.root_lower, it.root_upper, 0, it.root_ub, root_scores[i],
                                   root_rows.get(i)))
        seq += 1
    # MILP directly on small root problems, then a cutoff MILP on moderately small hard ones
    errors = bounder.errors
    if use_milp and heap:
        heap = _milp_nodes(task, items, heap, force=False, clock=clock, errors=errors)
    if use_milp and root_cutoff and heap and opts.milp_root_share > 0 and len(heap) <= opts.milp_root_max_boxes:
        heap = _milp_nodes(task, items, heap, force=False, clock=clock, cutoff=True,
                           max_unstable=opts.milp_root_unstable, share=opts.milp_root_share, errors=errors)
    child_cost = 3.0 * per_box_bound  # bound + falsify + pre-activation bounds, until measured

    def finalize(node: _Node, verdict: str, ub: float) -> None:
        it = items[node.item]
        frac = 0.5**node.depth
        it.leaf_ubs.append(ub)
        if verdict == "HOLDS":
            it.holds += frac
            it.proofs.append((node.path, bounder.main.name, ub))
        else:
            it.unknown_leaves += 1
        if len(it.leaves) < opts.region_cap:
            it.leaves.append((node.lower, node.upper, verdict, "input-split" if verdict == "HOLDS" else ""))

    while heap and time.perf_counter() < deadline:
        # size the batch so that bounding its children is predicted to end before the deadline
        max_pairs = min(max(1, opts.batch // 2), int(clock.left() / max(2.0 * child_cost, 1e-12)))
        if max_pairs < 1:
            break
        t_iter = time.perf_counter()
        milp_before = clock.milp_s
        batch: list[_Node] = []
        while heap and len(batch) < max_pairs:
            node = heapq.heappop(heap)
            it = items[node.item]
            if it.verdict is not None:
                continue
            if node.depth >= opts.max_depth or it.nodes >= opts.max_nodes:
                finalize(node, "UNKNOWN", node.ub)
                continue
            batch.append(node)
        if not batch:
            break
        # bisect each node along its best-scored dimension
        kids_lo, kids_hi, parents = [], [], []
        kid_paths: list[str] = []
        for node in batch:
            score = node.score if node.score is not None else node.upper - node.lower
            d = int(np.argmax(score))
            if not node.upper[d] > node.lower[d]:
                finalize(node, "UNKNOWN", node.ub)  # a point: nothing left to split
                continue
            mid = 0.5 * (node.lower[d] + node.upper[d])
            lo2, hi1 = node.lower.copy(), node.upper.copy()
            hi1[d] = mid
            lo2[d] = mid
            kids_lo += [node.lower, lo2]
            kids_hi += [hi1, node.upper]
            parents += [node, node]
            prefix = f"{node.path}," if node.path else ""
            kid_paths += [f"{prefix}{d}:0", f"{prefix}{d}:1"]
            items[node.item].nodes += 2
        if not parents:
            continue
        lo_arr, hi_arr = np.stack(kids_lo), np.stack(kids_hi)
        res_ub, slopes, inf32, arith = bounder.rows_ub(lo_arr, hi_arr)
        undecided: list[_Node] = []
        for k, parent in enumerate(parents):
            it = items[parent.item]
            _note_errors(it, inf32[k], arith[k])
            ub, row = _item_bound(res_ub[k], it.rows)
            ub = min(ub, parent.ub)  # the parent's bound is sound for the child as well
            rows_ub = res_ub[k][it.rows]
            if parent.row_ub is not None:
                rows_ub = np.minimum(rows_ub, parent.row_ub)
            child = _Node(-ub, seq, parent.item, lo_arr[k], hi_arr[k], parent.depth + 1, ub,
                          _split_scores(slopes[k] if slopes is not None else None, row, lo_arr[k], hi_arr[k]), rows_ub,
                          kid_paths[k])
            seq += 1
            if it.verdict is not None:
                continue
            if ub <= -margin:
                finalize(child, "HOLDS", ub)
            else:
                undecided.append(child)
        if undecided:
            found = _falsify(task, items, [n.item for n in undecided], [n.lower for n in undecided],
                             [n.upper for n in undecided], [0.5**n.depth for n in undecided],
                             restarts=2, steps=10, salt=seq)
            rest = [n for n, f in zip(undecided, found) if not f and items[n.item].verdict is None]
            if use_milp and rest:
                rest_heap = _milp_nodes(task, items, rest, force=opts.milp == "always", clock=clock, errors=errors)
                rest = rest_heap
            for n in rest:
                heapq.heappush(heap, n)
        spent = time.perf_counter() - t_iter - (clock.milp_s - milp_before)
        child_cost = max(spent, 0.0) / len(parents)
    # out of budget: every remaining open node is UNKNOWN (its parent bound stays a sound bound)
    for node in heap:
        if items[node.item].verdict is None:
            finalize(node, "UNKNOWN", node.ub)
    # an item whose every leaf was proved (no unknown leaf, none left open) HOLDS
    for i in open_idx:
        it = items[i]
        if it.verdict is None and it.unknown_leaves == 0 and it.leaf_ubs:
            it.verdict = "HOLDS"


class _Clock:
    """The chunk's deadline and the measured costs that decide whether a step may still start."""

    def __init__(self, deadline: float, per_box_bound: float) -> None:
        self.deadline = deadline
        self.per_box_bound = per_box_bound
        self.milp_s = 0.0  # wall seconds spent in MILP calls (build + solve)
        self.build_s = 0.0  # largest measured MILP build time (cvxpy model, not interruptible)

    def left(self) -> float:
        return self.deadline - time.perf_counter()


def _milp_nodes(
    task: ChunkTask,
    items: list[_Item],
    nodes: list[_Node],
    *,
    force: bool,
    clock: _Clock,
    cutoff: bool = False,
    max_unstable: int | None = None,
    share: float | None = None,
    errors: ErrorModel,
) -> list[_Node]:
    """Run the exact MILP on nodes with few unstable ReLUs; return the nodes still open.

    Each solve is limited to ``milp_time_limit`` and the time left before ``clock.deadline`` (with
    ``share``: that share of the time left, split evenly over the remaining candidate nodes). The
    model build is not interruptible, so a MILP starts only if twice the largest build time seen so
    far fits (and the pre-activation bounds only if their estimated cost does).
    ``cutoff``: decide "residual >= -margin somewhere?" instead of computing the maximum.
    """
    opts = task.options
    net = task.net
    margin = decision_margin(opts.margin, task.net.thresholds)  # + room for rounding residual + threshold
    limit_unstable = opts.milp_max_unstable if max_unstable is None else max_unstable
    live = [n for n in nodes if items[n.item].verdict is None]
    if not live:
        return []
    # pre-activation bounds cost a few bound passes per node (estimate: 3x the root cost per box)
    if clock.left() < 3.0 * clock.per_box_bound * len(live) + clock.build_s:
        heapq.heapify(live)
        return live
    live_lo, live_hi = np.stack([n.lower for n in live]), np.stack([n.upper for n in live])
    pre = preactivation_bounds(net, live_lo, live_hi)
    pre = errors.widen_preactivations(pre, live_lo, live_hi)  # big-M constants must contain the exact values
    unstable = count_unstable(pre, net)
    candidates = sum(1 for k in range(len(live)) if force or unstable[k] <= limit_unstable)
    keep: list[_Node] = []
    for k, node in enumerate(live):
        it = items[node.item]
        if it.verdict is not None:
            continue
        left = clock.left()
        if not (force or unstable[k] <= limit_unstable) or left <= 2.0 * clock.build_s:
            keep.append(node)
            continue
        time_limit = min(opts.milp_time_limit, left) if share is None else share * left / max(1, candidates)
        candidates -= 1
        # rows already proved on this node need no MILP; solve the open ones, worst first
        row_ub = node.row_ub if node.row_ub is not None else np.full(it.rows.size, np.inf)
        order = np.argsort(-row_ub)
        open_rows = it.rows[order][row_ub[order] > -margin]
        cut = None
        if cutoff:
            # the cutoff must leave room for the error budget added to the MILP's bound below
            _, inf32_n, arith_n = errors.residual_upper(np.zeros((1, net.out_dim)), node.lower[None], node.upper[None])
            budget = float(np.max((inf32_n + arith_n)[0, open_rows]))
            cut = _raw_cutoffs(net, open_rows, margin + 2.0 * budget) if math.isfinite(budget) else None
        t_m = time.perf_counter()
        res = milp_max_rows(
            net,
            open_rows,
            node.lower,
            node.upper,
            [(lb[k], ub[k]) for lb, ub in pre],
            time_limit=time_limit,
            stop_above=_raw_zero_crossing(net, open_rows),
            cutoff=cut,
        )
        clock.milp_s += time.perf_counter() - t_m
        clock.build_s = max(clock.build_s, res.build_s)
        it.milp_calls += 1
        # candidate violation from the incumbent: verify through the plain models
        if res.state is not None:
            real = verify_states(task.models, task.constraints[it.constraint], res.state[None, :])[0]
            kk = int(np.argmax(real))
            if float(real[kk]) > 0.0:
                it.verdict = "VIOLATED"
                it.cex_state = res.state.copy()
                it.cex_residual = float(real[kk])
                it.cex_instance = kk
                it.violated = 0.5**node.depth
                it.leaves.append((node.lower, node.upper, "VIOLATED", ""))
                _note_found(it, float(real[kk]), res.state)
                continue
            _note_found(it, float(np.max(real)), res.state)
        raw_rows = _scatter_rows(net, open_rows, res.upper)
        milp_all, inf32_m, arith_m = errors.residual_upper(raw_rows[None], node.lower[None], node.upper[None])
        milp_res = milp_all[0]
        _note_errors(it, np.where(np.isfinite(inf32_m[0]), inf32_m[0], 0.0), np.where(np.isfinite(arith_m[0]), arith_m[0], 0.0))
        new_rows = row_ub.copy()
        open_set = set(open_rows.tolist())
        for j, r in enumerate(it.rows.tolist()):
            if r in open_set:
                new_rows[j] = min(new_rows[j], float(milp_res[r]))
        ub = min(float(np.max(new_rows)), node.ub)
        node.row_ub = new_rows
        if res.exact and ub <= -margin:
            frac = 0.5**node.depth
            it.holds += frac
            it.leaf_ubs.append(ub)
            it.proofs.append((node.path, "milp-cutoff" if cut is not None else "milp", ub))
            if len(it.leaves) < opts.region_cap:
                it.leaves.append((node.lower, node.upper, "HOLDS", "cutoff-milp" if cutoff else "milp"))
            continue
        node.ub = ub
        node.priority = -ub
        keep.append(node)
    heapq.heapify(keep)
    return keep


def _scatter_rows(net: CompiledNet, rows: np.ndarray, values: np.ndarray) -> np.ndarray:
    full = np.full(net.out_dim, np.inf)
    full[rows] = values
    return full


def _raw_cutoffs(net: CompiledNet, rows: np.ndarray, margin: float) -> np.ndarray | None:
    """Per-row raw values whose MILP infeasibility proves residual <= -margin (None if a row has none).

    The target residual is -margin - 1e-8 (1 + margin), pulled back through the monotone post-map;
    the MILP's reported bound (cutoff + 1e-9 slack) then maps below -margin.
    """
    target = -margin - 1e-8 * (1.0 + margin)
    out = np.empty(rows.size)
    for i, r in enumerate(rows.tolist()):
        kind = int(net.post_kind[r])
        if kind == 0:
            raw = target
        else:
            q = (target - float(net.post_offset[r])) / float(net.post_scale[r])
            if kind == ACT_SIGMOID and 0.0 < q < 1.0:
                raw = math.log(q) - math.log1p(-q)
            elif kind == ACT_TANH and -1.0 < q < 1.0:
                raw = math.atanh(q)
            else:
                return None  # the residual cannot reach the target, or always does: no useful cutoff
        out[i] = raw - 4e-9 * (1.0 + abs(raw))
    return out


def _raw_zero_crossing(net: CompiledNet, rows: np.ndarray) -> float | None:
    """Stop the MILP's row loop early once an incumbent has a positive residual (only for plain rows)."""
    if np.all(net.post_kind[rows] == 0):
        return 0.0
    return None


# ---- ReLU-split branch and bound (bab.py) hook ---------------------------------------------------


def split_mode(opts: Options, net: CompiledNet) -> str:
    """The splitting method `solve_chunk` uses after the root bounds: ``input``, ``input-nocut`` or ``relu``.

    ``input-nocut``: input splitting without the root cutoff MILP (tiny input dims, where bisection
    with smart branching decides quickly and the cutoff MILP would take most of the budget).
    """
    if opts.split == "input":
        return "input"
    relu_ok = net.relu_only and net.n_relu() > 0
    if opts.split == "relu":
        return "relu" if relu_ok else "input"
    if opts.split != "auto":
        raise CertificationError(f"split must be one of {', '.join(SPLIT_MODES)}, got {opts.split!r}")
    # measured on bench_certify_hard (2-D and 4-D inputs too): ReLU BaB decided 16/16 of the low-dim
    # queries, input splitting without the cutoff MILP 15/16 and slower, so ReLU BaB comes first
    if relu_ok and net.n_relu() <= opts.relu_bab_max_relus:
        return "relu"
    if net.in_dim <= opts.input_split_max_dim:
        return "input-nocut"
    return "input"


def _relu_bab_items(
    task: ChunkTask, bounder: _Bounder, items: list[_Item], open_idx: list[int], deadline: float,
    root_rows: dict[int, np.ndarray],
) -> None:
    """ReLU-split BaB (`bab.relu_bab`) on every open row of every open item, until ``deadline``.

    One target per (item, row) whose root bound is not yet <= -margin; an item HOLDS when all its
    targets close (its root box is then one HOLDS leaf, closed_by ``relu-bab``). Candidate
    violations are re-verified through the plain models; the first real one makes the item VIOLATED.
    """
    opts = task.options
    margin = decision_margin(opts.margin, task.net.thresholds)  # + room for rounding residual + threshold
    targets: list[BabTarget] = []
    for i in open_idx:
        it = items[i]
        rows_ub = root_rows.get(i)
        for j, r in enumerate(it.rows.tolist()):
            ub = float(rows_ub[j]) if rows_ub is not None else it.root_ub
            if not ub <= -margin:
                targets.append(BabTarget(it.root_lower, it.root_upper, int(r), i, ub if math.isfinite(ub) else math.inf))
    if not targets:
        return
    # float error terms of each target's root box (every BaB subdomain lies in it)
    box_of = sorted({tg.group for tg in targets})
    k_of = {i: k for k, i in enumerate(box_of)}
    raw_sh, res_sh = bounder.errors.shift_terms(np.stack([items[i].root_lower for i in box_of]),
                                               np.stack([items[i].root_upper for i in box_of]))
    error_terms = (np.array([raw_sh[k_of[tg.group], tg.row] for tg in targets]),
                   np.array([res_sh[k_of[tg.group], tg.row] for tg in targets]))

    def violates(i: int, x: np.ndarray, frac: float, lower: np.ndarray, upper: np.ndarray) -> bool:
        it = items[i]
        if it.verdict is not None:
            return it.verdict == "VIOLATED"
        real = verify_states(task.models, task.constraints[it.constraint], x[None, :])[0]
        k = int(np.argmax(real))
        _note_found(it, float(real[k]), x)
        if float(real[k]) > 0.0:
            it.verdict = "VIOLATED"
            it.cex_state = x.copy()
            it.cex_residual = float(real[k])
            it.cex_instance = k
            it.violated = frac
            it.leaves.append((lower, upper, "VIOLATED", ""))
            return True
        return False

    def on_candidate(t: int, x: np.ndarray) -> bool:
        tg = targets[t]
        return violates(tg.group, x, 0.0, tg.lower, tg.upper)

    def falsify(ts: list[int], lowers: np.ndarray, uppers: np.ndarray) -> list[bool]:
        idx = [targets[t].group for t in ts]
        fresh = [k for k, i in enumerate(idx) if items[i].verdict is None]
        if not fresh:
            return [items[i].verdict == "VIOLATED" for i in idx]
        _falsify(task, items, [idx[k] for k in fresh], [lowers[k] for k in fresh], [uppers[k] for k in fresh],
                 [0.0] * len(fresh), restarts=2, steps=10, salt=len(targets) + int(time.perf_counter() * 1e3) % 997)
        return [items[i].verdict == "VIOLATED" for i in idx]

    results = relu_bab(task.net, targets, deadline, margin=margin, on_candidate=on_candidate, falsify=falsify,
                       error_terms=error_terms)
    by_item: dict[int, list[tuple[BabTarget, BabResult]]] = {}
    for tg, res in zip(targets, results):
        by_item.setdefault(tg.group, []).append((tg, res))
    for i, pairs in by_item.items():
        it = items[i]
        it.relu_domains += sum(r.domains for _, r in pairs)
        it.nodes += sum(r.domains for _, r in pairs)
        if it.verdict is not None:
            continue
        # rows proved at the root keep their root bound; BaB's bounds are sound on the whole box
        worst = max(r.upper for _, r in pairs)
        if all(r.status == "HOLDS" for _, r in pairs):
            it.verdict = "HOLDS"
            it.holds = 1.0
            rows_ub = root_rows.get(i)
            proved_rows = [float(v) for v in rows_ub if v <= -margin] if rows_ub is not None else []
            it.leaf_ubs.append(max([worst, *proved_rows]))
            it.leaves.append((it.root_lower, it.root_upper, "HOLDS", "relu-bab"))
            it.proofs.append(("", "relu-bab", it.leaf_ubs[-1]))
        else:
            it.leaf_ubs.append(worst)
            it.unknown_leaves += 1
            it.leaves.append((it.root_lower, it.root_upper, "UNKNOWN", ""))
