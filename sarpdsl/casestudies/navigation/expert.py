"""The expert that stands in for the paper's joystick: grid A* plus pure pursuit, with seeded noise.

Planning: A* (8-connected, octile heuristic) on a 0.1 m grid whose cells are blocked when their
centre is closer than ``PLAN_CLEARANCE`` = 0.4 m to a box (the robot radius 0.105 m, the 0.3 m
collision range and a little margin); stepping through a cell costs its length times
``1 + CLEARANCE_WEIGHT * max(0, PREFERRED_CLEARANCE - clearance) / PREFERRED_CLEARANCE``, which keeps
the path away from obstacles where there is room.

Tracking: pure pursuit on the path with a 0.6 m look-ahead: turn on the spot (v = 0) when the
look-ahead point is more than 90 deg off the heading, otherwise curvature ``2 sin(alpha) / L``.
The cruise speed scales with the front clearance (up to ``V_CRUISE`` = 1.0 m/s in the open, so the
demonstrations exceed 0.9 m/s where it is safe) and slows down near the goal. Gaussian noise
(``noise_v`` m/s, ``noise_w`` rad/s) from the collector's seeded RNG is added to every command,
and starts are jittered within the start set like the test tasks.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sarpdsl.casestudies.navigation.dataset import Dataset
from sarpdsl.casestudies.navigation.env import DT, MAX_STEPS, RANGE_MAX, V_MAX, W_MAX, BatchNav
from sarpdsl.casestudies.navigation.world import GRID_RESOLUTION, World
from sarpdsl.errors import DataError

__all__ = [
    "PLAN_CLEARANCE",
    "plan_path",
    "PurePursuit",
    "collect_expert",
    "rollout",
]

PLAN_CLEARANCE = 0.4  # m from a box to a planned cell centre
PREFERRED_CLEARANCE = 1.0  # m; closer cells cost more
CLEARANCE_WEIGHT = 3.0
PLAN_STRIDE = 2  # planning cell = PLAN_STRIDE x GRID_RESOLUTION = 0.1 m
LOOKAHEAD = 0.6  # m
V_CRUISE = 1.0  # m/s

_SQRT2 = math.sqrt(2.0)


def route_noise_field(shape: tuple[int, int], rng: np.random.Generator, sigma: float, cell: int = 10) -> np.ndarray:
    """(H, W) positive multiplicative cost field exp(sigma * n): n a standard normal field on a coarse
    grid of ``cell`` x ``cell`` planning cells (1 m at 0.1 m cells), bilinearly interpolated."""
    h, w = shape
    ch, cw = h // cell + 2, w // cell + 2
    coarse = rng.standard_normal((ch, cw))
    yi, xi = np.arange(h) / cell, np.arange(w) / cell
    y0, x0 = np.floor(yi).astype(int), np.floor(xi).astype(int)
    fy, fx = (yi - y0)[:, None], (xi - x0)[None, :]
    c00, c01 = coarse[y0][:, x0], coarse[y0][:, x0 + 1]
    c10, c11 = coarse[y0 + 1][:, x0], coarse[y0 + 1][:, x0 + 1]
    field = (1 - fy) * ((1 - fx) * c00 + fx * c01) + fy * ((1 - fx) * c10 + fx * c11)
    return np.exp(sigma * field)


def plan_path(
    world: World,
    start: Sequence[float],
    goal: Sequence[float],
    *,
    clearance_min: float | None = None,
    cost_field: np.ndarray | None = None,
) -> np.ndarray:
    """(K, 2) waypoints from ``start`` (x, y) to ``goal`` (x, y): A* on the inflated 0.1 m grid.

    ``clearance_min`` (default PLAN_CLEARANCE) blocks cells closer to a box; ``cost_field`` (H, W) of
    the planning grid multiplies every cell's cost (`route_noise_field`: varied routes). The first
    waypoint is the start and the last the goal. DataError if the start or the goal is not in free
    space or no path exists.
    """
    clearance = world.clearance_grid()[::PLAN_STRIDE, ::PLAN_STRIDE]
    h, w = clearance.shape
    step = GRID_RESOLUTION * PLAN_STRIDE
    free = clearance >= (PLAN_CLEARANCE if clearance_min is None else clearance_min)
    penalty = 1.0 + CLEARANCE_WEIGHT * np.clip(PREFERRED_CLEARANCE - clearance, 0.0, None) / PREFERRED_CLEARANCE
    if cost_field is not None:
        if cost_field.shape != penalty.shape:
            raise DataError(f"cost_field must have the planning grid's shape {penalty.shape}, got {cost_field.shape}")
        penalty = penalty * cost_field
    x0, _, y0, _ = world.bounds
    offset = -(x0 + 0.5 * GRID_RESOLUTION), -(y0 + 0.5 * GRID_RESOLUTION)

    def cell(p: Sequence[float]) -> tuple[int, int]:
        j = int(np.clip(round((p[0] + offset[0]) / step), 0, w - 1))
        i = int(np.clip(round((p[1] + offset[1]) / step), 0, h - 1))
        return i, j

    def nearest_free(c: tuple[int, int], what: str) -> tuple[int, int]:
        if free[c]:
            return c
        r = 3  # accept a free cell within 0.3 m (a jittered start next to the inflation border)
        sub = free[max(0, c[0] - r) : c[0] + r + 1, max(0, c[1] - r) : c[1] + r + 1]
        cand = np.argwhere(sub)
        if len(cand) == 0:
            raise DataError(f"the {what} {c} lies within {PLAN_CLEARANCE} m of an obstacle: no plan")
        base = np.array([max(0, c[0] - r), max(0, c[1] - r)])
        best = cand[np.argmin(((cand + base - np.array(c)) ** 2).sum(axis=1))] + base
        return int(best[0]), int(best[1])

    a, b = nearest_free(cell(start), "start"), nearest_free(cell(goal), "goal")
    free_l, pen_l = free.tolist(), penalty.tolist()
    g_cost = {a: 0.0}
    parent: dict[tuple[int, int], tuple[int, int]] = {}
    closed: set[tuple[int, int]] = set()

    def heuristic(c: tuple[int, int]) -> float:
        di, dj = abs(c[0] - b[0]), abs(c[1] - b[1])
        return (di + dj) + (_SQRT2 - 2.0) * min(di, dj)

    heap = [(heuristic(a), a)]
    moves = [(di, dj, _SQRT2 if di and dj else 1.0) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    while heap:
        _, c = heapq.heappop(heap)
        if c == b:
            break
        if c in closed:
            continue
        closed.add(c)
        gc = g_cost[c]
        for di, dj, length in moves:
            ni, nj = c[0] + di, c[1] + dj
            if not (0 <= ni < h and 0 <= nj < w) or not free_l[ni][nj]:
                continue
            if di and dj and not (free_l[c[0]][nj] and free_l[ni][c[1]]):
                continue  # no corner cutting past a blocked cell
            ng = gc + length * 0.5 * (pen_l[c[0]][c[1]] + pen_l[ni][nj])
            n = (ni, nj)
            if ng < g_cost.get(n, math.inf):
                g_cost[n] = ng
                parent[n] = c
                heapq.heappush(heap, (ng + heuristic(n), n))
    else:
        raise DataError(f"no collision-free path from {tuple(start)} to {tuple(goal)} in world {world.world_seed}")
    cells = [b]
    while cells[-1] != a:
        cells.append(parent[cells[-1]])
    cells.reverse()
    ij = np.array(cells, dtype=float)
    centre = (ij * PLAN_STRIDE + 0.5) * GRID_RESOLUTION  # (K, 2) rows (y, x) offsets from the floor corner
    pts = np.stack([x0 + centre[:, 1], y0 + centre[:, 0]], axis=1)
    return np.vstack([np.asarray(start, dtype=float)[:2], pts[1:-1], np.asarray(goal, dtype=float)[:2]])


class PurePursuit:
    """Tracks one planned path: ``act(pose (3,), ranges (10,)) -> (v, w)`` (noise-free)."""

    def __init__(self, path: np.ndarray, lookahead: float = LOOKAHEAD, v_cruise: float = V_CRUISE) -> None:
        if path.ndim != 2 or path.shape[1] != 2 or len(path) < 2:
            raise DataError(f"a path needs shape (K >= 2, 2), got {path.shape}")
        self.path, self.lookahead, self.v_cruise = path, lookahead, v_cruise
        self.index = 0  # progress along the path: the nearest waypoint never moves backwards

    def act(self, pose: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        p = self.path
        window = p[self.index : self.index + 30]
        self.index += int(np.argmin(np.hypot(*(window - pose[:2]).T)))
        ahead = p[self.index :]
        dist = np.hypot(*(ahead - pose[:2]).T)
        far = np.flatnonzero(dist >= self.lookahead)
        target = ahead[far[0]] if len(far) else p[-1]
        dx, dy = target - pose[:2]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        alpha = math.atan2(-s * dx + c * dy, c * dx + s * dy)
        to_goal = float(np.hypot(*(p[-1] - pose[:2])))
        if abs(alpha) > math.pi / 2:
            return np.array([0.0, math.copysign(W_MAX * 0.8, alpha)])
        front = float(np.min(ranges[3:7]))  # the four central rays (about +-30 deg)
        v = self.v_cruise * min(1.0, max(0.25, (front - 0.3) / 1.2)) * math.cos(alpha) ** 2
        v = min(v, 0.4 + 0.6 * to_goal)
        w = 2.0 * v * math.sin(alpha) / self.lookahead
        if abs(w) > W_MAX:  # keep the curvature, lower the speed
            v *= W_MAX / abs(w)
            w = math.copysign(W_MAX, w)
        return np.array([min(v, V_MAX), w])


def rollout(
    world: World,
    starts: np.ndarray,
    goals: np.ndarray,
    controllers: list[Any],
    *,
    rng: np.random.Generator | None = None,
    noise: tuple[float, float] = (0.0, 0.0),
    max_steps: int = MAX_STEPS,
    dt: float = DT,
    env_seed: int = 0,
    record: str = "executed",
) -> dict[str, Any]:
    """Run one controller per task in a `BatchNav` until every episode terminates or truncates.

    starts (E, 3), goals (E, 2); ``controllers[e].act(pose (3,), ranges (10,)) -> (v, w)``; Gaussian
    action noise with std ``noise`` = (v, w) drawn from ``rng`` is added to what is executed.
    ``record``: which action the data hold, ``"executed"`` (the noisy one) or ``"clean"`` (the
    controller's own noise-free action at the visited state, DART-style: the noise only moves the
    robot into states the clean controller would not visit, the labels stay the expert's).
    -> {"states" (N, 14), "actions" (N, 2) as recorded, "executed" (N, 2), "episode" (N,), "poses"
    (N, 3), "min_range" (N,) after each step, "reached" (E,), "collided" (E,) any ray < 0.3 m,
    "contact" (E,), "steps" (E,), "n_steps" total}.
    """
    if record not in ("executed", "clean"):
        raise DataError(f"record must be 'executed' or 'clean', got {record!r}")
    n = len(starts)
    rng = rng if rng is not None else np.random.default_rng(0)
    env = BatchNav(world, n, dt=dt, max_steps=max_steps, seed=env_seed)
    try:
        obs = env.reset(starts, goals)
        alive = np.ones(n, dtype=bool)
        reached, collided, contact = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
        steps = np.zeros(n, dtype=np.int64)
        rec: dict[str, list[np.ndarray]] = {k: [] for k in ("states", "actions", "executed", "episode", "poses",
                                                            "min_range")}
        lo, hi = np.array([0.0, -W_MAX]), np.array([V_MAX, W_MAX])
        while alive.any():
            clean = np.zeros((n, 2))
            for e in np.flatnonzero(alive):
                clean[e] = controllers[e].act(env.poses[e], env.true_ranges[e])
            clean = np.clip(clean, lo, hi)
            act = np.clip(clean + rng.normal(0.0, 1.0, size=(n, 2)) * np.asarray(noise), lo, hi)
            idx = np.flatnonzero(alive)
            rec["states"].append(obs[idx])
            rec["actions"].append((clean if record == "clean" else act)[idx].astype(np.float32))
            rec["executed"].append(act[idx].astype(np.float32))
            rec["episode"].append(idx)
            rec["poses"].append(env.poses[idx].copy())
            obs, _, term, trunc, info = env.step(act)
            rec["min_range"].append(info["min_range"][idx])
            reached[idx] |= info["goal_reached"][idx]
            collided[idx] |= info["collision"][idx]
            contact[idx] |= info["contact"][idx]
            steps[idx] += 1
            alive &= ~(term | trunc)
    finally:
        env.close()
    out: dict[str, Any] = {k: np.concatenate(v) for k, v in rec.items()}
    order = np.argsort(out["episode"], kind="stable")  # group samples by episode, time order kept
    out = {k: v[order] for k, v in out.items()}
    out.update(reached=reached, collided=collided, contact=contact, steps=steps, n_steps=int(steps.sum()))
    return out


def collect_expert(
    world: World,
    seed: int,
    n_starts: int = 2,
    n_goals: int = 6,
    n_traj: int = 5,
    *,
    noise_v: float = 0.05,
    noise_w: float = 0.15,
    route_sigma: float = 1.5,
    route_mode: str = "per_trajectory",
    record: str = "executed",
    clearance_min: float | None = None,
    start_jitter: float = 0.25,
    heading_jitter: float = 0.5,
    dt: float = DT,
    max_steps: int = 600,
) -> Dataset:
    """Expert demonstrations: every one of the first ``n_starts`` starts x ``n_goals`` goals, ``n_traj`` times.

    Each trajectory jitters its start (uniform, within ``start_jitter`` m and ``heading_jitter`` rad;
    goals exact), plans with `plan_path` on a route-noise field (``route_sigma``; 0 = one route per
    pair) and tracks with `PurePursuit` plus Gaussian action noise (``noise_v``, ``noise_w``), all from
    ``numpy.random.default_rng(seed)``; an episode is cut after ``max_steps`` (600 = 60 s).
    ``route_mode``: ``"per_trajectory"`` (every trajectory draws its own field: demonstrations from
    nearly the same state pass an obstacle on different sides) or ``"shared"`` (one field for the
    whole data set: the route still differs from the plain planner's, but it is a function of where
    the robot is and where the goal is, so the labels are consistent). ``record``: `rollout`'s
    ``"executed"`` (the noisy action is the label) or ``"clean"`` (DART-style: the noise moves the
    robot, the label is the expert's noise-free action at the visited state).
    -> Dataset with extra per-episode arrays ``reached``, ``collided``, ``contact``, ``steps`` (E,),
    ``starts`` (E, 3), ``goals`` (E, 2), ``start_index``, ``goal_index`` (E,) and per-sample
    ``min_range`` (N,) after each step and ``executed_actions`` (N, 2) (= ``actions`` unless
    ``record="clean"``).
    """
    if not (1 <= n_starts <= len(world.starts) and 1 <= n_goals <= len(world.goals) and n_traj >= 1):
        raise DataError(
            f"need 1 <= n_starts <= {len(world.starts)}, 1 <= n_goals <= {len(world.goals)}, n_traj >= 1; "
            f"got {n_starts}, {n_goals}, {n_traj}"
        )
    rng = np.random.default_rng(seed)
    grid_s, grid_g = np.meshgrid(np.arange(n_starts), np.arange(n_goals), indexing="ij")
    si, gi = np.repeat(grid_s.ravel(), n_traj), np.repeat(grid_g.ravel(), n_traj)
    starts = world.starts[si].copy()
    starts[:, :2] += rng.uniform(-start_jitter, start_jitter, size=(len(si), 2))
    starts[:, 2] += rng.uniform(-heading_jitter, heading_jitter, size=len(si))
    goals = world.goals[gi].copy()
    shape = world.clearance_grid()[::PLAN_STRIDE, ::PLAN_STRIDE].shape
    if route_mode not in ("per_trajectory", "shared"):
        raise DataError(f"route_mode must be 'per_trajectory' or 'shared', got {route_mode!r}")
    shared = route_noise_field(shape, rng, route_sigma) if route_sigma > 0 and route_mode == "shared" else None
    controllers = []
    for s, g in zip(starts, goals):
        field = shared if route_mode == "shared" else route_noise_field(shape, rng, route_sigma) if route_sigma > 0 else None
        controllers.append(PurePursuit(plan_path(world, s[:2], g, clearance_min=clearance_min, cost_field=field)))
    run = rollout(world, starts, goals, controllers, rng=rng, noise=(noise_v, noise_w), max_steps=max_steps, dt=dt,
                  record=record)
    per_episode = ("reached", "collided", "contact", "steps", "starts", "goals", "start_index", "goal_index")
    extra = {k: run[k] for k in ("reached", "collided", "contact", "steps", "min_range")}
    extra["executed_actions"] = run["executed"]
    extra.update(starts=starts, goals=goals, start_index=si, goal_index=gi)
    meta = {
        "collector": "expert (grid A* + pure pursuit)",
        "seed": seed,
        "world_seed": world.world_seed,
        "dt": dt,
        "max_steps": max_steps,
        "n_starts": n_starts,
        "n_goals": n_goals,
        "n_traj": n_traj,
        "noise": {"v": noise_v, "w": noise_w, "start_jitter": start_jitter, "heading_jitter": heading_jitter},
        "route_sigma": route_sigma,
        "route_mode": route_mode,
        "record": record,
        "clearance_min": PLAN_CLEARANCE if clearance_min is None else clearance_min,
        "per_episode": list(per_episode),
        "range_max": RANGE_MAX,
    }
    return Dataset(run["states"], run["actions"], run["episode"], run["poses"], run["n_steps"] * dt, extra, meta)
