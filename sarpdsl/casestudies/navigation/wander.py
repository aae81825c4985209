"""Reynolds-style wander data for the collision predictor: random roaming with imperfect avoidance.

Each of ``n_envs`` robots (a `BatchNav`) keeps a wander angle that random-walks every step; the
steering target sits on a circle of radius ``WANDER_RADIUS`` a distance ``WANDER_DISTANCE`` ahead,
offset by that angle, and the commanded turn rate is proportional to the target's bearing. The
cruise speed random-walks in [0.1, 1.0] m/s. Obstacle avoidance is deliberately imperfect, so that
collisions (a ray below 0.3 m) and contacts occur and the predictor sees positives: when the
central six rays see something closer than ``AVOID_RANGE`` the robot turns towards the more open
side and slows down, but only with a per-step probability drawn per episode from ``REACT_PROB``
(some episodes are careless); exploration noise is
added to every command so that (v, w) covers the action box.

An episode ends at contact (the robot is placed at a random free pose with a new random goal) or
after ``EPISODE_STEPS`` steps. Labels per sample t (state s_t, commanded a_t, next state s_t+1):
``collision_next`` (any true range at t+1 below 0.3 m), ``contact_next``, and
``collision_within_k`` (a collision at any of t+1 .. t+k in the same episode; ``k_known`` is
False where a negative label is uncertain: the episode ended before t+k without a contact (time
limit, goal reached by chance) or the data ended), and ``collision_hold_k`` (counterfactual: would
HOLDING a_t for k steps from s_t bring a ray below 0.3 m or contact at any of t+1 .. t+k?
`hold_collision`, kinematic, exact geometry). ``collision_within_k`` also depends on the wander
actions after a_t; ``collision_hold_k`` depends on a_t alone, so a predictor trained on it reads
the action more sharply (what repair needs for a gradient). It is always known.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from sarpdsl.casestudies.navigation.dataset import Dataset
from sarpdsl.casestudies.navigation.env import (
    COLLISION_RANGE,
    DT,
    ROBOT_RADIUS,
    V_MAX,
    W_MAX,
    BatchNav,
    RayCaster,
    unicycle_step,
)
from sarpdsl.casestudies.navigation.world import World, box_distances
from sarpdsl.errors import DataError

__all__ = ["collect_wander", "hold_collision", "WANDER_K"]

WANDER_RADIUS = 0.5  # m
WANDER_DISTANCE = 1.0  # m
WANDER_JITTER = 0.4  # rad per step (uniform +-)
AVOID_RANGE = 0.8  # m
REACT_PROB = (0.15, 0.9)  # per-step reaction probability, drawn uniformly per episode
EPISODE_STEPS = 600  # 60 s at 10 Hz
WANDER_K = 5  # default horizon of the within-k label (0.5 s at 10 Hz)


def collect_wander(
    world: World,
    seed: int,
    hours: float = 3.0,
    *,
    n_envs: int = 64,
    k: int = WANDER_K,
    noise_std: float = 0.0,
    dt: float = DT,
    hold_label: bool = False,
    progress: bool = False,
) -> Dataset:
    """About ``hours`` simulated hours of wander data (rounded up to whole batch steps of ``n_envs`` robots).

    All randomness from ``numpy.random.default_rng(seed)``. -> Dataset with per-sample extra arrays
    ``next_states`` (N, 14), ``collision_next``, ``contact_next``, ``collision_within_k``, ``k_known``,
    ``collision_hold_k`` (only with ``hold_label=True``; N,) bool and ``min_range_next`` (N,).
    ``progress`` prints a line per simulated quarter hour to stderr.
    """
    if hours <= 0 or n_envs < 1 or k < 1:
        raise DataError(f"need hours > 0, n_envs >= 1, k >= 1; got {hours}, {n_envs}, {k}")
    rng = np.random.default_rng(seed)
    n_batches = int(np.ceil(hours * 3600.0 / dt / n_envs))
    env = BatchNav(world, n_envs, noise_std=noise_std, dt=dt, max_steps=EPISODE_STEPS, seed=int(rng.integers(2**31)))
    n = n_envs
    cols: dict[str, list[np.ndarray]] = {
        k_: [] for k_ in ("states", "actions", "next", "coll", "contact", "minr", "done", "episode", "poses", "hold")
    }
    try:
        starts = world.random_free_poses(n, rng)
        goals = world.random_free_poses(n, rng)[:, :2]
        obs = env.reset(starts, goals)
        episode = np.arange(n)
        next_episode = n
        wander = rng.uniform(-0.5, 0.5, size=n)
        cruise = rng.uniform(0.2, 1.0, size=n)
        attentive = rng.uniform(*REACT_PROB, size=n)
        quarter = max(1, int(900.0 / dt / n))
        for b in range(n_batches):
            wander = np.clip(wander + rng.uniform(-WANDER_JITTER, WANDER_JITTER, size=n), -np.pi / 2, np.pi / 2)
            cruise = np.clip(cruise + rng.normal(0.0, 0.05, size=n), 0.1, V_MAX)
            bearing = np.arctan2(WANDER_RADIUS * np.sin(wander), WANDER_DISTANCE + WANDER_RADIUS * np.cos(wander))
            v, w = cruise.copy(), 2.0 * bearing
            ranges = env.true_ranges
            centre = ranges[:, 2:8]
            near = centre.min(axis=1) < AVOID_RANGE
            react = near & (rng.random(n) < attentive)
            side = np.sign(ranges[:, 5:].mean(axis=1) - ranges[:, :5].mean(axis=1))  # + : more room on the left
            side[side == 0] = 1.0
            w = np.where(react, side * W_MAX * 0.9, w)
            v = np.where(react, v * np.clip((centre.min(axis=1) - COLLISION_RANGE / 2) / AVOID_RANGE, 0.2, 1.0), v)
            v = np.clip(v + rng.normal(0.0, 0.1, size=n), 0.0, V_MAX)
            w = np.clip(w + rng.normal(0.0, 0.3, size=n), -W_MAX, W_MAX)
            act = np.stack([v, w], axis=1)
            cols["states"].append(obs)
            cols["actions"].append(act.astype(np.float32))
            cols["episode"].append(episode.copy())
            cols["poses"].append(env.poses.copy())
            if hold_label:
                cols["hold"].append(hold_collision(env.caster, env.poses, act, k, dt))
            obs, _, term, trunc, info = env.step(act)
            cols["next"].append(obs)
            cols["coll"].append(info["collision"])
            cols["contact"].append(info["contact"])
            cols["minr"].append(info["min_range"])
            done = term | trunc
            cols["done"].append(done)
            if done.any():
                idx = np.flatnonzero(done)
                new_starts = world.random_free_poses(len(idx), rng)
                new_goals = world.random_free_poses(len(idx), rng)[:, :2]
                obs = obs.copy()  # the recorded next states keep the pre-reset observation
                obs[idx] = env.reset_some(idx, new_starts, new_goals)
                episode[idx] = next_episode + np.arange(len(idx))
                next_episode += len(idx)
                wander[idx] = rng.uniform(-0.5, 0.5, size=len(idx))
                attentive[idx] = rng.uniform(*REACT_PROB, size=len(idx))
            if progress and (b + 1) % quarter == 0:
                print(f"wander: {(b + 1) * n * dt / 3600:.2f} of {hours:.2f} simulated hours", file=sys.stderr, flush=True)
    finally:
        env.close()
    stack = {k_: np.stack(v) for k_, v in cols.items() if v}  # (T, N, ...)
    within, known = _within_k(stack["coll"], stack["done"], stack["contact"], k)
    flat = {k_: v.swapaxes(0, 1).reshape(n * n_batches, *v.shape[2:]) for k_, v in stack.items()}  # robot-major
    within_f = within.swapaxes(0, 1).reshape(-1)
    known_f = known.swapaxes(0, 1).reshape(-1)
    extra: dict[str, Any] = {
        "next_states": flat["next"],
        "collision_next": flat["coll"],
        "contact_next": flat["contact"],
        "collision_within_k": within_f,
        "k_known": known_f,
        "min_range_next": flat["minr"],
    }
    if hold_label:
        extra["collision_hold_k"] = flat["hold"]
    n_samples = n * n_batches
    meta = {
        "collector": "wander (Reynolds-style, imperfect avoidance)",
        "seed": seed,
        "world_seed": world.world_seed,
        "dt": dt,
        "hours_requested": hours,
        "n_envs": n_envs,
        "k": k,
        "noise_std": noise_std,
        "n_episodes": int(next_episode),
        "n_contacts": int(flat["contact"].sum()),
        "positives": {
            "collision_next": float(flat["coll"].mean()),
            "collision_within_k": float(within_f.mean()),
            **({"collision_hold_k": float(flat["hold"].mean())} if hold_label else {}),
        },
        "per_episode": [],
        "constants": {
            "wander_radius": WANDER_RADIUS,
            "wander_distance": WANDER_DISTANCE,
            "wander_jitter": WANDER_JITTER,
            "avoid_range": AVOID_RANGE,
            "react_prob": REACT_PROB,
            "episode_steps": EPISODE_STEPS,
        },
    }
    return Dataset(flat["states"], flat["actions"], flat["episode"], flat["poses"], n_samples * dt, extra, meta)


def hold_collision(caster: RayCaster, poses: np.ndarray, actions: np.ndarray, k: int, dt: float = DT) -> np.ndarray:
    """(N,) bool: would holding actions (N, 2) from poses (N, 3) for k control periods bring a true range
    below COLLISION_RANGE (or the disc into contact) at any of steps 1..k? Kinematic, counterfactual."""
    n = len(poses)
    act = np.stack([np.clip(actions[:, 0], 0.0, V_MAX), np.clip(actions[:, 1], -W_MAX, W_MAX)], axis=1)
    out = np.zeros(n, dtype=bool)
    # a robot whose centre stays farther than 0.3 m from every box cannot read a range below 0.3 m:
    # only robots within 0.3 m + the distance they can travel need the rollout
    reach = COLLISION_RANGE + act[:, 0] * k * dt + 1e-6
    todo = np.flatnonzero(box_distances(caster.world, poses[:, :2]).min(axis=1) <= reach)
    if len(todo) == 0:
        return out
    seq = [poses[todo]]
    for _ in range(k):
        seq.append(unicycle_step(seq[-1], act[todo], dt))
    ahead = np.concatenate(seq[1:])  # (k m, 3), step-major
    clearance = box_distances(caster.world, ahead[:, :2]).min(axis=1)
    ranges = caster.cast(ahead, inside=clearance < 0)
    hit = (ranges.min(axis=1) < COLLISION_RANGE) | (clearance < ROBOT_RADIUS)
    out[todo] = hit.reshape(k, len(todo)).any(axis=0)
    return out


def _within_k(coll: np.ndarray, done: np.ndarray, contact: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, N) bool arrays: a collision at any of steps t .. t+k-1 of the same episode, and whether it is known.

    coll[t], contact[t] are the flags after step t (i.e. at t+1 for the sample taken before step t);
    done[t] ends the episode after step t. The window is unknown (unless already positive) when it runs
    past the end of the data or past an episode end that was not a contact (time limit, goal reached).
    """
    within = np.zeros_like(coll)
    known = np.ones_like(coll)
    alive = np.ones_like(coll)
    open_end = done & ~contact
    for j in range(k):
        within |= alive & _shifted(coll, j)
        beyond = np.zeros_like(coll)
        beyond[len(coll) - j :] = True
        known &= ~(alive & beyond)
        if j < k - 1:
            known &= ~(alive & _shifted(open_end, j))
        alive &= ~_shifted(done, j)
    return within, known | within


def _shifted(a: np.ndarray, j: int) -> np.ndarray:
    """out[t] = a[t + j] along axis 0 (False past the end)."""
    out = np.zeros_like(a)
    out[: len(a) - j] = a[j:]
    return out
