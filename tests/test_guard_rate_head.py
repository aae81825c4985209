"""The guard layer's adaptive step limit (``action_guard(rate_floor=)``, ``repair(guard_rate_floor=)``).

* exactness: for any actions and allowance outputs (random and huge, float32 and float64) the
  guarded plan equals the clip-by-clip reference, keeps the spec's box and rate limit R, and each
  step stays within ``floor + clip(h, 0, R - floor)``;
* identity on plans already inside that limit; a fresh policy (`add_rate_heads`) steps no further
  than the floor;
* soundness of certification through it: CROWN >= exact MILP >= dense samples, never VIOLATED;
* repair: on a toy whose constraint needs steps above the floor at some states, the fixed layer at
  the floor cannot repair it, the adaptive layer does, and supervising the allowance from targets
  keeps fewer slack states above the floor; errors for bad options.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _soundness import check_crown_milp_samples

from sarpdsl.certification import certify
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.errors import RepairError
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.models import load_model, mlp, save_model
from sarpdsl.networks.onnx_io import export_onnx, import_onnx
from sarpdsl.repairing.guard_layer import action_guard, add_rate_heads, guard_layers, guarded_copy, with_guard
from sarpdsl.repairing.sarp import repair

torch.set_num_threads(1)

BOX_RATE = """
state  x[2]
action a[t=6]
constraint a_box: -20 <= a <= 70
constraint a_rate: |Δa| <= 8
certify box:
    over x in [-1, 1]
    ensure a_box, a_rate
"""
RATE_ONLY = BOX_RATE.replace("constraint a_box: -20 <= a <= 70\n", "").replace("ensure a_box, a_rate", "ensure a_rate")


def _reference(g, a: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Clip by clip in float64: a (N, T), h (N,) -> the guarded plan (N, T)."""
    lo, hi = float(g.lower[0]), float(g.upper[0])
    top, f = float(g.step_up[0, 0]), float(g.rate_floor)
    r = f + np.clip(h, 0.0, top - f)
    b = np.empty_like(a)
    b[:, 0] = np.clip(a[:, 0], lo, hi)
    for t in range(a.shape[1] - 1):
        b[:, t + 1] = b[:, t] + np.clip(np.clip(a[:, t + 1] - a[:, t], -top, top), -r, r)
    return np.clip(b, lo, hi)


@pytest.mark.parametrize("text", [BOX_RATE, RATE_ONLY])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_adaptive_layer_matches_the_reference_and_keeps_the_guards(text: str, dtype: torch.dtype) -> None:
    spec = as_spec(text)
    g = action_guard(spec, rate_floor=5.0)
    assert g.n_heads == 1 and g.rate_floor < 5.0 < g.rate_floor + 2 * g.head_init() + 1e-12
    layer = torch.nn.Sequential(*guard_layers(g, dtype))
    rng = np.random.default_rng(1)
    n = 20_000
    scale = 10.0 ** rng.integers(0, 4 if not g.has_box else 8, (n, 1))  # no box: the running sum sets the scale
    a = rng.normal(size=(n, 6)) * scale
    h = rng.normal(size=n) * 4.0
    x = torch.from_numpy(np.concatenate([a, h[:, None]], 1)).to(dtype)
    out = layer(x).double().numpy()
    a, h = x[:, :6].double().numpy(), x[:, 6].double().numpy()  # the inputs the layer saw
    ref = _reference(g, a, h)
    # rounding at the scale of the bounds (70), or of the running sum without a box
    tol = (1e-9 if dtype == torch.float64 else 1e-5) * (70.0 + np.abs(ref) + (0.0 if g.has_box else 10.0 * scale))
    assert np.all(np.abs(out - ref) <= tol)
    steps = np.abs(np.diff(out, axis=1))
    r = g.rate_floor + np.clip(h, 0.0, float(g.step_up[0, 0]) - g.rate_floor)
    step_tol = 2.0 * float(tol.max())  # a difference of two outputs
    assert np.all(steps <= r[:, None] + step_tol)
    if g.has_box:  # the spec's guards hold exactly, with the slack to spare
        assert bool(g.inside(out).all())
        assert steps.max() < 8.0 and out.min() > -20.0 and out.max() < 70.0
    # the reference can fail: a plan whose steps exceed the allowance is changed
    assert np.mean(np.abs(out - a).max(axis=1) > 1e-3) > 0.5


