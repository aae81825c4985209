"""`recheck` / `sarp recheck`: agrees with certify on soundness-suite nets, flags tampered certificates.

Also: VNN-LIB box bounds are exact decimals of the float64 values, and split paths rebuild leaves.
"""

from __future__ import annotations

import copy
import json
from decimal import Decimal
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.certificate import Certificate
from sarpdsl.certification.examples import composed_example, constraint, toy_layout, toy_spec
from sarpdsl.certification.export import _dec
from sarpdsl.certification.recheck import _partitions, leaf_box, recheck_certificate
from sarpdsl.cli import main
from sarpdsl.ir import Gather
from sarpdsl.networks.models import mlp, save_model

torch.set_num_threads(1)

# (in, hidden, out, activation) from tests/test_cert_soundness.py NETS / SMALL_RELU
SUITE = [(2, [8], 1, "relu"), (3, [16, 16], 2, "relu"), (4, [32], 3, "tanh"), (4, [5, 5, 5], 2, "relu"), (3, [10, 10], 4, "tanh")]


def _suite_case(idx: int, shift: float):
    d_in, hidden, d_out, act = SUITE[idx]
    torch.manual_seed(100 + idx)
    policy = mlp(d_in, hidden, d_out, activation=act)
    layout = toy_layout(d_in, d_out)
    a = Gather(np.arange(layout.action_offset, layout.action_offset + d_out), "a")
    lo, hi = -0.5 * np.ones(d_in), 0.5 * np.ones(d_in)
    s = torch.from_numpy(lo + (hi - lo) * np.random.default_rng(idx).random((20_000, d_in)))
    with torch.no_grad():
        smax = float(policy.float()(s.float()).max())
    spec = toy_spec(layout, [constraint("a", a, "<=", smax + shift)], lower=lo, upper=hi)
    return spec, policy


@pytest.mark.parametrize("idx", range(len(SUITE)))
def test_recheck_agrees_with_certify_on_suite_nets(idx: int) -> None:
    # a threshold below the sampled max (VIOLATED) and one comfortably above it (HOLDS, often after splitting)
    for shift in (-0.02, 0.05):
        spec, policy = _suite_case(idx, shift)
        cert = certify(spec, policy, None, time_budget=8, backend="crown-ibp", seed=idx)
        rep = recheck_certificate(Certificate.from_json(json.loads(cert.dumps())), spec, policy, None, time_budget=60)
        assert rep.ok, (cert.summary(), rep.lines())
        e = cert.constraints[0]
        if shift < 0:
            assert e.verdict == "VIOLATED"
        if e.verdict == "HOLDS":
            assert rep.entries[0].methods and sum(rep.entries[0].methods.values()) == sum(len(p["leaves"]) for p in e.proofs)


def _tamper_cases():
    def flip(verdict):
        return lambda d: d["constraints"][0].update(verdict=verdict)

    def move_cex(d):
        d["constraints"][0]["counterexample"]["state"][0] *= -1.0

    def cex_value(d):
        d["constraints"][0]["counterexample"]["value"] += 0.1

    def drop_leaf(d):
        leaves = d["constraints"][0]["proofs"][0]["leaves"]
        if len(leaves) > 1:
            leaves.pop()
        else:  # a single root proof: claim a half box instead
            leaves[0][0] = "0:0"

    def threshold(d):
        d["constraints"][0]["threshold"] += 1.0

    return {"flip": flip, "move_cex": move_cex, "cex_value": cex_value, "drop_leaf": drop_leaf, "threshold": threshold}


