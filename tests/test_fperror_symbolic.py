"""The symbolic float32 error budget (`sarpdsl.certification.fperror`, part 1b of its docstring).

* soundness: on small guarded policies (the exact guard layer: clip, rate clip of the steps, running
  sum, clip) with a predictor, and on random ReLU MLPs, the budget bounds the real float32 - float64
  residual difference, sampled densely on each box and at states bisected onto the guard's clip
  kinks (where the float32 and the float64 pre-activation can fall on different sides);
* the check has teeth: a deliberately unsound variant (an unstable ReLU passes its error unchanged
  instead of keeping half of it) is caught on a constructed net with a large cancelling error;
* it is never looser than the interval budget, and through the guard it is much tighter.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

import sarpdsl.certification.fperror as fp
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.certification.fperror import ErrorModel, float32_joint_forward
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.compose import joint_forward
from sarpdsl.networks.models import mlp
from sarpdsl.repairing.guard_layer import action_guard, with_guard

torch.set_num_threads(1)

GUARDED = """
state   x[3]
action  a[t=6]
feature z[2]
predictor input = [x, a]
constraint a_box: -1 <= a <= 1.5
constraint a_rate: |Δa| <= 0.3
constraint z_max: z <= 5
certify box:
    over x in [-1, 1]
    ensure a_box, a_rate, z_max
"""

PLAIN = """
state   x[4]
action  a[3]
feature z[2]
predictor input = [x, a]
constraint a_box: -2 <= a <= 2
constraint z_max: z <= 1
certify box:
    over x in [-1, 1]
    ensure a_box, z_max
"""

CANCEL = """
state  q[2]
action a[1]
constraint a_max: a <= 0.5
certify box:
    over q in [0, 1]
    ensure a_max
