"""Value bounds of the computed plan (`sarpdsl.certification.fperror_range`) and their use in certificates.

* soundness: every plan the float32 model (and the float64 one) computes on dense and corner
  samples of a box lies inside the bounds, for plain MLPs and guarded ones, on small and huge boxes;
* tightness where it matters: behind a guard layer's box clip the bounds stay within 1e-4 of the
  clip's [l, h], however wild the policy before it;
* the certificate: with a slack far below the float32 budget of the layer's running sums, the box
  guard HOLDS with the value bounds and is UNKNOWN without them (so the rule is what decides).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import sarpdsl.certification.fperror as fperror
from sarpdsl.certification import certify
from sarpdsl.certification.fperror_interval import _plain_steps
from sarpdsl.certification.fperror_range import policy_value_bounds
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.models import mlp
from sarpdsl.repairing.guard_layer import action_guard, with_guard

torch.set_num_threads(1)

SPEC = """
state  x[3]
action a[t=8]
constraint a_box: -20 <= a <= 70
constraint a_rate: |Δa| <= 5
certify box:
    over x in [-1, 1]
    ensure a_box
"""


def _policy(seed: int, scale: float) -> torch.nn.Sequential:
    torch.manual_seed(seed)
    policy = mlp(3, [32, 32], 8)
    with torch.no_grad():
        policy[-1].weight.mul_(scale)
        policy[-1].bias.add_(25.0)
    return policy


def _samples(lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.uniform(lo, hi, (n, lo.size))
    s[: n // 4] = np.where(rng.random((n // 4, lo.size)) < 0.5, lo, hi)  # corners
    return s


@pytest.mark.parametrize("guarded", [False, True])
@pytest.mark.parametrize("half", [1.0, 1e3])
def test_value_bounds_contain_every_computed_plan(guarded: bool, half: float) -> None:
    spec = as_spec(SPEC)
    policy = _policy(1, 60.0)
    net = with_guard(policy, action_guard(spec, 1e-6)) if guarded else policy
    lo, hi = np.full(3, -half), np.full(3, 0.5 * half)
    s = _samples(lo, hi, 40_000, 2)
    with torch.no_grad():
        a32 = net(torch.from_numpy(s).float()).double().numpy()
        a64 = copy.deepcopy(net).double()(torch.from_numpy(s)).numpy()
    for float32, a in ((True, a32), (False, a64)):
        b = policy_value_bounds(_plain_steps(net, "policy"), lo[None], hi[None], float32=float32)
        assert b is not None
        assert np.all(a >= b[0]) and np.all(a <= b[1]), (float(np.min(a - b[0])), float(np.min(b[1] - a)))


def test_value_bounds_behind_the_clip_are_tight() -> None:
    spec = as_spec(SPEC)
    net = with_guard(_policy(3, 500.0), action_guard(spec, 1e-6))  # plans far outside -20..70 before the layer
    lo, hi = np.full((1, 3), -1.0), np.full((1, 3), 1.0)
    b = policy_value_bounds(_plain_steps(net, "policy"), lo, hi)
    assert b is not None
    assert float(b[0].min()) >= -20.0 - 1e-4 and float(b[1].max()) <= 70.0 + 1e-4, (b[0].min(), b[1].max())
    assert policy_value_bounds(_plain_steps(torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh()), "p"),
                               lo, hi) is None


def test_box_guard_holds_with_value_bounds_and_not_without(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = as_spec(SPEC)
    net = with_guard(_policy(4, 500.0), action_guard(spec, 1e-4))  # the layer 2.1e-3 .. 7.1e-3 inside the box
    # the bound engine's error model (guard_tail=False: the layer alone proves the box from its own weights)
    cert = certify(spec, net, None, time_budget=20, seed=0, guard_tail=False)
    assert cert.verdict == "HOLDS", cert.summary()
    monkeypatch.setattr(fperror, "VALUE_BOUNDS", False)
    plain = certify(spec, net, None, time_budget=20, seed=0, device_bounds=False, guard_tail=False)
    assert plain.verdict == "UNKNOWN", plain.summary()  # the error budget alone does not fit in the slack
    # the device-rounding bound (no budget added afterwards) fits without the value bounds
    assert certify(spec, net, None, time_budget=20, seed=0, guard_tail=False).verdict == "HOLDS"
    # and the guard tail proves it from the layer alone, whatever the engine's error model
    tail = certify(spec, net, None, time_budget=20, seed=0, device_bounds=False)
    assert tail.verdict == "HOLDS" and all(leaf[1] == "guard-tail" for c in tail.constraints for p in c.proofs
                                           for leaf in p["leaves"])
