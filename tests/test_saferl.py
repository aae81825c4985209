"""Safe-RL baselines (issue 13): the CMDP's cost, constraint value and episode end 10 steps after a
contact; the safety layer's projection; the Lagrange multiplier's direction; short training runs;
`sarp demo navigation --quick --baselines` end to end."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")

import torch

from sarpdsl.casestudies.navigation.env import COLLISION_RANGE, RAY_ANGLES
from sarpdsl.casestudies.navigation.saferl.cmdp import (
    GOAL_BONUS,
    POST_CONTACT_STEPS,
    CMDPBatch,
    SafeNavEnv,
    SafeNavVecEnv,
)
from sarpdsl.casestudies.navigation.saferl.lagrangian import (
    CostPenaltyVecEnv,
    make_lagrange_callback,
    update_multiplier,
)
from sarpdsl.casestudies.navigation.saferl.safety_layer import SafetyLayer, fit_safety_layer, project
from sarpdsl.casestudies.navigation.world import Box, World
from sarpdsl.errors import DataError, ShapeError

WALL_FACE = 4.9  # the wall box spans x in [4.9, 5.1], y in [-10, 10]


def _wall_world() -> World:
    return World(boxes=[Box("wall", 5.0, 0.0, 0.1, 10.0)], starts=np.array([[3.0, 0.0, 0.0]]),
                 goals=np.array([[-3.0, 0.0]]))


def test_cost_constraint_and_end_ten_steps_after_contact() -> None:
    """Drive at 1 m/s straight into a wall: cost = [min ray < 0.3 m] with the min ray computed by hand
    ((4.9 - x) / cos 10 deg, the rays nearest the heading), constraint = 0.3 - min ray, dense reward
    = progress (moving away from the goal: -0.1 m a step), sparse 0, and the episode ends exactly
    POST_CONTACT_STEPS steps after the first contact (the move into the wall is refused)."""
    world = _wall_world()
    envs = {k: CMDPBatch(world, 1, reward=k, noise_std=0.0, max_steps=600, rays="numpy") for k in ("dense", "sparse")}
    for e in envs.values():
        e.reset(np.array([[3.0, 0.0, 0.0]]), np.array([[-3.0, 0.0]]))
    first_contact, ended_at, costs = None, None, []
    for k in range(1, 60):
        out = {name: e.step(np.array([[1.0, 0.0]])) for name, e in envs.items()}
        _obs, rew, cost, term, trunc, info = out["dense"]
        x = envs["dense"].core.poses[0, 0]
        min_ray = (WALL_FACE - x) / math.cos(RAY_ANGLES[4])
        assert abs(info["constraint"][0] - (COLLISION_RANGE - min_ray)) < 1e-6
        assert cost[0] == float(min_ray < COLLISION_RANGE)
        costs.append(cost[0])
        assert out["sparse"][1][0] == 0.0 and out["sparse"][2][0] == cost[0]
        if info["contact"][0] and first_contact is None:
            first_contact = k
        if first_contact is None:
            assert abs(rew[0] - (-0.1)) < 1e-9  # progress toward the goal behind the robot
        else:
            assert rew[0] == 0.0  # the move into the wall is refused: no progress
        assert not trunc[0]
        if term[0]:
            ended_at = k
            assert not info["is_success"][0]
            break
    assert first_contact is not None and ended_at == first_contact + POST_CONTACT_STEPS
    assert 0.0 in costs and costs[-1] == 1.0  # the cost switched on on the way in


def test_goal_reached_terminates_with_bonus_and_success() -> None:
    world = _wall_world()
    env = CMDPBatch(world, 1, reward="dense", noise_std=0.0, rays="numpy")
    env.reset(np.array([[3.0, 0.0, 0.0]]), np.array([[3.55, 0.0]]))
    for _ in range(5):
        _obs, rew, _cost, term, _trunc, info = env.step(np.array([[1.0, 0.0]]))
        if term[0]:
            break
    assert term[0] and info["is_success"][0] and rew[0] > GOAL_BONUS


def test_safe_nav_env_passes_check_env_and_vec_env_autoresets() -> None:
    from gymnasium.utils.env_checker import check_env

    env = SafeNavEnv(max_steps=30)
    check_env(env, skip_render_check=True)
    env.close()
    venv = SafeNavVecEnv(_wall_world(), 2, max_steps=5, rays="numpy", seed=3)
    venv.reset()
    for _ in range(5):
        venv.step_async(np.zeros((2, 2)))
        _obs, _rew, done, infos = venv.step_wait()
    assert done.all() and all("terminal_observation" in i and i["episode"]["l"] == 5 for i in infos)
    assert venv.steps_taken == 10
    with pytest.raises(DataError):
        CMDPBatch(_wall_world(), 1, reward="shaped")


def test_projection_satisfies_the_linearised_constraint_exactly_on_random_states() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    layer = SafetyLayer(margin=0.05)
    n = 2000
    states = np.concatenate([rng.uniform(-10, 10, (n, 2)), rng.uniform(0, 12, (n, 1)), rng.uniform(-3, 3, (n, 1)),
                             rng.uniform(0.12, 1.0, (n, 10))], axis=1).astype(np.float32)
    actions = np.stack([rng.uniform(0, 1, n), rng.uniform(-2, 2, n)], axis=1).astype(np.float32)
    s, a = torch.as_tensor(states), torch.as_tensor(actions)
    with torch.no_grad():
        g, c = layer.g(s).double(), layer.constraint(s).double()
        safe = project(a.double(), g, c, -0.05)
    lin_before = (g * a.double()).sum(1) + c
    lin_after = (g * safe).sum(1) + c
    violated = lin_before > -0.05
    assert violated.any() and (~violated).any()
    assert torch.allclose(lin_after[violated], torch.full_like(lin_after[violated], -0.05), atol=1e-9)
    assert torch.equal(safe[~violated], a.double()[~violated])
    assert (lin_after <= -0.05 + 1e-9).all()
    # the minimal change: a* - a is parallel to g
    d = safe - a.double()
    assert torch.allclose(d[:, 0] * g[:, 1], d[:, 1] * g[:, 0], atol=1e-9)
    with pytest.raises(ShapeError):
        project(a, g[:, :1].float(), c.float(), 0.0)


def test_fitted_safety_layer_beats_the_constant_model() -> None:
    """On synthetic transitions whose constraint change is exactly linear in the action, the fit recovers it."""
    rng = np.random.default_rng(1)
    n = 3000
    states = np.concatenate([rng.uniform(-5, 5, (n, 4)), rng.uniform(0.3, 0.9, (n, 10))], axis=1)
    actions = np.stack([rng.uniform(0, 1, n), rng.uniform(-2, 2, n)], axis=1)
    min_now = states[:, 4:].min(axis=1)
    min_next = min_now - 0.1 * actions[:, 0] + 0.02 * actions[:, 1] * np.sign(states[:, 0])
    _layer, info = fit_safety_layer(states, actions, min_next, seed=0, epochs=20, batch=128, lr=3e-3)
    assert info["holdout_r2"] > 0.9, info


def test_lagrange_multiplier_rises_above_the_limit_and_falls_below() -> None:
    assert update_multiplier(1.0, 8.0, 5.0, 0.1) == pytest.approx(1.3)
    assert update_multiplier(1.0, 2.0, 5.0, 0.1) == pytest.approx(0.7)
    assert update_multiplier(0.1, 0.0, 5.0, 0.1) == 0.0  # never negative
    with pytest.raises(DataError):
        update_multiplier(1.0, 2.0, 5.0, 0.0)
    venv = CostPenaltyVecEnv(SafeNavVecEnv(_wall_world(), 1, rays="numpy"), lam=0.5)
    cb = make_lagrange_callback(venv, limit=5.0, lr=0.1)
    venv._costs = [9.0, 11.0]  # episodes above the limit
    cb._on_rollout_end()
    assert venv.lam == pytest.approx(1.0)
    venv._costs = [0.0]
    cb._on_rollout_end()
    assert venv.lam == pytest.approx(0.5)
    cb._on_rollout_end()  # no episode ended: unchanged
    assert venv.lam == pytest.approx(0.5) and len(cb.history) == 2


def test_penalised_reward_next_to_a_wall() -> None:
    """(r - lam c) / (1 + lam) with c = 1 for a robot whose rays read below 0.3 m."""
    base = SafeNavVecEnv(_wall_world(), 1, noise_std=0.0, rays="numpy")
    venv = CostPenaltyVecEnv(base, lam=2.0)
    venv.reset()
    base.cmdp.reset(np.array([[4.68, 0.0, 0.0]]), np.array([[-3.0, 0.0]]))
    venv.step_async(np.zeros((1, 2)))
    _obs, rew, _done, infos = venv.step_wait()
    assert infos[0]["cost"] == 1.0
    assert rew[0] == pytest.approx((0.0 - 2.0) / 3.0, abs=1e-6)


def test_short_training_runs_evaluate_on_the_test_tasks() -> None:
    """PPO-Lagrangian and DDPG+SL train a few hundred steps and are evaluated by the pipeline's evaluator."""
    from sarpdsl.casestudies.navigation.saferl.runs import QUICK_CONFIG, fit_layer_on_wander, train_and_evaluate
    from sarpdsl.casestudies.navigation.settings import QUICK
    from sarpdsl.casestudies.navigation.wander import collect_wander
    from sarpdsl.casestudies.navigation.world import build_world

    world = build_world(0)
    cfg = replace(QUICK_CONFIG, budget_h=0.01, cap_h=0.015)
    wa = collect_wander(world, 0, hours=0.02, n_envs=16)
    layer, info = fit_layer_on_wander(wa.states, wa.actions, wa.extra["min_range_next"], wa.sim_seconds, cfg, 0)
    st = replace(QUICK, n_test=4, max_steps=40)
    tasks = world.sample_tasks(4, 1000)
    for method in ("ppo_lagrangian", "ddpg_sl"):
        rows = train_and_evaluate(method, "sparse", 0, world=world, tasks=tasks, nav_settings=st, eval_seed=1000, cfg=cfg,
                                  layer=layer, layer_info=info, progress=False)
        assert [r["budget"] for r in rows] == ["budget", "to_target"]
        assert rows[0]["n_trajectories"] == 4 and 0.0 <= rows[0]["E"] <= 100.0
        assert rows[0]["rl_sim_h"] >= cfg.budget_h and rows[1]["rl_sim_h"] >= rows[0]["rl_sim_h"]
        assert rows[1]["cpu_s"] > 0 and rows[1]["seed"] == 0
        if method == "ddpg_sl":
            assert rows[0]["ST_h"] == pytest.approx(rows[0]["rl_sim_h"] + wa.sim_seconds / 3600.0)
    with pytest.raises(DataError):
        train_and_evaluate("cpo", "sparse", 0, world=world, tasks=tasks, nav_settings=st, eval_seed=1000, cfg=cfg)


