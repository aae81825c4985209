"""Honest about what is left open: refined UNKNOWN bounds with best_found, volume accounting, cross-checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sarpdsl.certification import certify
from sarpdsl.certification.examples import constraint, toy_layout, toy_spec
from sarpdsl.errors import CertificationError
from sarpdsl.ir import Gather
from sarpdsl.networks.models import mlp

torch.set_num_threads(1)


def _hard_case(gap: float = 2e-6):
    """5-16-16-1 ReLU net on [-1, 1]^5 (exact max 0.2295054, from MILP) with the threshold ``gap`` above it."""
    torch.manual_seed(31)
    policy = mlp(5, [16, 16], 1)
    layout = toy_layout(5, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    lo, hi = -np.ones(5), np.ones(5)
    spec = toy_spec(layout, [constraint("a", a, "<=", 0.2295054 + gap)], lower=lo, upper=hi)
    return spec, policy, lo, hi


def test_unknown_reports_the_refined_proven_bound_and_best_found() -> None:
    spec, policy, lo, hi = _hard_case()
    root = certify(spec, policy, None, time_budget=0.0, backend="crown-ibp").constraints[0]
    assert root.verdict == "UNKNOWN"
    # a node budget (not wall time) stops the input splitting: deterministic, with open and proved leaves
    e = certify(spec, policy, None, time_budget=60, max_nodes=400, milp="never", backend="crown-ibp",
                 split="input").constraints[0]
    assert e.verdict == "UNKNOWN"
    assert e.upper_bound < root.upper_bound - 0.1  # the max over the open leaves, not the root bound
    s = torch.from_numpy(lo + (hi - lo) * np.random.default_rng(0).random((50_000, 5)))
    with torch.no_grad():
        sampled = float(policy.float()(s.float()).max())
    assert e.best_found is not None
    assert sampled - 1e-3 <= e.best_found["value"] <= e.upper_bound  # the gap the user sees
    assert e.upper_bound >= sampled
    st = torch.tensor([e.best_found["state"]], dtype=torch.float64)
    with torch.no_grad():  # best_found is a value of the float32 model at that state
        assert float(policy.float()(st.float())) == pytest.approx(e.best_found["value"], abs=1e-12)
    vf = e.volume_fraction
    assert vf["holds"] > 0.5 and vf["open"] > 0.0 and vf["refuted_at_point"] == 0.0
    assert vf["holds"] + vf["open"] + vf["refuted_at_point"] == pytest.approx(1.0, abs=1e-12)


def test_volume_accounting_for_a_counterexample() -> None:
    """A counterexample proves a violation at one point: its leaf is `refuted_at_point`, not `violated volume`."""
    spec, policy, _, _ = _hard_case(gap=-0.05)
    e = certify(spec, policy, None, time_budget=5, backend="crown-ibp").constraints[0]
    assert e.verdict == "VIOLATED"
    vf = e.volume_fraction
    assert set(vf) == {"holds", "refuted_at_point", "open"}
    assert vf["holds"] + vf["refuted_at_point"] + vf["open"] == pytest.approx(1.0)
    assert e.best_found is not None and e.counterexample is not None
    assert e.best_found["value"] >= e.counterexample["value"] > e.threshold


class _Tampering:
    """Executor that runs the chunks, then corrupts their results (to test certify's cross-checks)."""

    def __init__(self, edit) -> None:
        self.edit = edit

    def map(self, fn, items):
        out = [fn(it) for it in items]
        for res in out:
            for r in res:
                self.edit(r)
        return out


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda r: setattr(r, "holds", 0.5), "proved|cover"),  # HOLDS without the whole volume proved
        (lambda r: setattr(r, "upper", 0.01), "inconsistency"),  # HOLDS with a bound above threshold - margin
    ],
)
def test_certify_raises_on_inconsistent_holds_instead_of_clamping(edit, match) -> None:
    torch.manual_seed(0)
    policy = mlp(2, [4], 1)
    layout = toy_layout(2, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    spec = toy_spec(layout, [constraint("a", a, "<=", 100.0)], lower=-np.ones(2), upper=np.ones(2))
    assert certify(spec, policy, None, time_budget=2, backend="crown-ibp").verdict == "HOLDS"
    with pytest.raises(CertificationError, match=match):
        certify(spec, policy, None, time_budget=2, backend="crown-ibp", executor=_Tampering(edit))


def test_timed_out_milp_still_gives_a_proven_bound() -> None:
    """A MILP stopped before any incumbent reports HiGHS's dual bound (max(cutoff, -dual) with a cutoff), not inf."""
    from sarpdsl.certification.backend import make_backend, preactivation_bounds
    from sarpdsl.certification.compiler import compile_constraints
    from sarpdsl.certification.milp import milp_max_rows

    torch.manual_seed(3)
    policy = mlp(4, [24, 24, 24], 1)
    layout = toy_layout(4, 1)
    a = Gather(np.array([layout.action_offset]), "a")
    net = compile_constraints(layout, policy, None, [constraint("a", a, "<=", 0.0)])
    lo, hi = -0.3 * np.ones(4), 0.3 * np.ones(4)
    pre = [(p[0][0], p[1][0]) for p in preactivation_bounds(net, lo[None], hi[None])]
    s = torch.from_numpy(lo + (hi - lo) * np.random.default_rng(3).random((50_000, 4)))
    with torch.no_grad():
        sampled = float(net.raw(s).max())
    crown = float(make_backend("crown").upper(net, lo[None], hi[None])[0, 0])
    for cut in (None, np.array([sampled + 1e-3])):
        res = milp_max_rows(net, np.arange(1), lo, hi, pre, time_limit=2.0, cutoff=cut)
        assert res.upper[0] >= sampled  # sound (exact maximum 0.0421 from a 9 s MILP)
        if not res.exact:
            assert np.isfinite(res.upper[0]) and res.upper[0] < crown  # refined, not the root bound
