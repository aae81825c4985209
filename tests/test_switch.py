"""The predictor switch (`sarpdsl.certification.switch.predictor_switch`).

* exactness: the switch MLP equals a reference computed step by step in float64 (the excesses,
  the gate, the clipped mix, then the guard clip by clip), on states where the gate is 0, 1 and on
  the ramp; in float32 it plays the primary's / the fallback's plan to float rounding where the
  gate is 0 / 1, and keeps the box and the step limit for every input, huge ones too;
* soundness of certification through it: CROWN >= exact MILP >= dense samples; a VIOLATED verdict's
  state really breaks the constraint;
* the switch is an ordinary model (save / load, ONNX round trip); errors for what it cannot build.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _soundness import check_crown_milp_samples

from sarpdsl.certification import certify
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.certification.switch import predictor_switch, switch_gate
from sarpdsl.errors import RepairError
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.models import load_model, mlp, save_model
from sarpdsl.networks.onnx_io import export_onnx, import_onnx
from sarpdsl.repairing.guard_layer import action_guard, with_guard

torch.set_num_threads(1)

SPEC = """
state  x[2]
action a[t=4]
feature z[2]
predictor input = [x, a]
constraint z_lim: z <= 0.5
constraint a_box: -1 <= a <= 1
constraint a_rate: |Δa| <= 0.8
certify box:
    over x in [-1, 1]
    ensure z_lim, a_box, a_rate
