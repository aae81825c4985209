"""What torch runs must be what sarpdsl reads: models whose forward can differ from their layers' types and
weights (subclasses of the supported layers, forward hooks and pre-hooks, a forward replaced on an instance,
a global forward hook) are refused everywhere a model enters, with an error naming the layer. Without this,
certify proved the weights' network while torch ran another one (HOLDS with the model as run breaking it)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from sarpdsl.certification import certify
from sarpdsl.errors import ModelFormatError
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.models import save_model
from sarpdsl.networks.tracing import as_mlp

torch.set_num_threads(1)

SPEC = "state x[1]\naction a[1]\nconstraint c: a <= 0.0105\ncertify b:\n    over x in [0.0, 1.0]\n    ensure c\n"


def _policy() -> nn.Sequential:
    """a = 0.01 relu(x) on [0, 1]: max 0.01, so `a <= 0.0105` holds; doubled, it does not."""
    pol = nn.Sequential(nn.Linear(1, 2), nn.ReLU(), nn.Linear(2, 1))
    with torch.no_grad():
        pol[0].weight.copy_(torch.tensor([[1.0], [-1.0]]))
        pol[0].bias.zero_()
        pol[2].weight.copy_(torch.tensor([[0.01, 0.0]]))
        pol[2].bias.zero_()
    return pol


class _Twice(nn.Linear):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 2 * super().forward(x)


class _Net(nn.Module):
    def __init__(self, last: nn.Module) -> None:
        super().__init__()
        self.first, self.last = nn.Linear(1, 2), last

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.last(torch.relu(self.first(x)))


def _subclassed() -> nn.Module:
    pol = _policy()
    twice = _Twice(2, 1)
    twice.load_state_dict(pol[2].state_dict())
    pol[2] = twice
    return pol


def _hooked() -> nn.Module:
    pol = _policy()
    pol[2].register_forward_hook(lambda m, i, o: 2 * o)
    return pol


def _pre_hooked() -> nn.Module:
    pol = _policy()
    pol[2].register_forward_pre_hook(lambda m, i: (2 * i[0],))
    return pol


def _instance_forward() -> nn.Module:
    pol = _policy()
    lin = pol[2]
    lin.forward = lambda x: 2 * nn.functional.linear(x, lin.weight, lin.bias)  # type: ignore[method-assign]
    return pol


def _qat() -> nn.Module:
    pol = _policy()
    qat = torch.ao.nn.qat.Linear(2, 1, qconfig=torch.ao.quantization.get_default_qat_qconfig("fbgemm"))
    qat.load_state_dict(pol[2].state_dict(), strict=False)
    pol[2] = qat
    return pol


def _traced_hook() -> nn.Module:
    pol = _policy()
    net = _Net(nn.Linear(2, 1))
    net.first.load_state_dict(pol[0].state_dict())
    net.last.load_state_dict(pol[2].state_dict())
    net.last.register_forward_hook(lambda m, i, o: 2 * o)
    return net


CASES = {"subclass": (_subclassed, "subclass of Linear"), "hook": (_hooked, "forward hook"),
         "pre-hook": (_pre_hooked, "forward pre-hook"), "instance forward": (_instance_forward, "replaced on the instance"),
         "qat": (_qat, "subclass of Linear"), "traced hook": (_traced_hook, "forward hook")}


@pytest.mark.parametrize("name", list(CASES))
def test_models_whose_forward_differs_are_refused(name: str, tmp_path) -> None:
    build, words = CASES[name]
    model = build()
    with torch.no_grad():  # the model as torch runs it computes something else than its weights say
        assert float(model(torch.ones(1, 1))) != float(_policy()(torch.ones(1, 1)))
    for call in (lambda: certify(as_spec(SPEC), model, None, time_budget=2, seed=0), lambda: as_mlp(model),
                 lambda: save_model(model, tmp_path / "m.sarpmodel")):
        with pytest.raises(ModelFormatError, match=words):
            call()
    assert not (tmp_path / "m.sarpmodel").exists()


def test_a_global_forward_hook_is_refused_and_plain_models_still_certify() -> None:
    handle = torch.nn.modules.module.register_module_forward_hook(lambda m, i, o: o)
    try:
        with pytest.raises(ModelFormatError, match="global forward hook"):
            certify(as_spec(SPEC), _policy(), None, time_budget=2, seed=0)
    finally:
        handle.remove()
    assert certify(as_spec(SPEC), _policy(), None, time_budget=2, seed=0).verdict == "HOLDS"

    class Named(nn.Sequential):  # a Sequential subclass without its own forward is traced into a plain one
        pass

    seq = as_mlp(Named(*_policy()))
    assert type(seq) is nn.Sequential and len(seq) == 3