def _planted():
    """a = s0 + 0.5 s1 on [-1, 1]^2 (max 1.5): HOLDS for 1.6 (after splitting on |.|), VIOLATED for 1.2."""
    torch.manual_seed(0)
    policy = torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.ReLU(), torch.nn.Linear(4, 1))
    with torch.no_grad():
        policy[0].weight.copy_(torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))
        policy[0].bias.zero_()
        policy[2].weight.copy_(torch.tensor([[1.0, -1.0, 0.5, -0.5]]))
        policy[2].bias.zero_()
    layout = toy_layout(2, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    lo, hi = -np.ones(2), np.ones(2)
    return layout, a, lo, hi, policy


@pytest.mark.parametrize("case", ["flip_holds_to_violated", "flip_holds_to_unknown", "drop_leaf", "threshold",
                                  "flip_violated_to_holds", "flip_violated_to_unknown", "move_cex", "cex_value"])
def test_recheck_flags_tampered_certificates(case: str) -> None:
    layout, a, lo, hi, policy = _planted()
    bound = 1.6 if case in ("flip_holds_to_violated", "flip_holds_to_unknown", "drop_leaf", "threshold") else 1.2
    spec = toy_spec(layout, [constraint("a", a, "<=", bound)], lower=lo, upper=hi)
    cert = certify(spec, policy, None, time_budget=5, backend="crown-ibp")
    assert cert.verdict == ("HOLDS" if bound > 1.5 else "VIOLATED")
    d = json.loads(cert.dumps())
    assert recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, policy, None).ok  # untouched: passes
    t = _tamper_cases()
    if case.startswith("flip"):
        t["flip"](case.rsplit("_", 1)[1].upper())(d)
        d["verdict"] = d["constraints"][0]["verdict"]  # a careful tamperer keeps the overall verdict consistent
    else:
        t[case](d)
    rep = recheck_certificate(Certificate.from_json(d), spec, policy, None)
    assert not rep.ok, rep.lines()


def test_recheck_rejects_other_models_and_tampered_overall_verdict() -> None:
    layout, a, lo, hi, policy = _planted()
    spec = toy_spec(layout, [constraint("a", a, "<=", 1.6)], lower=lo, upper=hi)
    d = json.loads(certify(spec, policy, None, time_budget=5, backend="crown-ibp").dumps())
    other = copy.deepcopy(policy)
    with torch.no_grad():
        other[2].bias.fill_(0.05)
    assert not recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, other, None).ok
    d["verdict"] = "VIOLATED"
    assert not recheck_certificate(Certificate.from_json(d), spec, policy, None).ok


def test_recheck_composed_graph_and_float64_semantics() -> None:
    layout, policy, predictor, cons = composed_example(1, "relu", "softmax")
    spec = toy_spec(layout, cons[:3], lower=-0.05 * np.ones(6), upper=0.05 * np.ones(6))
    for semantics in ("float32", "float64"):
        cert = certify(spec, policy, predictor, time_budget=6, backend="crown-ibp", semantics=semantics)
        rep = recheck_certificate(Certificate.from_json(json.loads(cert.dumps())), spec, policy, predictor)
        assert rep.ok and rep.semantics == semantics, rep.lines()


def test_split_paths_rebuild_leaves_and_partitions() -> None:
    lo, hi = np.array([0.0, -1.0]), np.array([1.0, 1.0])
    l1, h1 = leaf_box(lo, hi, "1:1,0:0")
    assert l1.tolist() == [0.0, 0.0] and h1.tolist() == [0.5, 1.0]
    assert _partitions([""]) and _partitions(["0:0", "0:1"]) and _partitions(["0:0", "0:1,1:0", "0:1,1:1"])
    assert not _partitions(["0:0"]) and not _partitions(["0:0", "1:1"]) and not _partitions(["", "0:0"])
    assert not _partitions(["0:0", "0:1", "0:1"])


def test_vnnlib_decimals_are_exact() -> None:
    for v in (0.1, -1e-7, 3.5, 1 / 3, 123456.789, -2.0**-30):
        text = _dec(v)
        assert "e" not in text.lower()
        assert Fraction(Decimal(text)) == Fraction(v)  # the exact binary value, not a rounded decimal


