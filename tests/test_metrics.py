"""Repair metrics on tiny hand-computed examples (every expected number is worked out by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.errors import DataError
from sarpdsl.language.spec import parse_spec
from sarpdsl.repairing.metrics import evaluate, safe_mask

# x[1] -> a[2] = policy(x) -> z[1] = a1 + a2 (a fixed linear predictor on [x, a])
_SPEC = """state   x[1]
action  a[2]
feature z[1]
predictor input = [x, a]

constraint amax: a <= 1.5
"""

S = np.array([[-4.0], [0.0], [1.0], [2.0], [3.0], [5.0]])


def _linear(weight: list[list[float]], bias: list[float]) -> nn.Sequential:
    lin = nn.Linear(len(weight[0]), len(weight))
    with torch.no_grad():
        lin.weight.copy_(torch.tensor(weight))
        lin.bias.copy_(torch.tensor(bias))
    return nn.Sequential(lin)


ORIGINAL = _linear([[1.0], [0.5]], [0.0, 0.0])  # a = (s, s/2)
REPAIRED = _linear([[0.5], [-0.5]], [0.0, 0.0])  # a = (s/2, -s/2)
PREDICTOR = _linear([[0.0, 1.0, 1.0]], [0.0])  # z = a1 + a2


def test_safety_efficacy_and_newly_unsafe() -> None:
    spec = parse_spec(_SPEC, "m.sarp")
    m = evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, S)
    # original a: (-4,-2) (0,0) (1,.5) | (2,1) (3,1.5) (5,2.5): the last three exceed 1.5 -> 3 safe of 6
    # repaired a: (-2,2) (0,0) (.5,-.5) (1,-1) (1.5,-1.5) (2.5,-2.5): s=-4 and s=5 exceed 1.5 -> 4 of 6
    assert m["n"] == 6 and m["n_unsafe_before"] == 3 and m["n_unsafe_after"] == 2
    assert m["safe_pct_before"] == 50.0
    assert m["safe_pct_after"] == pytest.approx(100 * 4 / 6)
    assert m["E"] == pytest.approx(100 * 2 / 3)  # s=2, s=3 fixed; s=5 still unsafe
    assert m["newly_unsafe"] == 1  # s=-4 became unsafe (a2 = 2)
    assert m["max_residual_before"] == pytest.approx(5 - 1.5)
    assert m["max_residual_after"] == pytest.approx(2.5 - 1.5)
    # s=3 repaired to exactly the bound 1.5: on the boundary is safe (tolerance 0)
    assert m["constraints"]["amax"] == {"safe_pct_before": 50.0, "safe_pct_after": pytest.approx(100 * 4 / 6),
                                        "max_residual_before": pytest.approx(3.5), "max_residual_after": pytest.approx(1.0)}


def test_relative_change_of_actions_features_and_constrained_quantity() -> None:
    spec = parse_spec(_SPEC, "m.sarp")
    m = evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, S)
    # A_b rows (s, s/2); A_a - A_b = (-s/2, -s): ||A_b||^2 = 1.25 Σs², ||ΔA||^2 = 1.25 Σs² -> RC = 100 %
    assert m["RC_action"] == pytest.approx(100.0)
    assert m["RC_constraints"]["amax"] == pytest.approx(100.0)  # the constrained quantity is a itself
    assert m["RC_signals"]["a"] == pytest.approx(100.0)
    # z_b = 1.5 s, z_a = 0: ||z_a - z_b|| / ||z_b|| = 100 %
    assert m["RC_feature"] == pytest.approx(100.0)
    # a smaller change: only a1 scaled by 0.9 -> ||ΔA||² = 0.01 Σs², ||A_b||² = 1.25 Σs²
    m2 = evaluate(spec, ORIGINAL, _linear([[0.9], [0.5]], [0.0, 0.0]), PREDICTOR, S)
    assert m2["RC_action"] == pytest.approx(100 * math.sqrt(0.01 / 1.25))
    # z_b = 1.5 s, z_a = 1.4 s -> 100 * 0.1 / 1.5
    assert m2["RC_feature"] == pytest.approx(100 * 0.1 / 1.5)


def test_side_effects_over_originally_safe_samples_only() -> None:
    spec = parse_spec(_SPEC, "m.sarp")
    expert = np.array([[0.0, 0.0]] * 6)
    true_z = np.zeros((6, 1))
    m = evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, S, expert_actions=expert, true_features=true_z)
    # originally safe: s = -4, 0, 1. Errors against 0:
    #   before: (-4,-2) (0,0) (1,.5) -> MSE = (16 + 4 + 1 + .25) / 6 = 21.25 / 6
    #   after: (-2,2) (0,0) (.5,-.5) -> MSE = (4 + 4 + .25 + .25) / 6 = 8.5 / 6
    assert m["SE_action"] == pytest.approx(100 * (8.5 - 21.25) / 21.25)
    #   z before: -6, 0, 1.5 -> MSE = (36 + 2.25) / 3; z after: 0, 0, 0 -> MSE 0  => SE = -100 %
    assert m["SE_state"] == pytest.approx(-100.0)
    # the unsafe samples do not count: changing their expert labels changes nothing
    expert2 = expert.copy()
    expert2[3:] = 99.0
    assert evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, S, expert_actions=expert2)["SE_action"] == m["SE_action"]
    none = evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, S)
    assert none["SE_action"] is None and none["SE_state"] is None


def test_degenerate_cases() -> None:
    spec = parse_spec(_SPEC, "m.sarp")
    safe_s = np.array([[0.0], [1.0]])
    m = evaluate(spec, ORIGINAL, ORIGINAL, PREDICTOR, safe_s)
    assert m["E"] is None  # no sample was unsafe before: efficacy is undefined, not 100
    assert m["safe_pct_before"] == m["safe_pct_after"] == 100.0 and m["newly_unsafe"] == 0
    assert m["RC_action"] == 0.0
    unsafe_s = np.array([[2.0], [5.0]])
    m = evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, unsafe_s, expert_actions=np.zeros((2, 2)))
    assert m["SE_action"] is None  # no originally safe samples
    # tolerance: a residual of 1.0 at s=5 is accepted with tolerance 1.0
    m = evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, unsafe_s, tolerance=1.0)
    # before: s=2 has residual 0.5 <= 1 (safe), s=5 has 3.5 (unsafe); after s=5 has residual 1.0 (safe)
    assert m["safe_pct_before"] == 50.0 and m["safe_pct_after"] == 100.0 and m["E"] == 100.0


def test_safe_mask_and_input_errors() -> None:
    r = torch.tensor([[0.0, -1.0], [0.1, -1.0], [-0.2, 0.0]])
    assert safe_mask(r, 0.0).tolist() == [True, False, True]
    assert safe_mask(r, 0.1).tolist() == [True, True, True]
    assert safe_mask(torch.zeros(3, 0), 0.0).tolist() == [True, True, True]
    spec = parse_spec(_SPEC, "m.sarp")
    with pytest.raises(DataError, match="expert actions have 2 rows"):
        evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, S, expert_actions=np.zeros((2, 2)))
    with pytest.raises(DataError, match="non-finite"):
        evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, np.array([[1.0], [np.nan]]))
    with pytest.raises(DataError, match="2-D"):
        evaluate(spec, ORIGINAL, REPAIRED, PREDICTOR, np.zeros(3))
