"""The exact guard layer (`sarpdsl.repairing.guard_layer`, ``repair(..., guard_layer=True)``).

* exactness: guarded actions satisfy the spec's box and rate constraints for any policy output
  (random and huge inputs, float32 and float64), checked with the spec's own residuals;
* identity on plans that already satisfy the guards;
* soundness of certification through it: on a small guarded net, CROWN's bound >= the exact MILP
  maximum >= every dense sample, the exact maximum satisfies the guards, and certify() never says
  VIOLATED (HOLDS for a rate-only guard; with a box too, the rate bound after the final box clip
  can stay a little loose, UNKNOWN);
* repair with the layer: the repaired policy includes it, the layer stays fixed, only the
  policy's own layers change, and it round-trips through the saved format;
* the guard covers exactly the projectable constraints and refuses the others.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from _soundness import check_crown_milp_samples

from sarpdsl.certification import certify
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.errors import RepairError
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.models import load_model, mlp, save_model
from sarpdsl.repairing.guard_layer import action_guard, guard_layers, with_guard
from sarpdsl.repairing.penalty import compile_penalty
from sarpdsl.repairing.sarp import repair

torch.set_num_threads(1)

SPEC = """
state  x[3]
action a[t=5]
constraint a_box: -1 <= a <= 1.5
constraint a_rate: |Δa| <= 0.3
constraint a_sum: sum(a) <= 100
certify box:
    over x in [-1, 1]
    ensure a_box, a_rate
"""

RATE_ONLY = """
state  x[3]
action a[t=6]
constraint a_rate: |Δa| <= 0.25
certify box:
    over x in [-1, 1]
    ensure a_rate