"""
LO, HI, RATE = -1.0, 1.0, 0.8
SEED, SCALE = 11, 2.0


def _models(dtype: torch.dtype = torch.float64) -> tuple[object, torch.nn.Sequential, torch.nn.Sequential, torch.nn.Sequential]:
    spec = as_spec(SPEC)
    guard = action_guard(spec)
    torch.manual_seed(SEED)  # a seed (of 0..11) where every regime of the gate is common
    nets = [mlp(2, [10], 4), mlp(2, [10], 4), mlp(6, [8], 2)]  # drawn before any guard layer (whose init draws too)
    with torch.no_grad():
        for m in nets[:2]:
            m[-1].weight.mul_(4.0)  # plans over the whole box, some at its bounds
        nets[2][0].weight.mul_(SCALE)
    primary, fallback = (with_guard(m.to(dtype), guard) for m in nets[:2])
    predictor = nets[2].to(dtype)
    return spec, primary, fallback, predictor


def _guard_reference(a: np.ndarray, slack: float = 1e-3) -> np.ndarray:
    lo, hi = LO + slack * (1 + abs(LO)), HI - slack * (1 + abs(HI))
    top = RATE - slack * (1 + RATE)
    b = np.empty_like(a)
    b[:, 0] = np.clip(a[:, 0], lo, hi)
    for t in range(a.shape[1] - 1):
        b[:, t + 1] = b[:, t] + np.clip(a[:, t + 1] - a[:, t], -top, top)
    return np.clip(b, lo, hi)


def _reference(primary, fallback, predictor, s: np.ndarray, margin: float, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """-> (gate (N,), plan (N, 4)), step by step in float64."""
    x = torch.from_numpy(s)
    with torch.no_grad():
        a_p, a_f = primary(x), fallback(x)
        e_p = torch.relu(predictor(torch.cat([x, a_p], 1)) - 0.5 + margin).sum(1).numpy()
        e_f = torch.relu(predictor(torch.cat([x, a_f], 1)) - 0.5 + margin).sum(1).numpy()
    g = np.minimum(np.minimum(1.0, e_p / ramp), 1.0 - np.minimum(1.0, e_f / ramp))
    k = (HI - LO) * g[:, None]
    mix = a_p.numpy() + np.clip(a_f.numpy() - a_p.numpy(), -k, k)
    return g, _guard_reference(mix)


@pytest.mark.parametrize(("margin", "ramp"), [(0.0, 0.5), (0.1, 0.05)])
def test_switch_matches_the_reference(margin: float, ramp: float) -> None:
    spec, primary, fallback, predictor = _models()
    sw, info = predictor_switch(spec, primary, fallback, predictor, gate_margin=margin, ramp=ramp, dtype=torch.float64)
    assert info.gate_constraints == ("z_lim",) and set(info.guard) == {"a_box.1", "a_box.2", "a_rate"}
    s = np.random.default_rng(1).uniform(-2, 2, (6000, 2))
    g, ref = _reference(primary, fallback, predictor, s, margin, ramp)
    # every regime of the gate occurs, so the comparison covers all of them
    assert (g <= 0).sum() > 100 and (g >= 1).sum() > 100 and ((g > 0) & (g < 1)).sum() > 20, (g <= 0).sum()
    np.testing.assert_allclose(switch_gate(spec, primary, fallback, predictor, s, gate_margin=margin, ramp=ramp), g,
                               atol=1e-12)
    with torch.no_grad():
        out = sw(torch.from_numpy(s)).numpy()
    assert np.abs(out - ref).max() < 1e-9


def test_switch_in_float32_plays_each_plan_and_keeps_the_guards() -> None:
    spec, primary, fallback, predictor = _models(torch.float32)
    sw, _ = predictor_switch(spec, primary, fallback, predictor)
    rng = np.random.default_rng(2)
    s = rng.uniform(-2, 2, (6000, 2)).astype(np.float32)
    g = switch_gate(spec, primary, fallback, predictor, s)
    x = torch.from_numpy(s)
    with torch.no_grad():
        out, a_p, a_f = sw(x).numpy(), primary(x).numpy(), fallback(x).numpy()
    assert np.abs(out - a_p)[g <= 0].max() < 1e-5
    assert np.abs(out - a_f)[g >= 1].max() < 1e-5
    assert np.abs(out - a_f)[g >= 1].max() < np.abs(a_p - a_f)[g >= 1].max()  # the fallback's plan, not the primary's
    big = np.concatenate([s, rng.uniform(-1e6, 1e6, (2000, 2)).astype(np.float32)])
    with torch.no_grad():
        plan = sw(torch.from_numpy(big)).numpy()
    assert np.all(np.isfinite(plan))
    assert plan.min() >= LO and plan.max() <= HI
    assert np.abs(np.diff(plan, axis=1)).max() <= RATE


def test_certification_through_the_switch_is_sound() -> None:
    spec, primary, fallback, predictor = _models()
    sw, _ = predictor_switch(spec, primary, fallback, predictor, ramp=0.5, dtype=torch.float64)
    net = compile_constraints(spec.layout, sw, predictor, list(spec.constraints))
    lo, hi = np.full(2, -0.8), np.full(2, -0.2)  # a box where the gate takes 0, 1 and the ramp (10 / 36 / 54 %)
    g = switch_gate(spec, primary, fallback, predictor, np.random.default_rng(0).uniform(lo, hi, (4000, 2)), ramp=0.5)
    assert (g <= 0).mean() > 0.05 and (g >= 1).mean() > 0.2 and ((g > 0) & (g < 1)).mean() > 0.2
    check_crown_milp_samples(net, lo, hi, n_rows=2)
    cert = certify(spec, sw, predictor, time_budget=20, seed=0)
    verdicts = {c.name: c.verdict for c in cert.constraints}
    for name in ("a_box.1", "a_box.2", "a_rate"):  # by construction
        assert verdicts.get(name, "HOLDS") != "VIOLATED", cert.summary()
    for c in cert.constraints:
        if c.verdict == "VIOLATED":
            assert c.counterexample is not None
            state = torch.tensor([c.counterexample["state"]], dtype=torch.float64)
            assert float(net.residuals(state).max()) > 0.0  # the counterexample really breaks the spec


def test_switch_is_an_ordinary_model(tmp_path) -> None:
    spec, primary, fallback, predictor = _models(torch.float32)
    sw, _ = predictor_switch(spec, primary, fallback, predictor)
    s = torch.from_numpy(np.random.default_rng(4).uniform(-2, 2, (500, 2)).astype(np.float32))
    save_model(sw, tmp_path / "switch.pt")
    again = load_model(tmp_path / "switch.pt")
    export_onnx(sw, tmp_path / "switch.onnx", input_dim=2)
    onnx = import_onnx(tmp_path / "switch.onnx")
    with torch.no_grad():
        ref = sw(s)
        assert torch.equal(again(s), ref)
        assert float((onnx(s) - ref).abs().max()) < 1e-5


def test_switch_errors() -> None:
    spec, primary, fallback, predictor = _models()
    with pytest.raises(RepairError, match="ramp"):
        predictor_switch(spec, primary, fallback, predictor, ramp=0.0)
    with pytest.raises(RepairError, match="gate_margin"):
        predictor_switch(spec, primary, fallback, predictor, gate_margin=-1.0)
    no_box = as_spec(SPEC.replace("constraint a_box: -1 <= a <= 1\n", "").replace("z_lim, a_box, a_rate", "z_lim, a_rate"))
    with pytest.raises(RepairError, match="needs a box"):
        predictor_switch(no_box, primary, fallback, predictor)
    only_guards = as_spec(SPEC.replace("constraint z_lim: z <= 0.5\n", "").replace("z_lim, a_box", "a_box"))
    with pytest.raises(RepairError, match="does not enforce"):
        predictor_switch(only_guards, primary, fallback, predictor)
    soft = torch.nn.Sequential(*list(predictor), torch.nn.Sigmoid())
    with pytest.raises(RepairError, match="ReLU-only"):
        predictor_switch(spec, primary, fallback, soft)


@pytest.mark.parametrize("weight", [0.0, 1.0, 1.5, 3.0])
def test_plan_blend_matches_the_reference_and_keeps_the_guards(weight: float) -> None:
    """plan_blend = guard(a_P + w (a_F - a_P)), step by step in float64; in float32 its plans keep the box and rate
    guards for any input (w = 3 leaves the box often, so the guard does the work), and a cascade built on it plays
    the blend only where the inner switch's plan misses the gate and the blend's meets it."""
    from sarpdsl.certification.switch import plan_blend

    spec, primary, fallback, predictor = _models()
    bl = plan_blend(spec, primary, fallback, predictor, weight, dtype=torch.float64)
    s = np.random.default_rng(2).uniform(-2, 2, (4000, 2))
    with torch.no_grad():
        x = torch.from_numpy(s)
        a_p, a_f = primary(x).numpy(), fallback(x).numpy()
        out = bl(x).numpy()
    ref = _guard_reference(a_p + weight * (a_f - a_p))
    assert np.abs(out - ref).max() < 1e-9
    if weight == 3.0:
        assert np.mean(np.abs(a_p + weight * (a_f - a_p)) > HI) > 0.2  # the raw blend leaves the box a lot
    bl32 = plan_blend(spec, primary, fallback, predictor, weight, dtype=torch.float32)
    big = np.random.default_rng(3).uniform(-1e3, 1e3, (4000, 2)).astype(np.float32)
    with torch.no_grad():
        a = bl32(torch.from_numpy(big)).numpy().astype(np.float64)
    assert action_guard(spec).inside(a, 1e-6).all()
    sw, _ = predictor_switch(spec, primary, fallback, predictor, ramp=0.05, dtype=torch.float64)
    cascade, _ = predictor_switch(spec, sw, bl, predictor, ramp=0.05, dtype=torch.float64)
    g = switch_gate(spec, sw, bl, predictor, s, ramp=0.05)
    with torch.no_grad():
        c, a_sw = cascade(x).numpy(), sw(x).numpy()
    assert np.abs(c[g <= 0] - a_sw[g <= 0]).max() < 1e-9 and np.abs(c[g >= 1] - out[g >= 1]).max(initial=0) < 1e-9
    with pytest.raises(RepairError, match="finite"):
        plan_blend(spec, primary, fallback, predictor, float("nan"))
