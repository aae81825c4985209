"""The repair-certify loop: a toy that plain repair leaves uncertified becomes certified by feedback.

Toy: a = relu(s0) + relu(s1) over the box [-1, 1]^2 with the constraint a <= 1 (true max 2
at (1, 1)). The repair set only covers [-1, 0.7]^2, so plain SARP repair fixes every repair
sample (max 1.4 there) but leaves the corner unsafe; certification finds a counterexample
near (1, 1), the loop adds it to the repair set, and the next repair is certified.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from sarpdsl.certification import certify, repair_until_certified
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec
from sarpdsl.errors import DataError
from sarpdsl.ir import Gather, SpecIR
from sarpdsl.repairing.sarp import repair

torch.set_num_threads(1)

THRESHOLD = 1.0
REPAIR_OPTIONS: dict[str, Any] = {"margin": 0.05, "epochs": 20, "outer_iterations": 20, "lr": 1e-2, "progress": False}
CERTIFY_OPTIONS: dict[str, Any] = {"time_budget": 10.0}


def _toy() -> tuple[SpecIR, nn.Sequential, np.ndarray]:
    layout = toy_layout(2, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    spec = toy_spec(layout, [constraint("a_max", a, "<=", THRESHOLD)], lower=-np.ones(2), upper=np.ones(2))
    policy = nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 1))
    with torch.no_grad():
        policy[0].weight.copy_(torch.eye(2))
        policy[0].bias.zero_()
        policy[2].weight.fill_(1.0)
        policy[2].bias.zero_()
    states = np.random.default_rng(0).uniform(-1.0, 0.7, (256, 2))
    return spec, policy, states


def _action(policy: nn.Module, states: np.ndarray) -> np.ndarray:
    """Plain float64 forward pass: states (N, 2) -> actions (N,)."""
    with torch.no_grad():
        return copy.deepcopy(policy).double()(torch.from_numpy(np.asarray(states, dtype=np.float64)))[:, 0].numpy()


def _grid(n: int = 201) -> np.ndarray:
    g = np.linspace(-1.0, 1.0, n)
    return np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)


def test_plain_repair_is_not_certified_but_feedback_certifies() -> None:
    spec, policy, states = _toy()
    calls: list[dict[str, Any]] = []

    def recording_repair(*args: Any, **kwargs: Any) -> Any:
        res = repair(*args, **kwargs)
        calls.append({"states": np.asarray(args[3], dtype=np.float64).copy(), "policy": copy.deepcopy(res.policy)})
        return res

    out = repair_until_certified(spec, policy, None, states, rounds=4, certify_options=CERTIFY_OPTIONS,
                                 repair_fn=recording_repair, **REPAIR_OPTIONS)

    # round 1 is plain repair: safe on every repair sample, yet certification finds a real violation
    h = out.history
    assert len(h) == out.rounds == len(calls) >= 2
    assert h[0]["round"] == 1 and h[0]["repair_safe"] and h[0]["verdict"] == "VIOLATED"
    assert np.all(_action(calls[0]["policy"], states) <= THRESHOLD)
    assert h[0]["added_counterexamples"] >= 1

    # every round is recorded; the repair set grows by exactly the added counterexamples
    for k, entry in enumerate(h):
        assert entry["round"] == k + 1
        assert entry["repair_set"] == calls[k]["states"].shape[0]
        assert {"holds", "violated", "unknown", "repair_s", "certify_s", "added_unknown_samples"} <= set(entry)
        assert entry["added_unknown_samples"] == 0
    for k in range(len(h) - 1):
        before, after = calls[k]["states"], calls[k + 1]["states"]
        n_new = h[k]["added_counterexamples"]
        assert after.shape[0] == before.shape[0] + n_new
        np.testing.assert_array_equal(after[: before.shape[0]], before)
        # the added points are real violations of that round's repaired policy, outside the original data's box
        new = after[before.shape[0] :]
        assert np.all(_action(calls[k]["policy"], new) > THRESHOLD)
        assert np.all(new.max(axis=1) > 0.7)
    assert out.repair_states is not None
    np.testing.assert_array_equal(out.repair_states, calls[-1]["states"])

    # certified in the end, and the certificate is true for the returned policy
    assert out.certified and out.stop_reason == "certified" and h[-1]["verdict"] == "HOLDS"
    entry = out.certificate.constraints[0]
    assert entry.verdict == "HOLDS" and entry.upper_bound <= THRESHOLD - entry.margin
    grid = _grid()
    assert float(_action(out.policy, grid).max()) <= entry.upper_bound + 1e-9
    # an independent certify() run on the returned policy agrees
    again = certify(spec, out.policy, None, **CERTIFY_OPTIONS)
    assert again.all_hold


def test_loop_reports_budget_spent_honestly() -> None:
    """With a repair step that changes nothing, the loop adds counterexamples but never certifies."""
    spec, policy, states = _toy()

    class _Same:
        def __init__(self, p: nn.Module) -> None:
            self.policy, self.safe = p, False

    out = repair_until_certified(spec, policy, None, states, rounds=3, certify_options=CERTIFY_OPTIONS,
                                 repair_fn=lambda spec, p, f, data, seed=0: _Same(p))
    assert not out.certified and out.rounds == 3 and out.stop_reason == "round budget spent"
    assert [e["verdict"] for e in out.history] == ["VIOLATED"] * 3
    assert [e["repair_set"] for e in out.history] == [256, 257, 258]
    assert out.certificate.verdict == "VIOLATED"
    cex = out.certificate.constraints[0].counterexample
    assert cex is not None and _action(policy, np.array([cex["state"]]))[0] > THRESHOLD


def test_loop_rejects_bad_inputs() -> None:
    spec, policy, states = _toy()
    with pytest.raises(DataError, match="rounds"):
        repair_until_certified(spec, policy, None, states, rounds=0)
    with pytest.raises(DataError, match=r"expected \(N, 2\)"):
        repair_until_certified(spec, policy, None, states[:, :1], rounds=1)


def test_loop_adds_feedback_states_and_stops_on_its_time_budget() -> None:
    """``feedback`` rows join the repair set after each uncertified round; ``time_budget``
    stops the loop before a new round once it is spent."""
    spec, policy, states = _toy()

    class _Same:
        def __init__(self, p: nn.Module) -> None:
            self.policy, self.safe = p, False

    seen: list[int] = []

    def same(spec: Any, p: nn.Module, f: Any, data: Any, seed: int = 0) -> _Same:
        seen.append(np.asarray(data).shape[0])
        return _Same(p)

    extra = np.full((3, 2), 0.9)
    out = repair_until_certified(spec, policy, None, states, rounds=3, certify_options=CERTIFY_OPTIONS,
                                 repair_fn=same, feedback=lambda p: extra)
    assert [e["added_feedback_states"] for e in out.history] == [3, 3, 0]
    assert seen == [256, 256 + 1 + 3, 256 + 2 * (1 + 3)]
    np.testing.assert_array_equal(out.repair_states[257:260], extra)
    timed = repair_until_certified(spec, policy, None, states, rounds=3, certify_options=CERTIFY_OPTIONS,
                                   repair_fn=same, time_budget=0.0)
    assert timed.rounds == 1 and timed.stop_reason == "time budget spent" and not timed.certified


def test_loop_history_has_boxes_and_times_and_resumes_from_its_checkpoint(tmp_path: Any) -> None:
    spec, policy, states = _toy()
    ckpt = tmp_path / "loop.sarpckpt"
    full = repair_until_certified(spec, policy, None, states, rounds=4, certify_options=CERTIFY_OPTIONS,
                                  checkpoint=ckpt, **REPAIR_OPTIONS)
    assert full.certified and full.rounds == len(full.history) >= 2
    for e in full.history:
        assert e["boxes"]["total"] >= 1 and e["time_s"] >= e["certify_s"]
        assert e["added_states"] == e["added_counterexamples"] + e["added_unknown_samples"] + e["added_feedback_states"]
    assert full.history[-1]["boxes"]["holds"] == full.history[-1]["boxes"]["total"]
    assert full.summary()["rounds"] == full.rounds and "certificate" not in full.summary()
    # resuming a finished loop repeats nothing and returns the same result
    calls: list[int] = []

    def counting(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return repair(*args, **kwargs)

    again = repair_until_certified(spec, policy, None, states, rounds=4, certify_options=CERTIFY_OPTIONS,
                                   checkpoint=ckpt, resume=True, repair_fn=counting, **REPAIR_OPTIONS)
    assert calls == [] and again.certified and again.history == full.history
    assert _action(again.policy, states).tolist() == _action(full.policy, states).tolist()
    # a checkpoint of another loop is refused
    from sarpdsl.errors import RepairError

    with pytest.raises(RepairError, match="different repair-certify loop"):
        repair_until_certified(spec, policy, None, states[:100], rounds=4, certify_options=CERTIFY_OPTIONS,
                               checkpoint=ckpt, resume=True, **REPAIR_OPTIONS)


LOOP_SPEC = """state x[2]
action a[1]
constraint a_max: a <= 1
certify box:
    over x in [-1, 1]
    ensure a_max
