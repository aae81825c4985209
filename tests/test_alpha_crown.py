"""Soundness and tightness of the native α-CROWN (sarpdsl/certification/alpha.py).

* upper and lower bounds contain dense samples (1/3 vertices, 1/6 near vertices) on random ReLU
  MLPs and on composed policy + predictor graphs with IR residuals, with and without the
  intermediate-layer optimisation;
* upper bounds >= the exact MILP maximum and lower bounds <= the exact MILP minimum on small nets;
* never looser than CROWN, per output row and per direction; with 0 iterations and without the
  final intersection it is CROWN (iteration 0 starts at CROWN's slopes); the optimisation really
  tightens (strictly below CROWN somewhere);
* chunking by the memory budget does not change the bounds; options are validated; tanh nets
  fall back to the library.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.alpha import NativeAlphaCrown
from sarpdsl.certification.backend import BoundPropagationBackend, NativeCrown, make_backend, preactivation_bounds
from sarpdsl.certification.compiler import CompiledNet, compile_constraints
from sarpdsl.certification.examples import box_samples, constraint, toy_layout, toy_spec
from sarpdsl.certification.milp import milp_max_rows
from sarpdsl.errors import CertificationError, ShapeError
from sarpdsl.ir import Abs, Gather, Linear, Reduce
from sarpdsl.networks.models import mlp

torch.set_num_threads(1)

TOL = 1e-9


def _sampled_range(net: CompiledNet, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
                   n: int = 40_000) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of the raw outputs (R,) over n samples of the box."""
    with torch.no_grad():
        v = net.raw(box_samples(lo, hi, n, rng))
    return v.amin(0).numpy(), v.amax(0).numpy()