"""


def _models(spec, policy: nn.Module, predictor: nn.Module | None):
    cons = tuple(spec.constraints)
    p32 = copy.deepcopy(policy).float()
    f32 = None if predictor is None else copy.deepcopy(predictor).float()
    em = ErrorModel(compile_constraints(spec.layout, p32, f32, cons), spec.layout, p32, f32, cons, "float32")
    return cons, p32, f32, em


def _observed(spec, cons, p32, f32, states: np.ndarray) -> np.ndarray:
    """max over states (N, Ds) of |residual(float32 models) - residual(exact float64 models)| per row -> (R,)."""
    s = torch.from_numpy(states)
    with torch.no_grad():
        x32 = float32_joint_forward(spec.layout, p32, f32, s)
        x64 = joint_forward(spec.layout, copy.deepcopy(p32).double(), None if f32 is None else copy.deepcopy(f32).double(), s)
    r32 = np.concatenate([c.residual.evaluate(x32).reshape(len(states), -1).numpy() for c in cons], 1)
    r64 = np.concatenate([c.residual.evaluate(x64).reshape(len(states), -1).numpy() for c in cons], 1)
    return np.abs(r32 - r64).max(0)


def _kink_states(policy: nn.Sequential, n_own: int, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
                 n: int = 1000) -> np.ndarray:
    """States (M, Ds) bisected (in float64) onto sign changes of the guard's ReLU pre-activations
    (the layers after the policy's first ``n_own`` modules): the clip kinks."""
    p64 = copy.deepcopy(policy).double()
    pre: list[torch.Tensor] = []
    hooks = [m.register_forward_pre_hook(lambda _m, inp: pre.append(inp[0].detach()))
             for m in list(p64)[n_own:] if isinstance(m, nn.ReLU)]

    def signs(s: np.ndarray) -> np.ndarray:
        pre.clear()
        with torch.no_grad():
            p64(torch.from_numpy(s))
        return np.concatenate([(p > 0).numpy() for p in pre], 1)

    a = rng.uniform(lo, hi, (n, lo.size))
    b = rng.uniform(lo, hi, (n, lo.size))
    sa, sb = signs(a), signs(b)
    rows = np.flatnonzero((sa != sb).any(1))
    # one sign change per pair, picked at random, bisected for all pairs at once
    ks = np.array([rng.choice(np.flatnonzero(sa[i] != sb[i])) for i in rows], dtype=np.int64)
    x0, x1 = a[rows].copy(), b[rows].copy()
    want = sa[rows, ks]
    for _ in range(60):
        mid = 0.5 * (x0 + x1)
        same = signs(mid)[np.arange(rows.size), ks] == want
        x0 = np.where(same[:, None], mid, x0)
        x1 = np.where(same[:, None], x1, mid)
    out = [x0, x1]
    for h in hooks:
        h.remove()
    return np.concatenate(out, 0)


def _guarded(seed: int):
    spec = as_spec(GUARDED)
    torch.manual_seed(seed)
    policy = mlp(3, [32, 32], 6)
    with torch.no_grad():
        for lin in policy:
            if isinstance(lin, nn.Linear):
                lin.weight.mul_(3.0)
    n_own = len(policy)
    gp = with_guard(policy, action_guard(spec))
    predictor = mlp(9, [32, 32], 2)
    return spec, gp, n_own, predictor


def _boxes(rng: np.random.Generator, ds: int) -> list[tuple[np.ndarray, np.ndarray]]:
    out = [(-np.ones(ds), np.ones(ds))]
    for _ in range(4):
        c = rng.uniform(-0.9, 0.9, ds)
        out.append((c - 0.05, c + 0.05))
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_symbolic_budget_bounds_float32_error_through_the_guard(seed: int) -> None:
    spec, gp, n_own, predictor = _guarded(seed)
    cons, p32, f32, em = _models(spec, gp, predictor)
    rng = np.random.default_rng(seed)
    for lo, hi in _boxes(rng, 3):
        sym = em.symbolic_inference(lo[None], hi[None])
        assert sym is not None
        states = np.concatenate([rng.uniform(lo, hi, (20000, 3)), _kink_states(gp, n_own, lo, hi, rng)])
        obs = _observed(spec, cons, p32, f32, states)
        assert np.all(obs <= sym[0]), (obs.max(), sym[0][obs > sym[0]])
        assert np.all(obs <= em.inference_error(lo[None], hi[None])[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_symbolic_budget_bounds_float32_error_on_random_mlps(seed: int) -> None:
    spec = as_spec(PLAIN)
    torch.manual_seed(seed)
    policy = mlp(4, [64, 64, 64], 3)
    predictor = mlp(7, [64, 64], 2)
    cons, p32, f32, em = _models(spec, policy, predictor)
    rng = np.random.default_rng(10 + seed)
    for lo, hi in _boxes(rng, 4):
        sym = em.symbolic_inference(lo[None], hi[None])
        assert sym is not None
        obs = _observed(spec, cons, p32, f32, rng.uniform(lo, hi, (6000, 4)))
        assert np.all(obs <= sym[0]), (obs.max(), sym[0].min())


def _cancelling_policy() -> nn.Sequential:
    """a = relu(x) - x, x = 1000 (s1 - s2): near s1 = s2 = 100 the float32 x carries an error of
    about 1000 ulp(100) while x itself is ~0, so relu(x) is unstable and the error cancels in the
    last layer only for the linear path (relu(x + 4) - 4 = x): a deliberately unsound ReLU rule
    that passes the unstable error unchanged claims a ~1e-6 budget against an error of ~1e-3."""
    first, split, last = nn.Linear(2, 1), nn.Linear(1, 2), nn.Linear(2, 1)
    with torch.no_grad():
        first.weight.copy_(torch.tensor([[1000.0, -1000.0]]))
        first.bias.zero_()
        split.weight.copy_(torch.tensor([[1.0], [1.0]]))
        split.bias.copy_(torch.tensor([0.0, 4.0]))
        last.weight.copy_(torch.tensor([[1.0, -1.0]]))
        last.bias.copy_(torch.tensor([4.0]))
    return nn.Sequential(first, split, nn.ReLU(), last)


def _cancel_case() -> tuple[bool, float, float]:
    """-> (symbolic budget >= observed error, budget, observed) on the cancelling net's box."""
    spec = as_spec(CANCEL)
    cons, p32, f32, em = _models(spec, _cancelling_policy(), None)
    lo, hi = np.full(2, 100.0 - 1e-3), np.full(2, 100.0 + 1e-3)
    rng = np.random.default_rng(0)
    t = rng.uniform(-9e-4, 9e-4, 20000)
    d = rng.uniform(-2e-5, 2e-5, 20000)  # |x| = 1000 |d| <= 0.02: around the kink
    states = np.stack([100.0 + t, 100.0 + t + d], 1)
    obs = float(_observed(spec, cons, p32, f32, states).max())
    sym = em.symbolic_inference(lo[None], hi[None])
    assert sym is not None
    return bool(obs <= sym[0, 0]), float(sym[0, 0]), obs


def test_cancelling_net_is_bounded() -> None:
    ok, budget, obs = _cancel_case()
    assert obs > 1e-4  # the constructed error is really there
    assert ok, (budget, obs)


def test_unsound_relu_rule_is_caught(monkeypatch) -> None:
    """Passing an unstable ReLU's error unchanged (no concretisation) is unsound: the check fails."""

    def pass_unstable(err: fp._SymErr, z: fp._Zono) -> fp._SymErr:
        dead = z.hi + err.bound() <= 0.0
        return fp._SymErr(err.coef * (~dead)[:, :, None], err.ids, np.where(dead, 0.0, err.re))

    monkeypatch.setattr(fp, "_relu_error", pass_unstable)
    ok, budget, obs = _cancel_case()
    assert not ok, (budget, obs)


def test_symbolic_budget_is_never_looser_and_much_tighter_through_the_guard() -> None:
    spec, gp, _, predictor = _guarded(0)
    cons, _, _, em = _models(spec, gp, predictor)
    boxes = _boxes(np.random.default_rng(3), 3)
    lo, hi = np.stack([b[0] for b in boxes]), np.stack([b[1] for b in boxes])
    old = em._interval(lo, hi)[0]
    new = em.inference_error(lo, hi)
    assert np.all(new <= old)
    names = [c.name for c in cons]
    rate = slice(*em.net.constraint_rows[names.index("a_rate")])
    z = slice(*em.net.constraint_rows[names.index("z_max")])
    assert float(np.median(new[:, rate] / old[:, rate])) < 0.5, np.median(new[:, rate] / old[:, rate])
    assert float(np.median(new[:, z] / old[:, z])) < 0.5, np.median(new[:, z] / old[:, z])


def test_interval_only_switch(monkeypatch) -> None:
    """SYMBOLIC = False gives the interval budget alone (what the benchmark's "before" runs use)."""
    spec, gp, _, predictor = _guarded(0)
    monkeypatch.setattr(fp, "SYMBOLIC", False)
    _, _, _, em = _models(spec, gp, predictor)
    lo, hi = -np.ones((1, 3)), np.ones((1, 3))
    assert np.array_equal(em.inference_error(lo, hi), em._interval(lo, hi)[0])


def test_residual_upper_refines_only_undecided_boxes() -> None:
    """With ``refine_above``, boxes whose interval-budget bound is already below it keep that bound;
    the others get the symbolic one (the same as refining every box); nothing is above the interval bound."""
    spec, gp, _, predictor = _guarded(0)
    cons = tuple(spec.constraints)
    p32, f32 = copy.deepcopy(gp).float(), copy.deepcopy(predictor).float()
    net = compile_constraints(spec.layout, p32, f32, cons)
    boxes = _boxes(np.random.default_rng(4), 3)
    lo, hi = np.stack([b[0] for b in boxes]), np.stack([b[1] for b in boxes])
    raw = np.zeros((lo.shape[0], net.out_dim))
    raw[0] -= 1e3  # box 0 is decided with either budget
    lazy = ErrorModel(net, spec.layout, p32, f32, cons, "float32", refine_above=-1e-3)
    eager = ErrorModel(net, spec.layout, p32, f32, cons, "float32")
    res_lazy, inf_lazy, _ = lazy.residual_upper(raw, lo, hi)
    res_eager, inf_eager, _ = eager.residual_upper(raw, lo, hi)
    interval = eager._interval(lo, hi)[0]
    assert np.array_equal(inf_lazy[0], interval[0])
    assert np.array_equal(inf_lazy[1:], inf_eager[1:])
    assert np.all(res_lazy[0] <= -1e-3) and np.all(inf_eager <= interval)
    assert np.all(res_eager <= res_lazy)