"""

def _toy(n_states: int) -> tuple[object, torch.nn.Sequential, np.ndarray]:
    """SPEC, a small policy whose plans break its guards (last layer scaled up), (n_states, 3) states."""
    spec = as_spec(SPEC)
    torch.manual_seed(0)
    policy = mlp(3, [16], 5)
    with torch.no_grad():
        policy[-1].weight.mul_(4.0)
    return spec, policy, np.random.default_rng(0).uniform(-1, 1, (n_states, 3)).astype(np.float32)



def _residuals(spec, policy, s: torch.Tensor) -> torch.Tensor:
    pen = compile_penalty(spec)
    lay = spec.layout
    with torch.no_grad():
        x = lay.joint(s, policy(s), None)
        return pen.residuals(x)


def test_guard_covers_box_and_rate_not_sum() -> None:
    spec = as_spec(SPEC)
    g = action_guard(spec)
    assert set(g.names) == {"a_box.1", "a_box.2", "a_rate"}
    assert g.not_covered == ("a_sum",)
    assert np.allclose(g.spec_bounds[0], -1.0) and np.allclose(g.spec_bounds[1], 1.5)
    assert np.allclose(g.spec_bounds[3], 0.3) and np.allclose(g.spec_bounds[2], 0.3)
    assert np.all(g.lower > -1.0) and np.all(g.upper < 1.5) and np.all(g.step_up < 0.3)  # the inward slack
    with pytest.raises(RepairError, match="cannot be projected"):
        action_guard(spec, names=["a_sum"])
    with pytest.raises(RepairError, match="no action-only box or rate"):
        action_guard(as_spec("state x[2]\naction a[2]\nconstraint c: x <= a + 1\n"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("text", [SPEC, RATE_ONLY])
def test_guarded_actions_always_satisfy_the_guards(dtype: torch.dtype, text: str) -> None:
    spec = as_spec(text)
    g = action_guard(spec)
    torch.manual_seed(0)
    policy = mlp(3, [32, 32], spec.layout.action.size).to(dtype)
    gp = with_guard(policy, g)
    for scale in (1.0, 30.0, 1e3):
        s = (torch.randn(4000, 3) * scale).to(dtype)
        raw = policy(s).detach()
        out = gp(s).detach()
        assert not bool(g.inside(raw).all())  # the raw policy breaks them, so the test can fail
        assert bool(g.inside(out).all()), scale
        r = _residuals(spec, gp, s)
        sl = [compile_penalty(spec).slices[n] for n in g.names]
        assert float(torch.cat([r[:, x] for x in sl], 1).max()) <= 0.0
    if spec.layout.action.size == 5:  # with a box bound even a huge output lands exactly on it
        huge = torch.nn.Sequential(*guard_layers(g, dtype))(torch.randn(100, 5, dtype=dtype) * 1e7)
        assert bool(g.inside(huge).all())


@pytest.mark.parametrize("text", [SPEC, RATE_ONLY])
def test_identity_on_plans_inside_the_guards(text: str) -> None:
    spec = as_spec(text)
    g = action_guard(spec)
    layer = torch.nn.Sequential(*guard_layers(g, torch.float64))
    rng = np.random.default_rng(1)
    da = spec.layout.action.size
    lo = np.where(np.isfinite(g.lower), g.lower, -5.0)[0]
    hi = np.where(np.isfinite(g.upper), g.upper, 5.0)[0]
    r = float(g.step_up.min())
    plans = []
    while len(plans) < 500:
        p = rng.uniform(lo, hi) + np.concatenate([[0.0], np.cumsum(rng.uniform(-r, r, da - 1))])
        if np.all((p >= lo) & (p <= hi)):
            plans.append(p)
    a = torch.tensor(np.array(plans))
    assert g.inside(a.numpy(), spec=False).all()
    out = layer(a)
    assert float((out - a).abs().max()) < 1e-12
    # one step too large is changed (so the identity check can fail)
    bad = a.clone()
    bad[:, 3] = bad[:, 2] + 2 * r
    assert float((layer(bad) - bad).abs().max()) > r / 2


@pytest.mark.parametrize("text", [SPEC, RATE_ONLY])
def test_certification_through_the_guard_is_sound_and_holds(text: str) -> None:
    spec = as_spec(text)
    g = action_guard(spec)
    torch.manual_seed(3)
    policy = mlp(3, [12], spec.layout.action.size).double()
    with torch.no_grad():
        policy[-1].weight.mul_(3.0)  # outputs well outside the guards, so the clips are active
    gp = with_guard(policy, g)
    cons = [c for c in spec.constraints if c.name in g.names]
    net = compile_constraints(spec.layout, gp, None, cons)
    lo, hi = -np.ones(3), np.ones(3)
    exact = check_crown_milp_samples(net, lo, hi)
    assert float(exact.upper.max()) <= 0.0  # by construction, the exact maximum satisfies the guards
    cert = certify(spec, gp, None, time_budget=20, seed=0)
    verdicts = {c.name: c.verdict for c in cert.constraints}
    assert "VIOLATED" not in verdicts.values(), cert.summary()
    if text == RATE_ONLY:  # the rate residual is one clip gadget: CROWN proves it exactly
        assert cert.verdict == "HOLDS", cert.summary()
    else:  # the box clips after the step clips: the box is proved; the rate may be left UNKNOWN
        assert verdicts["a_box.1"] == verdicts["a_box.2"] == "HOLDS", cert.summary()
    # without the guard the same policy is not safe
    assert certify(spec, policy, None, time_budget=30, seed=0).verdict != "HOLDS"


def test_repair_with_guard_layer(tmp_path) -> None:
    spec, policy, states = _toy(256)
    res = repair(spec, policy, None, states, guard_layer=True, progress=False, outer_iterations=2, epochs=1)
    g = action_guard(spec)
    assert res.config["guard_layer"]["constraints"] == list(g.names)
    assert res.violations_before > 0  # the original as given breaks the guards
    out = res.policy(torch.from_numpy(states)).detach()
    assert bool(g.inside(out).all()) and res.safe
    n_own = len(policy)
    # the guard's layers are the fixed ones built from the spec
    ref = torch.nn.Sequential(*guard_layers(g, torch.float32))
    for a, b in zip(list(res.policy)[n_own:], ref):
        if isinstance(a, torch.nn.Linear):
            assert torch.equal(a.weight, b.weight) and torch.equal(a.bias, b.bias)
    path = tmp_path / "p.sarpmodel"
    save_model(res.policy, path)
    back = load_model(path)
    assert torch.equal(back(torch.from_numpy(states)), res.policy(torch.from_numpy(states)))
    with pytest.raises(RepairError, match="qp"):
        repair(spec, policy, None, states, guard_layer=True, method="qp", progress=False)


def test_float32_budget_through_the_guard_is_sound_and_does_not_blow_up() -> None:
    """The float32 inference budget of a guarded policy bounds the real float32 - float64 residual
    difference, and (fusing the rate residual with the guard's running sums) stays of the order of
    the unguarded policy's budget instead of growing with the number of steps."""
    from sarpdsl.certification.fperror import ErrorModel

    spec = as_spec(RATE_ONLY)
    g = action_guard(spec)
    cons = [c for c in spec.constraints if c.name in g.names]
    torch.manual_seed(5)
    policy = mlp(3, [64, 64], 6)
    with torch.no_grad():
        for lin in policy:
            if isinstance(lin, torch.nn.Linear):
                lin.weight.mul_(4.0)
    gp = with_guard(policy, g)
    lo, hi = -np.ones(3), np.ones(3)
    budget = ErrorModel(compile_constraints(spec.layout, gp, None, cons), spec.layout, gp, None, cons,
                        "float32").inference_error(lo[None], hi[None])[0]
    base = ErrorModel(compile_constraints(spec.layout, policy, None, cons), spec.layout, policy, None, cons,
                      "float32").inference_error(lo[None], hi[None])[0]
    rng = np.random.default_rng(5)
    s32 = torch.from_numpy(rng.uniform(lo, hi, (20_000, 3)).astype(np.float32))
    pen = compile_penalty(spec)
    with torch.no_grad():
        a32 = gp(s32).double()
        g64 = copy.deepcopy(gp).double()
        a64 = g64(s32.double())
        r32 = pen.residuals(spec.layout.joint(s32.double(), a32, None)).numpy()
        r64 = pen.residuals(spec.layout.joint(s32.double(), a64, None)).numpy()
    diff = np.abs(r32 - r64).max(0)
    assert np.all(diff <= budget), (diff.max(), budget.min())
    assert float(budget.max()) <= 3.0 * float(base.max()) + 1e-4, (budget.max(), base.max())


def test_cli_repair_guard_layer(tmp_path, capsys) -> None:
    import json

    from sarpdsl.cli import main

    spec_file = tmp_path / "g.sarp"
    spec_file.write_text(SPEC)
    torch.manual_seed(0)
    policy = mlp(3, [16], 5)
    with torch.no_grad():
        policy[-1].weight.mul_(4.0)
    save_model(policy, tmp_path / "p.sarpmodel")
    states = np.random.default_rng(0).uniform(-1, 1, (128, 3)).astype(np.float32)
    np.save(tmp_path / "s.npy", states)
    args = ["repair", str(spec_file), "--policy", str(tmp_path / "p.sarpmodel"), "--data", str(tmp_path / "s.npy"),
            "--no-progress", "--outer-iterations", "1", "--epochs", "1"]
    assert main([*args, "--out", str(tmp_path / "o1"), "--guard-slack", "0.01"]) == 2  # needs --guard-layer
    assert "--guard-layer" in capsys.readouterr().err
    main([*args, "--out", str(tmp_path / "o2"), "--guard-layer", "--guard-slack", "0.01"])
    body = json.loads((tmp_path / "o2" / "repair.json").read_text())
    assert body["result"]["config"]["guard_layer"]["slack"] == 0.01
    repaired = load_model(tmp_path / "o2" / "policy.sarpmodel")
    assert bool(action_guard(as_spec(SPEC)).inside(repaired(torch.from_numpy(states)).detach()).all())
    for flags, needs in ((["--guard-margin"], "--guard-layer"), (["--pre-guard-weight", "1"], "--guard-layer"),
                         (["--rate-excess-floor", "1"], "--rate-excess-weight"),
                         (["--rate-excess-target"], "--rate-excess-weight")):
        assert main([*args, "--out", str(tmp_path / "o3"), *flags]) == 2
        assert needs in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "o4"), "--guard-layer", "--pre-guard-weight", "-1"]) == 2
    assert "pre_guard_weight must be finite and >= 0" in capsys.readouterr().err
    main([*args, "--out", str(tmp_path / "o5"), "--guard-layer", "--guard-margin", "--pre-guard-weight", "0.5"])
    config = json.loads((tmp_path / "o5" / "repair.json").read_text())["result"]["config"]
    assert config["pre_guard_weight"] == 0.5, config
    main([*args, "--out", str(tmp_path / "o6"), "--rate-excess-weight", "0.2", "--rate-excess-floor", "0.1"])
    config = json.loads((tmp_path / "o6" / "repair.json").read_text())["result"]["config"]
    assert config["rate_excess"] == {"weight": 0.2, "floor": 0.1}, config
    targets = np.full((states.shape[0], 5), np.nan, dtype=np.float32)
    targets[:8] = 0.5
    np.save(tmp_path / "t.npy", targets)
    main([*args, "--out", str(tmp_path / "o7"), "--rate-excess-weight", "0.2", "--rate-excess-target",
          "--targets", str(tmp_path / "t.npy")])
    config = json.loads((tmp_path / "o7" / "repair.json").read_text())["result"]["config"]
    assert config["rate_excess"] == {"weight": 0.2, "floor": 0.0, "reference": "target"}, config
    assert main([*args, "--out", str(tmp_path / "o8"), "--rate-excess-weight", "0.2", "--rate-excess-target"]) == 2
    assert "rate_excess_target=True needs" in capsys.readouterr().err