def test_cli_recheck_exit_codes(tmp_path: Path) -> None:
    torch.manual_seed(0)
    policy = mlp(4, [8], 2).eval()
    ppath = tmp_path / "policy.sarpmodel"
    save_model(policy, ppath)
    spec_path = tmp_path / "toy.sarp"
    spec_path.write_text(
        "state  x[4]\naction a[2]\n\nconstraint a_max: a <= 5.0\n\ncertify box:\n    over x in [-1, 1]\n    ensure a_max\n"
    )
    out = tmp_path / "cert"
    assert main(["certify", str(spec_path), "--policy", str(ppath), "--out", str(out), "--time-budget", "5", "--no-html"]) == 0
    assert main(["recheck", str(out / "certificate.json"), "--policy", str(ppath)]) == 0
    assert main(["recheck", str(out), "--policy", str(ppath), "--spec", str(spec_path)]) == 0
    d = json.loads((out / "certificate.json").read_text())
    d["constraints"][0]["verdict"] = "UNKNOWN"
    d["verdict"] = "UNKNOWN"
    (out / "bad.json").write_text(json.dumps(d))
    assert main(["recheck", str(out / "bad.json"), "--policy", str(ppath)]) == 1
    assert main(["recheck", str(tmp_path / "missing.json"), "--policy", str(ppath)]) == 2
    out64 = tmp_path / "cert64"
    assert main(["certify", str(spec_path), "--policy", str(ppath), "--out", str(out64), "--time-budget", "5",
                 "--no-html", "--semantics", "float64"]) == 0
    assert json.loads((out64 / "certificate.json").read_text())["dtype"] == "float64"
    assert main(["recheck", str(out64), "--policy", str(ppath)]) == 0


def test_recheck_flags_a_lowered_bound_and_needs_samples_for_local_domains() -> None:
    layout, a, lo, hi, policy = _planted()
    spec = toy_spec(layout, [constraint("a", a, "<=", 1.6)], lower=lo, upper=hi, eps=0.1)
    samples = np.array([[0.0, 0.0], [0.5, -0.5]])
    cert = certify(spec, policy, None, samples=samples, time_budget=5, backend="crown-ibp")
    assert cert.verdict == "HOLDS"
    d = json.loads(cert.dumps())
    assert recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, policy, None, samples=samples).ok
    assert not recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, policy, None).ok  # boxes unknown
    moved = samples + 0.01  # other boxes than the certified ones
    assert not recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, policy, None, samples=moved).ok
    d["constraints"][0]["upper_bound"] = -5.0  # claims a tighter bound than its own proof leaves
    assert not recheck_certificate(Certificate.from_json(d), spec, policy, None, samples=samples).ok


def test_recheck_proves_root_boxes_when_no_proofs_are_recorded() -> None:
    """A certificate without proof leaves (version 1) is re-proved from scratch: true claims pass, false ones fail."""
    layout, a, lo, hi, policy = _planted()
    spec = toy_spec(layout, [constraint("a", a, "<=", 1.6)], lower=lo, upper=hi)
    d = json.loads(certify(spec, policy, None, time_budget=5, backend="crown-ibp").dumps())
    d["constraints"][0]["proofs"] = []
    rep = recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, policy, None)
    assert rep.ok and "from scratch" in rep.lines()[0]
    false_spec = toy_spec(layout, [constraint("a", a, "<=", 1.4)], lower=lo, upper=hi)  # max is 1.5
    d["constraints"][0]["threshold"] = 1.4  # the tamperer edits the threshold consistently (toy specs share a hash)
    d["constraints"][0]["upper_bound"] = 1.3
    assert not recheck_certificate(Certificate.from_json(d), false_spec, policy, None).ok


_TWO_CONSTRAINTS = ("state x[1]\naction a[1]\nconstraint c_ok: a <= 5.0\nconstraint c_bad: a <= 0.5\n"
                    "certify box:\n    over x in [0, 1]\n    ensure c_ok, c_bad\n"
                    "certify small:\n    over x in [0, 0.1]\n    ensure c_ok\n")


def _relu_policy() -> torch.nn.Sequential:
    pol = torch.nn.Sequential(torch.nn.Linear(1, 1), torch.nn.ReLU())
    with torch.no_grad():
        pol[0].weight.fill_(1.0)
        pol[0].bias.zero_()
    return pol


