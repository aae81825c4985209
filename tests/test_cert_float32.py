"""Float semantics of certificates: HOLDS speaks about float32 inference unless semantics="float64".

* constructed nets where float64 certification says HOLDS but float32 inference violates (huge
  cancelling weights: a narrow pair and a wide layer); the float32-sound mode must not say HOLDS;
* the float32 error budget dominates the observed float32-vs-float64 differences on random nets;
* the float64 bound-arithmetic budget is tiny but present, and HOLDS entries satisfy
  upper_bound <= threshold - margin exactly (no clamp), with the proved volume equal to 1.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.certification import certify
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.certification.examples import composed_example, constraint, toy_layout, toy_spec
from sarpdsl.certification.fperror import ErrorModel, float32_joint_forward
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Gather
from sarpdsl.networks.compose import joint_forward

torch.set_num_threads(1)


def _cancelling_pair() -> tuple[nn.Sequential, float, np.ndarray, np.ndarray]:
    """a = relu(1e5 s - 1e-3) - relu(1e5 s) = -1e-3 exactly on s in [1, 1.0001]; float32 loses the 1e-3."""
    pol = nn.Sequential(nn.Linear(1, 2), nn.ReLU(), nn.Linear(2, 1))
    with torch.no_grad():
        pol[0].weight.copy_(torch.tensor([[1e5], [1e5]]))
        pol[0].bias.copy_(torch.tensor([-1e-3, 0.0]))
        pol[2].weight.copy_(torch.tensor([[1.0, -1.0]]))
        pol[2].bias.zero_()
    return pol, -5e-4, np.array([1.0]), np.array([1.0001])


def _cancelling_wide(width: int = 256) -> tuple[nn.Sequential, float, np.ndarray, np.ndarray]:
    """a = sum_i (+-1) relu(1e5 s + c_i): the large terms cancel exactly, leaving sum(+-c_i) = -0.01."""
    g = torch.Generator().manual_seed(0)
    c = 0.01 * torch.rand(width, generator=g, dtype=torch.float64)
    sign = torch.tensor([1.0, -1.0]).repeat(width // 2).to(torch.float64)
    pol = nn.Sequential(nn.Linear(1, width), nn.ReLU(), nn.Linear(width, 1)).float()
    with torch.no_grad():
        pol[0].weight.fill_(1e5)
        pol[0].bias.copy_(c.float())
        pol[2].weight.copy_(sign.float()[None, :])
        # the output bias sets the exact value to -0.01 (computed from the float32-rounded c)
        exact_sum = float((sign * pol[0].bias.double()).sum())
        pol[2].bias.fill_(-0.01 - exact_sum)
    return pol, -0.004, np.array([1.0]), np.array([1.001])


@pytest.mark.parametrize("make", [_cancelling_pair, _cancelling_wide])
def test_float64_holds_but_float32_violates_is_never_float32_holds(make) -> None:
    pol, thr, lo, hi = make()
    pol = pol.float()
    layout = toy_layout(1, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=lo, upper=hi)
    s = torch.linspace(float(lo[0]), float(hi[0]), 2001, dtype=torch.float64)[:, None]
    with torch.no_grad():
        y32 = pol(s.float()).double()[:, 0]
        y64 = copy.deepcopy(pol).double()(s)[:, 0]
    # the construction: float64 (= exact up to 1e-9 here) is below the threshold, float32 torch inference above it
    assert float(y64.max()) < thr - 1e-4
    assert float(y32.max()) > thr
    c64 = certify(spec, pol, None, time_budget=5, semantics="float64").constraints[0]
    assert c64.verdict == "HOLDS" and c64.upper_bound <= thr - c64.margin
    c32 = certify(spec, pol, None, time_budget=5).constraints[0]  # float32 is the default
    assert c32.verdict != "HOLDS"
    assert c32.upper_bound >= float(y32.max())  # sound for the float32 model
    if c32.verdict == "VIOLATED":  # the counterexample is real in float32 torch inference
        assert c32.counterexample is not None
        st = torch.tensor([c32.counterexample["state"]], dtype=torch.float64)
        assert lo[0] <= st[0, 0].item() <= hi[0]
        with torch.no_grad():
            v32 = pol(st.float()).double().item()
            v64 = copy.deepcopy(pol).double()(st).item()
        assert v32 > thr > v64
        assert c32.counterexample["value"] == pytest.approx(v32, abs=1e-12)


@pytest.mark.parametrize("case", [(1, "relu", "softmax"), (2, "tanh", "sigmoid"), (3, "relu", "sigmoid")])
def test_float32_budget_dominates_observed_float32_error(case) -> None:
    seed, act, pred_out = case
    layout, pol, pred, cons = composed_example(seed, act, pred_out)
    p32, f32 = copy.deepcopy(pol).float(), copy.deepcopy(pred).float()
    net = compile_constraints(layout, p32, f32, cons)
    em = ErrorModel(net, layout, p32, f32, cons, "float32")
    rng = np.random.default_rng(seed)
    for scale in (1.0, 0.05):
        c = rng.normal(0, 1, 6)
        lo, hi = c - scale, c + scale
        s = torch.from_numpy(lo + (hi - lo) * rng.random((20_000, 6)))
        with torch.no_grad():
            x32 = float32_joint_forward(layout, p32, f32, s)
            x64 = joint_forward(layout, copy.deepcopy(p32).double(), copy.deepcopy(f32).double(), s)
        r32 = np.concatenate([k.residual.evaluate(x32).numpy() for k in cons], 1)
        r64 = np.concatenate([k.residual.evaluate(x64).numpy() for k in cons], 1)
        observed = np.abs(r32 - r64).max(0)
        budget = em.inference_error(lo[None], hi[None])[0]
        assert np.all(budget >= observed), (observed, budget)
        assert float(budget.max()) < 1e-2  # and not vacuous
        # the float64 bound-arithmetic budget is orders of magnitude smaller, but present
        raw_e, fuse = em.bound_error(lo[None], hi[None])
        assert 0.0 < float(raw_e.max()) < 1e-6 and float(fuse.max()) < 1e-6


def test_float64_semantics_adds_no_inference_error_and_records_dtype() -> None:
    layout, pol, pred, cons = composed_example(1, "relu", "softmax")
    em = ErrorModel(compile_constraints(layout, pol, pred, cons), layout, pol, pred, cons, "float64")
    lo, hi = -np.ones((1, 6)), np.ones((1, 6))
    assert np.all(em.inference_error(lo, hi) == 0.0)
    spec = toy_spec(layout, cons[:1], lower=-0.1 * np.ones(6), upper=0.1 * np.ones(6))
    c64 = certify(spec, pol, pred, time_budget=2, semantics="float64")
    assert c64.dtype == "float64" and c64.to_json()["error_model"]["semantics"] == "float64"
    c32 = certify(spec, pol, pred, time_budget=2)
    assert c32.dtype == "float32" and c32.to_json()["error_model"]["unit_roundoff"] == 2.0**-24
    for cert in (c64, c32):  # the budget used, per root box
        b = cert.constraints[0].error_budget
        assert len(b["per_box"]) == cert.constraints[0].boxes["total"] and min(b["per_box"]) > 0.0
    assert c32.constraints[0].error_budget["max_inference"] > 1e3 * c64.constraints[0].error_budget["max_arithmetic"]
    with pytest.raises(CertificationError, match="semantics"):
        certify(spec, pol, pred, semantics="float16")


def test_holds_entries_are_consistent_without_clamping() -> None:
    """HOLDS: upper_bound <= threshold - margin in float64 as written, proved volume exactly 1, proofs cover the box."""
    pol, _, lo, hi = _cancelling_pair()
    layout = toy_layout(1, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    # exact maxima: -1e-3 on [1, 1.0001]; 0 on [-4, 1.0001] (both ReLUs unstable: needs splitting)
    for thr, box_lo in ((-9.9e-4, lo), (0.0, lo), (1e-5, lo - 5.0), (1.0, lo - 5.0)):
        spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=box_lo, upper=hi)
        e = certify(spec, pol, None, time_budget=5, backend="crown-ibp", semantics="float64").constraints[0]
        assert e.verdict == "HOLDS", e
        assert e.upper_bound <= e.threshold - e.margin
        assert e.volume_fraction == {"holds": 1.0, "refuted_at_point": 0.0, "open": 0.0}
        assert len(e.proofs) == 1 and sum(0.5 ** len(p.split(",")) if p else 1.0 for p, _, _ in e.proofs[0]["leaves"]) == 1.0
        assert all(b <= e.threshold - e.margin for _, _, b in e.proofs[0]["leaves"])


def test_counterexample_sign_is_exact_at_ties() -> None:
    """A residual within float64 rounding of 0 is re-evaluated exactly: 0 is not a violation, one ulp above is."""
    from sarpdsl.certification.falsify import PlainModels, _exact, verify_states

    layout = toy_layout(1, 1)
    pol = nn.Sequential(nn.Linear(1, 1))
    with torch.no_grad():
        pol[0].weight.fill_(1.0)
        pol[0].bias.zero_()
    a = Gather(np.array([layout.action_offset]), "a")
    con = constraint("a", a, "<=", 0.1)
    models = PlainModels.of(layout, pol, None, "float64")
    r = verify_states(models, con, np.array([[0.1], [np.nextafter(0.1, 1.0)], [0.0999]]))[:, 0]
    assert r[0] == 0.0 and r[1] > 0.0 and r[2] < 0.0
    # the exact evaluator agrees with the float64 one on every atom of a composed spec
    layout, pol, pred, cons = composed_example(1, "relu", "softmax")
    x = joint_forward(layout, pol.double(), pred.double(), torch.randn(3, 6, dtype=torch.float64)).detach()
    for c in cons:
        ref = c.residual.evaluate(x).numpy()
        for m in range(3):
            ex = np.array([float(v) for v in _exact(c.residual, x[m].numpy()).reshape(-1)])
            np.testing.assert_allclose(ex, ref[m], rtol=1e-12, atol=1e-12)
