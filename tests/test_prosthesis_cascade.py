"""A fallback recipe with a fallback of its own (`CaseSettings.fallback` nested): the case plays a cascade,
the primary's plan, else the first fallback's, else the second's, each where the predictor says it meets the
spec. Quick models and repairs (about 30 s), scored on the train and validation windows.

* the report nests the inner switch under the fallback, and the cascade is deeper than the single switch;
* the cascade never loses a window the single switch (the same primary and first fallback) keeps safe; the
  plans differ only where the switch's breaks the limit, and there the cascade's mostly meets it (the second
  fallback is played only where the first two fail; a ramp can mix two unsafe plans);
* the guards hold on every window.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.data import window_walk
from sarpdsl.casestudies.prosthesis.scoring import constraint_safe
from sarpdsl.casestudies.prosthesis.settings import GUARD_LAYER_CASE_SETTINGS
from sarpdsl.language.spec import load_spec
from sarpdsl.repairing.guard_layer import action_guard

torch.set_num_threads(1)


def test_cascade_plays_the_second_fallback_only_where_the_first_two_fail() -> None:
    case = "pressure_full"
    policy, predictor, _ = P.train_models("full", 0, quick=True)
    single = GUARD_LAYER_CASE_SETTINGS[case]
    assert single.fallback is not None
    fb = single.fallback
    fb2 = dataclasses.replace(fb, repair=dict(fb.repair) | {"margins": dict(fb.repair["margins"]) | {"pressure_limit": 20.0}})
    cascade = dataclasses.replace(single, fallback=dataclasses.replace(fb, fallback=fb2))
    kw = {"seed": 0, "quick": True, "do_certify": False, "do_replay": False, "do_loop": False, "do_feasibility": False}
    sw, res_sw, _ = P.run_case(case, policy, predictor, settings=single, **kw)
    cs, res_cs, _ = P.run_case(case, policy, predictor, settings=cascade, **kw)
    inner = res_cs["switch"]["fallback"]["switch"]
    assert inner["gate_constraints"] == ["pressure_limit"] and "switch" not in res_sw["switch"]["fallback"]
    assert len(cs) > len(sw)
    spec = load_spec(str(P.spec_path(case, "guarded")))
    s = np.concatenate([window_walk(P.load_walk(split), "full").states for split in ("train", "validation")])
    safe_sw = constraint_safe(spec, sw, predictor, s)["all"]
    safe_cs = constraint_safe(spec, cs, predictor, s)["all"]
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(s, dtype=np.float32))
        a_sw, a_cs = sw(x).numpy(), cs(x).numpy()
    differ = np.abs(a_sw - a_cs).max(axis=1) > 1e-3
    assert not np.any(safe_sw & ~safe_cs)  # no window lost
    assert differ.any() and safe_cs.sum() > safe_sw.sum()  # the second fallback is played somewhere
    # where the plans differ the switch's was unsafe (no window lost, above); the cascade's is safe there unless a
    # ramp mixed two unsafe plans (seed 0: 2 of the 3 windows rescued)
    assert not np.any(safe_sw[differ]) and 2 * safe_cs[differ].sum() > differ.sum(), (differ.sum(), safe_cs[differ].sum())
    assert res_cs["tune"]["switch_usage"]["fallback_pct"] >= res_sw["tune"]["switch_usage"]["fallback_pct"]
    assert bool(action_guard(spec).inside(a_cs).all())
