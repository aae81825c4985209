"""certify() keeps its wall-clock time_budget (bounds + falsification + splitting) and its verdicts stay sound.

Regression for root falsification that ignored the budget (512 PGD restarts x 30 steps per open box)
and for splitting steps that started just before the deadline.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec
from sarpdsl.ir import Gather
from sarpdsl.networks.models import mlp

torch.set_num_threads(1)

# wall seconds a run may exceed max(budget, uninterruptible root bound pass) by: one step's estimate
# error plus certificate assembly, with margin for a loaded 2-core machine
SLACK = 0.75
# the exact maximum of output 0 of the bench_certify hard net (seed 0) over [-0.3, 0.3]^14, by MILP
# (benchmarks/results/bench_certify_hard_seed0.json, exact_milp.max)
HARD_MAX = 0.012352438212489637


def _net(width: int, seed: int = 0):
    torch.manual_seed(seed)
    policy = mlp(14, [width, width], 2)
    layout = toy_layout(14, 2)
    return policy, layout, Gather(np.array([layout.action_offset]), "a0")


def _value(policy, states: np.ndarray) -> np.ndarray:
    """Output 0 of the float64 policy at states (..., 14) -> (...)."""
    with torch.no_grad():
        return copy.deepcopy(policy).double()(torch.from_numpy(np.asarray(states, dtype=np.float64)))[..., 0].numpy()


@pytest.fixture(scope="module", autouse=True)
def _warm() -> None:
    # first-call imports (alpha-CROWN pulls in torch._dynamo, seconds cold) are outside the budget
    policy, layout, a0 = _net(8, seed=1)
    certify(toy_spec(layout, [constraint("w", a0, "<=", 10.0)], eps=0.01), policy, None,
            samples=np.zeros((1, 14)), time_budget=0.5)


def test_many_open_boxes_respect_a_small_budget() -> None:
    policy, layout, a0 = _net(256)
    rng = np.random.default_rng(0)
    samples = rng.uniform(-0.3, 0.3, (8, 14))
    eps = 0.3
    probe = samples[:, None, :] + rng.uniform(-eps, eps, (8, 4000, 14))  # (8, 4000, 14) inside the boxes
    sampled_max = _value(policy, probe).max(axis=1)  # (8,)
    thr = float(np.median(sampled_max)) + 0.005  # some boxes easily violated, others open and hard
    spec = toy_spec(layout, [constraint("a0", a0, "<=", thr)], eps=eps)
    budget = 2.0
    cert = certify(spec, policy, None, samples=samples, time_budget=budget, seed=0)
    t = cert.timings
    # the old code spent ~1.2 s here (8 boxes: 4096 restarts) on top of the bounds, whatever the budget
    assert t["falsify_s"] <= 0.25 * budget + 0.15, t
    assert t["total_s"] <= max(budget, t["bound_s"]) + SLACK, t
    c = cert.constraints[0]
    assert c.boxes["holds"] + c.boxes["violated"] + c.boxes["unknown"] == 8
    # never a wrong verdict: VIOLATED comes with a real counterexample inside a box; a HOLDS entry
    # would contradict any sampled violation (there is one: thr is below the largest sampled value)
    assert c.verdict != "HOLDS"
    assert sampled_max.max() > thr
    assert c.counterexample is not None
    x = np.asarray(c.counterexample["state"])
    box = c.counterexample["box"]
    assert np.all(x >= samples[box] - eps - 1e-12) and np.all(x <= samples[box] + eps + 1e-12)
    assert float(_value(policy, x)) > thr
    assert c.upper_bound >= sampled_max.max() - 1e-9  # the reported bound is above every real value


def test_splitting_stops_at_the_deadline_and_hard_violation_is_still_found() -> None:
    policy, layout, a0 = _net(32)
    lo, hi = -0.3 * np.ones(14), 0.3 * np.ones(14)
    # just above the exact maximum: true answer HOLDS, which splitting cannot prove in 3 s
    budget = 3.0
    spec = toy_spec(layout, [constraint("a0", a0, "<=", HARD_MAX + 1e-4)], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=budget, seed=0)
    t = cert.timings
    assert cert.constraints[0].verdict in ("HOLDS", "UNKNOWN")
    assert cert.constraints[0].upper_bound >= HARD_MAX - 1e-9
    assert t["total_s"] <= max(budget, t["bound_s"]) + SLACK, t
    # just below it: only a point near the global maximum violates; a single open box keeps its
    # full 512 restarts when the budget allows, which finds it (8 restarts do not). The budget here is
    # generous so that the 512-restart call fits in falsify_share of it even on a loaded CI machine
    # (at 3 s it did not always: UNKNOWN, which is honest but not what this part tests); it takes ~0.1 s.
    budget = 20.0
    spec = toy_spec(layout, [constraint("a0", a0, "<=", HARD_MAX - 1e-4)], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=budget, seed=0)
    c = cert.constraints[0]
    assert c.verdict == "VIOLATED"
    assert c.counterexample is not None
    x = np.asarray(c.counterexample["state"])
    assert np.all(x >= lo) and np.all(x <= hi) and float(_value(policy, x)) > HARD_MAX - 1e-4
    assert cert.timings["total_s"] <= budget + SLACK


def test_zero_budget_bounds_and_one_falsification_round_only() -> None:
    policy, layout, a0 = _net(32)
    lo, hi = -0.3 * np.ones(14), 0.3 * np.ones(14)
    spec = toy_spec(layout, [constraint("a0", a0, "<=", HARD_MAX + 1e-4)], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=0.0, seed=0)
    assert cert.constraints[0].verdict == "UNKNOWN"  # open after the root bounds, no splitting allowed
    assert cert.timings["split_s"] <= 0.05
    assert cert.timings["total_s"] <= cert.timings["bound_s"] + 0.5


def test_milp_reports_its_build_time() -> None:
    # the budget guard skips a MILP whose (uninterruptible) model build would not fit: it needs build_s
    from sarpdsl.certification.backend import preactivation_bounds
    from sarpdsl.certification.compiler import compile_constraints
    from sarpdsl.certification.milp import milp_max_rows
    policy, layout, a0 = _net(8)
    net = compile_constraints(layout, policy, None, [constraint("a0", a0, "<=", 0.0)])
    lo, hi = -0.3 * np.ones(14), 0.3 * np.ones(14)
    pre = preactivation_bounds(net, lo[None], hi[None])
    res = milp_max_rows(net, np.arange(1), lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=10.0)
    assert res.exact
    assert 0.0 < res.build_s <= res.time_s
    assert res.upper[0] >= float(_value(policy, np.zeros(14))) - 1e-9


def _spy_escalation(monkeypatch) -> list[int]:  # type: ignore[no-untyped-def]
    """Record how many root boxes each call of the native alpha-CROWN (auto's root escalation) bounds."""
    from sarpdsl.certification.alpha import NativeAlphaCrown

    calls: list[int] = []
    real = NativeAlphaCrown.upper

    def spy(self, net, lower, upper):  # type: ignore[no-untyped-def]
        calls.append(int(lower.shape[0]))
        return real(self, net, lower, upper)

    monkeypatch.setattr(NativeAlphaCrown, "upper", spy)
    return calls


def test_root_escalation_starts_only_if_its_estimate_fits(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Regression: auto's first alpha-CROWN stage ran on every open root box whatever the budget
    (a 21-layer switch policy: 48 s of alpha-CROWN under a 15 s budget)."""
    import sarpdsl.certification.procedure as procedure

    policy, layout, a0 = _net(32)
    rng = np.random.default_rng(1)
    samples = rng.uniform(-0.05, 0.05, (6, 14))
    spec = toy_spec(layout, [constraint("a0", a0, "<=", HARD_MAX + 1e-4)], eps=0.25)
    calls = _spy_escalation(monkeypatch)
    cert = certify(spec, policy, None, samples=samples, time_budget=0.0, seed=0)
    assert calls == []  # no time left after the root bounds: the stage does not start
    assert cert.constraints[0].verdict == "UNKNOWN"
    # with time, it bounds every box the root pass left open: first a quarter (its estimate is unmeasured),
    # then the rest at the measured cost (the second stage, with the hidden layers, follows the same way)
    certify(spec, policy, None, samples=samples, time_budget=60.0, seed=0, split="input", max_nodes=1)
    assert calls[:2] == [1, 5], calls
    # a stage predicted to cost more than the time left does not start either
    calls.clear()
    monkeypatch.setattr(procedure, "_stage_cost_over_root", lambda stage, net: 1e12)
    certify(spec, policy, None, samples=samples, time_budget=60.0, seed=0, split="input", max_nodes=1)
    assert calls == []
