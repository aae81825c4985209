"""SARP repair on small synthetic problems: reaches the SafetyCheck, touches only the policy."""

from __future__ import annotations

import io
import itertools
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _repair_toys import toy_models, toy_spec, toy_states

from sarpdsl.errors import DataError, RepairError, ShapeError
from sarpdsl.ir import SpecIR
from sarpdsl.networks.models import mlp, model_hash
from sarpdsl.repairing.outer import _perturb
from sarpdsl.repairing.penalty import compile_penalty
from sarpdsl.repairing.sarp import load_data, repair, safety_check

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


@pytest.mark.parametrize("augment", ["none", "pgd"])  # PGD also differentiates through the predictor w.r.t. states
def test_predictor_bytes_and_original_policy_unchanged(augment: str) -> None:
    spec = toy_spec(predictor=True)
    policy, predictor = toy_models(predictor=True)
    assert predictor is not None
    pred_hash, pred_bytes = model_hash(predictor), _bytes(predictor)
    pol_hash = model_hash(policy)
    flags = [p.requires_grad for p in predictor.parameters()]
    s = toy_states(300)
    assert not safety_check(spec, policy, predictor, s)["passed"]
    res = repair(spec, policy, predictor, s, seed=1, progress=False, augment=augment, eps=0.05)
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
    pytest.importorskip("sarpdsl.repairing.qp")
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(100)
    res = repair(spec, policy, None, s, method="qp", margin=1e-4, progress=False)
    assert res.method == "qp"
    # the wrapper's SafetyCheck is our own, on the real model
    assert res.safe == safety_check(spec, res.policy, None, s)["passed"]


def _run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "sarpdsl", "repair", *args], env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.skipif(not (ROOT / "specs" / "toy_predictor.sarp").is_file(), reason="specs/toy_predictor.sarp missing")
def test_cli_repair_with_predictor_writes_model_json_and_html(tmp_path: Path) -> None:
    from sarpdsl.language.spec import load_spec
    from sarpdsl.networks.models import load_model, save_model
    from sarpdsl.networks.onnx_io import export_onnx
    spec_path = ROOT / "specs" / "toy_predictor.sarp"  # x[3] -> a[1]; z[2] = f(x, a); z[1] <= 0.5
    spec = load_spec(str(spec_path))
    torch.manual_seed(0)
    policy, predictor = mlp(3, [32, 32], 1), mlp(4, [16], 2)
    with torch.no_grad():
        predictor[0].weight[:, 3].mul_(4.0)  # z depends strongly on the action
        predictor[-1].bias[0].add_(0.55)  # z[1] > 0.5 on about a quarter of the states
    rng = np.random.default_rng(0)
    states = rng.normal(size=(600, 3)).astype(np.float32)
    held = rng.normal(size=(300, 3)).astype(np.float32)
    with torch.no_grad():
        acts = policy(torch.from_numpy(states)).numpy()
        feats = predictor(torch.from_numpy(np.concatenate([states, acts], 1))).numpy()
    before = safety_check(spec, policy, predictor, states)
    assert not before["passed"] and 0 < before["violations"] < 600  # the original violates on some samples
    save_model(policy, tmp_path / "policy.sarpmodel")
    export_onnx(predictor, tmp_path / "predictor.onnx")  # ONNX input works as well as the safe format
    np.savez(tmp_path / "data.npz", states=states, actions=acts, features=feats + 0.1)
    np.save(tmp_path / "held.npy", held)
    out = tmp_path / "out"
    done = _run_cli(str(spec_path), "--policy", str(tmp_path / "policy.sarpmodel"), "--predictor",
                    str(tmp_path / "predictor.onnx"), "--data", str(tmp_path / "data.npz"), "--eval",
                    str(tmp_path / "held.npy"), "--out", str(out), "--no-progress", "--seed", "2")
    assert done.returncode == 0, done.stderr
    assert f"SafetyCheck PASSED on 600 repair samples (tolerance 0): {before['violations']} -> 0" in done.stdout
    assert "evaluation split (300 samples)" in done.stdout
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.sarpckpt", "policy.sarpmodel", "repair.html",
                                                      "repair.json"]  # no temp files left
    repaired = load_model(out / "policy.sarpmodel")
    assert safety_check(spec, repaired, predictor, states)["passed"]  # independent re-check of the written model
    body = json.loads((out / "repair.json").read_text())
    assert body["format"] == "sarpdsl-repair-report" and body["result"]["safe"] is True
    assert body["result"]["policy_hash"] == model_hash(repaired)
    assert body["result"]["violations_before"] == before["violations"]
    assert body["result"]["metrics"]["SE_state"] is not None and body["result"]["metrics"]["SE_action"] is not None
    assert body["constraints"][0]["name"] == "z_max"
    ev = body["evaluation"]
    assert ev["n"] == 300
    assert ev["safe_pct_before"] == pytest.approx(100 * (1 - safety_check(spec, policy, predictor, held)["violations"] / 300))
    assert ev["safe_pct_after"] == pytest.approx(100 * (1 - safety_check(spec, repaired, predictor, held)["violations"] / 300))
    assert body["provenance"]["versions"]["torch"] == torch.__version__
    page = (out / "repair.html").read_text()
    assert "PASSED" in page and "Metrics on the evaluation split" in page
    assert page.count('<img alt="loss per outer iteration" src="data:image/png;base64,') == 1
    assert page.count('<img alt="violations per outer iteration" src="data:image/png;base64,') == 1
    assert "http://" not in page and "https://" not in page  # self-contained


