"""Degenerate networks certify instead of crashing: every ReLU stable on the box (the compiled graph is one
affine map, which alpha-CROWN has nothing to optimise in), and an all-zero last layer (nothing read from the
hidden layer, which the compiler's pruning used to leave zero neurons wide). Verdicts are checked against the
model as it runs."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from sarpdsl.certification import certify
from sarpdsl.language.spec import as_spec

torch.set_num_threads(1)


def _identity_pair() -> nn.Sequential:
    """a = relu(x) - relu(-x) = x."""
    pol = nn.Sequential(nn.Linear(1, 2), nn.ReLU(), nn.Linear(2, 1))
    with torch.no_grad():
        pol[0].weight.copy_(torch.tensor([[1.0], [-1.0]]))
        pol[0].bias.zero_()
        pol[2].weight.copy_(torch.tensor([[1.0, -1.0]]))
        pol[2].bias.zero_()
    return pol


def test_all_stable_relus_with_the_alpha_engine() -> None:
    for lo, thr, want in ((0.0, 1.5, "HOLDS"), (0.0, 0.5, "VIOLATED")):
        spec = as_spec(f"state x[1]\naction a[1]\nconstraint c: a <= {thr}\ncertify b:\n    over x in [{lo + 0.5}, 1.0]\n"
                       "    ensure c\n")
        cert = certify(spec, _identity_pair(), None, time_budget=3, seed=0, backend="auto")
        assert cert.constraints[0].verdict == want, cert.summary()
        if want == "VIOLATED":
            s = np.asarray(cert.constraints[0].counterexample["state"], dtype=np.float32).reshape(1, 1)
            with torch.no_grad():
                assert float(_identity_pair()(torch.from_numpy(s))) > thr


def test_an_all_zero_last_layer() -> None:
    pol = nn.Sequential(nn.Linear(1, 2), nn.ReLU(), nn.Linear(2, 1))
    with torch.no_grad():
        pol[0].weight.fill_(1.0)
        pol[0].bias.zero_()
        pol[2].weight.zero_()
        pol[2].bias.fill_(1.0)
    for thr, want in ((2.0, "HOLDS"), (0.5, "VIOLATED")):
        spec = as_spec(f"state x[1]\naction a[1]\nconstraint c: a <= {thr}\ncertify b:\n    over x in [0, 1]\n    ensure c\n")
        for backend in ("crown", "auto"):
            assert certify(spec, pol, None, time_budget=3, seed=0, backend=backend).constraints[0].verdict == want
