"""Best-first branch and bound over the input dimensions, closed by the exact MILP on small nodes.

`_branch_and_bound` bisects the dimension with the largest |CROWN slope| x width, bounds all open
nodes of a chunk in one batch, falsifies the children cheaply, and hands nodes whose number of
unstable ReLUs is small (or that reach the depth limit) to `_milp_nodes` (ReLU networks only).
A node at depth d covers 2^-d of its root box's volume. Shapes: node boxes are (Ds,) float64.
"""

from __future__ import annotations

import heapq
import math
import time

import numpy as np

from sarpdsl.certification.backend import preactivation_bounds
from sarpdsl.certification.chunk import (
    ChunkTask,
    _Bounder,
    _Clock,
    _falsify,
    _Item,
    _item_bound,
    _Node,
    _note_errors,
    _note_found,
)
from sarpdsl.certification.compiler import ACT_SIGMOID, ACT_TANH, CompiledNet
from sarpdsl.certification.falsify import verify_states
from sarpdsl.certification.fperror import ErrorModel, decision_margin
from sarpdsl.certification.milp import count_unstable, milp_max_rows


def _split_scores(slopes: np.ndarray | None, row: int, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    width = upper - lower
    if slopes is None:
        return width.copy()
    return np.abs(slopes[row]) * width + 1e-12 * width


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
