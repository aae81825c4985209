"""The feasibility ceiling on toys where the answer is known by construction."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import sarpdsl
from sarpdsl.certification.ceiling import action_polytope, feasibility
from sarpdsl.errors import DataError, RepairError
from sarpdsl.language.spec import parse_spec

# f(s, a) = s + a with a in [-1, 1]: a state is feasible iff s + min(a) = s - 1 <= 1, i.e. s <= 2,
# and every state s > 2 is provably infeasible (s + a > 1 for every admissible a).
LINEAR = """state  x[1]
action a[1]
feature z[1]
predictor input = [x, a]
constraint z_max: z <= 1
constraint a_box: -1 <= a <= 1
"""

# a 6-step plan with a box and a rate limit; the feature is the plan's last entry plus the state
RATE = """state  x[1]
action a[t=6]
feature z[1]
predictor input = [x, a]
constraint z_max: z <= 0
constraint a_box: -1 <= a <= 1
constraint a_rate: |Δa| <= 0.2
"""


def _sum_predictor(n_in: int, weights: list[float]) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(n_in, 1))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([weights]))
        net[0].bias.zero_()
    return net


def test_linear_toy_ceiling_is_exact_and_infeasible_states_are_proven() -> None:
    spec = parse_spec(LINEAR, "lin.sarp")
    pred = _sum_predictor(2, [1.0, 1.0])
    s = np.array([[-3.0], [0.0], [1.5], [1.95], [2.05], [2.5], [4.0], [10.0]])
    policy = nn.Sequential(nn.Linear(1, 1))  # pi(s) = s: unsafe for s > 0.5, outside the box for s > 1
    with torch.no_grad():
        policy[0].weight.fill_(1.0)
        policy[0].bias.zero_()
    res = feasibility(spec, pred, s, policy=policy, restarts=4, steps=100, seed=0)
    feasible = s[:, 0] <= 2.0
    assert np.array_equal(res.witnessed, feasible)
    assert res.witnessed_pct == pytest.approx(50.0)
    # every witness really is admissible and safe through the predictor
    w = res.witness[feasible]
    assert np.all(np.abs(w) <= 1.0)
    assert np.all(s[feasible, 0] + w[:, 0] <= 1.0)
    assert np.all(np.isnan(res.witness[~feasible]))
    # the infeasible ones are proven (s > 2: the bound over the whole box a in [-1, 1])
    assert list(res.status[~feasible]) == ["proven_infeasible"] * int((~feasible).sum())
    assert np.all(res.best_residual[~feasible] > 0)
    assert all(v == ["z_max"] for v, f in zip(res.violated, feasible) if not f)
    assert res.projected == ("a_box.1", "a_box.2") and res.penalised == ("z_max",)
    # at s = 1.95 the only witnesses have a <= -0.95: the box's lower bound binds (z_max has 0.05 to spare)
    assert res.binding[3] == ["a_box.1"] and res.violated[3] == []
    text = res.statement()
    assert "4 of 8 states (50.0%)" in text and "4 of them proven infeasible" in text
    assert "not a proof" in text
    js = res.to_json()
    assert js["summary"]["proven_infeasible"] == 4 and js["states"][4]["witness"] is None
    targets = res.repair_targets(mask=s[:, 0] > 0.5)
    assert np.isnan(targets[0]).all() and np.isfinite(targets[2]).all() and np.isnan(targets[5]).all()


def test_no_proof_claimed_where_a_witness_is_merely_hard_to_find() -> None:
    spec = parse_spec(LINEAR, "lin.sarp")
    pred = _sum_predictor(2, [1.0, 1.0])
    s = np.array([[1.5], [3.0]])
    res = feasibility(spec, pred, s, restarts=1, steps=0, seed=0, prove=False)  # no search at all
    # a random start may or may not be a witness for s = 1.5; s = 3 is never one, and is not "proven"
    assert res.status[1] == "no_witness"
    assert res.info["proof"] == {"attempted": False}


def test_rate_limited_plan_the_ceiling_follows_the_rate_limit() -> None:
    # z = s + a_6; from the expert plan a = 1 (constant) reaching a_6 <= -s needs the rate limit:
    # any admissible plan has a_6 >= -1, so the state is feasible iff s <= 1.
    spec = parse_spec(RATE, "rate.sarp")
    pred = _sum_predictor(7, [1.0, 0, 0, 0, 0, 0, 1.0])
    s = np.array([[-0.5], [0.3], [0.9], [1.2], [3.0]])
    expert = np.ones((5, 6))
    res = feasibility(spec, pred, s, expert_actions=expert, restarts=3, steps=300, seed=1)
    assert list(res.witnessed) == [True, True, True, False, False]
    w = res.witness[:3]
    assert np.all(np.abs(np.diff(w, axis=1)) <= 0.2 + 1e-7) and np.all(np.abs(w) <= 1 + 1e-7)
    assert np.all(s[:3, 0] + w[:, -1] <= 1e-7)
    assert res.status[4] == "proven_infeasible"  # 3 + a_6 >= 2 > 0 on the whole box
    assert res.projected == ("a_box.1", "a_box.2", "a_rate")


def test_projection_is_the_exact_euclidean_projection() -> None:
    cvxpy = pytest.importorskip("cvxpy")
    spec = parse_spec(RATE, "rate.sarp")
    poly, rest = action_polytope(spec)
    assert [c.name for c in rest] == ["z_max"] and poly.rows == 6 + 6 + 10
    y = torch.randn(6, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2.0
    a, _, conv = poly.project(y, iterations=20000, tol=1e-11)
    assert bool(conv.all())
    G, h = poly.G.numpy(), poly.h.numpy()
    for i in range(y.shape[0]):
        v = cvxpy.Variable(6)
        prob = cvxpy.Problem(cvxpy.Minimize(cvxpy.sum_squares(v - y[i].numpy())), [G @ v <= h - 1e-6 * (1 + np.abs(h))])
        prob.solve(solver="CLARABEL")
        assert np.allclose(a[i].numpy(), v.value, atol=1e-6)
        assert float(poly.violation(a[i : i + 1])[0]) <= 0.0


def test_public_api_and_input_errors() -> None:
    assert sarpdsl.feasibility is feasibility
    spec = parse_spec(LINEAR, "lin.sarp")
    pred = _sum_predictor(2, [1.0, 1.0])
    with pytest.raises(RepairError, match="pass predictor="):
        feasibility(spec, None, np.zeros((2, 1)))
    with pytest.raises(sarpdsl.ShapeError, match=r"shape \(2, 3\)"):
        feasibility(spec, pred, np.zeros((2, 3)))
    with pytest.raises(DataError, match="expert actions have 1 rows"):
        feasibility(spec, pred, np.zeros((2, 1)), expert_actions=np.zeros((1, 1)))
    with pytest.raises(RepairError, match="restarts"):
        feasibility(spec, pred, np.zeros((2, 1)), restarts=0)


def test_cli_feasible_writes_json_and_html(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import json

    from sarpdsl.cli import main
    from sarpdsl.networks.models import save_model

    spec_path = tmp_path / "lin.sarp"
    spec_path.write_text(LINEAR)
    save_model(_sum_predictor(2, [1.0, 1.0]), tmp_path / "f.sarpmodel")
    np.save(tmp_path / "s.npy", np.array([[0.0], [1.0], [3.0]]))
    np.save(tmp_path / "a.npy", np.zeros((3, 1)))
    out = tmp_path / "out"
    code = main([ "feasible", str(spec_path), "--predictor", str(tmp_path / "f.sarpmodel"), "--samples",
                  str(tmp_path / "s.npy"), "--expert", str(tmp_path / "a.npy"), "--out", str(out), "--restarts", "2",
                  "--steps", "50", "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    assert "2/3 states with a witness (66.67%), 1 without, 1 proven infeasible" in text
    body = json.loads((out / "feasibility.json").read_text())
    assert body["summary"]["witnessed"] == 2 and body["states"][2]["status"] == "proven_infeasible"
    assert "versions" in body["provenance"]
    assert "Feasibility ceiling" in (out / "report.html").read_text()
    code = main(["feasible", str(spec_path), "--predictor", str(tmp_path / "f.sarpmodel"), "--samples",
                 str(tmp_path / "missing.npy"), "--out", str(out)])
    assert code == 2 and "no such data file" in capsys.readouterr().err
    # --aim on the projected box: a in [-0.5, 0.5] leaves s = 1 (needs a <= 0) a witness, s = 3 none
    code = main(["feasible", str(spec_path), "--predictor", str(tmp_path / "f.sarpmodel"), "--samples",
                 str(tmp_path / "s.npy"), "--out", str(out), "--restarts", "2", "--steps", "50", "--no-progress",
                 "--no-proof", "--aim", "a_box=0.5"])
    assert code == 0 and "2/3 states with a witness" in capsys.readouterr().out
    body = json.loads((out / "feasibility.json").read_text())
    assert body["provenance"]["config"]["aims"] == {"a_box": 0.5}
    assert all(abs(st["witness"][0]) <= 0.5 + 1e-6 for st in body["states"][:2])
    code = main(["feasible", str(spec_path), "--predictor", str(tmp_path / "f.sarpmodel"), "--samples",
                 str(tmp_path / "s.npy"), "--out", str(out), "--aim", "a_box"])
    err = capsys.readouterr().err
    assert code == 2 and "--aim takes NAME=VALUE" in err and "Traceback" not in err


def test_aims_ask_for_witnesses_with_room_to_spare() -> None:
    spec = parse_spec(LINEAR, "lin.sarp")
    pred = _sum_predictor(2, [1.0, 1.0])
    s = np.array([[0.0], [0.5], [1.5]])
    expert = np.full((3, 1), 0.9)  # z = s + 0.9: a witness for s = 0 without room, not for s >= 0.5
    plain = feasibility(spec, pred, s, expert_actions=expert, restarts=1, steps=200, seed=0)
    roomy = feasibility(spec, pred, s, expert_actions=expert, restarts=1, steps=200, seed=0, aims={"z_max": 0.4})
    assert plain.witnessed.all() and roomy.witnessed.all()
    assert plain.witness[0, 0] == pytest.approx(0.9)  # already a witness: kept as it is
    z_roomy = s[:, 0] + roomy.witness[:, 0]
    assert np.all(z_roomy <= 1.0 - 0.4 + 1e-6)  # s = 1.5 reaches z = 0.6 with a = -0.9 (inside the box)
    assert roomy.info["aims"] == {"z_max": 0.4}
    with pytest.raises(RepairError, match="did you mean `z_max`"):
        feasibility(spec, pred, s, aims={"z_mx": 1.0})


def test_action_only_spec_is_decided_by_the_projection_alone() -> None:
    spec = parse_spec("state x[1]\naction a[t=6]\nconstraint a_box: -1 <= a <= 1\nconstraint a_rate: |Δa| <= 0.2\n"
                      "constraint reach: max(a) >= 0.5\n", "act.sarp")
    poly, rest = action_polytope(spec)
    assert poly.names == ("a_box.1", "a_box.2", "a_rate") and [c.name for c in rest] == ["reach"]  # max: not polyhedral
    jagged = np.array([[-3.0, 3.0, -3.0, 3.0, -3.0, 3.0]] * 2)
    res = feasibility(spec, None, np.zeros((2, 1)), expert_actions=jagged, restarts=2, steps=200, seed=0)
    assert res.witnessed.all()
    w = res.witness
    assert np.all(np.abs(np.diff(w, axis=1)) <= 0.2) and np.all(np.abs(w) <= 1) and np.all(w.max(axis=1) >= 0.5)


def test_proofs_are_sound_against_dense_sampling_on_a_relu_predictor() -> None:
    from sarpdsl.networks.models import mlp

    torch.manual_seed(3)
    pred = mlp(2, [16, 16], 1)
    with torch.no_grad():
        pred[0].weight.mul_(3.0)
        pred[-1].weight.mul_(3.0)
    s = np.linspace(-3, 3, 41)[:, None]
    grid = torch.linspace(-1, 1, 20001)
    with torch.no_grad():
        z = torch.stack([pred(torch.stack([torch.full_like(grid, float(v)), grid], 1))[:, 0] for v in s[:, 0]])
    limit = round(float(z.min(dim=1).values.median()), 3)  # about half of the states are infeasible
    spec = parse_spec(LINEAR.replace("z <= 1", f"z <= {limit}"), "relu.sarp")
    res = feasibility(spec, pred, s, restarts=3, steps=150, seed=0)
    feasible_somewhere = (z <= limit).any(dim=1).numpy()
    proven = res.status == "proven_infeasible"
    assert not np.any(proven & feasible_somewhere)  # a proof is never wrong
    assert not np.any(res.witnessed & ~feasible_somewhere)  # nor is a witness
    assert proven.any() and res.witnessed.any()  # the toy has both kinds
    # the search finds (almost) every state the dense grid says is feasible
    assert int((feasible_somewhere & ~res.witnessed).sum()) <= 2


def test_checkpoint_resume_repeats_nothing_and_refuses_another_search(tmp_path) -> None:  # type: ignore[no-untyped-def]
    spec = parse_spec(LINEAR, "lin.sarp")
    pred = _sum_predictor(2, [1.0, 1.0])
    s = np.array([[0.0], [1.9], [3.0]])
    ckpt = tmp_path / "f.sarpckpt"
    first = feasibility(spec, pred, s, restarts=2, steps=50, seed=0, checkpoint=ckpt, prove=False)
    assert ckpt.is_file() and first.info["restarts_run"] == 2
    again = feasibility(spec, pred, s, restarts=2, steps=50, seed=0, checkpoint=ckpt, resume=True, prove=False)
    assert np.array_equal(again.best_action, first.best_action) and list(again.status) == list(first.status)
    with pytest.raises(RepairError, match="different feasibility search"):
        feasibility(spec, pred, s[:2], restarts=2, steps=50, seed=0, checkpoint=ckpt, resume=True)


def test_aims_on_projected_constraints_shrink_the_admissible_set() -> None:
    # z = s - (a_6 - a_1): safe iff the plan rises by at least s. With steps <= 0.2 over 5 steps the
    # largest rise is 1.0, so s <= 1 is feasible; with the rate aim 0.1 (steps <= 0.1) only s <= 0.5.
    spec = parse_spec(RATE, "rate.sarp")
    pred = _sum_predictor(7, [1.0, 1.0, 0, 0, 0, 0, -1.0])
    s = np.array([[0.3], [0.8], [1.5]])
    plain = feasibility(spec, pred, s, restarts=4, steps=400, seed=0, prove=False)
    assert list(plain.witnessed) == [True, True, False]
    aimed = feasibility(spec, pred, s, restarts=4, steps=400, seed=0, prove=False, aims={"a_rate": 0.1})
    assert list(aimed.witnessed) == [True, False, False]
    w = aimed.witness[0]
    assert np.abs(np.diff(w)).max() <= 0.1 + 1e-6 and w[-1] - w[0] >= 0.3 - 1e-6
    assert aimed.info["aims"]["a_rate"] == 0.1
    # a box aim shrinks the box: [-1, 1] -> [-0.6, 0.6], so the rise is at most 1.0 still, but a
    # state that needs the plan's end at or below -0.7 (z = s + a_6 with s = 0.7) loses its witness
    end = _sum_predictor(7, [1.0, 0, 0, 0, 0, 0, 1.0])
    s2 = np.array([[0.5], [0.7]])
    assert list(feasibility(spec, end, s2, restarts=3, steps=300, seed=0, prove=False).witnessed) == [True, True]
    boxed = feasibility(spec, end, s2, restarts=3, steps=300, seed=0, prove=False, aims={"a_box": 0.4})
    assert list(boxed.witnessed) == [True, False] and np.abs(boxed.witness[0]).max() <= 0.6 + 1e-6
    with pytest.raises(RepairError, match="a_rate"):
        feasibility(spec, pred, s, aims={"a_rat": 0.1})
    with pytest.raises(RepairError, match="leave the action box empty"):
        feasibility(spec, pred, s, aims={"a_box": 1.5})
