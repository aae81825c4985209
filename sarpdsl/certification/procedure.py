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

This module is the driver and the ReLU-split items; the chunk's types, the sound bounder and
item falsification are in `sarpdsl.certification.chunk`, input splitting and its MILP leaves
in `sarpdsl.certification.input_split`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from sarpdsl.certification.bab import BabResult, BabTarget, relu_bab
from sarpdsl.certification.backend import Backend
from sarpdsl.certification.chunk import (
    SPLIT_MODES,
    ChunkTask,
    ItemResult,
    Options,
    _Bounder,
    _falsify,
    _Item,
    _item_bound,
    _note_errors,
    _note_found,
    _root_falsify,
)
from sarpdsl.certification.compiler import CompiledNet
from sarpdsl.certification.falsify import verify_states
from sarpdsl.certification.fperror import decision_margin
from sarpdsl.certification.input_split import _branch_and_bound, _split_scores
from sarpdsl.errors import CertificationError

__all__ = ["Options", "ChunkTask", "ItemResult", "solve_chunk", "run_chunk", "split_mode", "SPLIT_MODES"]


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
    dev_rows = bounder.device_rows  # (B, R) where the device-rounding bound was kept, or None
    for i, it in enumerate(items):
        b = i // n_con
        it.root_ub, it.worst_row = _item_bound(res_ub[b], it.rows)
        it.root_method = bounder.main.name + ("+device" if dev_rows is not None and dev_rows[b, it.worst_row] else "")
        _note_errors(it, inf32[b], arith[b])
        it.root_by = f"root:{it.root_method}"
        root_rows[i] = res_ub[b][it.rows].copy()
        root_scores[i] = _split_scores(slopes[b] if slopes is not None else None, it.worst_row, it.root_lower, it.root_upper)
    stage_box_s: float | None = None  # measured wall s per box of the previous stage
    for stage, ratio in bounder.root_stages:
        open_idx = [i for i, it in enumerate(items) if it.root_ub > -margin]
        if not open_idx:
            break
        boxes = sorted({i // n_con for i in open_idx})
        if stage_box_s is None:  # no measurement yet: predicted from the root pass's own cost
            per_box, share = per_box_bound * _stage_cost_over_root(stage, net), ESCALATION_SHARE
        else:  # the next stage: from the previous stage's measured cost
            per_box, share = stage_box_s * ratio, opts.falsify_share
        done = _escalate(bounder, stage, items, open_idx, boxes, root_rows, lower_chunk, upper_chunk, per_box, share, deadline)
        if done is None:
            break  # not even one box fits in the budget: splitting gets the time
        stage_box_s = done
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


ESCALATION_SHARE = 0.5  # the first root escalation stage may use this share of the time left


def _stage_cost_over_root(stage: Backend, net: CompiledNet) -> float:
    """Predicted per-box cost of a root escalation stage over the root bound pass (the stage's own
    estimate where it has one; 4 otherwise, about the library's alpha-CROWN on small nets)."""
    est = getattr(stage, "cost_over_crown", None)
    return float(est(net)) if callable(est) else 4.0


def _escalate(bounder: _Bounder, stage: Backend, items: list[_Item], open_idx: list[int], boxes: list[int],
              root_rows: dict[int, np.ndarray], lower_chunk: np.ndarray, upper_chunk: np.ndarray, per_box: float, share: float,
              deadline: float) -> float | None:
    """Tighten the open items' root bounds with ``stage`` on the root boxes ``boxes``, in slices that fit
    ``share`` of the time left at ``per_box`` predicted wall s per box (re-measured after every slice);
    the boxes left over keep their bounds (``root_rows``: each item's residual row bounds, tightened in place).
    -> measured wall s per box, or None if no slice fit."""
    n_con = len(bounder.net.constraint_rows)
    todo = list(boxes)
    measured: float | None = None
    while todo:
        est = per_box if measured is None else measured
        fit = len(todo) if est <= 0 else int(share * (deadline - time.perf_counter()) // est)
        if fit <= 0:
            break
        if measured is None:  # an unmeasured estimate may be off: start with a quarter of the boxes
            fit = min(fit, max(1, len(todo) // 4))
        part, todo = todo[:fit], todo[fit:]
        t_stage = time.perf_counter()
        extra_raw = stage.upper(bounder.net, lower_chunk[part], upper_chunk[part])
        extra_ub, inf32_x, arith_x = bounder.errors.residual_upper(extra_raw, lower_chunk[part], upper_chunk[part])
        measured = (time.perf_counter() - t_stage) / len(part)
        pos = {b: k for k, b in enumerate(part)}
        for i in open_idx:
            k = pos.get(i // n_con)
            if k is None:
                continue
            ub, row = _item_bound(extra_ub[k], items[i].rows)
            root_rows[i] = np.minimum(root_rows[i], extra_ub[k][items[i].rows])
            _note_errors(items[i], inf32_x[k], arith_x[k])
            if ub < items[i].root_ub:
                items[i].root_ub, items[i].worst_row = ub, row
                items[i].root_method = f"{bounder.main.name}+{bounder.opts.escalation}"
                items[i].root_by = f"root:{items[i].root_method}"
    return measured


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