def _boxes(d: int, rng: np.random.Generator, scales: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    c = rng.normal(0, 1, (len(scales), d))
    w = np.stack([s * rng.uniform(0.05, 1.0, d) for s in scales])
    return c - w, c + w


def _policy_net(d_in: int, hidden: list[int], d_out: int, seed: int) -> CompiledNet:
    torch.manual_seed(seed)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    return compile_constraints(layout, mlp(d_in, hidden, d_out), None, [constraint("a", a, "<=", 0.0)])


NETS = [(3, [16, 16], 2), (6, [64, 32], 3), (8, [24, 24, 24], 2), (2, [64, 64, 64], 1), (9, [16, 32, 16], 3),
        (12, [96, 96], 4)]


@pytest.mark.parametrize("idx", range(len(NETS)))
def test_bounds_contain_samples_and_never_looser_than_crown(idx: int) -> None:
    d_in, hidden, d_out = NETS[idx]
    net = _policy_net(d_in, hidden, d_out, 900 + idx)
    rng = np.random.default_rng(900 + idx)
    lo, hi = _boxes(d_in, rng, (1.0, 0.3, 0.05))
    crown_pre = NativeCrown().all_bounds(net, lo, hi)[-1]  # (lb, ub) of the raw outputs, CROWN ∩ IBP
    for inter in (False, True):
        lb, ub, slopes = NativeAlphaCrown(intermediate=inter, iterations=15).bounds(net, lo, hi)
        assert lb is not None and ub is not None and slopes is not None
        assert slopes.shape == (lo.shape[0], net.out_dim, d_in)
        assert np.all(ub <= crown_pre[1]) and np.all(lb >= crown_pre[0]), "looser than CROWN"
        for b in range(lo.shape[0]):
            smin, smax = _sampled_range(net, lo[b], hi[b], rng)
            assert np.all(ub[b] >= smax - TOL * (1 + np.abs(smax))), (inter, b, ub[b], smax)
            assert np.all(lb[b] <= smin + TOL * (1 + np.abs(smin))), (inter, b, lb[b], smin)


def _composed_relu(seed: int) -> CompiledNet:
    """ReLU policy 6->24->24->4 + ReLU predictor 10->16->3 (linear outputs), residuals with abs, Δ, max/min/sum."""
    torch.manual_seed(seed)
    ds, da, dz = 6, 4, 3
    layout = toy_layout(ds, da, dz)
    policy = mlp(ds, [24, 24], da)
    predictor = mlp(ds + da, [16], dz)
    ao, zo = layout.action_offset, layout.feature_offset
    a = Gather(np.arange(ao, ao + da), "a")
    z = Gather(np.arange(zo, zo + dz), "z")
    s2 = Gather(np.arange(ds).reshape(2, 3), "s")
    delta_a = Linear(((1.0, Gather(np.arange(ao + 1, ao + da))), (-1.0, Gather(np.arange(ao, ao + da - 1)))))
    cons = [
        constraint("a_hi", a, "<=", 0.5),
        constraint("z_lo", z, ">=", 0.2),
        constraint("rate", Abs(delta_a), "<=", 0.3),
        constraint("spread", Linear(((1.0, Reduce("max", s2)), (-1.0, Reduce("min", s2)), (0.3, Reduce("sum", s2)))),
                   "<=", 1.0),
        constraint("mix", Linear(((1.0, Reduce("max", Abs(z))), (2.0, Gather(np.array([ao])))), 0.1), "<=", 1.0),
    ]
    return compile_constraints(layout, policy, predictor, cons)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_composed_graph_bounds_contain_samples(seed: int) -> None:
    """Policy + predictor with abs / Δ / max / min / sum residuals, through `make_backend`."""
    net = _composed_relu(seed)
    assert net.relu_only
    rng = np.random.default_rng(seed)
    lo, hi = _boxes(net.in_dim, rng, (0.5, 0.1))
    crown = make_backend("crown").upper(net, lo, hi)
    for name in ("alpha-crown", "best"):
        ub = make_backend(name).upper(net, lo, hi)
        assert np.all(ub <= crown), name
        for b in range(lo.shape[0]):
            _, smax = _sampled_range(net, lo[b], hi[b], rng)
            assert np.all(ub[b] >= smax - TOL * (1 + np.abs(smax))), (name, b)


SMALL = [(2, [6, 6], 1), (3, [8], 2), (4, [8, 8], 1), (2, [10, 5], 2), (3, [6, 6, 6], 1), (5, [12, 12], 2)]


@pytest.mark.parametrize("idx", range(len(SMALL)))
def test_bounds_contain_the_exact_milp_extremes(idx: int) -> None:
    """ub >= exact max and lb <= exact min (MILP on the net and on its negation)."""
    d_in, hidden, d_out = SMALL[idx]
    torch.manual_seed(1200 + idx)
    policy = mlp(d_in, hidden, d_out)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    neg = compile_constraints(layout, policy, None, [constraint("na", Linear(((-1.0, a),)), "<=", 0.0)])
    rng = np.random.default_rng(1200 + idx)
    lo, hi = _boxes(d_in, rng, (1.0,))
    lb, ub, _ = NativeAlphaCrown(intermediate=True).bounds(net, lo, hi)
    assert lb is not None and ub is not None
    for n, check in ((net, lambda m: ub[0] >= m - 1e-6), (neg, lambda m: lb[0] <= -m + 1e-6)):
        pre = preactivation_bounds(n, lo, hi)
        res = milp_max_rows(n, np.arange(d_out), lo[0], hi[0], [(p[0][0], p[1][0]) for p in pre], time_limit=30)
        assert res.exact
        assert np.all(check(res.upper)), (ub, lb, res.upper)


def test_iteration_zero_is_crown_and_optimisation_tightens() -> None:
    """0 steps, no intersection: CROWN's bound (same slopes); 20 steps: strictly tighter somewhere, never looser."""
    net = _policy_net(10, [64, 64, 64], 4, 77)
    rng = np.random.default_rng(77)
    lo, hi = _boxes(10, rng, (0.5, 0.2, 0.05))
    crown_lb, crown_ub = NativeCrown().all_bounds(net, lo, hi)[-1]
    lb0, ub0, _ = NativeAlphaCrown(iterations=0, intersect_crown=False).bounds(net, lo, hi)
    assert lb0 is not None and ub0 is not None
    # CROWN ∩ IBP can only be tighter than CROWN; where CROWN wins (almost everywhere) they agree
    assert np.all(ub0 >= crown_ub - 1e-9 * (1 + np.abs(crown_ub)))
    assert np.all(lb0 <= crown_lb + 1e-9 * (1 + np.abs(crown_lb)))
    assert np.median(np.abs(ub0 - crown_ub)) < 1e-9 and np.median(np.abs(lb0 - crown_lb)) < 1e-9
    lb, ub, _ = NativeAlphaCrown(iterations=20, intersect_crown=False).bounds(net, lo, hi)
    assert lb is not None and ub is not None
    assert np.all(ub <= ub0 + 1e-9 * (1 + np.abs(ub0))) and np.all(lb >= lb0 - 1e-9 * (1 + np.abs(lb0)))
    assert np.mean(ub0 - ub) > 1e-3 and np.mean(lb - lb0) > 1e-3, "the optimisation did not tighten anything"
    # separate slopes per direction: the upper and lower bounds are each tighter than one shared slope gives
    lib = BoundPropagationBackend("alpha-crown").upper(net, lo, hi)
    assert np.mean(ub) <= np.mean(lib) + 1e-9


def test_chunking_by_memory_budget_does_not_change_bounds() -> None:
    net = _policy_net(6, [48, 48], 3, 5)
    rng = np.random.default_rng(5)
    lo, hi = _boxes(6, rng, (0.5, 0.3, 0.2, 0.1, 0.05))
    big = NativeAlphaCrown(search_dtype=torch.float64, intermediate=True)
    tiny = NativeAlphaCrown(search_dtype=torch.float64, intermediate=True, memory_bytes=1)
    assert tiny.chunk_boxes(net) == 1 and big.chunk_boxes(net) >= lo.shape[0]
    np.testing.assert_allclose(tiny.upper(net, lo, hi), big.upper(net, lo, hi), rtol=1e-7, atol=1e-7)
    crown_small = NativeCrown(max_bytes=1)
    assert crown_small.chunk_boxes(net) == 1
    np.testing.assert_allclose(crown_small.upper(net, lo, hi), NativeCrown().upper(net, lo, hi), rtol=1e-10, atol=1e-10)


def test_options_validated_and_tanh_nets_use_the_library() -> None:
    for kw in ({"iterations": -1}, {"intermediate_iterations": -1}, {"lr": 0.0}, {"lr": float("nan")},
               {"lr_decay": 1.5}, {"memory_bytes": 0}):
        with pytest.raises(CertificationError):
            NativeAlphaCrown(**kw)  # type: ignore[arg-type]
    # the hidden layers get half the final rows' steps (rounded up) unless set: 0 stays 0 (= CROWN)
    assert [NativeAlphaCrown(iterations=n).intermediate_iterations for n in (0, 1, 7, 30)] == [0, 1, 4, 15]
    assert NativeAlphaCrown(iterations=3, intermediate_iterations=9).intermediate_iterations == 9
    torch.manual_seed(3)
    layout = toy_layout(4, 2)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + 2), "a")
    net = compile_constraints(layout, mlp(4, [16], 2, activation="tanh"), None, [constraint("a", a, "<=", 0.0)])
    assert not net.relu_only
    lo, hi = -0.5 * np.ones((1, 4)), 0.5 * np.ones((1, 4))
    ub = make_backend("alpha-crown").upper(net, lo, hi)
    np.testing.assert_allclose(ub, BoundPropagationBackend("alpha-crown").upper(net, lo, hi))
    with pytest.raises(CertificationError):
        NativeAlphaCrown().bounds(net, lo, hi)
    relu_net = _policy_net(4, [8], 2, 1)
    with pytest.raises(ShapeError, match=r"\(2, 3\).*\(B, 4\)"):
        NativeAlphaCrown().bounds(relu_net, np.zeros((2, 3)), np.ones((2, 3)))


