"""ReLU-split branch and bound (certification/bab.py): sound bounds, HOLDS only when true, violations found.

Checked against dense sampling (restricted to each subdomain's sign pattern) and against the exact
MILP on tiny random ReLU nets.
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.bab import BabTarget, bab_bounds, relu_bab
from sarpdsl.certification.backend import NativeCrown, preactivation_bounds
from sarpdsl.certification.compiler import CompiledNet, compile_constraints
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec
from sarpdsl.certification.milp import milp_max_rows
from sarpdsl.certification.procedure import Options, split_mode
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Gather
from sarpdsl.networks.models import mlp

torch.set_num_threads(1)


def _case(seed: int, ds: int = 3, hidden: tuple[int, ...] = (10, 10), thr: float = 0.0):
    torch.manual_seed(seed)
    policy = mlp(ds, list(hidden), 1).double()
    layout = toy_layout(ds, 1)
    a0 = Gather(np.array([layout.action_offset]), "a0")
    con = constraint("a0", a0, "<=", thr)
    net = compile_constraints(layout, policy, None, [con])
    return policy, layout, a0, net


def _pre_and_out(net: CompiledNet, x: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """x (M, Ds) -> (hidden pre-activations per layer (M, n_j), raw output row 0 (M,))."""
    h = x
    pres = []
    for lay in net.layers[:-1]:
        z = h @ lay.weight.T + lay.bias
        pres.append(z)
        h = np.where(lay.act == 1, np.maximum(z, 0.0), z)
    last = net.layers[-1]
    return pres, (h @ last.weight.T + last.bias)[:, 0]


def _exact_max(net: CompiledNet, lo: np.ndarray, hi: np.ndarray) -> float:
    pre = preactivation_bounds(net, lo[None], hi[None])
    res = milp_max_rows(net, np.arange(1), lo, hi, [(a[0], b[0]) for a, b in pre], time_limit=60.0)
    assert res.exact
    return float(res.value)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_split_bounds_dominate_samples_in_the_subdomain_and_never_exceed_crown(seed: int) -> None:
    _, _, _, net = _case(seed)
    rng = np.random.default_rng(seed)
    lo, hi = -np.ones(3), np.ones(3)
    x = rng.uniform(lo, hi, (20000, 3))
    pres, out = _pre_and_out(net, x)
    # root (no split): not looser than the native CROWN bound, and above every sample
    none = [np.zeros(lay.out_dim, dtype=np.int8) for lay in net.layers[:-1]]
    root, empty = bab_bounds(net, lo, hi, 0, none)
    crown = float(NativeCrown().upper(net, lo[None], hi[None])[0, 0])
    assert not empty
    assert root <= crown + 1e-9
    assert root >= out.max() - 1e-9
    # random sign patterns on 1-4 neurons: the bound covers every sample of that subdomain
    for _ in range(10):
        splits = [np.zeros(lay.out_dim, dtype=np.int8) for lay in net.layers[:-1]]
        for _k in range(int(rng.integers(1, 5))):
            j = int(rng.integers(0, len(splits)))
            splits[j][int(rng.integers(0, splits[j].size))] = rng.choice([-1, 1])
        inside = np.ones(x.shape[0], dtype=bool)
        for z, s in zip(pres, splits):
            inside &= np.all((s[None, :] == 0) | (s[None, :] * z >= 0), axis=1)
        ub, empty = bab_bounds(net, lo, hi, 0, splits)
        if empty:
            assert not inside.any()  # a subdomain proved empty has no sample in it
        elif inside.any():
            assert ub >= out[inside].max() - 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bab_holds_only_when_true_and_matches_the_exact_milp(seed: int) -> None:
    _, _, _, net0 = _case(seed, ds=4, hidden=(12, 12, 12))
    lo, hi = -0.5 * np.ones(4), 0.5 * np.ones(4)
    true_max = _exact_max(net0, lo, hi)
    gap = 2e-3 * max(abs(true_max), 0.05)
    for thr, expect in ((true_max + gap, "HOLDS"), (true_max - gap, "VIOLATED")):
        _, _, _, net = _case(seed, ds=4, hidden=(12, 12, 12), thr=thr)
        found: list[np.ndarray] = []

        def on_candidate(t: int, x: np.ndarray, net: CompiledNet = net, found: list[np.ndarray] = found) -> bool:
            with torch.no_grad():
                v = float(net.residuals(torch.from_numpy(x[None]))[0, 0])
            if v > 0:
                found.append(x)
            return v > 0

        root = float(NativeCrown().upper(net, lo[None], hi[None])[0, 0])
        res = relu_bab(net, [BabTarget(lo, hi, 0, 0, root)], time.perf_counter() + 30.0, margin=1e-6,
                       on_candidate=on_candidate)[0]
        if expect == "HOLDS":
            assert res.status == "HOLDS", res
            assert true_max - thr <= res.upper <= -1e-6  # sound and proved
        else:
            assert res.status != "HOLDS"
            assert res.upper >= true_max - thr - 1e-9  # still a sound bound above the real maximum
            if res.status == "VIOLATED":
                assert found and np.all(found[-1] >= lo) and np.all(found[-1] <= hi)
        assert res.upper <= root + 1e-12


def test_certify_relu_bab_finds_planted_violation_and_proves_the_rest() -> None:
    policy, layout, a0, net = _case(5, ds=6, hidden=(16, 16))
    lo, hi = -0.4 * np.ones(6), 0.4 * np.ones(6)
    true_max = _exact_max(net, lo, hi)
    # planted: a threshold just below the exact maximum is violated at some input; the bound above is sound
    spec = toy_spec(layout, [constraint("a0", a0, "<=", true_max - 1e-3)], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=10, split="relu", seed=0)
    c = cert.constraints[0]
    assert c.verdict == "VIOLATED"
    x = np.asarray(c.counterexample["state"])
    assert np.all(x >= lo) and np.all(x <= hi)
    with torch.no_grad():
        v = float(copy.deepcopy(policy).double()(torch.from_numpy(x[None]))[0, 0])
    assert v > true_max - 1e-3
    spec = toy_spec(layout, [constraint("a0", a0, "<=", true_max + 2e-3 * max(abs(true_max), 0.05))], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=20, split="relu", seed=0)
    c = cert.constraints[0]
    assert c.verdict in ("HOLDS", "UNKNOWN")
    assert c.upper_bound >= true_max - 1e-9
    if c.verdict == "HOLDS":
        by = {r.get("closed_by") for r in cert.regions if r["verdict"] == "HOLDS"}
        assert by and all(by), by  # every HOLDS region names its method
        assert cert.to_json()["regions"][0].get("closed_by")


def test_split_option_is_checked_and_auto_picks_by_input_dim() -> None:
    policy, layout, a0, net = _case(0)
    spec = toy_spec(layout, [constraint("a0", a0, "<=", 10.0)], lower=-np.ones(3), upper=np.ones(3))
    with pytest.raises(CertificationError, match="split must be"):
        certify(spec, policy, None, split="sideways")
    assert split_mode(Options(), net) == "relu"  # a small ReLU net
    assert split_mode(Options(split="relu"), net) == "relu"
    assert split_mode(Options(split="input"), net) == "input"
    assert split_mode(Options(relu_bab_max_relus=5), net) == "input-nocut"  # too many ReLUs, 3 input dims
    _, _, _, net8 = _case(0, ds=8)
    assert split_mode(Options(relu_bab_max_relus=5), net8) == "input"


def test_unknown_after_a_tiny_budget_keeps_a_sound_bound() -> None:
    _, _, _, net = _case(7, ds=5, hidden=(24, 24, 24))
    lo, hi = -np.ones(5), np.ones(5)
    x = np.random.default_rng(0).uniform(lo, hi, (20000, 5))
    _, out = _pre_and_out(net, x)
    res = relu_bab(net, [BabTarget(lo, hi, 0, 0, math.inf)], time.perf_counter() + 0.3, margin=1e-6,
                   on_candidate=lambda t, x: False)[0]
    assert res.upper >= out.max() - 1e-9
    if res.status == "HOLDS":
        assert out.max() <= -1e-6


def test_the_root_pass_and_its_alpha_steps_stop_at_the_deadline(monkeypatch: pytest.MonkeyPatch) -> None:
    """A clock that advances 1 s per reading: with a 6 s budget the 30 root alpha steps must be cut
    short (they used to run to the end, and a 2 s budget took ~20 s on deep nets), and the result
    stays a sound bound."""
    import sarpdsl.certification.bab as bab

    class Clock:
        t = 0.0

        def perf_counter(self) -> float:
            self.t += 1.0
            return self.t

    calls = {"n": 0}
    real_backward = bab._backward

    def counting_backward(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        return real_backward(*args, **kwargs)

    _, _, _, net = _case(7, ds=5, hidden=(24, 24, 24))
    lo, hi = -np.ones(5), np.ones(5)
    _, out = _pre_and_out(net, np.random.default_rng(0).uniform(lo, hi, (20000, 5)))
    monkeypatch.setattr(bab, "time", Clock())
    monkeypatch.setattr(bab, "_backward", counting_backward)
    res = relu_bab(net, [BabTarget(lo, hi, 0, 0, math.inf)], 6.0, margin=1e-6, on_candidate=lambda t, x: False)[0]
    assert calls["n"] < bab.BabOptions().alpha_iters // 2, calls
    assert res.upper >= out.max() - 1e-9
    if res.status == "HOLDS":
        assert out.max() <= -1e-6