def test_recheck_fails_when_an_entry_is_deleted_or_repeated() -> None:
    """Coverage: an entry deleted (overall verdict edited to match) or duplicated makes recheck fail; a certificate
    of a subset of the domains re-checks, and names the domains it does not cover."""
    from sarpdsl.language.spec import as_spec

    spec, pol = as_spec(_TWO_CONSTRAINTS), _relu_policy()
    cert = certify(spec, pol, None, time_budget=3, seed=0)
    assert [(e.name, e.domain, e.verdict) for e in cert.constraints] == [
        ("c_ok", "box", "HOLDS"), ("c_bad", "box", "VIOLATED"), ("c_ok", "small", "HOLDS")]
    d = json.loads(cert.dumps())
    assert recheck_certificate(Certificate.from_json(copy.deepcopy(d)), spec, pol, None).ok
    dropped = copy.deepcopy(d)
    dropped["constraints"] = [e for e in dropped["constraints"] if e["name"] != "c_bad"]
    dropped["verdict"] = "HOLDS"
    rep = recheck_certificate(Certificate.from_json(dropped), spec, pol, None)
    assert not rep.ok and any("no entries for `c_bad`" in p for p in rep.problems), rep.lines()
    twice = copy.deepcopy(d)
    twice["constraints"].append(copy.deepcopy(twice["constraints"][0]))
    rep = recheck_certificate(Certificate.from_json(twice), spec, pol, None)
    assert not rep.ok and any("2 entries for `c_ok`" in p for p in rep.problems), rep.lines()
    # a domain dropped whole (entries and its configuration record): re-checks, and says what is not covered
    whole = copy.deepcopy(d)
    whole["constraints"] = [e for e in whole["constraints"] if e["domain"] != "box"]
    whole["verdict"] = "HOLDS"
    whole["provenance"]["config"]["domains"] = [x for x in whole["provenance"]["config"]["domains"] if x["name"] != "box"]
    rep = recheck_certificate(Certificate.from_json(whole), spec, pol, None)
    assert rep.ok and rep.uncovered_domains == ["box"], rep.lines()
    assert any(line.startswith("note") and "`box`" not in line and "box" in line for line in rep.lines())
    # the entries dropped but the configuration still listing the domain: fails
    listed = copy.deepcopy(whole)
    listed["provenance"]["config"]["domains"] = d["provenance"]["config"]["domains"]
    assert not recheck_certificate(Certificate.from_json(listed), spec, pol, None).ok
    sub = certify(spec, pol, None, time_budget=3, seed=0, domains=["small"])
    rep = recheck_certificate(Certificate.from_json(json.loads(sub.dumps())), spec, pol, None)
    assert rep.ok and rep.uncovered_domains == ["box"]


def test_samples_with_the_axes_swapped_are_refused() -> None:
    """(N, 8, 10) has as many entries as obs[t=10, ch=8] needs but another layout: flattening it would certify
    scrambled states. certify and recheck take (N, 80) or (N, 10, 8) only, and name both shapes (a DataError, as
    for any other bad samples)."""
    from sarpdsl.errors import DataError
    from sarpdsl.language.spec import as_spec

    spec = as_spec("state obs[t=10, ch=8]\naction a[1]\nconstraint c: a <= 5.0\n"
                   "certify near:\n    around samples eps 0.1\n    ensure c\n")
    pol = torch.nn.Sequential(torch.nn.Linear(80, 1))
    rng = np.random.default_rng(0)
    ok = rng.random((3, 10, 8))
    cert = certify(spec, pol, None, samples=ok, time_budget=2, seed=0)
    assert certify(spec, pol, None, samples=ok.reshape(3, 80), time_budget=2, seed=0).verdict == cert.verdict
    with pytest.raises(DataError, match=r"shape \(3, 8, 10\).*needs \(N, 80\) or \(N, 10, 8\)"):
        certify(spec, pol, None, samples=ok.transpose(0, 2, 1), time_budget=2, seed=0)
    with pytest.raises(DataError, match=r"shape \(3, 8, 10\)"):
        recheck_certificate(cert, spec, pol, None, samples=ok.transpose(0, 2, 1))
    assert recheck_certificate(cert, spec, pol, None, samples=ok).ok