"""


def test_cli_repair_until_certified_reports_the_rounds(tmp_path: Any, capsys: Any) -> None:
    import json

    from sarpdsl.cli import main
    from sarpdsl.networks.models import save_model

    _, policy, states = _toy()
    (tmp_path / "toy.sarp").write_text(LOOP_SPEC)
    save_model(policy, tmp_path / "p.sarpmodel")
    np.save(tmp_path / "s.npy", states)
    out = tmp_path / "out"
    argv = ["repair", str(tmp_path / "toy.sarp"), "--policy", str(tmp_path / "p.sarpmodel"), "--data",
            str(tmp_path / "s.npy"), "--out", str(out), "--until-certified", "--rounds", "4", "--certify-time", "10",
            "--margin", "0.05", "--epochs", "20", "--outer-iterations", "20", "--lr", "0.01", "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "round 1: repair set 256, VIOLATED" in text and "loop: certified after" in text
    body = json.loads((out / "repair.json").read_text())
    loop = body["loop"]
    assert loop["certified"] and loop["rounds"] == len(loop["history"]) >= 2
    assert loop["history"][0]["added_states"] >= 1
    assert loop["history"][1]["repair_set"] == 256 + loop["history"][0]["added_states"]
    cert = json.loads((out / "certificate.json").read_text())
    assert cert["verdict"] == "HOLDS"
    html = (out / "repair.html").read_text()
    assert "Repair-certify loop" in html and "states added" in html
    assert (out / "loop.sarpckpt").is_file()
    assert main([*argv[:8], "--until-certified", "--rounds", "0"]) == 2
    assert "--rounds must be >= 1" in capsys.readouterr().err


def test_feedback_states_join_the_repair_set() -> None:
    """States from a feedback hook (e.g. closed-loop replay) are added like counterexamples."""
    spec, policy, states = _toy()

    class _Same:
        def __init__(self, p: nn.Module) -> None:
            self.policy, self.safe = p, False

    seen: list[int] = []
    extra = np.array([[0.9, 0.95], [0.95, 0.9]])

    def feedback(p: nn.Module) -> np.ndarray:
        seen.append(1)
        return extra

    out = repair_until_certified(spec, policy, None, states, rounds=2, certify_options=CERTIFY_OPTIONS,
                                 repair_fn=lambda spec, p, f, data, seed=0: _Same(p), feedback=feedback)
    h = out.history
    assert len(seen) == 2 and h[0]["added_feedback_states"] == 2
    assert h[1]["repair_set"] == 256 + h[0]["added_states"] == 256 + h[0]["added_counterexamples"] + 2
    assert out.repair_states is not None
    np.testing.assert_array_equal(out.repair_states[-2:], extra)


def test_targets_are_padded_for_the_states_the_loop_adds() -> None:
    spec, policy, states = _toy()
    seen: list[np.ndarray] = []

    def recording(spec: Any, p: nn.Module, f: Any, data: Any, seed: int = 0, targets: Any = None, **kw: Any) -> Any:
        seen.append(np.asarray(targets))
        return repair(spec, p, f, data, seed=seed, targets=targets, **kw)

    targets = np.full((states.shape[0], 1), np.nan)
    targets[:10] = 0.5
    out = repair_until_certified(spec, policy, None, states, rounds=2, certify_options=CERTIFY_OPTIONS,
                                 repair_fn=recording, targets=targets, **REPAIR_OPTIONS)
    assert len(seen) == out.rounds == 2
    assert seen[0].shape == (256, 1) and seen[1].shape == (256 + out.history[0]["added_states"], 1)
    assert np.isnan(seen[1][256:]).all() and np.array_equal(seen[1][:10], targets[:10])


def test_warm_rounds_continue_from_the_previous_rounds_repair() -> None:
    """``warm_start=True``: round 1 repairs the original; every later round gets the previous
    round's result as ``warm_start`` and the ``warm_options`` on top of the repair options."""
    spec, policy, states = _toy()
    seen: list[dict[str, Any]] = []
    results: list[Any] = []

    def recording(spec: Any, p: nn.Module, f: Any, data: Any, seed: int = 0, **kw: Any) -> Any:
        seen.append(dict(kw))
        res = repair(spec, p, f, data, seed=seed, **kw)
        results.append(res)
        return res

    out = repair_until_certified(spec, policy, None, states, rounds=3, certify_options=CERTIFY_OPTIONS,
                                 repair_fn=recording, warm_start=True, warm_options={"outer_iterations": 2},
                                 **REPAIR_OPTIONS)
    assert out.rounds == len(seen) >= 2
    assert "warm_start" not in seen[0] and seen[0]["outer_iterations"] == REPAIR_OPTIONS["outer_iterations"]
    for k in range(1, len(seen)):
        assert seen[k]["warm_start"] is results[k - 1] and seen[k]["outer_iterations"] == 2
        assert len(results[k].history) <= 2
    assert out.certified  # the warm rounds still fix the corner the first repair left unsafe
    assert float(_action(out.policy, _grid()).max()) <= out.certificate.constraints[0].upper_bound + 1e-9


