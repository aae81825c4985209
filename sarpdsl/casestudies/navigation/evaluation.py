"""Closed-loop evaluation of a navigation policy: batched rollouts on test tasks, the Table I row
(GR, E, ST_h, stalls, min-scan and velocity digests) and the on-policy repair states.

State layout (`sarpdsl.casestudies.navigation.env`): s = [x_g, y_g, d_g, phi_g, r_1 .. r_10], (14,).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.navigation.env import COLLISION_RANGE, N_RAYS, OBS_DIM, V_MAX, BatchNav
from sarpdsl.casestudies.navigation.settings import TRAIN_TASK_SEED, NavSettings

__all__ = ["COLLISION_DISTANCE", "STATE_DIM", "GOAL_SLICE", "RAY_SLICE", "STALL_WINDOW", "STALL_DISTANCE", "rollout",
           "onpolicy_states", "stalled_robots", "table_row", "evaluate_policy"]

COLLISION_DISTANCE = COLLISION_RANGE  # m: the paper's evaluation collision, any ray below this
STATE_DIM = OBS_DIM
GOAL_SLICE = slice(0, 4)  # x_g, y_g, d_g, phi_g
RAY_SLICE = slice(4, 4 + N_RAYS)  # r_1 .. r_10



@torch.no_grad()
def _act(policy: nn.Module, obs: np.ndarray) -> np.ndarray:
    p0 = next(iter(policy.parameters()))
    return policy(torch.from_numpy(np.asarray(obs, dtype=np.float32)).to(p0.dtype)).double().numpy()


def rollout(world: Any, policy: nn.Module, starts: np.ndarray, goals: np.ndarray, *, max_steps: int,
            noise_std: float, seed: int) -> dict[str, Any]:
    """Run ``policy`` from starts (n, 3) to goals (n, 2) in a `BatchNav` (all n robots at once).

    An episode ends when its goal is reached, on contact with the geometry, or after ``max_steps``.
    -> per-sample arrays over the active (robot, step) pairs, in robot-major order: ``states``
    (M, 14) the states the policy acted on, ``actions`` (M, 2) its raw output, ``min_range`` (M,)
    the true smallest ray after the step, ``collision`` / ``contact`` (M,) bool, ``robot`` (M,);
    per-robot ``paths`` (list of (T_i + 1, 2)), ``reached``, ``contact_end``, ``steps`` (n,).
    """
    n = starts.shape[0]
    env = BatchNav(world, n, noise_std=noise_std, max_steps=max_steps, seed=seed)
    try:
        obs = env.reset(starts, goals)
        active = np.ones(n, dtype=bool)
        reached = np.zeros(n, dtype=bool)
        contact_end = np.zeros(n, dtype=bool)
        steps = np.zeros(n, dtype=np.int64)
        rec: dict[str, list[np.ndarray]] = {k: [] for k in ("states", "actions", "min_range", "collision", "contact",
                                                            "robot", "t")}
        poses = [env.poses[:, :2].copy()]
        for t in range(max_steps):
            a = _act(policy, obs)
            obs_next, _r, term, trunc, info = env.step(a)
            idx = np.flatnonzero(active)
            rec["states"].append(obs[idx])
            rec["actions"].append(a[idx])
            rec["min_range"].append(info["min_range"][idx])
            rec["collision"].append(info["collision"][idx])
            rec["contact"].append(info["contact"][idx])
            rec["robot"].append(idx)
            rec["t"].append(np.full(idx.size, t))
            poses.append(np.where(active[:, None], info["pose"][:, :2], np.nan))
            steps[idx] += 1
            reached[idx] = info["goal_reached"][idx]
            contact_end[idx] = info["contact"][idx] & ~info["goal_reached"][idx]
            active &= ~(term | trunc)
            obs = obs_next
            if not active.any():
                break
    finally:
        env.close()
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rec.items()}
    order = np.lexsort((cat["t"], cat["robot"]))
    out: dict[str, Any] = {k: v[order] for k, v in cat.items()}
    traj = np.stack(poses, axis=1)  # (n, T + 1, 2), NaN after the end
    out["paths"] = [traj[i, : steps[i] + 1] for i in range(n)]
    out["reached"], out["contact_end"], out["steps"] = reached, contact_end, steps
    return out


def onpolicy_states(world: Any, policy: nn.Module, settings: NavSettings, seed: int) -> tuple[np.ndarray, dict[str, Any]]:
    """States (M, 14) the policy visits in closed loop on ``settings.onpolicy_tasks`` *training*
    tasks, drawn from the start and goal sets with seed ``TRAIN_TASK_SEED + seed`` (run_demo refuses
    an evaluation seed equal to it). -> (states, digest of those rollouts)."""
    tseed = TRAIN_TASK_SEED + seed
    tasks = world.sample_tasks(settings.onpolicy_tasks, tseed)
    roll = rollout(world, policy, tasks["starts"], tasks["goals"], max_steps=settings.max_steps,
                   noise_std=settings.eval_noise_std, seed=tseed)
    row = table_row(roll, 0.0)
    # a state that already reads a ray below the collision distance violates the constraint whatever
    # the action (the label looks at t+1..t+k): such states cannot be repaired and are left out
    states = roll["states"]
    ok = states[:, RAY_SLICE].min(axis=1) >= COLLISION_DISTANCE
    return states[ok], {"tasks": settings.onpolicy_tasks, "task_seed": tseed, "states_visited": int(states.shape[0]),
                        "states_used": int(ok.sum()), "GR": row["GR"], "E": row["E"],
                        "rule": f"visited states whose smallest ray reads >= {COLLISION_DISTANCE} m"}


def _quantiles(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {q: None for q in ("min", "p01", "p05", "p50", "p95", "max", "mean")}
    qs = np.quantile(x, [0.0, 0.01, 0.05, 0.5, 0.95, 1.0])
    return {"min": float(qs[0]), "p01": float(qs[1]), "p05": float(qs[2]), "p50": float(qs[3]), "p95": float(qs[4]),
            "max": float(qs[5]), "mean": float(x.mean())}


STALL_WINDOW = 100  # control steps (10 s)
STALL_DISTANCE = 0.05  # m


def stalled_robots(roll: dict[str, Any]) -> np.ndarray:
    """(n,) bool: the robot timed out (no goal, no contact) and moved less than `STALL_DISTANCE` m
    over its last `STALL_WINDOW` steps (it stands still; the other timeouts keep moving, e.g. circle)."""
    timeout = ~roll["reached"] & ~roll["contact_end"]
    out = np.zeros(len(timeout), dtype=bool)
    for i in np.flatnonzero(timeout):
        path = roll["paths"][i]
        if len(path) > STALL_WINDOW:
            out[i] = float(np.max(np.linalg.norm(path[-STALL_WINDOW:] - path[-1], axis=1))) < STALL_DISTANCE
    return out


def _last_states(roll: dict[str, Any], robots: np.ndarray) -> np.ndarray:
    return np.stack([roll["states"][np.flatnonzero(roll["robot"] == i)[-1]] for i in robots]) if robots.size else \
        np.zeros((0, STATE_DIM))


def table_row(roll: dict[str, Any], st_hours: float, reference: nn.Module | None = None) -> dict[str, Any]:
    """The Table I analogue of one policy: GR, E (%), ST_h, plus counts and velocity / min-scan digests.

    ``reference`` (the original policy): for the robots that stall, whether it would command
    v >= 0.1 m/s at the stalled state (the stop is the repair's) or not (the original stops there too).
    """
    n = len(roll["reached"])
    m = int(roll["collision"].size)
    v = np.clip(roll["actions"][:, 0], 0.0, V_MAX) if m else np.zeros(0)
    stalled = stalled_robots(roll) if n else np.zeros(0, dtype=bool)
    stall: dict[str, Any] = {"stalled_pct": 100.0 * float(np.mean(stalled)) if n else None,
                             "rule": f"timed out and moved < {STALL_DISTANCE} m over the last {STALL_WINDOW} steps"}
    if reference is not None and n:
        last = _last_states(roll, np.flatnonzero(stalled))
        ref_v = _act(reference, last)[:, 0] if last.shape[0] else np.zeros(0)
        stall["stalled_where_original_moves_pct"] = 100.0 * float(np.sum(ref_v >= 0.1)) / n
    return {
        "GR": 100.0 * float(np.mean(roll["reached"])) if n else None,
        "E": 100.0 * float(np.mean(~roll["collision"])) if m else None,
        "ST_h": st_hours,
        "n_trajectories": n,
        "n_samples": m,
        "contact_pct": 100.0 * float(np.mean(roll["contact"])) if m else None,
        "ended_in_contact_pct": 100.0 * float(np.mean(roll["contact_end"])) if n else None,
        "timeout_pct": 100.0 * float(np.mean(~roll["reached"] & ~roll["contact_end"])) if n else None,
        "trajectories_without_collision_pct": 100.0 * float(np.mean([
            not np.any(roll["collision"][roll["robot"] == i]) for i in range(n)])) if n else None,
        "stall": stall,
        "mean_steps": float(np.mean(roll["steps"])) if n else None,
        "v_max": float(v.max()) if m else None,
        "v_mean": float(v.mean()) if m else None,
        "pct_samples_v_gt_0.9": 100.0 * float(np.mean(roll["actions"][:, 0] > 0.9)) if m else None,
        "min_scan": _quantiles(roll["min_range"]),
        "v": _quantiles(v),
    }


def evaluate_policy(world: Any, policy: nn.Module, tasks: dict[str, np.ndarray], settings: NavSettings, st_hours: float,
                    seed: int, reference: nn.Module | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Closed-loop evaluation on the test tasks (``reference``: see `table_row`).
    -> (table row, arrays for the report and certification)."""
    roll = rollout(world, policy, tasks["starts"], tasks["goals"], max_steps=settings.max_steps,
                   noise_std=settings.eval_noise_std, seed=seed)
    row = table_row(roll, st_hours, reference)
    arrays = {
        "paths": roll["paths"],
        "reached": roll["reached"],
        "collided": np.array([bool(np.any(roll["collision"][roll["robot"] == i])) for i in range(len(roll["reached"]))]),
        "min_scan": roll["min_range"],
        "v": np.clip(roll["actions"][:, 0], 0.0, V_MAX) if roll["actions"].size else np.zeros(0),
        "states": roll["states"],
    }
    return row, arrays
