"""Guard-tail proofs (`sarpdsl.certification.guard_proof`): action constraints proved from a policy's final
clip layers for every finite input.

* soundness: the proven bound dominates the residuals of the models as they run (float32 and float64) on
  random and huge inputs, also with no slack in the layer (where rounding decides), and it is tight;
* no proof from tails of another shape, nor for a layer looser than the spec (whose violation sampling finds);
* certify() uses it (HOLDS, method ``guard-tail``) where the bound engine alone leaves the rate after the box
  clip open, keeps every other constraint with the engine, and `recheck` accepts it;
* boxes whose values could overflow get no tail proof.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.falsify import PlainModels, verify_states
from sarpdsl.certification.fperror import device_roundoff
from sarpdsl.certification.guard_proof import GUARD_TAIL_METHOD, finite_boxes, guard_tail_proof, tail_input_magnitude
from sarpdsl.certification.recheck import recheck_certificate
from sarpdsl.language.spec import as_spec
from sarpdsl.networks.models import mlp
from sarpdsl.repairing.guard_layer import action_guard, with_guard

torch.set_num_threads(1)

SPEC = """
state  x[3]
action a[t=8]
constraint a_box: -20 <= a <= 70
constraint a_rate: |Δa| <= 8
constraint a_sum: sum(a) <= 400
certify box:
    over x in [-1, 1]
    ensure a_box, a_rate, a_sum
"""
GUARDS = ("a_box.1", "a_box.2", "a_rate")


def _guarded(seed: int, slack: float | None = None, scale: float = 400.0, text: str = SPEC) -> torch.nn.Sequential:
    """A random policy (outputs far outside the guards) with `text`'s guard layer."""
    torch.manual_seed(seed)
    policy = mlp(3, [16, 16], 8)
    with torch.no_grad():
        policy[-1].weight.mul_(scale)
    g = action_guard(as_spec(text)) if slack is None else action_guard(as_spec(text), slack)
    return with_guard(policy, g)


def _worst(spec, models: PlainModels, names: tuple[str, ...], states: np.ndarray) -> dict[str, float]:
    cons = {c.name: c for c in spec.constraints}
    return {n: float(verify_states(models, cons[n], states).max()) for n in names}


@pytest.mark.parametrize("semantics", ["float32", "float64"])
@pytest.mark.parametrize("seed", [0, 1])
def test_tail_bound_dominates_the_running_models_for_any_input(semantics: str, seed: int) -> None:
    spec = as_spec(SPEC)
    models = PlainModels.of(spec.layout, _guarded(seed), None, semantics)
    proofs = guard_tail_proof(spec.layout, models.policy, spec.constraints, device_roundoff(semantics))
    assert set(proofs) == set(GUARDS)  # a_sum is not a box or step row: left to the engine
    rng = np.random.default_rng(seed)
    states = np.concatenate([rng.uniform(-1, 1, (20000, 3)), rng.normal(0, 1e3, (5000, 3)), rng.normal(0, 1e12, (2000, 3))])
    worst = _worst(spec, models, GUARDS, states)
    raw = PlainModels.of(spec.layout, models.policy[:-9], None, semantics)  # the same policy without the guard
    with torch.no_grad():
        plans = raw.policy(torch.from_numpy(states[:20000]).to(next(raw.policy.parameters()).dtype)).double().numpy()
    assert np.abs(np.diff(plans, axis=1)).max() > 8 and plans.max() > 70  # unguarded it breaks both, so the test can fail
    for n in GUARDS:
        assert worst[n] <= proofs[n].bound < 0.0, (n, worst[n], proofs[n].bound)
    gap = {n: proofs[n].bound - worst[n] for n in GUARDS}  # tight: the layer's slack, not a loose bound
    assert gap["a_rate"] < 0.02 and min(gap["a_box.1"], gap["a_box.2"]) < 0.1, gap


@pytest.mark.parametrize("semantics", ["float32", "float64"])
def test_without_slack_rounding_decides_and_the_bound_covers_it(semantics: str) -> None:
    spec = as_spec(SPEC)
    models = PlainModels.of(spec.layout, _guarded(2, slack=0.0, scale=4000.0), None, semantics)
    proofs = guard_tail_proof(spec.layout, models.policy, spec.constraints, device_roundoff(semantics))
    rng = np.random.default_rng(5)
    worst = _worst(spec, models, GUARDS, rng.uniform(-1, 1, (40000, 3)))
    for n in GUARDS:
        assert worst[n] <= proofs[n].bound, (n, worst[n], proofs[n].bound)
        assert proofs[n].bound > 0.0  # the rounding of the layer itself is counted: no HOLDS on a zero-slack layer
        assert proofs[n].bound < (1e-3 if semantics == "float32" else 1e-11)


