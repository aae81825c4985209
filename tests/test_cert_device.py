"""Device-rounding bounds (`compile_constraints(device_rounding=True)` + `NativeCrown(device_rounding=u)`).

* the unfused compilation is the same computation, with annotations the fused one does not carry;
* its bounds dominate the models *as they run in float32* (dense float32 samples) and the exact
  maximum (MILP), on random ReLU models with consecutive Linears and a predictor reading the state;
* a float32 cancellation that the exact model does not have is not certified in float32 semantics
  (and is in float64);
* on a 28-layer composition (a switch of switches) the bound stays close to CROWN's where the
  budget added afterwards grows past 100, so `certify` proves a constraint it could not before.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from _soundness import check_crown_milp_samples
from test_switch import _models

from sarpdsl.certification import certify
from sarpdsl.certification.backend import NativeCrown
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.certification.falsify import PlainModels
from sarpdsl.certification.fperror import U32, ErrorModel, float32_joint_forward
from sarpdsl.certification.recheck import recheck_certificate
from sarpdsl.certification.switch import predictor_switch
from sarpdsl.language.spec import as_spec

torch.set_num_threads(1)

SPEC = """
state  x[3]
action a[t=4]
feature z[2]
predictor input = [x, a]
constraint z_lim: z <= 0.5
constraint a_rate: |Δa| <= 0.8
certify box:
    over x in [-1, 1]
    ensure z_lim, a_rate
"""


def _random_models(seed: int) -> tuple[object, torch.nn.Sequential, torch.nn.Sequential]:
    torch.manual_seed(seed)
    policy = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.ReLU(), torch.nn.Linear(16, 8),
                                 torch.nn.Linear(8, 12), torch.nn.ReLU(), torch.nn.Linear(12, 4))  # two Linears in a row
    predictor = torch.nn.Sequential(torch.nn.Linear(7, 16), torch.nn.ReLU(), torch.nn.Linear(16, 2))
    return as_spec(SPEC), policy.double(), predictor.double()


def _float32_residuals(spec, m: PlainModels, s: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """(N, R) residuals of the float32 models at states s (N, Ds), evaluated exactly from their outputs."""
    with torch.no_grad():
        x = float32_joint_forward(spec.layout, m.policy, m.predictor, torch.from_numpy(s))
        return torch.cat([c.residual.evaluate(x).reshape(s.shape[0], -1) for c in spec.constraints], 1).numpy()


def test_the_unfused_compilation_is_the_same_computation() -> None:
    spec, policy, predictor = _random_models(0)
    cons = list(spec.constraints)
    net = compile_constraints(spec.layout, policy, predictor, cons)
    dnet = compile_constraints(spec.layout, policy, predictor, cons, device_rounding=True)
    s = torch.from_numpy(np.random.default_rng(0).uniform(-2, 2, (500, 3)))
    np.testing.assert_allclose(dnet.residuals(s).numpy(), net.residuals(s).numpy(), rtol=0, atol=1e-12)
    assert len(dnet.layers) > len(net.layers)  # nothing fused
    assert all(lay.rounded is None for lay in net.layers)
    assert all(lay.rounded is not None and lay.state_copy is not None for lay in dnet.layers)
    assert dnet.layers[0].rounded is not None and set(dnet.layers[0].rounded.tolist()) <= {0, 3}
    assert int(dnet.layers[-1].rounded.sum()) == 0  # the residual is evaluated exactly


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_device_bounds_dominate_float32_runs_and_the_exact_maximum(seed: int) -> None:
    spec, policy, predictor = _random_models(seed)
    m = PlainModels.of(spec.layout, policy, predictor, "float32")
    cons = list(spec.constraints)
    net = compile_constraints(spec.layout, m.policy, m.predictor, cons)
    dnet = compile_constraints(spec.layout, m.policy, m.predictor, cons, device_rounding=True)
    rng = np.random.default_rng(seed)
    for _ in range(2):
        c = rng.uniform(-0.8, 0.8, 3)
        lo, hi = c - 0.2, c + 0.2
        dev = NativeCrown(device_rounding=U32).upper(dnet, lo[None], hi[None])[0]
        exact = check_crown_milp_samples(net, lo, hi, n_rows=3)
        crown = NativeCrown().upper(net, lo[None], hi[None])[0]
        rows = np.sort(np.argsort(-crown)[:3])
        assert np.all(dev[rows] >= exact.upper - 1e-9)
        s = rng.uniform(lo, hi, (40_000, 3))
        s[:8000] = np.where(rng.random((8000, 3)) < 0.5, lo, hi)
        assert np.all(dev >= _float32_residuals(spec, m, s).max(0))
        assert np.all(dev >= crown - 1e-9) and np.all(dev - crown <= 1e-3 * (1.0 + np.abs(crown)))


def _difference_of_relus(spec, w: list[float], b: list[float]):  # type: ignore[no-untyped-def]
    """a = relu(w0 x + b0) - relu(w1 x + b1) -> (float64 policy, its float32 PlainModels, the device-rounding net)."""
    policy = torch.nn.Sequential(torch.nn.Linear(1, 2), torch.nn.ReLU(), torch.nn.Linear(2, 1)).double()
    with torch.no_grad():
        policy[0].weight.copy_(torch.tensor([[w[0]], [w[1]]]))
        policy[0].bias.copy_(torch.tensor(b))
        policy[2].weight.copy_(torch.tensor([[1.0, -1.0]]))
        policy[2].bias.zero_()
    m = PlainModels.of(spec.layout, policy, None, "float32")
    return policy, m, compile_constraints(spec.layout, m.policy, None, list(spec.constraints), device_rounding=True)


CANCEL_SPEC = """
state  x[1]
action a[1]
constraint a_lim: a <= 1.5
certify box:
    over x in [0.5, 1.0]
    ensure a_lim
