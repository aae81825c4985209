"""SARP repair on small synthetic problems: reaches the SafetyCheck, touches only the policy."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch
from _repair_toys import toy_models, toy_spec, toy_states

from sarpdsl.errors import DataError, RepairError, ShapeError
from sarpdsl.models import mlp, model_hash
from sarpdsl.penalty import compile_penalty
from sarpdsl.repair import _perturb, load_data, repair, safety_check

ROOT = Path(__file__).resolve().parent.parent


def _bytes(model: torch.nn.Module) -> bytes:
    buf = io.BytesIO()
    torch.save({k: v.clone() for k, v in model.state_dict().items()}, buf)
    return buf.getvalue()


@pytest.mark.parametrize("method", ["sarp", "penalty"])
def test_repair_reaches_full_safety_check(method: str) -> None:
    spec = toy_spec(rate=True)
    policy, _ = toy_models()
    s = toy_states(400)
    before = safety_check(spec, policy, None, s)
    assert not before["passed"] and before["violations"] > 100  # the original really violates
    res = repair(spec, policy, None, s, method=method, seed=0, progress=False)
    assert res.safe and res.violations_after == 0 and res.stop_reason == "safety_check_passed"
    after = safety_check(spec, res.policy, None, s)  # independent re-check on the returned model
    assert after["passed"] and after["max_residual"] <= 0.0
    assert res.metrics["E"] == 100.0 and res.metrics["newly_unsafe"] == 0 and res.metrics["safe_pct_after"] == 100.0
    assert res.history[-1]["violations"] == 0
    if method == "penalty":
        assert all(h["lambda_max"] == 0.0 for h in res.history)
    elif len(res.history) > 1:
        # dual ascent: multipliers only grow while constraints are violated
        lam = [h["lambda_max"] for h in res.history]
        assert lam[1] > 0 and all(b >= a for a, b in itertools.pairwise(lam))


def test_predictor_bytes_and_original_policy_unchanged() -> None:
    spec = toy_spec(predictor=True)
    policy, predictor = toy_models(predictor=True)
    assert predictor is not None
    pred_hash, pred_bytes = model_hash(predictor), _bytes(predictor)
    pol_hash = model_hash(policy)
    flags = [p.requires_grad for p in predictor.parameters()]
    s = toy_states(300)
    assert not safety_check(spec, policy, predictor, s)["passed"]
    res = repair(spec, policy, predictor, s, seed=1, progress=False)
    assert res.safe
    assert model_hash(predictor) == pred_hash and _bytes(predictor) == pred_bytes
    assert [p.requires_grad for p in predictor.parameters()] == flags  # flags restored
    assert all(p.grad is None for p in predictor.parameters())
    assert model_hash(policy) == pol_hash  # the input policy is not modified in place
    assert model_hash(res.policy) != pol_hash
    assert safety_check(spec, res.policy, predictor, s)["passed"]


def test_deterministic_given_seed() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(200)
    a = repair(spec, policy, None, s, seed=3, progress=False, outer_iterations=2)
    b = repair(spec, policy, None, s, seed=3, progress=False, outer_iterations=2)
    c = repair(spec, policy, None, s, seed=4, progress=False, outer_iterations=2)
    assert model_hash(a.policy) == model_hash(b.policy)
    assert model_hash(a.policy) != model_hash(c.policy)


def test_only_chosen_layers_change() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(200)
    res = repair(spec, policy, None, s, layers=[-1], progress=False)
    assert res.config["layers"] == [2]
    for i in (0, 2):  # the first two Linear layers are modules 0 and 2
        assert torch.equal(res.policy[i].weight, policy[i].weight)
    assert not torch.equal(res.policy[4].weight, policy[4].weight)
    with pytest.raises(RepairError, match="out of range"):
        repair(spec, policy, None, s, layers=[7], progress=False)


def test_margin_pushes_inside() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(300)
    res = repair(spec, policy, None, s, margin=0.2, progress=False, seed=0)
    assert res.safe and res.stop_reason == "safety_check_passed"
    assert res.achieved_margin is not None and res.achieved_margin >= 0.1  # stop_fraction 0.5 of the margin
    assert safety_check(spec, res.policy, None, s)["max_residual"] <= -0.1


def test_bc_loss_and_expert_actions() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(200)
    with torch.no_grad():
        experts = torch.clamp(policy(s), max=0.9)
    res = repair(spec, policy, None, {"states": s, "actions": experts}, bc_weight=1.0, progress=False)
    assert res.safe and res.metrics["SE_action"] is not None
    with pytest.raises(RepairError, match="expert actions"):
        repair(spec, policy, None, s, bc_weight=1.0, progress=False)


@pytest.mark.parametrize("mode", ["random", "pgd"])
def test_augmentation_stays_in_eps_box_and_repairs(mode: str) -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(64)
    eps = torch.tensor([0.1, 0.2, 0.0, 0.3])
    g = torch.Generator().manual_seed(0)
    sp = _perturb(spec, compile_penalty(spec), policy, None, s, eps, 2, mode, 3, 0.0, g)
    assert sp.shape == (128, 4)
    base = s.repeat(2, 1)
    assert bool(((sp - base).abs() <= eps + 1e-6).all())
    assert float((sp - base).abs().max()) > 0
    res = repair(spec, policy, None, s, augment=mode, eps=eps.numpy(), progress=False)
    assert res.safe


def test_already_safe_policy_is_returned_unchanged() -> None:
    spec = toy_spec(bound=100.0)
    policy, _ = toy_models()
    res = repair(spec, policy, None, toy_states(50), progress=False)
    assert res.safe and res.stop_reason == "already_safe" and res.history == []
    assert model_hash(res.policy) == model_hash(policy)


def test_time_budget_is_respected_and_reported() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    res = repair(spec, policy, None, toy_states(200), time_budget=1e-9, progress=False)
    assert res.stop_reason == "time_budget" and len(res.history) == 1


def test_input_errors_are_sarp_errors() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    with pytest.raises(ShapeError, match=r"\(7, 3\).*\(N, 4\)"):
        repair(spec, policy, None, torch.zeros(7, 3), progress=False)
    bad = toy_states(5)
    bad[2, 1] = float("nan")
    with pytest.raises(DataError, match="non-finite"):
        repair(spec, policy, None, bad, progress=False)
    with pytest.raises(RepairError, match="did you mean `epochs`"):
        repair(spec, policy, None, toy_states(5), epoch=3, progress=False)
    with pytest.raises(RepairError, match="lr"):
        repair(spec, policy, None, toy_states(5), lr=-1.0, progress=False)
    with pytest.raises(RepairError, match="unknown repair method"):
        repair(spec, policy, None, toy_states(5), method="magic", progress=False)  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="policy takes input"):
        repair(spec, mlp(5, [4], 2), None, toy_states(5), progress=False)
    with pytest.raises(DataError, match="states"):
        repair(spec, policy, None, {"actions": np.zeros((5, 2))}, progress=False)
    with pytest.raises(RepairError, match="resume"):
        repair(spec, policy, None, toy_states(5), resume=True, progress=False)


def test_load_data_formats(tmp_path: Path) -> None:
    s = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    np.save(tmp_path / "s.npy", s)
    np.savez(tmp_path / "d.npz", states=s, actions=np.zeros((10, 2), np.float32))
    assert load_data(tmp_path / "s.npy")["states"].shape == (10, 4)
    d = load_data(tmp_path / "d.npz")
    assert set(d) == {"states", "actions"}
    np.savez(tmp_path / "bad.npz", x=s)
    with pytest.raises(DataError, match="states"):
        load_data(tmp_path / "bad.npz")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataError):
        load_data(tmp_path / "obj.npy")  # pickled object arrays are refused
    with pytest.raises(DataError, match="no such"):
        load_data(tmp_path / "missing.npy")


def test_repair_through_real_spec_file() -> None:
    path = ROOT / "specs" / "toy_box.sarp"
    if not path.is_file():
        pytest.skip("specs/toy_box.sarp not present")
    policy, _ = toy_models()
    s = torch.rand(300, 4) * 2 - 1  # the spec's box [-1, 1]^4
    res = repair(str(path), policy, None, s, progress=False)
    assert res.safe and res.metrics["n"] == 300
    assert res.to_json().startswith("{")


def test_qp_method_dispatch() -> None:
    pytest.importorskip("sarpdsl.qp")
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(100)
    res = repair(spec, policy, None, s, method="qp", margin=1e-4, progress=False)
    assert res.method == "qp"
    # the wrapper's SafetyCheck is our own, on the real model
    assert res.safe == safety_check(spec, res.policy, None, s)["passed"]
