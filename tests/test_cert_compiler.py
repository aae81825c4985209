"""The compiled float64 network equals joint_forward + Constraint.residual.evaluate."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.certification.compiler import ACT_RELU, compile_constraints, compile_spec
from sarpdsl.certification.examples import composed_example, constraint, navigation_spec, toy_layout
from sarpdsl.errors import CertificationError, ShapeError
from sarpdsl.ir import Abs, Gather, Linear, Reduce
from sarpdsl.networks.compose import joint_forward
from sarpdsl.networks.models import mlp

torch.set_num_threads(1)


def _reference(layout, policy, predictor, cons, s: torch.Tensor) -> torch.Tensor:
    p64 = policy.double()
    f64 = predictor.double() if predictor is not None else None
    with torch.no_grad():
        x = joint_forward(layout, p64, f64, s)
        return torch.cat([c.residual.evaluate(x) for c in cons], 1)


@pytest.mark.parametrize("case", [(1, "relu", "softmax"), (2, "tanh", "sigmoid"), (5, "relu", None), (6, "tanh", "softmax")])
def test_compiled_residuals_match_plain_models(case) -> None:
    seed, act, out = case
    if out is None:
        torch.manual_seed(seed)
        layout = toy_layout(5, 3)
        policy = mlp(5, [16, 8], 3, activation=act)
        predictor = None
        ao = layout.action_offset
        a = Gather(np.arange(ao, ao + 3))
        cons = [
            constraint("a", a, "<=", 0.5),
            constraint("d", Abs(a), "<=", 1.0),
            constraint("m", Reduce("max", Abs(Gather(np.arange(ao, ao + 3).reshape(1, 3)))), ">=", -1.0),
        ]
    else:
        layout, policy, predictor, cons = composed_example(seed, act, out)
    net = compile_constraints(layout, policy, predictor, cons)
    s = torch.randn(2000, layout.state.size, dtype=torch.float64) * 2
    ref = _reference(layout, policy, predictor, cons, s)
    with torch.no_grad():
        got = net.residuals(s)
        mod = net.as_module()(s)
    assert got.shape == ref.shape == (2000, sum(c.count for c in cons))
    assert (got - ref).abs().max().item() < 1e-10
    assert (mod - ref).abs().max().item() < 1e-10
    assert net.out_dim == ref.shape[1]
    # rows and thresholds are consistent with the constraints
    for ci, c in enumerate(cons):
        start, stop = net.constraint_rows[ci]
        assert stop - start == c.count
        assert all(net.rows[r].constraint == ci for r in range(start, stop))


def test_softmax_probability_bound_is_rewritten_to_the_logit() -> None:
    spec = navigation_spec(0.1)
    torch.manual_seed(0)
    policy = mlp(14, [32], 2)
    predictor = mlp(16, [16], 2, out_activation="softmax")
    net = compile_spec(spec, policy, predictor)
    # the collision row is a post-mapped logit difference: no sigmoid neuron in the layers
    assert net.post_kind.tolist() == [3]
    assert all(int(np.sum(lay.act == 3)) == 0 for lay in net.layers)
    s = torch.rand(500, 14, dtype=torch.float64) * 3
    ref = _reference(spec.layout, policy, predictor, spec.constraints, s)
    with torch.no_grad():
        assert (net.residuals(s) - ref).abs().max().item() < 1e-12


def test_pickle_round_trip_keeps_the_function() -> None:
    layout, policy, predictor, cons = composed_example(3, "relu", "sigmoid")
    net = compile_constraints(layout, policy, predictor, cons)
    s = torch.randn(50, layout.state.size, dtype=torch.float64)
    with torch.no_grad():
        before = net.residuals(s)
    net2 = pickle.loads(pickle.dumps(net))
    with torch.no_grad():
        assert torch.equal(net2.residuals(s), before)


def test_relu_only_detection_and_identity_carries() -> None:
    torch.manual_seed(0)
    layout = toy_layout(4, 2)
    policy = mlp(4, [8, 8], 2)
    a = Gather(np.arange(4, 6))
    net = compile_constraints(layout, policy, None, [constraint("a", Abs(a), "<=", 1.0)])
    assert net.relu_only
    assert net.n_relu() == 16 + 4  # 2x8 hidden + relu(e), relu(-e) for each of the 2 actions
    tanh_net = compile_constraints(layout, mlp(4, [8], 2, activation="tanh"), None, [constraint("a", a, "<=", 1.0)])
    assert not tanh_net.relu_only
    assert any(int(np.sum(lay.act == ACT_RELU)) == 0 for lay in tanh_net.layers)


def test_unsupported_models_are_rejected_clearly() -> None:
    layout = toy_layout(3, 3, 3)
    z = Gather(np.arange(layout.feature_offset, layout.feature_offset + 3))
    cons = [constraint("z", z, "<=", 0.5)]
    policy = mlp(3, [4], 3)
    with pytest.raises(CertificationError, match="3 classes"):
        compile_constraints(layout, policy, mlp(6, [4], 3, out_activation="softmax"), cons)
    with pytest.raises(CertificationError, match="unsupported layer"):
        compile_constraints(layout, nn.Sequential(nn.Linear(3, 3), nn.ELU(), nn.Linear(3, 3)), mlp(6, [4], 3), cons)
    with pytest.raises(ShapeError):
        compile_constraints(layout, mlp(4, [4], 3), mlp(6, [4], 3), cons)
    with pytest.raises(CertificationError):
        compile_constraints(layout, policy, mlp(6, [4], 3), [])


def test_monotone_rewrite_handles_negative_coefficients() -> None:
    torch.manual_seed(1)
    layout = toy_layout(3, 2, 2)
    policy = mlp(3, [8], 2, out_activation="tanh")
    predictor = mlp(5, [8], 2, out_activation="sigmoid")
    ao, zo = layout.action_offset, layout.feature_offset
    cons = [
        constraint("p_low", Gather(np.array([zo])), ">=", 0.3),
        constraint("a_low", Linear(((-3.0, Gather(np.array([ao + 1]))),), 0.2), "<=", 0.5),
    ]
    net = compile_constraints(layout, policy, predictor, cons)
    assert sorted(net.post_kind.tolist()) == [2, 3]
    assert np.all(net.post_scale > 0)
    s = torch.randn(300, 3, dtype=torch.float64) * 3
    ref = _reference(layout, policy, predictor, cons, s)
    with torch.no_grad():
        assert (net.residuals(s) - ref).abs().max().item() < 1e-12


def test_relu_pairs_that_carry_a_value_compile_to_identity_neurons() -> None:
    """A plain Sequential carries v past a ReLU layer as relu(v), relu(-v) read back as their difference
    (the predictor switch does): the compiler makes each pair one identity neuron, the same function,
    and CROWN then bounds the carried values exactly (a pair straddling 0 is relaxed twice otherwise).
    Rows that only look alike (negated but read back with equal coefficients: |.|) stay ReLUs."""
    from sarpdsl.certification.backend import make_backend

    layout = toy_layout(2, 2)
    first = nn.Linear(2, 7)
    second = nn.Linear(7, 2)
    with torch.no_grad():
        # v = x1 + 2 x2 + 0.25 and u = x1 + 2 x2, each as a pair; 0.5 x1 as a pair read back as |0.5 x1|; one plain unit
        first.weight.copy_(torch.tensor([[1.0, 2.0], [-1.0, -2.0], [1.0, 2.0], [-1.0, -2.0], [0.5, 0.0], [-0.5, 0.0],
                                         [3.0, 1.0]]))
        first.bias.copy_(torch.tensor([0.25, -0.25, 0.0, 0.0, 0.0, 0.0, -1.0]))
        # row 0: 2 v - 2 u = 0.5 for every input; row 1: |0.5 x1| + relu(3 x1 + x2 - 1)
        second.weight.copy_(torch.tensor([[2.0, -2.0, -2.0, 2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]))
        second.bias.zero_()
    policy = nn.Sequential(first, nn.ReLU(), second).double()
    ao = layout.action_offset
    cons = [constraint("a", Linear(((1.0, Gather(np.arange(ao, ao + 2))),), 0.0), "<=", 0.0)]
    net = compile_constraints(layout, policy, None, cons)
    assert net.n_relu() == 3  # the two carry pairs are identity neurons; |0.5 x1|'s pair and the plain unit stay
    s = torch.from_numpy(np.random.default_rng(0).uniform(-3, 3, (4000, 2)))
    np.testing.assert_allclose(net.residuals(s).numpy(), _reference(layout, policy, None, cons, s).numpy(), atol=1e-12)
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])  # v and u straddle 0
    ub = make_backend("crown").upper(net, lo[None], hi[None])[0]
    dense = net.residuals(torch.from_numpy(np.random.default_rng(1).uniform(lo, hi, (20000, 2)))).amax(0).numpy()
    assert np.all(ub >= dense - 1e-9)
    assert abs(ub[0] - 0.5) < 1e-9  # the constant 2 v - 2 u, bounded exactly