def test_identity_inside_the_allowance_and_a_fresh_policy_steps_at_most_the_floor() -> None:
    spec = as_spec(BOX_RATE)
    g = action_guard(spec, rate_floor=5.0)
    layer = torch.nn.Sequential(*guard_layers(g, torch.float64))
    rng = np.random.default_rng(2)
    a = np.cumsum(rng.uniform(-4.9, 4.9, (500, 6)), axis=1) * 0.5 + 20.0
    for h in (-3.0, 0.0, 2.0):  # steps below the floor: unchanged, whatever the allowance
        x = np.concatenate([a, np.full((500, 1), h)], 1)
        assert np.allclose(layer(torch.from_numpy(x)).numpy(), a, atol=1e-9)
    big = a.copy()
    big[:, 3:] += 7.5 - (a[:, 3:4] - a[:, 2:3])  # one step of 7.5: kept only where the allowance reaches it
    x = np.concatenate([big, np.full((500, 1), 2.6)], 1)
    assert np.allclose(layer(torch.from_numpy(x)).numpy(), big, atol=1e-9)
    x[:, -1] = 1.0
    assert np.abs(layer(torch.from_numpy(x)).numpy() - big).max() > 1.0
    torch.manual_seed(0)
    policy = mlp(2, [16], 6)
    with torch.no_grad():
        policy[-1].weight.mul_(40.0)  # plans far outside the guards
    gp = guarded_copy(policy, g)
    assert gp[len(policy) - 1].out_features == 7 and policy[-1].out_features == 6  # the original is untouched
    s = torch.from_numpy(rng.uniform(-1, 1, (2000, 2)).astype(np.float32))
    with torch.no_grad():
        steps = gp(s).diff(dim=1).abs()
    assert float(steps.max()) <= 5.0 and float(steps.max()) > 4.9
    with pytest.raises(RepairError, match=r"\(N, 7\)"):
        with_guard(policy, g)


@pytest.mark.parametrize("text", [BOX_RATE, RATE_ONLY])
def test_certification_through_the_adaptive_layer_is_sound(text: str) -> None:
    spec = as_spec(text)
    g = action_guard(spec, rate_floor=5.0)
    torch.manual_seed(3)
    policy = mlp(2, [12], 7).double()
    with torch.no_grad():
        policy[-1].weight.mul_(12.0)  # steps and allowances spread over every clip's regimes
    gp = with_guard(policy, g)
    cons = [c for c in spec.constraints if c.name in g.names]
    net = compile_constraints(spec.layout, gp, None, cons)
    lo, hi = -np.ones(2), np.ones(2)
    exact = check_crown_milp_samples(net, lo, hi)
    assert float(exact.upper.max()) <= 0.0
    cert = certify(spec, gp, None, time_budget=20, seed=0)
    assert "VIOLATED" not in {c.verdict for c in cert.constraints}, cert.summary()


# The toy repair: |Δa| <= 1 by the layer, and a rise a@6 - a@1 >= 4 relu(x1) - 0.5. With steps of at
# most 0.5 (the floor) the rise is at most 2.5, so the states with x1 > 0.75 need a higher limit.
REACH = """
state  x[2]
action a[t=6]
constraint a_rate: |Δa| <= 1
constraint reach: a@1 - a@6 + 2 * (x[1] + |x[1]|) <= 0.5
"""


def _reach_toy() -> tuple[object, torch.nn.Sequential, np.ndarray]:
    spec = as_spec(REACH)
    torch.manual_seed(0)
    policy = mlp(2, [24], 6)
    with torch.no_grad():
        policy[-1].weight.mul_(0.1)
        policy[-1].bias.zero_()
    return spec, policy, np.random.default_rng(0).uniform(-1, 1, (256, 2)).astype(np.float32)