def test_no_proof_from_other_tails_or_a_looser_layer() -> None:
    spec = as_spec(SPEC)
    u = device_roundoff("float32")
    torch.manual_seed(0)
    assert guard_tail_proof(spec.layout, mlp(3, [16, 16], 8), spec.constraints, u) == {}
    gp = _guarded(0)
    # a stage-two unit that reads its stage-one unit with +1 (unbounded) breaks every proof through it
    bad = copy.deepcopy(gp)
    with torch.no_grad():
        w = bad[-7].weight
        k = int(torch.nonzero(w[0]).flatten()[0])
        w[0, k] = 1.0
    assert set(guard_tail_proof(spec.layout, bad, spec.constraints, u)) < set(GUARDS)
    # an output row that is not -1 on one unit
    bad2 = copy.deepcopy(gp)
    with torch.no_grad():
        bad2[-1].weight[3] *= 0.5
    assert "a_rate" not in guard_tail_proof(spec.layout, bad2, spec.constraints, u)
    # a rate-only layer (no box): its chain head is unbounded, so the steps' rounding has no bound from the tail
    rate_only = SPEC.replace("constraint a_box: -20 <= a <= 70\n", "").replace("ensure a_box, a_rate", "ensure a_rate")
    assert guard_tail_proof(as_spec(rate_only).layout, _guarded(0, text=rate_only), as_spec(rate_only).constraints, u) == {}
    # a layer that allows steps of 9: the bound is sound (> 0), so nothing is proved, and sampling finds the violation
    loose = _guarded(0, text=SPEC.replace("|Δa| <= 8", "|Δa| <= 9"))
    tp = guard_tail_proof(spec.layout, loose, spec.constraints, u)
    assert tp["a_rate"].bound > 0.9
    states = np.random.default_rng(0).uniform(-1, 1, (20000, 3))
    assert _worst(spec, PlainModels.of(spec.layout, loose, None, "float32"), ("a_rate",), states)["a_rate"] > 0.5
    cert = certify(spec, loose, None, time_budget=5, seed=0)
    rate = next(c for c in cert.constraints if c.name == "a_rate")
    assert rate.verdict == "VIOLATED" and all(leaf[1] != GUARD_TAIL_METHOD for p in rate.proofs for leaf in p["leaves"])