"""


def test_a_float32_cancellation_is_not_certified_in_float32() -> None:
    """a = relu(1e8 x + 1) - relu(1e8 x) is 1 exactly, but in float32 the +1 is lost in the rounding of
    1e8 x (ulp 4 to 8) and a takes values up to 8: a <= 1.5 holds in float64, not on a float32 device."""
    spec = as_spec(CANCEL_SPEC)
    policy, m, dnet = _difference_of_relus(spec, [1e8, 1e8], [1.0, 0.0])
    lo, hi = np.array([[0.5]]), np.array([[1.0]])
    assert float(NativeCrown(device_rounding=U32).upper(dnet, lo, hi)[0, 0]) > 0.0  # residual a - 1.5 may exceed 0
    assert float(NativeCrown(device_rounding=2.0**-53).upper(dnet, lo, hi)[0, 0]) < 0.0
    with torch.no_grad():
        run = m.policy(torch.linspace(0.5, 1.0, 20_001, dtype=torch.float32)[:, None]).max()
    assert float(run) > 1.5  # the float32 model does break it
    assert certify(spec, policy, None, time_budget=5, seed=0).verdict != "HOLDS"
    assert certify(spec, policy, None, time_budget=5, seed=0, semantics="float64").verdict == "HOLDS"


SUM_SPEC = """
state  x[1]
action a[1]
constraint a_lim: a <= 7.9
certify box:
    over x in [4.25, 7.5]
    ensure a_lim
"""


def test_a_float32_sum_that_rounds_up_is_not_certified_in_float32() -> None:
    """a = relu(x + 1e8) - relu(1e8) is x <= 7.5 exactly, but float32 rounds x + 1e8 to 1e8 + 8 (ulp 8): the
    state is read almost exactly, so only the rounding of the sum itself can keep a <= 7.9 from HOLDS."""
    spec = as_spec(SUM_SPEC)
    policy, m, dnet = _difference_of_relus(spec, [1.0, 0.0], [1e8, 1e8])
    with torch.no_grad():
        assert float(m.policy(torch.tensor([[5.0]])).item()) == 8.0  # the device's value
    lo, hi = np.array([[4.25]]), np.array([[7.5]])
    assert float(NativeCrown(device_rounding=U32).upper(dnet, lo, hi)[0, 0]) >= 0.1  # 8 - 7.9
    assert float(NativeCrown(device_rounding=2.0**-53).upper(dnet, lo, hi)[0, 0]) < 0.0
    assert certify(spec, policy, None, time_budget=5, seed=0).verdict == "VIOLATED"


NEAR = """
certify near:
    around samples eps 0.04
    ensure a_rate
