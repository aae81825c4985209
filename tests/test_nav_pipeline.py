"""Navigation case study, parts 3-7: models, labels, evaluation metrics, certification domains,
and `sarp demo navigation --quick` end to end (a subprocess, as a user runs it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")
pytest.importorskip("gymnasium")

from sarpdsl.casestudies.navigation import evaluation as NE
from sarpdsl.casestudies.navigation import pipeline as NP
from sarpdsl.casestudies.navigation.models import (
    FitConfig,
    classification_metrics,
    predictor_inputs,
    train_bc_policy,
    train_collision_predictor,
)
from sarpdsl.casestudies.navigation.report import REPORT_FORMAT, TABLE_KEYS
from sarpdsl.casestudies.navigation.settings import METHODS
from sarpdsl.errors import DataError
from sarpdsl.networks.models import load_model

ROOT = Path(__file__).resolve().parent.parent


def test_collision_labels_by_hand() -> None:
    # two episodes; a ray below 0.3 m at samples 3 (episode 0) and 5 (episode 1)
    r = np.array([1.0, 1.0, 1.0, 0.2, 1.0, 0.25, 1.0])
    ep = np.array([0, 0, 0, 0, 0, 1, 1])
    assert NP.collision_labels(r, ep, 1).tolist() == [0, 0, 0, 1, 0, 1, 0]
    # k = 3: sample t sees t..t+2 of its own episode; episode 1's hit does not leak into episode 0
    assert NP.collision_labels(r, ep, 3).tolist() == [0, 1, 1, 1, 0, 1, 0]
    with pytest.raises(DataError):
        NP.collision_labels(r, ep, 0)


def test_models_fold_normalisation_and_softmax() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    s = rng.uniform(0.12, 3.5, (800, 14))
    s[:, :4] = rng.normal(0, 5, (800, 4))
    act = np.stack([0.2 * s[:, 4] - 0.1 * s[:, 9], 0.1 * s[:, 3]], 1)
    pol, _info = train_bc_policy(s, act, seed=0, config=FitConfig(hidden=(256, 256), max_epochs=20, patience=10),
                                groups=np.arange(800) // 40)
    assert [m.__class__.__name__ for m in pol] == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
    assert pol[0].out_features == 256 and pol[2].out_features == 256
    # the folded policy runs on raw units: far better than predicting the mean
    with torch.no_grad():
        err = np.mean((pol(torch.from_numpy(s).float()).double().numpy() - act) ** 2, axis=0)
    assert np.all(err < 0.3 * act.var(axis=0))
    a = rng.uniform([0, -2], [1, 2], (800, 2))
    x = predictor_inputs(s, a)
    y = (s[:, 4:].min(1) - 0.5 * a[:, 0] < 0.6).astype(int)
    pred, _pinfo = train_collision_predictor(x, y, seed=0, config=FitConfig(hidden=(128,), max_epochs=40, patience=10))
    assert isinstance(pred[-1], torch.nn.Softmax) and pred[0].in_features == 16 and pred[0].out_features == 128
    m = classification_metrics(pred, x, y)
    assert m["accuracy"] > 0.8, m
    # the predictor depends on the action: more speed, more collision probability near obstacles
    near = x[np.argsort(s[:, 4:].min(1))[:50]].copy()
    slow, fast = near.copy(), near.copy()
    slow[:, 14], fast[:, 14] = 0.0, 1.0
    with torch.no_grad():
        ps = pred(torch.from_numpy(slow).float())[:, 1].mean()
        pf = pred(torch.from_numpy(fast).float())[:, 1].mean()
    assert pf > ps


def test_table_row_counts_by_hand() -> None:
    roll = {
        "reached": np.array([True, False]),
        "contact_end": np.array([False, True]),
        "collision": np.array([False, False, True, False, True]),
        "contact": np.array([False, False, False, False, True]),
        "robot": np.array([0, 0, 0, 1, 1]),
        "actions": np.array([[0.5, 0], [1.2, 0], [0.8, 0], [-0.1, 0], [0.95, 0]]),
        "min_range": np.array([1.0, 0.5, 0.2, 1.0, 0.1]),
        "steps": np.array([3, 2]),
    }
    row = NE.table_row(roll, 0.25)
    assert row["GR"] == 50.0 and row["E"] == pytest.approx(60.0) and row["ST_h"] == 0.25
    assert row["trajectories_without_collision_pct"] == 0.0
    assert row["v_max"] == 1.0  # commanded 1.2 is clipped to the env's V_MAX before it acts
    assert row["pct_samples_v_gt_0.9"] == pytest.approx(40.0)  # the raw output: 1.2 and 0.95


def test_stalled_robots_by_hand() -> None:
    # robot 0 stands still for its last 100+ steps, robot 1 keeps circling, robot 2 reached its goal
    still = np.concatenate([np.linspace([0, 0], [1, 0], 50), np.tile([[1.0, 0.0]], (151, 1))])
    t = np.linspace(0, 20, 201)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    roll = {
        "reached": np.array([False, False, True]),
        "contact_end": np.array([False, False, False]),
        "paths": [still, circle, still],
        "states": np.zeros((3, 14)), "robot": np.array([0, 1, 2]),
    }
    assert NE.stalled_robots(roll).tolist() == [True, False, False]
    moved = still.copy()
    moved[-60] += 0.2  # a move inside the last 100 steps: not a stall
    assert NE.stalled_robots(roll | {"paths": [moved, circle, still]}).tolist() == [False, False, False]


def test_feasible_states_against_a_hand_built_predictor() -> None:
    # p_collision = sigmoid(20 (c(s) - 0.5 + 0.2 v - 0.5)) with c(s) = s[4] (the first ray): the safest
    # grid action is v = 0, so a state is feasible at threshold 0.5 iff s[4] <= 1.0
    lin = torch.nn.Linear(16, 2)
    with torch.no_grad():
        lin.weight.zero_()
        lin.bias.zero_()
        lin.weight[1, 4], lin.weight[1, 14], lin.bias[1] = 20.0, 4.0, -20.0
    pred = torch.nn.Sequential(lin, torch.nn.Softmax(dim=-1))
    states = np.zeros((4, 14))
    states[:, 4] = [0.2, 0.95, 1.05, 3.0]
    mask, pmin = NP.feasible_states(pred, states, 0.5)
    assert mask.tolist() == [True, True, False, False]
    assert pmin == pytest.approx(1 / (1 + np.exp(-20 * (states[:, 4] - 1.0))), rel=1e-5)
    grid = NP.action_grid()
    assert grid.shape == (231, 2) and grid[:, 0].min() == 0.0 and grid[:, 1].max() == 2.0


def test_merge_data_of_two_worlds() -> None:
    def part(n: int, ep0: int, tag: str) -> dict[str, Any]:
        src = {"states": np.full((n, 14), float(n)), "actions": np.zeros((n, 2)), "episode": np.arange(n) // 2 + ep0,
               "labels": np.zeros(n, dtype=np.int64), "sim_seconds": 0.1 * n}
        info = {"samples": n, "episodes": (n + 1) // 2, "sim_hours": 0.1 * n / 3600, "collision_pct": 10.0 * n}
        return {"expert": src | {"hash": tag}, "wander": src | {"min_ray_next": np.ones(n)}, "hash": tag,
                "info": {"expert": info, "wander": info, "from_cache": True, "collect_wall_s": 1.0}}
    a, b = part(4, 0, "a"), part(6, 0, "b")
    m = NP.merge_data([a, b], [0, 3])
    assert m["expert"]["states"].shape == (10, 14) and m["wander"]["min_ray_next"].shape == (10,)
    assert m["expert"]["episode"].tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]  # the second world's ids follow the first's
    assert m["expert"]["sim_seconds"] == pytest.approx(1.0)
    assert m["info"]["expert"]["samples"] == 10 and m["info"]["expert"]["collision_pct"] == pytest.approx(52.0)
    assert m["info"]["train_world_seeds"] == [0, 3] and m["hash"] != NP.merge_data([b, a], [3, 0])["hash"]
    assert NP.merge_data([a], [0]) is a


def test_around_domain_boxes() -> None:
    from sarpdsl.language.spec import load_spec

    spec = load_spec(str(NP.spec_path(NP.SPEC_FILES["collision"])))
    st = NP.settings_for(True)
    eps = NP.certify_eps(st, 0.05)
    assert eps.shape == (14,) and np.all(eps[NP.RAY_SLICE] == 0.05) and np.all(eps[NP.GOAL_SLICE] == st.goal_eps)
    dom = NP.around_domain(spec, "noise", eps, ("collision_risk",))
    s = np.full((3, 14), 1.0)
    lo, hi = dom.boxes(s)
    assert np.allclose(hi - lo, 2 * eps[None, :]) and [c.name for c in dom.constraints] == ["collision_risk"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    return env


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("nav") / "run"
    proc = subprocess.run([sys.executable, "-m", "sarpdsl", "demo", "navigation", "--quick", "--out", str(out),
                           "--seed", "0", "--eval-seed", "7", "--world-seed", "0"],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return {"out": out, "proc": proc, "report": json.loads((out / "report.json").read_text())}


def test_quick_demo_report_keys(quick_demo: dict[str, Any]) -> None:
    rep, out = quick_demo["report"], quick_demo["out"]
    assert rep["format"] == REPORT_FORMAT
    assert set(METHODS) <= set(rep["table"])
    for m in METHODS:
        row = rep["table"][m]
        for k in TABLE_KEYS:
            assert isinstance(row[k], int | float) and np.isfinite(row[k]), (m, k, row[k])
        assert 0.0 <= row["GR"] <= 100.0 and 0.0 <= row["E"] <= 100.0 and row["ST_h"] > 0
        assert row["n_trajectories"] == rep["config"]["settings"]["n_test"]
    assert rep["table"]["sarp_penalty"]["ST_h"] > rep["table"]["original"]["ST_h"]  # + the wander data
    assert 0.0 <= rep["collision_model"]["accuracy"] <= 1.0
    assert rep["config"]["seed"] == 0 and rep["config"]["eval_seed"] == 7 and rep["config"]["world_seed"] == 0
    assert "versions" in rep["provenance"] and rep["provenance"]["config"]["eval_seed"] == 7
    for m in METHODS:
        for dom in ("noise", "scan"):
            entry = rep["certification"][m][dom]["entries"][0]
            assert entry["verdict"] in ("HOLDS", "VIOLATED", "UNKNOWN")
            b = entry["boxes"]
            assert b["holds"] + b["violated"] + b["unknown"] == b["total"] == rep["certification"][m]["n_states"]
    html = (out / "report.html").read_text()
    assert "Table I analogue" in html and "data:image/png;base64" in html
    # stdout carries the results only; the models the report describes are on disk
    assert "GR =" in quick_demo["proc"].stdout
    for m in METHODS[1:]:
        assert (out / f"repaired_{m}.sarpmodel").is_file()
    assert load_model(out / "collision_predictor.sarpmodel")[-1].__class__.__name__ == "Softmax"


def test_quick_demo_table_is_the_saved_policy(quick_demo: dict[str, Any]) -> None:
    """Re-run the closed loop with the saved repaired policy: the report's GR and E are its numbers."""
    from sarpdsl.casestudies.navigation.world import build_world

    rep, out = quick_demo["report"], quick_demo["out"]
    st = NP.settings_for(True)
    world = build_world(0)
    tasks = world.sample_tasks(st.n_test, 7)
    pol = load_model(out / "repaired_sarp_lagrangian.sarpmodel")
    row, _ = NP.evaluate_policy(world, pol, tasks, st, 1.0, seed=7)
    assert row["GR"] == pytest.approx(rep["table"]["sarp_lagrangian"]["GR"])
    assert row["E"] == pytest.approx(rep["table"]["sarp_lagrangian"]["E"])


def test_demo_bad_input_is_one_line(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    proc = subprocess.run([sys.executable, "-m", "sarpdsl", "demo", "navigation", "--quick", "--out", str(f)],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "expected a directory" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "sarpdsl", "demo", "prosthesis", "--world-seed", "1"],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_eval_seed_must_not_be_the_training_task_seed(tmp_path: Path) -> None:
    from sarpdsl.casestudies.navigation.settings import TRAIN_TASK_SEED

    with pytest.raises(DataError, match="training tasks"):
        NP.run_demo(tmp_path / "run", seed=3, eval_seed=TRAIN_TASK_SEED + 3, quick=True, progress=False)