def test_pre_guard_weight_pulls_the_plan_before_the_layer_inside() -> None:
    """Where the layer's clips saturate, plain repair gets no gradient from the guards and leaves the
    policy's own plans outside them; ``pre_guard_weight`` brings them back (both repairs are safe)."""
    spec = as_spec(SPEC.replace("sum(a) <= 100", "sum(a) <= 2"))
    torch.manual_seed(0)
    policy = mlp(3, [16], 5)
    with torch.no_grad():
        policy[-1].weight.mul_(3.0)
        policy[-1].bias.add_(0.8)
    states = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (256, 3)).astype(np.float32))
    g = action_guard(spec)

    def outside(res: object) -> float:
        with torch.no_grad():
            pre = res.policy[: len(policy)](states)  # type: ignore[attr-defined]
        return float(np.mean(~g.inside(pre)))

    assert float(np.mean(~g.inside(policy(states).detach()))) > 0.9
    plain = repair(spec, policy, None, states, guard_layer=True, progress=False, seed=0)
    pulled = repair(spec, policy, None, states, guard_layer=True, pre_guard_weight=1.0, progress=False, seed=0)
    assert plain.safe and pulled.safe
    assert outside(plain) > 0.5  # nothing pulls the saturated plans back
    assert outside(pulled) < 0.1
    assert pulled.config["pre_guard_weight"] == 1.0 and "pre_guard_weight" not in plain.config
    assert pulled.history[-1]["pre_guard_outside"] == round(outside(pulled) * 256)


