"""Soundness suite: every certified upper bound is >= the maximum found by dense sampling.

* >= 20 random MLPs (ReLU, tanh and sigmoid, up to 3 hidden layers of 256) plus composed policy +
  predictor graphs with IR residuals (abs, Δ, max/min/sum, softmax, '>=' and '==');
  for IBP, CROWN, alpha-CROWN and the best-of backend; 10^5 samples per box, a third of
  them box vertices and a sixth near-vertex points (piecewise-linear maxima sit there);
* a navigation-sized composed graph (policy 14->256->256->2 + predictor 16->128->2 softmax);
* the native CROWN (piecewise-linear nets) equals bound_propagation's CROWN up to round-off and
  is never looser; its per-layer pre-activation bounds (the MILP's big-M) contain sampled values;
* on small ReLU nets, CROWN's bound >= the exact MILP maximum, and the MILP bound >= every sample;
* HOLDS never contradicts the MILP: with the threshold just above/below the exact maximum,
  certify() says HOLDS only when the MILP maximum is below the threshold.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.backend import make_backend, preactivation_bounds
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.certification.examples import box_samples, composed_example, constraint, navigation_spec, toy_layout, toy_spec
from sarpdsl.certification.milp import count_unstable, milp_max_rows
from sarpdsl.ir import Gather
from sarpdsl.networks.models import mlp

torch.set_num_threads(1)

N_SAMPLES = 100_000
TOL = 1e-9


def _random_box(d: int, rng: np.random.Generator, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    c = rng.normal(0, 1, d)
    w = scale * rng.uniform(0.02, 1.0, d)
    w[rng.random(d) < 0.1] = 0.0  # some unperturbed dims, as in `around samples` with eps 0
    return c - w, c + w


def _sampled_max(net, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, n: int = N_SAMPLES) -> np.ndarray:
    with torch.no_grad():
        best = None
        for part in torch.split(box_samples(lo, hi, n, rng), 25_000):
            m = net.raw(part).amax(0).numpy()
            best = m if best is None else np.maximum(best, m)
    assert best is not None
    return best


NETS = [
    # (in, hidden, out, activation) — 24 plain MLPs
    (2, [8], 1, "relu"),
    (3, [16, 16], 2, "relu"),
    (4, [32], 3, "tanh"),
    (5, [16, 16, 16], 1, "tanh"),
    (6, [64, 32], 2, "relu"),
    (8, [24, 24, 24], 2, "relu"),
    (3, [10, 10], 4, "tanh"),
    (7, [48], 1, "relu"),
    (10, [32, 32], 3, "tanh"),
    (2, [64, 64, 64], 1, "relu"),
    (4, [5, 5, 5], 2, "relu"),
    (12, [40, 20], 2, "tanh"),
    (6, [128], 2, "relu"),
    (9, [16, 32, 16], 3, "relu"),
    (5, [96, 96], 1, "tanh"),
    (14, [32, 32], 2, "relu"),
    (3, [256], 2, "relu"),
    (4, [256, 256], 1, "tanh"),
    (14, [256, 256], 2, "relu"),
    (6, [256, 256, 256], 2, "relu"),
    (5, [64, 64, 64], 2, "tanh"),
    (8, [12], 6, "relu"),
    (4, [32, 32], 2, "sigmoid"),
    (6, [64, 64, 64], 1, "sigmoid"),
]


@pytest.mark.parametrize("idx", range(len(NETS)))
def test_random_mlp_bounds_dominate_samples(idx: int) -> None:
    d_in, hidden, d_out, act = NETS[idx]
    torch.manual_seed(100 + idx)
    rng = np.random.default_rng(100 + idx)
    policy = mlp(d_in, hidden, d_out, activation=act)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    big = max(hidden) >= 256 and len(hidden) >= 2
    methods = ["ibp", "crown", "best"] if big else ["ibp", "crown", "alpha-crown", "best"]
    scale = 0.3 if big else 1.0
    for _ in range(1 if big else 2):
        lo, hi = _random_box(d_in, rng, scale)
        smax = _sampled_max(net, lo, hi, rng)
        for m in methods:
            ub = make_backend(m).upper(net, lo[None], hi[None])[0]
            assert np.all(ub >= smax - TOL * (1 + np.abs(smax))), (m, ub, smax)


@pytest.mark.parametrize("case", [(1, "relu", "softmax"), (2, "tanh", "sigmoid"), (3, "relu", "sigmoid"), (4, "tanh", "softmax")])
def test_composed_graph_bounds_dominate_samples(case: tuple[int, str, str]) -> None:
    seed, act, pred_out = case
    layout, policy, predictor, cons = composed_example(seed, act, pred_out)
    net = compile_constraints(layout, policy, predictor, cons)
    rng = np.random.default_rng(seed)
    lo, hi = _random_box(layout.state.size, rng, 0.5)
    smax = _sampled_max(net, lo, hi, rng)
    smax_res = net.post_numpy(smax[None])[0]  # the post-map is monotone: max commutes with it
    if net.relu_only:
        native = make_backend("crown").upper(net, lo[None], hi[None])
        np.testing.assert_allclose(native, make_backend("crown-bp").upper(net, lo[None], hi[None]), rtol=1e-8, atol=1e-8)
    for m in ["ibp", "crown", "crown-bp", "alpha-crown", "best"]:
        ub_raw = make_backend(m).upper(net, lo[None], hi[None])[0]
        assert np.all(ub_raw >= smax - TOL * (1 + np.abs(smax))), m
        ub_res = net.post_numpy(ub_raw[None])[0]
        assert np.all(ub_res >= smax_res - TOL * (1 + np.abs(smax_res))), m


def _nav_net():
    """The navigation layout (specs/nav_collision.sarp): policy 14->256->256->2, predictor 16->128->2 softmax."""
    spec = navigation_spec()
    torch.manual_seed(11)
    policy = mlp(14, [256, 256], 2)
    predictor = mlp(16, [128], 2, out_activation="softmax")
    return spec, compile_constraints(spec.layout, policy, predictor, spec.constraints)


def test_navigation_sized_composed_bounds() -> None:
    """Nav-sized policy + softmax predictor: all backends dominate 1e5 samples; native CROWN == library CROWN."""
    spec, net = _nav_net()
    assert net.relu_only  # the 2-class softmax is a post-map on the logit difference
    dom = spec.domains[0]
    rng = np.random.default_rng(11)
    span = dom.upper - dom.lower
    boxes = [(dom.lower, dom.upper)]
    for f in (0.1, 0.01):
        c = dom.lower + span * rng.random(14)
        boxes.append((np.maximum(c - f * span, dom.lower), np.minimum(c + f * span, dom.upper)))
    lo, hi = np.stack([b[0] for b in boxes]), np.stack([b[1] for b in boxes])
    ubs = {m: make_backend(m).upper(net, lo, hi) for m in ["ibp", "crown", "crown-bp", "alpha-crown", "best"]}
    assert np.all(ubs["crown"] <= ubs["crown-bp"] + 1e-9 * (1 + np.abs(ubs["crown-bp"])))
    np.testing.assert_allclose(ubs["crown"], ubs["crown-bp"], rtol=1e-8, atol=1e-8)
    for b in range(lo.shape[0]):
        smax = _sampled_max(net, lo[b], hi[b], rng)
        smax_res = net.post_numpy(smax[None])[0]
        for m, ub in ubs.items():
            assert np.all(ub[b] >= smax - TOL * (1 + np.abs(smax))), (m, b)
            assert np.all(net.post_numpy(ub[b][None])[0] >= smax_res - TOL), (m, b)


def test_batched_boxes_match_single_boxes() -> None:
    torch.manual_seed(7)
    layout, policy, predictor, cons = composed_example(7, "relu", "softmax")
    net = compile_constraints(layout, policy, predictor, cons)
    rng = np.random.default_rng(7)
    boxes = [_random_box(layout.state.size, rng, 0.3) for _ in range(5)]
    lo = np.stack([b[0] for b in boxes])
    hi = np.stack([b[1] for b in boxes])
    be = make_backend("crown")
    batched = be.upper(net, lo, hi)
    single = np.concatenate([be.upper(net, lo[i : i + 1], hi[i : i + 1]) for i in range(5)])
    np.testing.assert_allclose(batched, single, rtol=1e-10, atol=1e-10)


RELU_NETS = [i for i, n in enumerate(NETS) if n[3] == "relu"]


@pytest.mark.parametrize("idx", RELU_NETS)
def test_native_crown_agrees_with_library_crown(idx: int) -> None:
    """The native CROWN (piecewise-linear nets) is never looser than bound_propagation's, and equal up to round-off."""
    d_in, hidden, d_out, act = NETS[idx]
    torch.manual_seed(100 + idx)
    rng = np.random.default_rng(500 + idx)
    policy = mlp(d_in, hidden, d_out, activation=act)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    scale = 0.3 if max(hidden) >= 256 else 1.0
    boxes = [_random_box(d_in, rng, scale * f) for f in (1.0, 0.3, 0.05, 0.01)]
    lo, hi = np.stack([b[0] for b in boxes]), np.stack([b[1] for b in boxes])
    native, native_slopes = make_backend("crown").upper_with_slopes(net, lo, hi)
    lib, lib_slopes = make_backend("crown-bp").upper_with_slopes(net, lo, hi)
    tol = 1e-9 * (1 + np.abs(lib))
    assert np.all(native <= lib + tol), np.max(native - lib)
    np.testing.assert_allclose(native, lib, rtol=1e-8, atol=1e-8)
    assert native_slopes is not None and lib_slopes is not None
    np.testing.assert_allclose(native_slopes, lib_slopes, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("idx", [1, 5, 9, 15, 19])
def test_native_preactivation_bounds_contain_samples(idx: int) -> None:
    """Every layer's pre-activation bounds (the MILP's big-M constants) contain the sampled pre-activations."""
    d_in, hidden, d_out, act = NETS[idx]
    torch.manual_seed(100 + idx)
    rng = np.random.default_rng(700 + idx)
    policy = mlp(d_in, hidden, d_out, activation=act)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    boxes = [_random_box(d_in, rng, f) for f in (0.5, 0.05)]
    lo, hi = np.stack([b[0] for b in boxes]), np.stack([b[1] for b in boxes])
    pre = preactivation_bounds(net, lo, hi)
    for b in range(lo.shape[0]):
        h = box_samples(lo[b], hi[b], 20_000, rng)
        for k, lay in enumerate(net.layers):
            z = h @ torch.from_numpy(lay.weight).T + torch.from_numpy(lay.bias)
            zl, zu = z.amin(0).numpy(), z.amax(0).numpy()
            assert np.all(pre[k][0][b] <= zl + 1e-9 * (1 + np.abs(zl))), k
            assert np.all(pre[k][1][b] >= zu - 1e-9 * (1 + np.abs(zu))), k
            h = torch.where(torch.from_numpy(lay.act == 1), z.clamp(min=0), z)


SMALL_RELU = [(2, [6, 6], 1), (3, [8], 2), (4, [8, 8], 1), (2, [10, 5], 2), (3, [6, 6, 6], 1)]


@pytest.mark.parametrize("idx", range(len(SMALL_RELU)))
def test_crown_dominates_exact_milp_and_milp_dominates_samples(idx: int) -> None:
    d_in, hidden, d_out = SMALL_RELU[idx]
    torch.manual_seed(200 + idx)
    rng = np.random.default_rng(200 + idx)
    policy = mlp(d_in, hidden, d_out)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    lo, hi = _random_box(d_in, rng)
    lo[hi == lo] -= 0.1  # keep every dim open here
    pre = preactivation_bounds(net, lo[None], hi[None])
    res = milp_max_rows(net, np.arange(d_out), lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=30)
    assert res.exact
    crown = make_backend("crown").upper(net, lo[None], hi[None])[0]
    smax = _sampled_max(net, lo, hi, rng)
    for r in range(d_out):
        assert res.upper[r] >= smax[r] - 1e-7, "MILP bound below a sampled value"
        assert crown[r] >= res.upper[r] - 1e-6, "CROWN below the exact maximum"
    # the MILP's incumbent is a real input attaining (almost) its bound
    assert res.state is not None
    with torch.no_grad():
        val = net.raw(torch.from_numpy(res.state[None]))[0, res.row].item()
    assert abs(val - res.value) < 1e-6


@pytest.mark.parametrize("idx", range(3))
def test_holds_never_contradicts_milp(idx: int) -> None:
    d_in, hidden = [(3, [8, 8]), (4, [10]), (2, [6, 6, 6])][idx]
    torch.manual_seed(300 + idx)
    policy = mlp(d_in, hidden, 1)
    layout = toy_layout(d_in, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    lo, hi = -np.ones(d_in), np.ones(d_in)
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    pre = preactivation_bounds(net, lo[None], hi[None])
    exact = milp_max_rows(net, np.arange(1), lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=30)
    assert exact.exact
    true_max = exact.value
    for delta in (0.05, 1e-3, -1e-3, -0.05):
        thr = true_max + delta
        spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=lo, upper=hi)
        cert = certify(spec, policy, None, time_budget=10, seed=idx)
        verdict = cert.constraints[0].verdict
        if delta < 0:
            assert verdict != "HOLDS", (delta, cert.summary())
        if verdict == "HOLDS":
            assert cert.constraints[0].upper_bound >= true_max - 1e-6
        if verdict == "VIOLATED":
            cex = cert.constraints[0].counterexample
            assert cex is not None
            with torch.no_grad():  # the plain model in float64, as certify re-verifies it
                v = copy.deepcopy(policy).double()(torch.tensor([cex["state"]], dtype=torch.float64)).item()
            assert v > thr


@pytest.mark.slow
@pytest.mark.parametrize("idx", range(len(NETS)))
def test_random_mlp_bounds_many_boxes_slow(idx: int) -> None:
    d_in, hidden, d_out, act = NETS[idx]
    torch.manual_seed(1000 + idx)
    rng = np.random.default_rng(1000 + idx)
    policy = mlp(d_in, hidden, d_out, activation=act)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    for _ in range(5):
        lo, hi = _random_box(d_in, rng)
        smax = _sampled_max(net, lo, hi, rng, n=400_000)
        for m in ["ibp", "crown", "alpha-crown", "best"]:
            ub = make_backend(m).upper(net, lo[None], hi[None])[0]
            assert np.all(ub >= smax - TOL * (1 + np.abs(smax))), (m, ub, smax)


@pytest.mark.parametrize("idx", range(3))
def test_cutoff_milp_agrees_with_exact_maximum(idx: int) -> None:
    """The cutoff MILP proves 'nothing reaches c' exactly when the exact maximum is below c."""
    d_in, hidden = [(3, [8, 8]), (4, [10]), (2, [6, 6, 6])][idx]
    torch.manual_seed(400 + idx)
    policy = mlp(d_in, hidden, 1)
    layout = toy_layout(d_in, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    lo, hi = -np.ones(d_in), np.ones(d_in)
    pre = [(p[0][0], p[1][0]) for p in preactivation_bounds(net, lo[None], hi[None])]
    exact = milp_max_rows(net, np.arange(1), lo, hi, pre, time_limit=30)
    assert exact.exact
    above = milp_max_rows(net, np.arange(1), lo, hi, pre, time_limit=30, cutoff=np.array([exact.value + 1e-3]))
    assert above.exact and above.state is None
    assert exact.value <= above.upper[0] <= exact.value + 1e-3 + 1e-8
    below = milp_max_rows(net, np.arange(1), lo, hi, pre, time_limit=30, cutoff=np.array([exact.value - 1e-3]))
    assert below.state is not None and below.value >= exact.value - 1e-3 - 1e-7
    with torch.no_grad():
        real = net.raw(torch.from_numpy(below.state[None]))[0, 0].item()
    assert real >= exact.value - 1e-3 - 1e-7


def test_definite_verdicts_near_the_maximum_of_a_mid_sized_relu_net() -> None:
    """A net with more unstable ReLUs than the node MILP takes (the root cutoff-MILP path): thresholds 1e-3 from the max."""
    torch.manual_seed(31)
    policy = mlp(5, [16, 16], 1)
    layout = toy_layout(5, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    lo, hi = -np.ones(5), np.ones(5)
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    pre = preactivation_bounds(net, lo[None], hi[None])
    assert int(count_unstable(pre, net)[0]) > 24
    exact = milp_max_rows(net, np.arange(1), lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=60)
    assert exact.exact
    for delta, expect in ((1e-3, "HOLDS"), (-1e-3, "VIOLATED")):
        thr = exact.value + delta
        spec = toy_spec(layout, [constraint("a", a, "<=", thr)], lower=lo, upper=hi)
        entry = certify(spec, policy, None, time_budget=30, seed=1).constraints[0]
        assert entry.verdict == expect, (delta, entry)
        if expect == "HOLDS":
            assert exact.value <= entry.upper_bound <= thr - entry.margin
        else:
            assert entry.counterexample is not None
            with torch.no_grad():
                v = copy.deepcopy(policy).double()(torch.tensor([entry.counterexample["state"]], dtype=torch.float64))
            assert v.item() > thr