def test_cli_errors_are_clean_messages(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec_path = ROOT / "specs" / "toy_predictor.sarp"
    if not spec_path.is_file():
        pytest.skip("specs/toy_predictor.sarp missing")
    from sarpdsl.cli import main
    from sarpdsl.networks.models import save_model
    save_model(mlp(3, [8], 1), tmp_path / "policy.sarpmodel")
    save_model(mlp(5, [8], 2), tmp_path / "bad_predictor.sarpmodel")
    np.save(tmp_path / "s.npy", np.zeros((10, 3), np.float32))
    np.save(tmp_path / "s4.npy", np.zeros((10, 4), np.float32))
    (tmp_path / "evil.sarpmodel").write_bytes(b"not a model")
    base = ["repair", str(spec_path), "--policy", str(tmp_path / "policy.sarpmodel"), "--data", str(tmp_path / "s.npy"),
            "--out", str(tmp_path / "out"), "--no-progress"]
    cases = [
        (["--predictor", str(tmp_path / "bad_predictor.sarpmodel")], r"error: predictor takes input of shape \(N, 5\).*\(N, 4\)"),
        (["--predictor", str(tmp_path / "evil.sarpmodel")], "error: .*not a safe sarpdsl model file"),
        (["--predictor", str(tmp_path / "bad_predictor.sarpmodel"), "--epochs", "0"], "error: repair option `epochs`"),
        ([], r"error: the spec declares a predictive model at .*toy_predictor\.sarp:\d+:\d+, but none was given"),
        (["--predictor", str(tmp_path / "bad_predictor.sarpmodel"), "--eval", str(tmp_path / "s4.npy")], r"error: .*s4.npy"),
    ]
    for extra, msg in cases:
        assert main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert re.search(msg, err), err
        assert "Traceback" not in err
    assert not (tmp_path / "out" / "repair.json").exists()  # nothing was written for a failed run


def _timed_spec(bound: float = 1.0) -> SpecIR:
    """state x[i=4], action a[t=4] with time axis t, constraint a <= bound on all 4 steps."""
    from _repair_toys import SPAN

    from sarpdsl.ir import Constraint, Gather, Layout, SignalInfo, TensorDecl

    layout = Layout(TensorDecl("state", "x", ("i",), (4,), None, SPAN), TensorDecl("action", "a", ("t",), (4,), "t", SPAN))
    a_idx = np.arange(4, 8)
    signals = {"a": SignalInfo("a", "action", ("t",), (4,), (1,), a_idx, None, "t", SPAN)}
    cons = (Constraint("a_max", Gather(a_idx, "a"), "<=", bound, SPAN, axes=("t",), axis_sizes=(4,)),)
    return SpecIR(path="<timed>", source="", layout=layout, signals=signals, constants={}, constraints=cons)


def test_time_diff_follows_the_declared_time_axis() -> None:
    from _repair_toys import SPAN

    from sarpdsl.ir import TensorDecl
    from sarpdsl.repairing.outer import _time_diff
    a = torch.arange(12.0).reshape(2, 6) ** 2  # (N=2, ch=2 x t=3), row-major
    decl = TensorDecl("action", "a", ("ch", "t"), (2, 3), "t", SPAN)
    want = torch.diff(a.reshape(2, 2, 3), dim=2).reshape(2, 4)
    assert torch.equal(_time_diff(a, decl), want)
    decl_t_first = TensorDecl("action", "a", ("t", "ch"), (3, 2), "t", SPAN)
    assert torch.equal(_time_diff(a, decl_t_first), torch.diff(a.reshape(2, 3, 2), dim=1).reshape(2, 4))


def test_smooth_weight_keeps_the_change_smooth() -> None:
    spec = _timed_spec()
    torch.manual_seed(0)
    policy = mlp(4, [16, 16], 4)
    with torch.no_grad():
        policy[-1].bias.add_(0.3)
        policy[-1].weight.mul_(3.0)
    s = toy_states(300)
    with torch.no_grad():
        a0 = policy(s)

    def roughness(res: object) -> float:  # mean squared step-to-step difference of the change
        with torch.no_grad():
            d = res.policy(s) - a0  # type: ignore[attr-defined]
        return float((torch.diff(d, dim=1) ** 2).sum(dim=1).mean())

    plain = repair(spec, policy, None, s, progress=False, seed=0)
    smooth = repair(spec, policy, None, s, smooth_weight=5.0, progress=False, seed=0)
    assert plain.violations_before > 0 and plain.safe and smooth.safe
    assert smooth.config["smooth_weight"] == 5.0 and "smooth_weight" not in plain.config
    assert roughness(smooth) < 0.5 * roughness(plain)


def test_smooth_weight_errors() -> None:
    policy, _ = toy_models()
    s = toy_states(50)
    with pytest.raises(RepairError, match="time axis"):
        repair(toy_spec(), policy, None, s, smooth_weight=1.0, progress=False)  # a[i=2] has no time axis
    with pytest.raises(RepairError, match="smooth_weight must be"):
        repair(toy_spec(), policy, None, s, smooth_weight=-1.0, progress=False)


_MID_SPEC = """
state  x[3]
action a[t=6]
signal mid := a[t=3..4]
constraint mid_low: mid <= -0.5
"""


def test_rate_excess_weight_keeps_steps_within_the_originals() -> None:
    """Lowering only the middle of the plan makes plain repair jagged; the rate-excess term keeps
    every step within max(|original step|, floor) while the constraint is still (all but) met."""
    from sarpdsl.language.spec import as_spec

    spec = as_spec(_MID_SPEC)
    torch.manual_seed(0)
    policy = mlp(3, [16], 6)
    s = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (256, 3)).astype(np.float32))
    with torch.no_grad():
        allow = torch.clamp(torch.diff(policy(s), dim=1).abs(), min=0.3)

    def worst_excess(res: object) -> float:
        with torch.no_grad():
            a = res.policy(s)  # type: ignore[attr-defined]
        return float(torch.relu(torch.diff(a, dim=1).abs() - allow).max())

    plain = repair(spec, policy, None, s, progress=False, seed=0)
    smooth = repair(spec, policy, None, s, rate_excess_weight=1.0, rate_excess_floor=0.3, progress=False, seed=0)
    assert plain.violations_before == 256 and plain.safe
    assert worst_excess(plain) > 0.1  # plain repair turns the plan jagged
    assert worst_excess(smooth) < 0.1 * worst_excess(plain)
    assert smooth.violations_after <= 3 and smooth.max_residual_after is not None and smooth.max_residual_after < 0.01
    assert smooth.config["rate_excess"] == {"weight": 1.0, "floor": 0.3} and "rate_excess" not in plain.config
    assert "rate_excess_states" in smooth.history[-1] and "rate_excess_states" not in plain.history[-1]