"""


def test_a_deep_composition_keeps_a_tight_bound_and_its_certificate() -> None:
    spec, primary, fallback, predictor = _models()
    sw, _ = predictor_switch(spec, primary, fallback, predictor, ramp=0.5)
    deep, _ = predictor_switch(spec, sw, fallback, predictor, ramp=0.5)  # a switch of switches
    m = PlainModels.of(spec.layout, deep, predictor, "float32")
    cons = tuple(spec.constraints)
    net = compile_constraints(spec.layout, m.policy, m.predictor, cons)
    dnet = compile_constraints(spec.layout, m.policy, m.predictor, cons, device_rounding=True)
    assert len(net.layers) >= 25
    c = np.random.default_rng(0).uniform(-0.9, 0.9, (6, 2))
    lo, hi = c - 0.05, c + 0.05
    crown = NativeCrown().upper(net, lo, hi)
    after = ErrorModel(net, spec.layout, m.policy, m.predictor, cons, "float32").residual_upper(crown, lo, hi)[0]
    dev = NativeCrown(device_rounding=U32).upper(dnet, lo, hi)
    assert (after - crown).max() > 100.0  # the budget added afterwards: useless at this depth
    assert (dev - crown).max() < 1e-2 and np.all(dev >= crown - 1e-9)
    s = np.random.default_rng(1).uniform(lo[0], hi[0], (20_000, 2))
    assert np.all(dev[0] >= _float32_residuals(spec, m, s).max(0))
    near = as_spec(SPEC_SWITCH_NEAR)
    # the engine alone (guard_tail=False: the switch's final guard layer would prove a_rate from its own weights)
    with_dev = certify(near, deep, predictor, samples=c, domains=["near"], time_budget=5, seed=0, guard_tail=False)
    without = certify(near, deep, predictor, samples=c, domains=["near"], time_budget=5, seed=0, device_bounds=False,
                      guard_tail=False)
    assert with_dev.verdict == "HOLDS", with_dev.summary()  # a_rate holds by construction (the guard)
    assert without.verdict == "UNKNOWN"
    assert with_dev.provenance["config"]["device_bounds"] == [True]
    leaves = [leaf for c in with_dev.constraints for p in c.proofs for leaf in p["leaves"]]
    assert leaves and all("device" in leaf[1] for leaf in leaves)  # the proofs name the bound that closed them
    check = recheck_certificate(with_dev, near, deep, predictor, samples=c)
    assert check.ok, check.lines()
    assert any("native-crown-device" in e.methods for e in check.entries)  # the independent engines could not


SPEC_SWITCH_NEAR = copy.copy(__import__("test_switch").SPEC) + NEAR


def test_cli_device_bounds_flag(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from sarpdsl.cli import main
    from sarpdsl.networks.models import save_model

    (tmp_path / "s.sarp").write_text(CANCEL_SPEC)
    save_model(_difference_of_relus(as_spec(CANCEL_SPEC), [1e8, 1e8], [1.0, 0.0])[0], tmp_path / "p.sarpmodel")
    for flag, used in (("--device-bounds", True), ("--no-device-bounds", False)):
        out = tmp_path / flag
        assert main(["certify", str(tmp_path / "s.sarp"), "--policy", str(tmp_path / "p.sarpmodel"), "--no-html",
                     "--no-progress", "--time-budget", "2", "--out", str(out), flag]) == 1  # 1: not HOLDS
        cert = json.loads((out / "certificate.json").read_text())
        assert cert["provenance"]["config"]["device_bounds"] == [used]
        assert cert["verdict"] != "HOLDS"  # the float32 cancellation either way