def test_certify_passes_alpha_options_and_records_them() -> None:
    torch.manual_seed(4)
    policy = mlp(4, [16, 16], 1)
    layout = toy_layout(4, 1)
    a0 = Gather(np.array([layout.action_offset]), "a0")
    spec = toy_spec(layout, [constraint("a0", a0, "<=", 100.0)], lower=-np.ones(4), upper=np.ones(4))
    cert = certify(spec, policy, None, backend="alpha-crown", alpha_iterations=3, alpha_lr=0.2, time_budget=1.0)
    assert cert.verdict == "HOLDS"
    assert cert.provenance["config"]["alpha"] == {"escalation": "alpha-crown", "alpha_iterations": 3, "alpha_lr": 0.2,
                                                  "alpha_intermediate": True}
    for bad in ({"alpha_iterations": -2}, {"alpha_lr": -1.0}, {"escalation": "magic"}):
        with pytest.raises(CertificationError):
            certify(spec, policy, None, **bad)  # type: ignore[arg-type]


CLI_SPEC = """\
state  x[4]
action a[2]

constraint a_max: a <= 100.0

certify box:
    over x in [-1, 1]
    ensure a_max
"""


def test_cli_alpha_flags(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """--alpha-* reach the certificate's provenance; bad values are one-line errors with exit status 2."""
    import json

    from sarpdsl.cli import main
    from sarpdsl.networks.models import save_model

    torch.manual_seed(0)
    save_model(mlp(4, [8], 2), tmp_path / "p.sarpmodel")
    (tmp_path / "s.sarp").write_text(CLI_SPEC)
    base = ["certify", str(tmp_path / "s.sarp"), "--policy", str(tmp_path / "p.sarpmodel"), "--no-html"]
    out = tmp_path / "c"
    assert main([*base, "--out", str(out), "--backend", "alpha-crown", "--alpha-iterations", "4", "--alpha-lr", "0.3",
                 "--no-alpha-intermediate"]) == 0
    cfg = json.loads((out / "certificate.json").read_text())["provenance"]["config"]["alpha"]
    assert cfg == {"escalation": "alpha-crown", "alpha_iterations": 4, "alpha_lr": 0.3, "alpha_intermediate": False}
    capsys.readouterr()
    for bad in (["--alpha-iterations", "-1"], ["--alpha-lr", "0"], ["--alpha-lr", "nan"]):
        assert main([*base, "--out", str(tmp_path / "bad"), *bad]) == 2
        err = capsys.readouterr().err
        assert "alpha" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