def test_rate_excess_target_reads_the_target_plans_steps() -> None:
    """With targets that step down in the middle of the plan (the jagged plan repair aims at), the
    allowance read from the target lets repair follow them; read from the original it fights them."""
    from sarpdsl.language.spec import as_spec

    spec = as_spec(_MID_SPEC)
    torch.manual_seed(0)
    policy = mlp(3, [16], 6)
    s = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (256, 3)).astype(np.float32))
    with torch.no_grad():
        a0 = policy(s)
    target = a0.clone()
    target[:, 2:4] = -0.7  # meets mid_low with room, with steps the original never has
    allow_t = torch.clamp(torch.diff(target, dim=1).abs(), min=0.3)

    def run(on_target: bool) -> tuple[float, float]:
        res = repair(spec, policy, None, s, targets=target.numpy(), rate_excess_weight=1.0, rate_excess_floor=0.3,
                     rate_excess_target=on_target, progress=False, seed=0)
        with torch.no_grad():
            a = res.policy(s)
        assert res.config["rate_excess"].get("reference") == ("target" if on_target else None)
        return float(torch.relu(torch.diff(a, dim=1).abs() - allow_t).max()), float(((a - target) ** 2).sum(1).mean())

    (exc_t, dist_t), (_, dist_o) = run(True), run(False)
    assert exc_t < 0.1 and dist_t < 0.5 * dist_o, (exc_t, dist_t, dist_o)
    with pytest.raises(RepairError, match="rate_excess_target=True needs"):
        repair(spec, policy, None, s, rate_excess_weight=1.0, rate_excess_target=True, progress=False)


def test_rate_excess_and_pre_guard_errors() -> None:
    policy, _ = toy_models()
    s = toy_states(50)
    with pytest.raises(RepairError, match="rate_excess_weight > 0 needs a time axis"):
        repair(toy_spec(), policy, None, s, rate_excess_weight=1.0, progress=False)
    with pytest.raises(RepairError, match="rate_excess_floor must be"):
        repair(toy_spec(), policy, None, s, rate_excess_floor=-1.0, progress=False)
    with pytest.raises(RepairError, match="pre_guard_weight > 0 needs guard_layer=True"):
        repair(toy_spec(), policy, None, s, pre_guard_weight=1.0, progress=False)
    with pytest.raises(RepairError, match="pre_guard_weight must be"):
        repair(toy_spec(), policy, None, s, pre_guard_weight=float("nan"), progress=False)