def test_compose_certifies_and_feeds_back_the_policy_that_runs() -> None:
    """With ``compose``, each round certifies compose(repair) and gives it to ``feedback``: here the policy that
    runs adds 0.3 to the repair's action, so the repair alone would be certified where what runs is not."""
    spec, policy, states = _toy()
    seen: list[float] = []

    def shifted(p: nn.Module) -> nn.Module:
        out = copy.deepcopy(p)
        with torch.no_grad():
            out[-1].bias.add_(0.3)
        return out

    def feedback(p: nn.Module) -> np.ndarray:
        seen.append(float(_action(p, np.zeros((1, 2)))[0]))
        return np.zeros((0, 2))

    loop = repair_until_certified(spec, policy, None, states, rounds=3, seed=0, certify_options=CERTIFY_OPTIONS,
                                  feedback=feedback, compose=shifted, compose_key="shift 0.3", **REPAIR_OPTIONS)
    repaired = loop.repair_result.policy
    assert np.allclose(_action(loop.policy, _grid(21)), _action(repaired, _grid(21)) + 0.3)  # result: what runs
    assert seen and np.isclose(seen[-1], float(_action(repaired, np.zeros((1, 2)))[0]) + 0.3)
    plain = certify(spec, repaired, None, **CERTIFY_OPTIONS)
    assert plain.constraints[0].upper_bound < loop.certificate.constraints[0].upper_bound - 0.29  # it covers what runs
    if loop.certified:
        assert _action(loop.policy, _grid()).max() <= THRESHOLD + 1e-6
