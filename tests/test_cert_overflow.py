"""float32 overflow inside the models: a hidden layer (or the state itself) past float32's range turns the
values the device computes into inf or NaN, whatever the float64 bound of the outputs says. Certify must never
say HOLDS there (it said HOLDS with an upper bound of 2e9 for a model whose float32 output is inf: the error
budgets checked only the models' inputs and outputs, the device-rounding engine nothing). Checked against the
model as run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.certification import certify
from sarpdsl.language.spec import as_spec

torch.set_num_threads(1)


def _net(act: type[nn.Module], w1: float, w2: float) -> nn.Sequential:
    """a = w2 act(w1 x): with w1 = 1e25 on x ~ 1e14 the hidden value (1e39) overflows float32."""
    pol = nn.Sequential(nn.Linear(1, 1), act(), nn.Linear(1, 1))
    with torch.no_grad():
        pol[0].weight.fill_(w1)
        pol[0].bias.zero_()
        pol[2].weight.fill_(w2)
        pol[2].bias.zero_()
    return pol


def _run32(pol: nn.Module, x: float) -> float:
    with torch.no_grad():
        return float(pol.float()(torch.tensor([[x]], dtype=torch.float32)))


SPEC = "state x[1]\naction a[1]\nconstraint c: a <= 1e14\ncertify b:\n    over x in [1e14, 2e14]\n    ensure c\n"


@pytest.mark.parametrize("kw", [{}, {"device_bounds": False}, {"backend": "crown"}, {"backend": "ibp"}])
def test_a_hidden_overflow_is_not_certified(kw: dict) -> None:
    pol = _net(nn.ReLU, 1e25, 1e-30)
    assert not np.isfinite(_run32(pol, 1.5e14))  # float32: inf; float64 gives 1.5e9 <= 1e14
    e = certify(as_spec(SPEC), pol, None, time_budget=3, seed=0, **kw).constraints[0]
    assert e.verdict != "HOLDS", e
    if e.verdict == "VIOLATED":
        assert not np.isfinite(_run32(pol, float(np.asarray(e.counterexample["state"]).reshape(-1)[0])))
    # float64 semantics: no overflow, HOLDS is right
    assert certify(as_spec(SPEC), pol.double(), None, time_budget=3, seed=0, semantics="float64",
                   **kw).constraints[0].verdict == "HOLDS"


def test_without_overflow_the_same_net_still_certifies() -> None:
    pol = _net(nn.ReLU, 1e20, 1e-25)  # hidden 1e34: inside float32's range
    assert np.isfinite(_run32(pol, 2e14))
    assert certify(as_spec(SPEC), pol, None, time_budget=3, seed=0).constraints[0].verdict == "HOLDS"


def test_tanh_nets_and_huge_samples() -> None:
    spec = as_spec("state x[1]\naction a[1]\nconstraint c: a <= 1e14\ncertify b:\n    around samples eps 1\n    ensure c\n")
    pol = _net(nn.ReLU, 1.0, 1.0)
    for samples in (np.array([[1e300]]), np.array([[3.5e38]])):  # the state itself is past float32's range
        e = certify(spec, pol, None, samples=samples, time_budget=3, seed=0).constraints[0]
        assert e.verdict != "HOLDS", (samples, e)
    tanh = nn.Sequential(nn.Linear(1, 1), nn.Tanh(), nn.Linear(1, 1), nn.ReLU(), nn.Linear(1, 1))
    with torch.no_grad():
        for lin, w in zip((tanh[0], tanh[2], tanh[4]), (1.0, 3e38, 1e-30)):
            lin.weight.fill_(w)
            lin.bias.zero_()
        tanh[2].bias.fill_(3e38)  # 3e38 tanh(x) + 3e38 > 3.4e38: inf in float32
    sp = as_spec("state x[1]\naction a[1]\nconstraint c: a <= 1e14\ncertify b:\n    over x in [1, 2]\n    ensure c\n")
    assert not np.isfinite(_run32(tanh, 1.5))
    assert certify(sp, tanh, None, time_budget=3, seed=0).constraints[0].verdict != "HOLDS"