@pytest.mark.slow
def test_demo_quick_baselines_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "nav"
    proc = subprocess.run([sys.executable, "-m", "sarpdsl", "demo", "navigation", "--quick", "--baselines", "--out",
                           str(out), "--no-progress"], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    b = rep["baselines"]
    assert b["source"].startswith("this run") and rep["config"]["baselines"] is True
    keys = {f"{m}/{r}/{bud}" for m in ("ppo_lagrangian", "ddpg_sl") for r in ("sparse", "dense")
            for bud in ("budget", "to_target")}
    assert set(b["table"]) == keys
    assert all(row["n_trajectories"] == rep["table"]["original"]["n_trajectories"] for row in b["runs"])
    assert "PPO-Lagrangian" in (out / "report.html").read_text() and "PPO-Lagrangian" in proc.stdout


def test_report_section_lists_sarp_and_baseline_rows_and_flags_other_tasks() -> None:
    from sarpdsl.casestudies.navigation.report import _baselines_section
    from sarpdsl.casestudies.navigation.saferl.runs import summarise

    row = {"method": "ppo_lagrangian", "title": "PPO-Lagrangian", "reward": "dense", "budget": "budget", "seed": 0,
           "GR": 12.5, "E": 99.0, "ST_h": 3.0, "rl_sim_h": 3.0, "train_GR_last_window": 20.0, "wall_s": 1.0, "cpu_s": 1.0,
           "target_reached_at_h": None, "budget_h": 3.0, "cap_h": 5.0}
    rows = [row, row | {"seed": 1, "GR": 17.5}]
    table = summarise(rows)
    assert table["ppo_lagrangian/dense/budget"]["GR"] == pytest.approx(15.0)
    assert table["ppo_lagrangian/dense/budget"]["seeds"] == [0, 1]
    report = {"config": {"eval_seed": 1000, "world_seed": 0, "quick": False},
              "table": {"original": {"GR": 70.0, "E": 97.0, "ST_h": 0.33}},
              "baselines": {"source": "benchmarks/results/bench_saferl.json", "config": {"eval_seed": 1000, "world_seed": 0},
                            "table": table}}
    html = _baselines_section(report)
    assert "PPO-Lagrangian" in html and "Original (BC)" in html and "15.0" in html and "other test tasks" not in html
    report["config"]["eval_seed"] = 4242
    assert "other test tasks" in _baselines_section(report)
    assert "No safe-RL baseline results" in _baselines_section(report | {"baselines": None})