def test_repair_raises_the_limit_where_the_spec_needs_it(tmp_path) -> None:
    spec, policy, states = _reach_toy()
    opts = {"progress": False, "outer_iterations": 12, "epochs": 6, "lr": 3e-3, "guard_layer": True}
    fixed = repair(spec, policy, None, states, guard_margin=True, margins={"a_rate": 0.5}, **opts)
    assert not fixed.safe  # steps <= 0.5 cannot rise far enough
    res = repair(spec, policy, None, states, guard_rate_floor=0.5, **opts)
    assert res.safe, res.history[-1]
    assert res.config["guard_layer"]["adaptive_rate"]["floor"] == 0.5
    s = torch.from_numpy(states)

    def max_steps(p: torch.nn.Module) -> np.ndarray:
        with torch.no_grad():
            return p(s).diff(dim=1).abs().amax(dim=1).numpy()

    steps = max_steps(res.policy)
    need = states[:, 0] > 0.8
    easy = states[:, 0] < 0.0  # the constraint is slack there: no reason to step beyond the floor
    assert steps.max() <= 1.0 and np.all(steps[need] > 0.5)
    assert res.history[-1]["rate_allowance_states"] > 0
    path = tmp_path / "p.sarpmodel"  # the saved policy is the guarded MLP with its allowance output
    save_model(res.policy, path)
    assert torch.equal(load_model(path)(s), res.policy(s))
    export_onnx(res.policy, tmp_path / "p.onnx")  # and the ONNX model computes the same plans
    assert torch.allclose(import_onnx(tmp_path / "p.onnx")(s), res.policy(s), atol=1e-6)
    # supervising the allowance from targets that rise only where x1 > 0.6: the slack states stay at the floor
    with torch.no_grad():
        a0 = policy(s).numpy()
    tgt = np.full_like(a0, np.nan)
    rows = states[:, 0] > 0.6
    tgt[rows] = a0[rows, :1] + ((4.0 * states[rows, :1] - 0.2) / 5.0) * np.arange(6)[None]
    sup = repair(spec, policy, None, states, guard_rate_floor=0.5, guard_rate_weight=1.0, targets=tgt, **opts)
    assert sup.safe and sup.config["guard_rate_weight"] == 1.0
    assert sup.config["guard_rate_weight_states"] == int((np.abs(np.diff(tgt[rows], axis=1)).max(axis=1) > 0.5).sum())
    steps_s = max_steps(sup.policy)
    assert np.all(steps_s[need] > 0.5)
    assert np.mean(steps[easy] > 0.5 + 1e-6) > 0.5  # unsupervised, the allowance spreads to the slack states
    assert np.mean(steps_s[easy] > 0.5 + 1e-6) <= 0.1
    # an allowance that starts below its ReLU's kink is lifted only by the supervision
    dead = repair(spec, policy, None, states, guard_rate_floor=0.5, guard_rate_init=-1.0, **opts)
    assert not dead.safe and float(max_steps(dead.policy).max()) <= 0.5  # no supervision: the floor layer
    lifted = repair(spec, policy, None, states, guard_rate_floor=0.5, guard_rate_init=-1.0, guard_rate_weight=1.0,
                    targets=tgt, **opts)
    assert lifted.config["guard_rate_init"] == -1.0
    assert np.all(max_steps(lifted.policy)[need] > 0.5)
    # with augmentation the PGD copies inherit their state's supervision (recorded), unless switched off
    short = opts | {"outer_iterations": 1, "epochs": 1}
    aug = {"augment": "pgd", "eps": 0.05, "guard_rate_floor": 0.5, "guard_rate_weight": 1.0, "targets": tgt}
    on = repair(spec, policy, None, states, **aug, **short)
    off = repair(spec, policy, None, states, guard_rate_perturbed=False, **aug, **short)
    assert on.config.get("guard_rate_perturbed") is True and "guard_rate_perturbed" not in off.config
    with torch.no_grad():
        assert not torch.equal(on.policy(s), off.policy(s))  # the copies' supervision changes the repair


def test_adaptive_layer_errors() -> None:
    spec, policy, states = _reach_toy()
    with pytest.raises(RepairError, match="below the layer's step limit"):
        action_guard(spec, rate_floor=1.0)
    with pytest.raises(RepairError, match="> 0"):
        action_guard(spec, rate_floor=0.0)
    with pytest.raises(RepairError, match="slack > 0"):
        action_guard(spec, 0.0, rate_floor=0.5)
    two = as_spec("state x[1]\naction a[t=3, j=2]\nconstraint r1: |Δa[j=1]| <= 1\nconstraint r2: |Δa[j=2]| <= 0.5\n")
    with pytest.raises(RepairError, match=r"below the layer's step limit 0\.4985"):  # every series' limit counts
        action_guard(two, rate_floor=0.7)
    assert np.allclose(action_guard(two, rate_floor=0.3).allowance_max, [0.998 - 0.2987, 0.4985 - 0.2987])
    with pytest.raises(RepairError, match="symmetric"):
        action_guard(as_spec("state x[1]\naction a[t=3]\nconstraint up: Δa <= 1\nconstraint dn: Δa >= -2\n"),
                     rate_floor=0.5)
    with pytest.raises(RepairError, match="has none"):
        action_guard(as_spec("state x[1]\naction a[t=3]\nconstraint b: a <= 1\n"), rate_floor=0.5)
    with pytest.raises(RepairError, match="needs guard_layer"):
        repair(spec, policy, None, states, guard_rate_floor=0.5, progress=False)
    with pytest.raises(RepairError, match="needs guard_rate_floor and targets"):
        repair(spec, policy, None, states, guard_layer=True, guard_rate_weight=1.0, progress=False)
    with pytest.raises(RepairError, match="needs guard_rate_floor and targets"):
        repair(spec, policy, None, states, guard_layer=True, guard_rate_floor=0.5, guard_rate_weight=1.0, progress=False)
    with pytest.raises(RepairError, match="guard_rate_init"):
        repair(spec, policy, None, states, guard_layer=True, guard_rate_floor=0.5, guard_rate_init=0.5, progress=False)
    g = action_guard(spec, rate_floor=0.5)
    assert add_rate_heads(policy, action_guard(spec)) is policy  # a fixed layer reads no allowance
    with pytest.raises(RepairError, match=r"\(N, 4\)"):
        add_rate_heads(mlp(2, [4], 4), g)