def test_certify_uses_the_tail_and_recheck_accepts_it(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = as_spec(SPEC)
    gp = _guarded(3)
    cert = certify(spec, gp, None, time_budget=10, seed=0)
    by = {c.name: c for c in cert.constraints}
    assert [c.name for c in cert.constraints] == ["a_box.1", "a_box.2", "a_rate", "a_sum"]  # the spec's order
    for n in GUARDS:
        assert by[n].verdict == "HOLDS", cert.summary()
        assert {leaf[1] for p in by[n].proofs for leaf in p["leaves"]} == {GUARD_TAIL_METHOD}
        assert by[n].best_found is not None and by[n].best_found["value"] <= by[n].upper_bound <= by[n].threshold
    assert all(leaf[1] != GUARD_TAIL_METHOD for p in by["a_sum"].proofs for leaf in p["leaves"])
    dom = cert.provenance["config"]["domains"][0]
    assert set(dom["guard_tail"]) == set(GUARDS)
    assert "proved from the policy's final guard layer (guard-tail)" in cert.summary()
    from sarpdsl.certification.report import render_certificate_html

    assert "guard-tail (1)" in render_certificate_html(cert.to_json())
    # the same function with an exact identity Linear appended: no tail of the proof's shape, so the engine decides
    ident = torch.nn.Linear(8, 8)
    with torch.no_grad():
        ident.weight.copy_(torch.eye(8))
        ident.bias.zero_()
    engine_only = certify(spec, torch.nn.Sequential(*gp, ident), None, time_budget=10, seed=0)
    assert all(leaf[1] != GUARD_TAIL_METHOD for c in engine_only.constraints for p in c.proofs for leaf in p["leaves"])
    assert next(c for c in engine_only.constraints if c.name == "a_rate").verdict != "VIOLATED"
    report = recheck_certificate(cert, spec, gp, None, time_budget=30)
    assert report.ok, report.lines()
    checks = {e.name: e for e in report.entries}
    assert checks["a_rate"].methods == {"guard-tail (re-computation)": 1}
    # the re-check re-derives the proof and samples: a tail that proves nothing, or a bound the samples exceed, fails it
    import sarpdsl.certification.recheck as recheck_mod
    from sarpdsl.certification.guard_proof import TailProof

    with monkeypatch.context() as m:
        m.setattr(recheck_mod, "guard_tail_proof", lambda *a, **k: {})
        bad = recheck_certificate(cert, spec, gp, None, time_budget=5)
        assert not bad.ok and any("does not prove" in p for e in bad.entries for p in e.problems)
        m.setattr(recheck_mod, "guard_tail_proof", lambda lay, pol, cons, u, mag=None: {c.name: TailProof(c.name, -50.0, 1, True)
                                                                             for c in cons})
        bad = recheck_certificate(cert, spec, gp, None, time_budget=5)
        assert not bad.ok and any("sampled residual" in p for e in bad.entries for p in e.problems)


def test_boxes_that_could_overflow_get_no_tail_proof() -> None:
    gp = _guarded(0)
    u = device_roundoff("float32")
    lo, hi = np.array([[-1.0] * 3, [-1e36] * 3]), np.array([[1.0] * 3, [1e36] * 3])
    assert finite_boxes(gp, lo, hi, u).tolist() == [True, False]
    with torch.no_grad():
        gp[0].weight.mul_(1e15)  # values up to ~1e34 on this box: finite in float32, but past the 1e30 limit
    wide = SPEC.replace("over x in [-1, 1]", "over x in [-1e15, 1e15]")
    assert not finite_boxes(gp, -np.full((1, 3), 1e15), np.full((1, 3), 1e15), u).any()
    cert = certify(as_spec(wide), gp, None, time_budget=3, seed=0)
    assert all(leaf[1] != GUARD_TAIL_METHOD for c in cert.constraints for p in c.proofs for leaf in p["leaves"])
    assert cert.provenance["config"]["domains"][0]["guard_tail"] == {}


def test_cli_guard_tail_flag(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from sarpdsl.cli import main
    from sarpdsl.networks.models import save_model

    (tmp_path / "s.sarp").write_text(SPEC.replace(", a_sum", ""))
    save_model(_guarded(3), tmp_path / "p.sarpmodel")
    for flag, used in (("--guard-tail", True), ("--no-guard-tail", False)):
        out = tmp_path / flag
        main(["certify", str(tmp_path / "s.sarp"), "--policy", str(tmp_path / "p.sarpmodel"), "--no-html",
              "--no-progress", "--time-budget", "3", "--out", str(out), flag])
        cert = json.loads((out / "certificate.json").read_text())
        assert cert["provenance"]["config"]["guard_tail"] is used
        methods = {leaf[1] for c in cert["constraints"] for p in c["proofs"] for leaf in p["leaves"]}
        assert (GUARD_TAIL_METHOD in methods) is used
        if used:
            assert cert["verdict"] == "HOLDS"
            from sarpdsl.cli.commands.certify import summary_lines

            assert sum("(guard-tail)" in line for line in summary_lines(cert)) == 3


def test_engine_and_tail_constraints_interleaved_keep_the_domains_order() -> None:
    text = SPEC.replace("constraint a_sum: sum(a) <= 400", "constraint a_sum: sum(a) <= 400\nconstraint a_low: sum(a) >= -400")
    spec = as_spec(text.replace("ensure a_box, a_rate, a_sum", "ensure a_sum, a_box, a_rate, a_low"))
    cert = certify(spec, _guarded(3), None, time_budget=3, seed=0)
    assert [c.name for c in cert.constraints] == ["a_sum", "a_box.1", "a_box.2", "a_rate", "a_low"]
    tail = {c.name for c in cert.constraints if any(leaf[1] == GUARD_TAIL_METHOD for p in c.proofs for leaf in p["leaves"])}
    assert tail == set(GUARDS)


def test_a_rate_only_layer_is_proved_on_its_boxes_and_breaks_far_outside() -> None:
    """Without a box bound the chain head is the raw plan value, so the running sums round at its scale: in float32
    a huge input breaks the rate (the layer holds by construction in real arithmetic only). The proof therefore
    needs the head's magnitude on the certified boxes (``guard-tail-box``)."""
    text = SPEC.replace("constraint a_box: -20 <= a <= 70\n", "").replace("ensure a_box, a_rate, a_sum", "ensure a_rate")
    spec = as_spec(text)
    gp = _guarded(0, text=text)
    models = PlainModels.of(spec.layout, gp, None, "float32")
    u = device_roundoff("float32")
    rate = next(c for c in spec.constraints if c.name == "a_rate")
    assert guard_tail_proof(spec.layout, models.policy, spec.constraints, u) == {}  # nothing for every input
    lo, hi = -np.ones((1, 3)), np.ones((1, 3))
    mag = tail_input_magnitude(models.policy, lo, hi, u)
    assert mag is not None
    tp = guard_tail_proof(spec.layout, models.policy, spec.constraints, u, mag)["a_rate"]
    assert tp.box_dependent and tp.method == "guard-tail-box" and tp.bound < 0.0
    rng = np.random.default_rng(0)
    assert float(verify_states(models, rate, rng.uniform(-1, 1, (40000, 3))).max()) <= tp.bound
    assert float(verify_states(models, rate, rng.normal(0, 1e4, (20000, 3))).max()) > 0.0  # far outside: broken
    cert = certify(spec, gp, None, time_budget=3, seed=0)
    assert cert.verdict == "HOLDS" and {leaf[1] for p in cert.constraints[0].proofs for leaf in p["leaves"]} == {
        "guard-tail-box"}
    assert "on these boxes (guard-tail-box)" in cert.summary()
    check = recheck_certificate(cert, spec, gp, None, time_budget=5)
    assert check.ok and check.entries[0].methods == {"guard-tail-box (re-computation)": 1}, check.lines()
    wide = as_spec(text.replace("over x in [-1, 1]", "over x in [-1e5, 1e5]"))  # the bound grows with the box
    far = certify(wide, gp, None, time_budget=3, seed=0)
    assert all(leaf[1] != "guard-tail-box" for c in far.constraints for p in c.proofs for leaf in p["leaves"])
    assert far.verdict != "HOLDS"
