"""Provable QP repair (sarpdsl.repairing.qp): the repaired policy satisfies every constraint on every
repair sample when run through the real models; infeasible specs give a conflict report."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import _qp_toys as T
import cvxpy as cp
import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.errors import InfeasibleRepairError, ModelFormatError, RepairError, ShapeError
from sarpdsl.ir import Abs, Const, Gather, Linear, Reduce
from sarpdsl.networks.models import mlp, model_hash
from sarpdsl.repairing.qp import ConflictReport, qp_repair

torch.set_num_threads(1)
SPECS = Path(__file__).resolve().parent.parent / "specs"
# Post-check tolerance used throughout: residual <= -margin + TOL on the real float32 models.
TOL = 1e-6


def _rate_problem(n: int = 300, ds: int = 8, da: int = 10, hidden: int = 48, gain: float = 6.0, seed: int = 0):
    lay = T.layout(ds, da)
    spec = T.spec_of(lay, T.rate_constraint(lay, 1.0))
    return spec, T.scaled_policy(ds, da, hidden, gain, seed), T.states(n, ds, seed)


def test_action_rate_repair_holds_on_real_models() -> None:
    spec, pol, s = _rate_problem()
    before = T.residuals(spec, pol, None, s)
    assert (before > 0).any(dim=1).sum() >= 20  # the original really violates
    out = qp_repair(spec, pol, None, s, tolerance=TOL)
    after = T.residuals(spec, out.policy, None, s)
    assert out.safe and out.info["status"] == "optimal"
    assert float(after.max()) <= TOL
    assert out.info["post_check"]["max_residual"] == pytest.approx(float(after.max()), abs=1e-9)
    # only the last layer moved; the input policy is untouched
    for k, (p0, p1) in enumerate(zip(pol.parameters(), out.policy.parameters())):
        if k < 4:
            assert torch.equal(p0, p1)
    assert not torch.equal(T.lin(pol, -1).weight, T.lin(out.policy, -1).weight)
    assert torch.equal(T.residuals(spec, pol, None, s), before)
    assert out.info["dtheta_norm"] > 0 and out.info["solver"] == "CLARABEL"


def test_active_set_gives_the_full_qp_optimum() -> None:
    """The active-set / row-space solution equals the minimum-norm QP over *all* rows."""
    spec, pol, s = _rate_problem(n=120, ds=6, da=6, hidden=24, gain=6.0, seed=1)
    out = qp_repair(spec, pol, None, s)
    assert out.safe
    with torch.no_grad():
        h = pol[:-1](s).double().numpy()
    ht = np.concatenate([h, np.ones((h.shape[0], 1))], axis=1)
    last = T.lin(pol, -1)
    a0 = ht @ np.concatenate([last.weight.detach().double().numpy(), last.bias.detach().double().numpy()[:, None]], 1).T
    theta = cp.Variable((6, ht.shape[1]))
    act = a0 + ht @ theta.T
    diff = act[:, 1:] - act[:, :-1]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(theta)), [diff <= 1.0, -diff <= 1.0])
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"
    # the QP aims a guard (~1e-6) inside the constraints, so objectives agree to ~1e-4 relative
    assert out.info["objective"] == pytest.approx(prob.value, rel=1e-4)
    assert out.info["iterations"] >= 1 and len(out.info["active_set_sizes"]) == out.info["iterations"]
    assert max(out.info["active_set_sizes"]) < out.info["rows_total"]


def test_margin_and_fidelity() -> None:
    spec, pol, s = _rate_problem(n=200, seed=2)
    plain = qp_repair(spec, pol, None, s)
    margin = qp_repair(spec, pol, None, s, margin=0.1)
    assert margin.safe and float(T.residuals(spec, margin.policy, None, s).max()) <= -0.1 + TOL
    assert margin.info["objective"] > plain.info["objective"]
    fid = qp_repair(spec, pol, None, s, fidelity=10.0)
    assert fid.safe
    # the fidelity term trades weight change for smaller action change on the repair set
    assert fid.info["fidelity_term"] < plain.info["fidelity_term"]
    assert fid.info["dtheta_norm"] >= plain.info["dtheta_norm"] - 1e-9


def test_already_safe_policy_is_returned_unchanged() -> None:
    spec, pol, s = _rate_problem(gain=0.5)
    assert float(T.residuals(spec, pol, None, s).max()) < 0
    out = qp_repair(spec, pol, None, s)
    assert out.info["status"] == "already_safe" and out.safe and out.info["iterations"] == 0
    assert model_hash(out.policy) == model_hash(pol)


def _predictor_problem(seed: int = 0, bound: float = 0.3):
    ds, da, dz = 6, 3, 4
    lay = T.layout(ds, da, dz)
    spec = T.spec_of(
        lay,
        T.bound_constraint("z_max", T.feature(lay), "<=", bound),
        T.bound_constraint("a_abs", Abs(T.action(lay)), "<=", 10.0),
    )
    torch.manual_seed(seed)
    pol, pred = mlp(ds, [32, 32], da), mlp(ds + da, [32, 32], dz)
    with torch.no_grad():
        T.lin(pol, -1).weight.mul_(4.0)
        T.lin(pred, -1).bias.add_(0.1)
        T.lin(pred, 0).weight[:, ds:].mul_(3.0)  # z depends strongly on the action
    return spec, pol, pred, T.states(400, ds, seed)


def test_predictor_repair_holds_on_real_models() -> None:
    spec, pol, pred, s = _predictor_problem()
    before = T.residuals(spec, pol, pred, s)
    assert (before > 0).any(dim=1).sum() >= 10
    pred_hash = model_hash(pred)
    out = qp_repair(spec, pol, pred, s, max_relinearizations=20)
    after = T.residuals(spec, out.policy, pred, s)
    assert out.safe, out.info["post_check"]
    assert float(after.max()) <= TOL
    assert model_hash(pred) == pred_hash  # the predictor is frozen
    assert out.info["uses_predictor"] and out.info["exact_linearisation"] is True
    assert len(out.info["pattern_changes"]) == out.info["relinearizations"]


def test_predictor_repair_relinearises_until_real_models_agree() -> None:
    spec, pol, pred, s = _predictor_problem(seed=2, bound=0.3)
    out = qp_repair(spec, pol, pred, s, max_relinearizations=20)
    assert out.info["relinearizations"] >= 1 and out.info["pattern_changes"][0] > 0
    assert out.safe and float(T.residuals(spec, out.policy, pred, s).max()) <= TOL


def test_unverified_result_is_flagged_not_claimed() -> None:
    """With no re-linearisation allowed, a result the real predictor rejects is reported as such."""
    spec, pol, pred, s = _predictor_problem(seed=2, bound=0.3)
    with pytest.warns(RuntimeWarning, match="NOT verified"):
        out = qp_repair(spec, pol, pred, s, max_relinearizations=0)
    real_max = float(T.residuals(spec, out.policy, pred, s).max())
    assert real_max > TOL and not out.safe and out.info["status"] == "unverified"
    assert out.info["post_check"]["max_residual"] == pytest.approx(real_max, abs=1e-9)


def test_toy_predictor_spec_file() -> None:
    from sarpdsl.language.spec import load_spec
    spec = load_spec(SPECS / "toy_predictor.sarp")
    torch.manual_seed(3)
    pol, pred = mlp(3, [16, 16], 1), mlp(4, [16], 2)
    with torch.no_grad():
        T.lin(pred, 0).weight[:, 3:].mul_(4.0)
        T.lin(pred, -1).bias.add_(0.6)
        T.lin(pol, -1).weight.mul_(3.0)
    s = T.states(300, 3, 3)
    assert (T.residuals(spec, pol, pred, s) > 0).any()
    out = qp_repair(spec, pol, pred, s)
    assert out.safe and float(T.residuals(spec, out.policy, pred, s).max()) <= TOL


def test_nav_speed_spec_file_two_sided() -> None:
    from sarpdsl.language.spec import load_spec
    spec = load_spec(SPECS / "nav_speed.sarp")
    pol = T.scaled_policy(14, 2, 32, 8.0, 4)
    with torch.no_grad():
        T.lin(pol, -1).bias[0] = 0.45
    s = T.states(400, 14, 4).abs()
    r0 = T.residuals(spec, pol, None, s)
    assert (r0[:, 0] > 0).any() and (r0[:, 1] > 0).any()  # both v < 0 and v > 0.9 occur
    out = qp_repair(spec, pol, None, s)
    assert out.safe and float(T.residuals(spec, out.policy, None, s).max()) <= TOL


# ---------------------------------------------------------------------------- infeasibility


def test_contradictory_bounds_give_conflict_report() -> None:
    """v <= 0.5 and v >= 0.7 cannot both hold: every sample needs 0.2 of slack."""
    lay = T.layout(5, 2)
    v = Gather(np.array([lay.action_offset]), "v")
    spec = T.spec_of(lay, T.bound_constraint("v_max", v, "<=", 0.5), T.bound_constraint("v_min", v, ">=", 0.7))
    pol = T.scaled_policy(5, 2, 16, 1.0, 5)
    s = T.states(50, 5, 5)
    with pytest.raises(InfeasibleRepairError) as err:
        qp_repair(spec, pol, None, s)
    rep = err.value.report
    assert isinstance(rep, ConflictReport)
    assert set(rep.by_constraint) <= {"v_max", "v_min"} and rep.rows
    assert rep.total_slack == pytest.approx(0.2 * rep.samples_considered, rel=1e-4)
    assert all(0 <= row["sample"] < 50 for row in rep.rows)
    assert "infeasible" in str(err.value) and "v_m" in str(err.value)
    assert rep.to_dict()["rows_considered"] == rep.rows_considered


def test_constraint_the_last_layer_cannot_change() -> None:
    """A violated state-only requirement is reported as unchangeable, with its exact slack."""
    lay = T.layout(4, 2)
    x0 = Gather(np.array([0]), "x")
    spec = T.spec_of(lay, T.bound_constraint("frozen", x0, "<=", 0.0))
    pol = T.scaled_policy(4, 2, 8, 1.0, 6)
    s = T.states(20, 4, 6)
    with pytest.raises(InfeasibleRepairError) as err:
        qp_repair(spec, pol, None, s)
    rep = err.value.report
    assert isinstance(rep, ConflictReport)
    assert rep.unchangeable == int((s[:, 0] > 0).sum())
    assert rep.total_slack == pytest.approx(float(s[:, 0].clamp(min=0).sum()), rel=1e-5)


# ---------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("name", "build", "why"),
    [
        ("abs_ge", lambda a, a2: (Abs(a), ">=", 1.0), "concave"),
        ("min_le", lambda a, a2: (Reduce("min", a2), "<=", 0.0), "concave"),
        ("max_ge", lambda a, a2: (Reduce("max", a2), ">=", 0.0), "concave"),
        ("mixed", lambda a, a2: (Linear(((1.0, Reduce("max", a2)), (1.0, Reduce("min", a2)))), "<=", 1.0), "neither"),
        ("abs_of_max", lambda a, a2: (Abs(Linear(((1.0, Reduce("max", a2)),), -1.0)), "<=", 1.0), "not convex"),
    ],
)
def test_nonconvex_constraints_are_rejected(name, build, why) -> None:
    lay = T.layout(4, 3)
    a = T.action(lay)
    a2 = Gather(a.index.reshape(1, 3), "a")  # shape (1, 3): reductions give shape (1,)
    expr, sense, bound = build(a, a2)
    spec = T.spec_of(lay, T.bound_constraint(name, expr, sense, bound))
    with pytest.raises(RepairError) as err:
        qp_repair(spec, T.scaled_policy(4, 3, 8, 1.0, 0), None, T.states(10, 4))
    msg = str(err.value)
    assert f"`{name}`" in msg and str(T.SPAN) in msg and why in msg and "method='sarp'" in msg


def test_policy_with_output_activation_is_rejected() -> None:
    spec, _, s = _rate_problem(n=10)
    pol = mlp(8, [16], 10, out_activation="tanh")
    with pytest.raises(RepairError, match="ends in Tanh"):
        qp_repair(spec, pol, None, s)


def test_shape_errors_name_both_shapes() -> None:
    spec, pol, _ = _rate_problem(n=10)
    with pytest.raises(ShapeError) as err:
        qp_repair(spec, pol, None, torch.zeros(5, 7))
    assert "(5, 7)" in str(err.value) and "(N, 8)" in str(err.value)
    with pytest.raises(ShapeError):
        qp_repair(spec, mlp(8, [16], 9), None, torch.zeros(5, 8))
    with pytest.raises(ModelFormatError):
        qp_repair(spec, nn.Sequential(nn.Linear(8, 10), nn.GELU()), None, torch.zeros(5, 8))


def test_bad_options_and_unknown_solver() -> None:
    spec, pol, s = _rate_problem(n=10)
    bad: list[dict[str, Any]] = [{"margin": -1.0}, {"fidelity": float("nan")}, {"tolerance": -1.0}, {"time_limit": 0.0},
                                 {"blas_threads": 0}]
    for kw in bad:
        with pytest.raises(RepairError):
            qp_repair(spec, pol, None, s, **kw)
    with pytest.raises(RepairError, match="not installed"):
        qp_repair(spec, pol, None, s, solver="NOPE")


# ---------------------------------------------------------------------------- solvers


def test_falls_back_when_clarabel_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    spec, pol, s = _rate_problem(n=120, ds=6, da=6, hidden=16, seed=7)
    real_solve = cp.Problem.solve

    def flaky(self, *args, **kwargs):
        if kwargs.get("solver") == "CLARABEL":
            raise cp.error.SolverError("simulated Clarabel failure")
        return real_solve(self, *args, **kwargs)

    monkeypatch.setattr(cp.Problem, "solve", flaky)
    out = qp_repair(spec, pol, None, s)
    assert out.info["solver"] == "OSQP" and out.safe
    first = out.info["solver_attempts"][0]
    assert first["solver"] == "CLARABEL" and "simulated" in first["error"]
    assert float(T.residuals(spec, out.policy, None, s).max()) <= TOL


def test_every_solver_failing_is_a_repair_error(monkeypatch: pytest.MonkeyPatch) -> None:
    spec, pol, s = _rate_problem(n=60, ds=6, da=6, hidden=16, seed=7)

    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("down")

    monkeypatch.setattr(cp.Problem, "solve", broken)
    with pytest.raises(RepairError, match="every QP solver failed"):
        qp_repair(spec, pol, None, s)


def test_repair_dispatches_method_qp() -> None:
    from sarpdsl.repairing.sarp import repair
    spec, pol, s = _rate_problem(n=150, seed=8)
    res = repair(spec, pol, None, s, method="qp", progress=False)
    assert res.safe and res.method == "qp"
    assert res.info["qp"]["status"] == "optimal"


def test_input_policy_not_mutated() -> None:
    spec, pol, s = _rate_problem(n=100, seed=9)
    snap = copy.deepcopy(pol.state_dict())
    qp_repair(spec, pol, None, s)
    for k, v in pol.state_dict().items():
        assert torch.equal(v, snap[k])


def test_const_only_linear_terms_encode() -> None:
    """Constants and scaled terms inside Linear encode (sanity for the encoder on the solve path)."""
    lay = T.layout(3, 2)
    a = T.action(lay)
    expr = Linear(((2.0, a), (1.0, Const(0.5))), -0.25)  # 2a + 0.25
    spec = T.spec_of(lay, T.bound_constraint("lin", expr, "<=", 1.0))
    pol = T.scaled_policy(3, 2, 8, 4.0, 10)
    s = T.states(80, 3, 10)
    out = qp_repair(spec, pol, None, s)
    assert out.safe and float(T.residuals(spec, out.policy, None, s).max()) <= TOL