def test_cli_repair_guard_rate_floor(tmp_path, capsys) -> None:
    import json

    from sarpdsl.cli import main

    _, policy, states = _reach_toy()
    spec_file = tmp_path / "r.sarp"
    spec_file.write_text(REACH)
    save_model(policy, tmp_path / "p.sarpmodel")
    np.save(tmp_path / "s.npy", states)
    args = ["repair", str(spec_file), "--policy", str(tmp_path / "p.sarpmodel"), "--data", str(tmp_path / "s.npy"),
            "--no-progress", "--outer-iterations", "1", "--epochs", "1"]
    assert main([*args, "--out", str(tmp_path / "o1"), "--guard-rate-floor", "0.5"]) == 2
    assert "--guard-rate-floor needs --guard-layer" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "o2"), "--guard-layer", "--guard-rate-floor", "0.5",
                 "--guard-rate-weight", "1"]) == 2
    assert "needs guard_rate_floor and targets" in capsys.readouterr().err
    targets = np.full((states.shape[0], 6), np.nan, dtype=np.float32)
    targets[:8] = np.arange(6, dtype=np.float32) * 0.8
    np.save(tmp_path / "t.npy", targets)
    main([*args, "--out", str(tmp_path / "o3"), "--guard-layer", "--guard-rate-floor", "0.5", "--guard-rate-weight", "2",
          "--targets", str(tmp_path / "t.npy")])
    config = json.loads((tmp_path / "o3" / "repair.json").read_text())["result"]["config"]
    assert config["guard_layer"]["adaptive_rate"]["floor"] == 0.5 and config["guard_rate_weight"] == 2.0, config
    assert config["guard_rate_weight_states"] == 8
    repaired = load_model(tmp_path / "o3" / "policy.sarpmodel")
    with torch.no_grad():
        assert float(repaired(torch.from_numpy(states)).diff(dim=1).abs().max()) <= 1.0


def test_loop_warm_starts_and_resumes_an_adaptive_layer(tmp_path) -> None:
    """The repair-certify loop with ``guard_rate_floor``: its warm-started second round loads the
    first round's policy (allowance output included), and a resumed loop rebuilds the same model."""
    from sarpdsl.certification.loop import repair_until_certified

    spec = as_spec(REACH + "certify box:\n    over x in [-1, 1]\n    ensure reach\n")
    _, policy, states = _reach_toy()
    opts = {"guard_layer": True, "guard_rate_floor": 0.5, "outer_iterations": 2, "epochs": 2, "lr": 3e-3,
            "progress": False}
    cert = {"time_budget": 0.0}
    ckpt = tmp_path / "loop.sarpckpt"
    full = repair_until_certified(spec, policy, None, {"states": states[:64]}, rounds=2, certify_options=cert,
                                  checkpoint=ckpt, warm_start=True, warm_options={"outer_iterations": 1}, **opts)
    assert len(full.history) == 2 or full.certified
    again = repair_until_certified(spec, policy, None, {"states": states[:64]}, rounds=2, certify_options=cert,
                                   checkpoint=ckpt, resume=True, warm_start=True, warm_options={"outer_iterations": 1},
                                   **opts)
    x = torch.from_numpy(np.random.default_rng(2).uniform(-1, 1, (400, 2)).astype(np.float32))
    assert torch.equal(full.policy(x).detach(), again.policy(x).detach())
    assert float(again.policy(x).detach().diff(dim=1).abs().max()) <= 1.0
