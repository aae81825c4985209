"""Per-constraint repair margins and weights (spec `repair { margin NAME = v }` and the API), and targets."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _repair_toys import toy_models, toy_spec, toy_states

from sarpdsl.errors import DataError, RepairError, SpecSemanticError
from sarpdsl.language.parser import parse
from sarpdsl.language.printer import print_spec
from sarpdsl.language.spec import parse_spec
from sarpdsl.repairing.penalty import compile_penalty
from sarpdsl.repairing.sarp import repair

HEAD = """state x[2]
action a[2]
signal v := a[1] m/s
signal w := a[2] rad/s
constraint speed: 0 <= v <= 1 m/s
constraint turn: |w| <= 2 rad/s weight 3
monitor slow: v <= 2 m/s
"""


def _spec(block: str):  # type: ignore[no-untyped-def]
    return parse_spec(HEAD + "repair {\n" + block + "\n}\n", "t.sarp")


def test_spec_sets_margin_and_weight_per_constraint() -> None:
    spec = _spec("margin = 0.1\nmargin speed = 0.05 m/s\nmargin turn = 0.2   weight speed = 2")
    by = {c.name: c for c in spec.constraints}
    assert by["speed.1"].repair_margin == by["speed.2"].repair_margin == 0.05  # a chain: every part
    assert by["turn"].repair_margin == 0.2 and by["turn"].weight == 3.0
    assert by["speed.1"].weight == by["speed.2"].weight == 2.0
    assert spec.options.margin == 0.1
    # neither changes the residual, so checking/certification are unchanged
    plain = parse_spec(HEAD, "t.sarp")
    x = torch.tensor([[0.0, 0.0, 1.5, -2.5]])
    for c, c0 in zip(spec.constraints, plain.constraints):
        assert torch.equal(c.residual.evaluate(x), c0.residual.evaluate(x))
    pen = compile_penalty(spec, default_margin=spec.options.margin)
    assert pen.margins is not None
    assert pen.by_constraint(pen.margins) == {"speed.1": 0.05, "speed.2": 0.05, "turn": 0.2}
    assert pen.by_constraint(pen.weights) == {"speed.1": 2.0, "speed.2": 2.0, "turn": 3.0}
    # without per-constraint entries every constraint gets the repair-wide margin (old behaviour)
    pen0 = compile_penalty(parse_spec(HEAD, "t.sarp"), default_margin=0.3)
    assert pen0.margins is not None and pen0.by_constraint(pen0.margins) == {"speed.1": 0.3, "speed.2": 0.3, "turn": 0.3}


def test_printer_round_trips_per_constraint_options() -> None:
    text = HEAD + "repair {\n    margin speed = 0.05 m/s\n    weight speed = 2\n    mu0 = 3\n}\n"
    printed = print_spec(parse(text, "t.sarp"))
    assert "margin speed = 0.05 m/s" in printed and "weight speed = 2" in printed
    assert parse(printed, "t.sarp") == parse(text, "t.sarp")


@pytest.mark.parametrize(
    ("block", "message"),
    [
        ("margin sped = 1", "no constraint named `sped`"),
        ("margin speed = 1 rad/s", "`margin speed` is in `rad/s`, but `speed` is in `m/s`"),
        ("weight turn = 2", "the weight of `turn` is set twice"),
        ("mu0 speed = 1", "`mu0` cannot be set per constraint"),
        ("margin slow = 1", "`slow` is a monitor"),
        ("epochs = 3 s", "repair option `epochs` takes no unit"),
        ("weight speed = 0", "`weight speed` must be > 0"),
        ("margin speed = -1", "`margin speed` must be >= 0"),
        ("margin speed = 1\nmargin speed = 2", "`margin speed` is set twice"),
        ("weight speed = 2 m/s", "a weight takes no unit"),
    ],
)
def test_per_constraint_option_errors(block: str, message: str) -> None:
    with pytest.raises(SpecSemanticError) as exc:
        _spec(block)
    assert message in str(exc.value)
    if "sped" in block:
        assert "did you mean `speed`?" in str(exc.value)


def test_api_names_resolve_full_name_first_and_unknown_names_fail() -> None:
    spec = _spec("margin speed = 0.05")
    pen = compile_penalty(spec, default_margin=0.0, margins={"speed": 0.4, "speed.2": 0.1}, weights={"turn": 5})
    assert pen.margins is not None
    assert pen.by_constraint(pen.margins) == {"speed.1": 0.4, "speed.2": 0.1, "turn": 0.0}
    assert pen.by_constraint(pen.weights)["turn"] == 5.0
    with pytest.raises(RepairError, match=r"margins: unknown constraint `turm`; did you mean `turn`\?"):
        compile_penalty(spec, default_margin=0.0, margins={"turm": 1.0})
    with pytest.raises(RepairError, match=r"weights\['turn'\] = 0.0 is invalid"):
        compile_penalty(spec, weights={"turn": 0})
    with pytest.raises(RepairError, match="must be finite and >= 0"):
        compile_penalty(spec, default_margin=0.0, margins={"turn": float("nan")})


def test_repair_uses_each_constraints_own_margin() -> None:
    spec = toy_spec(rate=True)  # a_max: a <= 1 (2 scalars), a_rate: |a2 - a1| <= 0.5
    policy, _ = toy_models()
    s = toy_states(256)
    res = repair(spec, policy, None, s, margins={"a_max": 0.4}, epochs=5, progress=False, seed=0)
    pc = res.per_constraint
    assert set(pc) == {"a_max", "a_rate"}
    assert pc["a_max"]["margin"] == 0.4 and pc["a_rate"]["margin"] == 0.0
    assert res.safe
    # the stop rule asks for stop_fraction (0.5) of each constraint's own margin
    assert pc["a_max"]["achieved_margin"] >= 0.2 - 1e-6
    with torch.no_grad():
        a = res.policy(s)
    assert float(a.max()) <= 1.0 - 0.2 + 1e-5
    assert pc["a_max"]["max_residual"] == pytest.approx(float(a.max()) - 1.0, abs=1e-5)
    assert res.margin == 0.0  # the repair-wide margin is unchanged
    assert res.config["margins"] == {"a_max": 0.4, "a_rate": 0.0}


def test_margin_not_reached_is_reported_per_constraint() -> None:
    spec = toy_spec(rate=True)
    policy, _ = toy_models()
    s = toy_states(128)
    res = repair(spec, policy, None, s, margins={"a_rate": 0.45}, outer_iterations=1, epochs=1, lr=1e-4,
                 progress=False, seed=0)
    assert not res.margin_reached
    assert "a_rate" in res.margins_not_reached()
    d = res.per_constraint["a_rate"]
    assert d["margin_violations"] > 0 and d["achieved_margin"] < 0.45
    assert res.history[-1]["margin_violations_by"]["a_rate"] == d["margin_violations"] or res.best_iteration == 0


def test_weights_override_and_qp_refuses_mixed_margins() -> None:
    spec = toy_spec(rate=True)
    policy, _ = toy_models()
    s = toy_states(64)
    with pytest.raises(RepairError, match="did you mean `a_max`"):
        repair(spec, policy, None, s, weights={"a_mx": 2.0}, progress=False)
    with pytest.raises(RepairError, match="per-constraint margins"):
        repair(spec, policy, None, s, method="qp", margins={"a_max": 0.1}, progress=False)


def test_targets_replace_the_original_action_in_the_distance_term() -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(256)
    with torch.no_grad():
        a0 = policy(s)
    bad = (a0 > 1.0).any(dim=1)
    targets = np.full(tuple(a0.shape), np.nan)
    targets[bad.numpy()] = -0.5  # a safe action far from the boundary
    kw = dict(epochs=5, progress=False, seed=0)
    plain = repair(spec, policy, None, s, **kw)
    aimed = repair(spec, policy, None, s, targets=targets, **kw)
    assert plain.safe and aimed.safe
    with torch.no_grad():
        d_plain = float(((plain.policy(s)[bad] + 0.5) ** 2).sum(dim=1).mean())
        d_aimed = float(((aimed.policy(s)[bad] + 0.5) ** 2).sum(dim=1).mean())
    assert d_aimed < 0.9 * d_plain  # pulled towards the targets (the loop stops once the SafetyCheck passes)
    assert aimed.config["targets"]["rows"] == int(bad.sum())
    with pytest.raises(DataError, match="targets have shape"):
        repair(spec, policy, None, s, targets=targets[:10], **kw)
    partial = targets.copy()
    partial[np.flatnonzero(~bad.numpy())[0], 0] = 0.0
    with pytest.raises(DataError, match="all finite"):
        repair(spec, policy, None, s, targets=partial, **kw)


def test_cli_constraint_margin_and_weight(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import json
    from pathlib import Path

    from sarpdsl.cli import main
    from sarpdsl.networks.models import mlp, save_model

    spec = Path(__file__).resolve().parent.parent / "specs" / "toy_per_constraint.sarp"
    torch.manual_seed(0)
    save_model(mlp(2, [8], 3), tmp_path / "p.sarpmodel")
    save_model(mlp(5, [8], 1), tmp_path / "f.sarpmodel")
    np.save(tmp_path / "s.npy", np.random.default_rng(0).normal(size=(64, 2)).astype(np.float32))
    base = ["repair", str(spec), "--policy", str(tmp_path / "p.sarpmodel"), "--predictor", str(tmp_path / "f.sarpmodel"),
            "--data", str(tmp_path / "s.npy"), "--out", str(tmp_path / "out"), "--outer-iterations", "2", "--epochs", "1",
            "--no-progress"]
    code = main([*base, "--constraint-margin", "a_rate=0.3", "--constraint-weight", "z_max=1.5"])
    assert code in (0, 1)
    body = json.loads((tmp_path / "out" / "repair.json").read_text())
    by = {c["name"]: c for c in body["constraints"]}
    assert by["a_rate"]["repair_margin"] == 0.3 and by["a_box.1"]["repair_margin"] == 0.5  # API over spec over default
    assert by["z_max"]["repair_margin"] == 0.05 and by["z_max"]["weight"] == 1.5 and by["a_rate"]["weight"] == 2.0
    assert body["result"]["per_constraint"]["a_rate"]["margin"] == 0.3
    capsys.readouterr()
    assert main([*base, "--constraint-margin", "a_rat=0.3"]) == 2
    assert "did you mean `a_rate`?" in capsys.readouterr().err
    assert main([*base, "--constraint-weight", "z_max"]) == 2
    assert "NAME=VALUE" in capsys.readouterr().err
