"""Planted violations: known unsafe regions give VIOLATED with real counterexamples; safe ones HOLD.

Also: around-samples domains, per-box counts and volume fractions, the certificate JSON
schema, and identical verdicts through a (pickling) executor with other chunking.
"""

from __future__ import annotations

import copy
import json
import pickle

import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.certification import Certificate, certify
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec
from sarpdsl.errors import CertificationError, DataError
from sarpdsl.ir import Gather
from sarpdsl.networks.compose import joint_forward

torch.set_num_threads(1)


def _set(layer: nn.Module, weight: list[list[float]], bias: list[float]) -> None:
    assert isinstance(layer, nn.Linear)
    with torch.no_grad():
        layer.weight.copy_(torch.tensor(weight))
        layer.bias.copy_(torch.tensor(bias))


def _planted_policy() -> nn.Sequential:
    """a = 10 relu(s0 - 0.8) + 0.01 (relu noise) - 0.5: unsafe (a > 0) exactly where s0 > ~0.85."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 1))
    _set(net[0], [[1.0, 0, 0], [0.3, -0.5, 0.2], [-0.2, 0.4, 0.7], [0.1, 0.1, -0.6]], [-0.8, 0.1, 0.0, 0.05])
    _set(net[2], [[10.0, 0.01, 0.01, 0.01]], [-0.5])
    return net


def _action_spec(lower, upper, eps=None):
    layout = toy_layout(3, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    return toy_spec(layout, [constraint("a_max", a, "<=", 0.0, unit="rad")], lower=lower, upper=upper, eps=eps)


def _true_residual(spec, policy, predictor, state) -> float:
    p64 = copy.deepcopy(policy).double()
    f64 = copy.deepcopy(predictor).double() if predictor is not None else None
    with torch.no_grad():
        x = joint_forward(spec.layout, p64, f64, torch.from_numpy(np.asarray(state, dtype=np.float64)[None, :]))
        return float(spec.constraints[0].residual.evaluate(x).max())


def test_planted_violation_is_found_and_real() -> None:
    policy = _planted_policy()
    spec = _action_spec(-np.ones(3), np.ones(3))
    cert = certify(spec, policy, None, time_budget=10)
    entry = cert.constraints[0]
    assert cert.verdict == "VIOLATED" and entry.verdict == "VIOLATED"
    cex = entry.counterexample
    assert cex is not None
    state = np.asarray(cex["state"])
    assert np.all(state >= -1) and np.all(state <= 1)
    assert state[0] > 0.8  # inside the planted region
    assert _true_residual(spec, policy, None, state) > 0  # really violates through the plain model
    assert cex["value"] > entry.threshold  # oriented value above the limit
    assert entry.upper_bound >= cex["value"]
    assert cert.counterexamples().shape == (1, 3)


def test_safe_part_of_the_domain_holds() -> None:
    policy = _planted_policy()
    spec = _action_spec(np.array([-1.0, -1, -1]), np.array([0.7, 1, 1]))
    cert = certify(spec, policy, None, time_budget=10)
    entry = cert.constraints[0]
    assert entry.verdict == "HOLDS", cert.summary()
    assert entry.upper_bound <= entry.threshold - entry.margin
    assert entry.volume_fraction["holds"] == 1.0
    assert cert.all_hold and cert.counterexamples().shape[0] == 0


def test_spent_budget_is_unknown_with_its_volume() -> None:
    """A true property that needs splitting, given no splitting budget: UNKNOWN, never HOLDS, with a sound bound."""
    from sarpdsl.certification.backend import make_backend, preactivation_bounds
    from sarpdsl.certification.compiler import compile_constraints
    from sarpdsl.certification.milp import milp_max_rows
    from sarpdsl.networks.models import mlp
    torch.manual_seed(400)
    policy = mlp(3, [8, 8], 1)
    layout = toy_layout(3, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    lo, hi = -np.ones(3), np.ones(3)
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    pre = [(p[0][0], p[1][0]) for p in preactivation_bounds(net, lo[None], hi[None])]
    exact = milp_max_rows(net, np.arange(1), lo, hi, pre, time_limit=30)
    assert exact.exact
    thr = exact.value + 1e-3  # the property holds
    assert make_backend("best").upper(net, lo[None], hi[None])[0, 0] > thr  # but the root bound cannot show it
    spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=0.0)
    entry = cert.constraints[0]
    assert entry.verdict == "UNKNOWN" and cert.verdict == "UNKNOWN" and not cert.all_hold
    assert entry.counterexample is None
    assert entry.volume_fraction["open"] == 1.0 and entry.boxes["unknown"] == 1
    assert entry.upper_bound >= exact.value
    assert "open 100.000% (budget spent)" in cert.summary()
    # the gap is visible: a value verified at a concrete input, at most the true maximum
    assert entry.best_found is not None and entry.best_found["value"] <= exact.value + 1e-6 <= entry.upper_bound + 1e-6
    # the same query with a budget is decided
    assert certify(spec, policy, None, time_budget=20.0).constraints[0].verdict == "HOLDS"


def test_around_samples_counts_boxes() -> None:
    policy = _planted_policy()
    spec = _action_spec(None, None, eps=0.02)
    samples = np.array([[0.0, 0.0, 0.0], [0.95, 0.1, -0.2], [0.5, 0.3, 0.3], [0.9, -0.5, 0.5]])
    cert = certify(spec, policy, None, samples=samples, time_budget=10)
    entry = cert.entry("a_max", "local")
    assert entry.boxes == {"total": 4, "holds": 2, "violated": 2, "unknown": 0}
    assert entry.counterexample is not None and entry.counterexample["box"] in (1, 3)
    assert cert.box_counterexamples.shape == (2, 3)
    for s in cert.box_counterexamples:
        assert _true_residual(spec, policy, None, s) > 0
    assert entry.volume_fraction["holds"] == pytest.approx(0.5)
    with pytest.raises(CertificationError, match="around samples"):
        certify(spec, policy, None)
    with pytest.raises(DataError):
        certify(spec, policy, None, samples=np.zeros((2, 5)))


def test_planted_collision_with_softmax_predictor() -> None:
    """p_collision = softmax(l)[1] with l1 - l0 = 8 (a0 - 0.9): unsafe iff a0 > 0.9; a0 = s0."""
    layout = toy_layout(2, 1, 2)
    policy = nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 1))
    predictor = nn.Sequential(nn.Linear(3, 2), nn.Softmax(dim=-1))
    _set(policy[0], [[1.0, 0.0], [-1.0, 0.0]], [0.0, 0.0])
    _set(policy[2], [[1.0, -1.0]], [0.0])  # a0 = relu(s0) - relu(-s0) = s0
    _set(predictor[0], [[0.0, 0.0, 0.0], [0.0, 0.0, 8.0]], [0.0, -7.2])
    p = Gather(np.array([layout.feature_offset + 1]), "p_collision")
    con = constraint("collision", p, "<=", 0.5)
    unsafe = toy_spec(layout, [con], lower=np.array([-1.0, -1.0]), upper=np.array([1.0, 1.0]))
    cert = certify(unsafe, policy, predictor, time_budget=10)
    entry = cert.constraints[0]
    assert entry.verdict == "VIOLATED"
    assert entry.counterexample is not None
    s = entry.counterexample["state"]
    assert s[0] > 0.9
    assert _true_residual(unsafe, policy, predictor, s) > 0
    assert 0.5 < entry.counterexample["value"] <= 1.0  # a probability above the limit
    safe = toy_spec(layout, [con], lower=np.array([-1.0, -1.0]), upper=np.array([0.85, 1.0]))
    cert2 = certify(safe, policy, predictor, time_budget=10)
    assert cert2.verdict == "HOLDS"
    # the bound is on the probability itself (monotone rewrite through the logit): sigmoid(8 * (0.85 - 0.9))
    exact = 1 / (1 + np.exp(0.4))
    c2 = cert2.constraints[0]
    # float32 semantics (default): the exact maximum of the float32-cast model (bias -7.2 rounds to
    # float32) plus the float32 error budget it reports
    exact32 = 1 / (1 + np.exp(-(8 * 0.85 + float(np.float32(-7.2)))))
    assert exact32 <= c2.upper_bound <= exact32 + c2.error_budget["max_inference"] + c2.error_budget["max_arithmetic"] + 1e-9
    assert 0.0 < c2.error_budget["max_inference"] < 1e-4
    c64 = certify(safe, policy, predictor, time_budget=10, semantics="float64").constraints[0]
    assert c64.upper_bound == pytest.approx(exact, abs=1e-6) and c64.error_budget["max_inference"] == 0.0


class _PicklingExecutor:
    """Stands in for a distributed executor: every argument and result crosses a pickle boundary."""

    def map(self, fn, items):
        return [pickle.loads(pickle.dumps(fn(pickle.loads(pickle.dumps(it))))) for it in items]


def test_executor_and_chunking_do_not_change_verdicts() -> None:
    policy = _planted_policy()
    spec = _action_spec(None, None, eps=0.03)
    rng = np.random.default_rng(0)
    samples = rng.uniform(-1, 1, (9, 3))
    a = certify(spec, policy, None, samples=samples, time_budget=20, seed=3)
    b = certify(spec, policy, None, samples=samples, time_budget=20, seed=3, executor=_PicklingExecutor(), chunk_size=2)
    ja, jb = a.to_json(), b.to_json()
    for key in ("verdict", "boxes", "counterexample", "upper_bound"):
        assert ja["constraints"][0][key] == jb["constraints"][0][key]
    assert ja["verdict"] == jb["verdict"]


def test_certificate_json_schema_and_round_trip(tmp_path) -> None:
    policy = _planted_policy()
    spec = _action_spec(-np.ones(3), np.ones(3))
    cert = certify(spec, policy, None, time_budget=5, policy_path="p.sarpmodel")
    d = cert.to_json()
    assert set(d) == {
        "format", "version", "verdict", "spec", "models", "backend", "margin", "dtype", "error_model", "seed",
        "constraints", "regions", "timings", "provenance",
    }
    assert d["format"] == "sarpdsl-certificate" and d["version"] == 2 and d["dtype"] == "float32"
    assert d["error_model"]["semantics"] == "float32" and d["error_model"]["unit_roundoff"] == 2.0**-24
    assert set(d["spec"]) == {"path", "sha256"}
    assert d["models"]["policy"]["path"] == "p.sarpmodel" and d["models"]["predictor"] is None
    c = d["constraints"][0]
    assert set(c) == {
        "name", "domain", "sense", "unit", "source", "verdict", "upper_bound", "threshold", "margin",
        "worst_instance", "counterexample", "best_found", "boxes", "volume_fraction", "error_budget", "proofs", "time_s",
    }
    assert c["unit"] == "rad" and c["sense"] == "<="
    assert set(c["counterexample"]) == {"state", "value", "instance", "box"}
    assert set(c["boxes"]) == {"total", "holds", "violated", "unknown"}
    assert set(c["volume_fraction"]) == {"holds", "refuted_at_point", "open"}
    assert set(c["best_found"]) == {"value", "state", "box", "instance"}
    assert set(c["error_budget"]) == {"max_inference", "max_arithmetic", "per_box"}
    for r in d["regions"]:
        assert set(r) == {"constraint", "domain", "box", "lower", "upper", "verdict"}
    assert set(d["timings"]) == {"total_s", "bound_s", "falsify_s", "split_s"}
    assert "versions" in d["provenance"] and "config" in d["provenance"]
    path = tmp_path / "cert.json"
    cert.save(path)
    again = Certificate.load(path)
    assert again.to_json()["constraints"] == d["constraints"]
    assert json.loads(path.read_text())["verdict"] == "VIOLATED"
    with pytest.raises(CertificationError):
        Certificate.from_json({"format": "other"})
