"""Navigation environment speed (issue 11, item 8, env half) and the data collectors' simulated time.

Measures, on the canonical world (world_seed 0), with random actions drawn uniformly from the action
box and finished episodes reset to new tasks from the start/goal sets (the resets are timed too):

* ``batched``: `BatchNav` kinematic env steps/s for several batch sizes, rays from pybullet's
  ``rayTestBatch`` (the default) and from the exact numpy ray caster;
* ``single``: the gymnasium `NavEnv` (one robot per step), kinematic and pybullet dynamics;
* ``vector``: the gymnasium vector env `NavVecEnv` (``gym.make_vec``, 64 robots, same-step autoreset);
* ``collectors``: `collect_expert` (2 starts x 6 goals x 5 trajectories) and `collect_wander`
  (3 simulated hours): wall/CPU seconds and simulated time (the paper's ST column);
* ``bc_check`` (``--bc-check``): a quick 2 x 256 BC policy trained on the expert data with and
  without route noise and run on 200 tasks (why the expert's routes vary: without it BC does not
  collide). In-sample for the world and the data seed; the task seed is ``--eval-seed``.

Every entry records wall and CPU seconds; the report records the load average before and after
(os.getloadavg) so contention on the shared machine is visible. Target: >= 5,000 kinematic env
steps/s on 2 cores (batched).

    .venv/bin/python benchmarks/bench_nav_env.py [--seconds 3] [--seed 0] [--skip-collectors] [--bc-check]

Writes benchmarks/results/bench_nav_env.json (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results" / "bench_nav_env.json"


def _log(msg: str) -> None:
    print(f"[bench_nav_env {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _batched(world: Any, n_envs: int, rays: str, seconds: float, seed: int) -> dict[str, Any]:
    from sarpdsl.casestudies.navigation.env import BatchNav

    rng = np.random.default_rng(seed)
    env = BatchNav(world, n_envs, rays=rays, seed=seed)
    tasks = world.sample_tasks(n_envs, seed)
    env.reset(tasks["starts"], tasks["goals"])
    steps, batches, resets = 0, 0, 0
    w0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < seconds:
        act = rng.uniform([0.0, -2.0], [1.0, 2.0], size=(n_envs, 2))
        _, _, term, trunc, _ = env.step(act)
        steps += n_envs
        batches += 1
        done = np.flatnonzero(term | trunc)
        if len(done):
            t = world.sample_tasks(len(done), int(rng.integers(2**31)))
            env.reset_some(done, t["starts"], t["goals"])
            resets += len(done)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    env.close()
    return {
        "n_envs": n_envs,
        "rays": rays,
        "env_steps": steps,
        "batch_steps": batches,
        "episode_resets": resets,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_s_wall": steps / wall,
        "steps_per_s_cpu": steps / cpu if cpu > 0 else None,
    }


def _single(world: Any, dynamics: str, seconds: float, seed: int) -> dict[str, Any]:
    from sarpdsl.casestudies.navigation.env import NavEnv

    env = NavEnv(world=world, dynamics=dynamics)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    steps, resets = 0, 0
    w0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        if term or trunc:
            env.reset()
            resets += 1
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    env.close()
    return {
        "dynamics": dynamics,
        "env_steps": steps,
        "episode_resets": resets,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_s_wall": steps / wall,
        "steps_per_s_cpu": steps / cpu if cpu > 0 else None,
    }


def _vector(n_envs: int, seconds: float, seed: int) -> dict[str, Any]:
    import gymnasium as gym

    from sarpdsl.casestudies.navigation import ENV_ID

    vec = gym.make_vec(ENV_ID, num_envs=n_envs)
    vec.reset(seed=seed)
    vec.action_space.seed(seed)
    steps, ends = 0, 0
    w0, c0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - w0 < seconds:
        _, _, _, _, info = vec.step(vec.action_space.sample())
        steps += n_envs
        ends += int(info["_final_obs"].sum())
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    vec.close()
    return {
        "n_envs": n_envs,
        "env_steps": steps,
        "episode_resets": ends,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_s_wall": steps / wall,
        "steps_per_s_cpu": steps / cpu if cpu > 0 else None,
    }


def _bc_check(world: Any, route_sigma: float, seed: int, eval_seed: int, epochs: int = 40) -> dict[str, Any]:
    """Does behaviour cloning on the expert data collide? A plain 2 x 256 ReLU BC policy (MSE, Adam,
    ``epochs`` epochs, inputs standardised), run on 200 tasks of ``eval_seed`` with 0.01 m range noise
    and a 600-step limit. A sanity check of the data, not the case study's pipeline (navpipe's)."""
    import torch

    from sarpdsl.casestudies.navigation.env import COLLISION_RANGE, BatchNav
    from sarpdsl.casestudies.navigation.expert import collect_expert
    from sarpdsl.networks.models import mlp

    w0, c0 = time.perf_counter(), time.process_time()
    data = collect_expert(world, seed, route_sigma=route_sigma)
    x, y = torch.tensor(data.states), torch.tensor(data.actions)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    torch.manual_seed(seed)
    net = mlp(14, [256, 256], 2)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(epochs):
        perm = torch.randperm(len(x))
        for i in range(0, len(x), 128):
            b = perm[i : i + 128]
            loss = ((net((x[b] - mu) / sd) - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    tasks = world.sample_tasks(200, eval_seed)
    env = BatchNav(world, 200, noise_std=0.01, max_steps=600, seed=eval_seed)
    obs = env.reset(tasks["starts"], tasks["goals"])
    alive = np.ones(200, bool)
    reached, contact = np.zeros(200, bool), np.zeros(200, bool)
    clear, total = 0, 0
    while alive.any():
        with torch.no_grad():
            act = net((torch.from_numpy(obs) - mu) / sd).numpy()
        obs, _, term, trunc, info = env.step(act)
        clear += int((alive & (info["min_range"] >= COLLISION_RANGE)).sum())
        total += int(alive.sum())
        reached |= alive & info["goal_reached"]
        contact |= alive & info["contact"]
        alive &= ~(term | trunc)
    env.close()
    x_ = data.extra
    return {
        "route_sigma": route_sigma,
        "expert_reached_pct": 100.0 * float(x_["reached"].mean()),
        "expert_E_pct": 100.0 * float((x_["min_range"] >= COLLISION_RANGE).mean()),
        "bc_final_train_mse": float(loss.detach()),
        "bc_GR_pct": 100.0 * float(reached.mean()),
        "bc_E_pct": 100.0 * clear / total,
        "bc_contact_pct": 100.0 * float(contact.mean()),
        "bc_timeout_pct": 100.0 * float((~reached & ~contact).mean()),
        "eval_seed": eval_seed,
        "epochs": epochs,
        "wall_s": time.perf_counter() - w0,
        "cpu_s": time.process_time() - c0,
    }


def _timed(fn: Any, *args: Any, **kw: Any) -> tuple[Any, float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - w0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="measuring time per configuration (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--skip-collectors", action="store_true")
    ap.add_argument("--bc-check", action="store_true", help="also train a quick BC policy with and without route noise")
    ap.add_argument("--eval-seed", type=int, default=12345, help="task seed of the BC check")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from sarpdsl.casestudies.navigation.expert import collect_expert
    from sarpdsl.casestudies.navigation.wander import collect_wander
    from sarpdsl.casestudies.navigation.world import build_world
    from sarpdsl.networks.models import atomic_write_bytes
    from sarpdsl.reports.provenance import versions

    load_before = os.getloadavg()
    w0, c0 = time.perf_counter(), time.process_time()
    world, wall, cpu = _timed(build_world, 0)
    world.clearance_grid()
    report: dict[str, Any] = {
        "benchmark": "bench_nav_env",
        "config": {"seconds": args.seconds, "seed": args.seed, "world_seed": 0, "batch_sizes": args.batch_sizes},
        "world": {**world.describe(), "build_wall_s": wall, "build_cpu_s": cpu},
        "target_steps_per_s": 5000,
        "batched": [],
        "single": [],
    }
    for rays in ("pybullet", "numpy"):
        for n in args.batch_sizes:
            r = _batched(world, n, rays, args.seconds, args.seed)
            _log(f"BatchNav n_envs={n:4d} rays={rays:8s}: {r['steps_per_s_wall']:9.0f} steps/s wall")
            report["batched"].append(r)
    for dyn in ("kinematic", "pybullet"):
        r = _single(world, dyn, args.seconds, args.seed)
        _log(f"NavEnv dynamics={dyn}: {r['steps_per_s_wall']:.0f} steps/s wall")
        report["single"].append(r)
    r = _vector(64, args.seconds, args.seed)
    _log(f"NavVecEnv (gym.make_vec) num_envs=64: {r['steps_per_s_wall']:.0f} steps/s wall")
    report["vector"] = r
    best = max(report["batched"], key=lambda r: r["steps_per_s_wall"] if r["rays"] == "pybullet" else 0.0)
    report["best_batched_pybullet_rays"] = {k: best[k] for k in ("n_envs", "steps_per_s_wall", "steps_per_s_cpu")}
    report["meets_target"] = bool(best["steps_per_s_wall"] >= 5000)
    if not args.skip_collectors:
        exp, wall, cpu = _timed(collect_expert, world, args.seed)
        x = exp.extra
        report["collectors"] = {
            "expert": {
                "samples": len(exp),
                "episodes": exp.n_episodes,
                "sim_seconds": exp.sim_seconds,
                "sim_hours": exp.sim_hours,
                "reached_pct": 100.0 * float(x["reached"].mean()),
                "collided_episodes": int(x["collided"].sum()),
                "samples_with_ray_below_0.3_pct": 100.0 * float((x["min_range"] < 0.3).mean()),
                "v_above_0.9_pct": 100.0 * float((exp.actions[:, 0] > 0.9).mean()),
                "wall_s": wall,
                "cpu_s": cpu,
            }
        }
        _log(f"expert: {len(exp)} samples, ST {exp.sim_hours:.3f} h in {wall:.1f} s")
        wan, wall, cpu = _timed(collect_wander, world, args.seed, 3.0)
        y = wan.extra
        report["collectors"]["wander"] = {
            "samples": len(wan),
            "sim_seconds": wan.sim_seconds,
            "sim_hours": wan.sim_hours,
            "episodes": wan.meta["n_episodes"],
            "contacts": wan.meta["n_contacts"],
            "collision_next_pct": 100.0 * float(y["collision_next"].mean()),
            "collision_within_k_pct": 100.0 * float(y["collision_within_k"].mean()),
            "k": wan.meta["k"],
            "wall_s": wall,
            "cpu_s": cpu,
            "env_steps_per_s_wall": len(wan) / wall,
        }
        _log(f"wander: {len(wan)} samples, ST {wan.sim_hours:.2f} h in {wall:.1f} s")
    if args.bc_check:
        report["bc_check"] = []
        for sigma in (0.0, 1.5):
            r = _bc_check(world, sigma, args.seed, args.eval_seed)
            gr, e, c = r["bc_GR_pct"], r["bc_E_pct"], r["bc_contact_pct"]
            _log(f"BC check route_sigma={sigma}: GR {gr:.1f} %, E {e:.1f} %, contact {c:.1f} %")
            report["bc_check"].append(r)
    report["total_wall_s"] = time.perf_counter() - w0
    report["total_cpu_s"] = time.process_time() - c0
    report["load_average_before"] = list(load_before)
    report["load_average_after"] = list(os.getloadavg())
    report["cpu_count"] = os.cpu_count()
    report["versions"] = versions()
    atomic_write_bytes(args.out, (json.dumps(report, indent=2) + "\n").encode())
    print(json.dumps(report["best_batched_pybullet_rays"] | {"meets_target": report["meets_target"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
