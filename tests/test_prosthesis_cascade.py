"""A fallback recipe with a fallback of its own (`CaseSettings.fallback` nested): the case plays a cascade,
the primary's plan, else the first fallback's, else the second's, each where the predictor says it meets the
spec. Quick models and repairs (about 30 s), scored on the train and validation walks and time- and
force-warped copies of them.

* the report nests the inner switch under the fallback, and the cascade is deeper than the single switch;
* the cascade never loses a window the single switch (the same primary and first fallback) keeps safe; where
  the plans differ, mostly the switch's breaks the limit and the cascade's meets it (the second fallback is
  played only where the first two fail; on a ramp the gates mix plans near their thresholds);
* the guards hold on every window.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.data import warp_walk, window_walk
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
    walks = [P.load_walk("train"), P.load_walk("validation")]
    walks += [warp_walk(w, speed, force) for w in walks[:2] for speed, force in ((0.8, 1.0), (1.2, 1.0), (1.0, 1.1))]
    s = np.concatenate([window_walk(w, "full").states for w in walks])  # 7442 windows: many where the plans differ
    safe_sw = constraint_safe(spec, sw, predictor, s)["all"]
    safe_cs = constraint_safe(spec, cs, predictor, s)["all"]
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(s, dtype=np.float32))
        a_sw, a_cs = sw(x).numpy(), cs(x).numpy()
    differ = np.abs(a_sw - a_cs).max(axis=1) > 1e-3
    assert not np.any(safe_sw & ~safe_cs)  # no window lost
    assert differ.any() and safe_cs.sum() > safe_sw.sum()  # the second fallback is played somewhere
    # where the plans differ, mostly the switch's breaks the limit and the cascade's meets it (seed 0: 18 of 24; the
    # rest are ramps, which mix two plans near the gate's threshold)
    rescued = differ & safe_cs & ~safe_sw
    assert 2 * rescued.sum() > differ.sum(), (differ.sum(), rescued.sum())
    assert res_cs["tune"]["switch_usage"]["fallback_pct"] >= res_sw["tune"]["switch_usage"]["fallback_pct"]
    assert bool(action_guard(spec).inside(a_cs).all())