def test_guard_margins_move_the_layer_inside_the_spec() -> None:
    """``action_guard(margins=)`` / ``repair(guard_margin=True)``: the layer enforces each covered
    constraint at its margin for any input (huge ones too); the spec's bounds stay as stated."""
    spec = as_spec(SPEC)
    g0, g = action_guard(spec), action_guard(spec, margins={"a_rate": 0.1, "a_box.2": 0.5})
    assert np.allclose(g.upper, 1.0 - 1e-3 * 2.0) and np.allclose(g.step_up, 0.2 - 1e-3 * 1.2)
    assert np.allclose(g.lower, g0.lower)  # a_box.1 has no margin
    for a, b in zip(g.spec_bounds, g0.spec_bounds):
        assert np.array_equal(a, b)
    layer = torch.nn.Sequential(*guard_layers(g, torch.float64))
    x = torch.from_numpy(np.random.default_rng(1).normal(0.0, 1e4, (500, 5)))
    out = layer(x).detach()
    assert float(out.max()) <= 1.0 and float(torch.diff(out, dim=1).abs().max()) <= 0.2
    assert float(out.min()) >= -1.0
    assert g.to_json()["margins"] == {"a_box.2": 0.5, "a_rate": 0.1} and "margins" not in g0.to_json()
    with pytest.raises(RepairError, match="does not cover: a_sum"):
        action_guard(spec, margins={"a_sum": 1.0})
    with pytest.raises(RepairError, match="empty"):
        action_guard(spec, margins={"a_box.1": 1.5, "a_box.2": 1.5})
    torch.manual_seed(0)
    policy = mlp(3, [16], 5)
    with torch.no_grad():
        policy[-1].weight.mul_(4.0)
    states = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (64, 3)).astype(np.float32))
    res = repair(spec, policy, None, states, guard_layer=True, guard_margin=True, margins={"a_rate": 0.1}, progress=False,
                 outer_iterations=1, epochs=1)
    assert res.config["guard_layer"]["margins"] == {"a_rate": 0.1}
    assert float(torch.diff(res.policy(states).detach(), dim=1).abs().max()) <= 0.2
    with pytest.raises(RepairError, match="guard_margin=True needs guard_layer=True"):
        repair(spec, policy, None, states, guard_margin=True, progress=False)


def test_loop_resumes_a_layer_at_its_margins(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A repair-certify loop with ``guard_margin=True``, resumed from its checkpoint, returns the same
    model: the resumed layer keeps the margins' bounds (steps <= 0.2 here, not the spec's 0.3)."""
    from sarpdsl.certification.loop import repair_until_certified

    spec, policy, states = _toy(64)
    opts = {"guard_layer": True, "guard_margin": True, "margins": {"a_rate": 0.1}, "outer_iterations": 1, "epochs": 1,
            "progress": False}
    cert = {"time_budget": 0.0}
    ckpt = tmp_path / "loop.sarpckpt"
    full = repair_until_certified(spec, policy, None, {"states": states}, rounds=1, certify_options=cert,
                                  checkpoint=ckpt, **opts)
    again = repair_until_certified(spec, policy, None, {"states": states}, rounds=1, certify_options=cert,
                                   checkpoint=ckpt, resume=True, **opts)
    x = torch.from_numpy(np.random.default_rng(2).normal(0.0, 1e3, (400, 3)).astype(np.float32))
    a_full, a_again = full.policy(x).detach(), again.policy(x).detach()
    assert torch.equal(a_full, a_again)
    assert float(torch.diff(a_again, dim=1).abs().max()) <= 0.2 and float(a_again.max()) <= 1.5
