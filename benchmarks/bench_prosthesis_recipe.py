"""Issue 10, recipe part: guard-layer pressure recipes scored on the *tuning part* only, with a diagnosis.

Runs `prosthesis.run_case` (guard-layer variant; one repair per case, no loop, certification or
replay, to keep each candidate cheap) for candidate recipes and writes only numbers on the tuning
part: the train split and the first half of validation (`data.split_tune_heldout`). `run_case`
also scores the held-out half internally; this script neither prints nor writes those numbers.

Per run it records the tuning-half E, E_witnessed, witnessed share, guard and jaggedness shares
(`signals`), and a diagnosis of the unsafe-before *witnessed* tuning windows that stay unsafe:
how far their predicted force is above the limit, whether the repaired policy's own plan (before
the guard layer) leaves the guards there (the layer's clips then saturate and pass no gradient),
and the same share over all tuning windows and the repair set. Writes
``benchmarks/results/bench_prosthesis_recipe.json`` (wall + CPU seconds and machine load per run).

    python benchmarks/bench_prosthesis_recipe.py --seeds 0 --cases pressure_full --configs layer pre_guard
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.data import split_tune_heldout, window_walk
from sarpdsl.casestudies.prosthesis.scoring import constraint_safe, witness_search
from sarpdsl.casestudies.prosthesis.settings import DEFAULT_SETTINGS, GUARD_LAYER_FIRST_SETTINGS, SPEED_WARPS, CaseSettings
from sarpdsl.casestudies.prosthesis.settings import GUARD_LAYER_THIRD_SETTINGS as THIRD
from sarpdsl.language.spec import load_spec
from sarpdsl.repairing.guard_layer import action_guard

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_prosthesis_tuning import _digest, merged_runs, seed_case_models, tuning_parser, write_runs  # noqa: E402  (the sibling script's helpers)

OUT = ROOT / "benchmarks" / "results" / "bench_prosthesis_recipe.json"


def _candidates(case: str) -> dict[str, CaseSettings]:
    base = GUARD_LAYER_FIRST_SETTINGS[case]  # the first guard-layer recipe (bench_demo.json before the third pass)
    rep = dict(base.repair)

    def with_(**kw: Any) -> CaseSettings:
        return dataclasses.replace(base, repair=rep | kw)

    return {
        "layer": base,
        "pre_guard": with_(pre_guard_weight=1.0),
        "rate_excess": with_(rate_excess_weight=1.0, rate_excess_floor=4.5),
        "pre_guard_rate_excess": with_(pre_guard_weight=1.0, rate_excess_weight=1.0, rate_excess_floor=4.5),
        "m8": with_(margins=dict(rep["margins"]) | {"pressure_limit": 8.0}),
        "m8_rate_excess": with_(margins=dict(rep["margins"]) | {"pressure_limit": 8.0}, rate_excess_weight=1.0,
                                rate_excess_floor=4.5),
        # no post-layer pull of the steps towards 5 deg (ankle_rate margin 0: the layer keeps <= 8);
        # jaggedness controlled by the rate-excess term alone, weaker than the pressure penalty
        "re01": with_(margins=dict(rep["margins"]) | {"ankle_rate": 0.0}, rate_excess_weight=0.1, rate_excess_floor=4.5),
        "re03": with_(margins=dict(rep["margins"]) | {"ankle_rate": 0.0}, rate_excess_weight=0.3, rate_excess_floor=4.5),
        "re1": with_(margins=dict(rep["margins"]) | {"ankle_rate": 0.0}, rate_excess_weight=1.0, rate_excess_floor=4.5),
        "re01_eps18": dataclasses.replace(
            with_(margins=dict(rep["margins"]) | {"ankle_rate": 0.0}, rate_excess_weight=0.1, rate_excess_floor=4.5),
            augment_eps_scale=1.5 * base.augment_eps_scale),
        "re01_m8": with_(margins=dict(rep["margins"]) | {"ankle_rate": 0.0, "pressure_limit": 8.0},
                         rate_excess_weight=0.1, rate_excess_floor=4.5),
        # the layer enforces the guards at their repair margins (-18..68 deg, steps <= 5 deg)
        "guard_margin": with_(guard_margin=True),
        "guard_margin_pre_guard": with_(guard_margin=True, pre_guard_weight=1.0),
        "pre_guard_rate_excess_m8": with_(pre_guard_weight=1.0, rate_excess_weight=1.0, rate_excess_floor=4.5,
                                          margins=dict(rep["margins"]) | {"pressure_limit": 8.0}),
        "pre_guard_rate_excess_notgt": dataclasses.replace(
            with_(pre_guard_weight=1.0, rate_excess_weight=1.0, rate_excess_floor=4.5), witness_targets=False),
        "pre_guard_rate_excess_eps18": dataclasses.replace(
            with_(pre_guard_weight=1.0, rate_excess_weight=1.0, rate_excess_floor=4.5),
            augment_eps_scale=1.5 * base.augment_eps_scale),
    } | _fourth_pass(case) | _fifth_pass(case) | _sixth_pass(case) | _seventh_pass(case) | _eighth_pass(case) \
        | _ninth_pass(case) | _tenth_pass(case) | _eleventh_pass(case) | _twelfth_pass(case)


def _fourth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, fourth pass (base: ``re01``, the third-pass default): witness targets searched first
    with steps <= 4.5 deg (ankle_rate aim 3.5 under the 8 deg guard) and / or with a pressure aim
    (room to spare below 50), the plain witness where none is found; ``sw45_gm*``: smooth by
    construction, the layer at the guard margins (steps <= 5 deg, -18..68 deg) with targets inside them."""
    third = THIRD[case]
    margins = dict(third.repair["margins"])
    smooth, inside = (("ankle_rate", 3.5),), (("ankle_rate", 3.5), ("pressure_limit", 3.0), ("ankle_range", 2.0))

    def with_(aims: tuple[tuple[str, float], ...], repair: dict[str, Any] | None = None, **kw: Any) -> CaseSettings:
        return dataclasses.replace(third, repair=dict(third.repair) | (repair or {}), target_aims=aims, **kw)

    def gm(aims: tuple[tuple[str, float], ...] = inside, repair: dict[str, Any] | None = None, **kw: Any) -> CaseSettings:
        extra = dict(repair or {})
        layer = {"guard_margin": True, "margins": margins | {"ankle_rate": 3.0} | extra.pop("margins", {})}
        return with_(aims, layer | extra, **kw)

    return {
        "sw45": with_(smooth),
        "sw45_p3": with_((*smooth, ("pressure_limit", 3.0))),
        "p3": with_((("pressure_limit", 3.0),)),
        "sw45_p5_eps4": with_((*smooth, ("pressure_limit", 5.0)), augment_eps_scale=4.0),
        "sw45_p5_noaug": with_((*smooth, ("pressure_limit", 5.0)), {"augment": "none"}),
        "sw45_p3_re1": with_((*smooth, ("pressure_limit", 3.0)), {"rate_excess_weight": 1.0}),
        "sw45_gm": gm(),
        "sw45_gm_eps4": gm(augment_eps_scale=4.0),
        "sw45_gm_m3": gm(repair={"margins": {"pressure_limit": 3.0}}),
        "sw45_gm_req": gm(aims_required=True),
        "sw45_gm_pg": gm(repair={"pre_guard_weight": 1.0}),
        "sw45_gm_p5": gm((("ankle_rate", 3.5), ("pressure_limit", 5.0), ("ankle_range", 2.0))),
        "sw45_gm_re0": gm(repair={"rate_excess_weight": 0.0}),
        "sw45_gm_big": gm(target_search=(("restarts", 16), ("steps", 400))),
    }


def _fifth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, fifth pass (base: the fourth-pass default ``sw45_gm`` for pressure_full, ``re01`` for
    pressure_partial): the repair optimiser (lr, mu_max, outer iterations; ``sw45_gm`` leaves 11-55
    repair states violating in-sample), and repair states from time-stretched (speed 0.9 / 1.1) and
    force-scaled (0.9 / 1.1) copies of the train walk; after the choice (``sw45_gm_warp``), a wider
    pressure margin, no smoothness term and a narrower PGD box on top of it."""
    gm = _fourth_pass(case)["sw45_gm"]

    def with_(st: CaseSettings, repair: dict[str, Any] | None = None, **kw: Any) -> CaseSettings:
        return dataclasses.replace(st, repair=dict(st.repair) | (repair or {}), **kw)

    speed, force = SPEED_WARPS, ((1.0, 0.9), (1.0, 1.1))
    m8 = {"margins": dict(gm.repair["margins"]) | {"pressure_limit": 8.0}}
    return {
        "sw45_gm_lr3": with_(gm, {"lr": 3e-4}),
        "sw45_gm_lr1": with_(gm, {"lr": 1e-3}),
        "sw45_gm_mu5": with_(gm, {"mu_max": 1e5}),
        "sw45_gm_o60": with_(gm, {"outer_iterations": 60}),
        "sw45_gm_warp": with_(gm, warps=speed),
        "sw45_gm_warpf": with_(gm, warps=force),
        "sw45_gm_warp4": with_(gm, warps=speed + force),
        "re01_warp": with_(THIRD[case], warps=speed),
        # a wider pressure margin (generalisation room), with targets 3 or 5 force units below the limit
        "sw45_gm_warp_m8": with_(gm, m8, warps=speed),
        "sw45_gm_warp_m8p5": with_(gm, m8, warps=speed,
                                   target_aims=(("ankle_rate", 3.5), ("pressure_limit", 5.0), ("ankle_range", 2.0))),
        # no smoothness term (the layer bounds the steps anyway); a PGD box half as wide
        "sw45_gm_warp_s0": with_(gm, {"smooth_weight": 0.0}, warps=speed),
        "sw45_gm_warp_eps6": with_(gm, warps=speed, augment_eps_scale=6.0),
    }


def _sixth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, sixth pass: back to the layer at the spec's 8 deg guard (``re01``), with targets inside the
    5 deg margins where they exist and the speed warps, and a stronger rate-excess term whose allowance
    reads each targeted state's *target* plan (``rate_excess_target``): steps above 4.5 deg only where the
    plan repair aims at has them, i.e. where no smooth witness was found."""
    inside = (("ankle_rate", 3.5), ("pressure_limit", 3.0), ("ankle_range", 2.0))

    def ta(weight: float) -> CaseSettings:
        return dataclasses.replace(THIRD[case], repair=dict(THIRD[case].repair) | {
            "rate_excess_weight": weight, "rate_excess_target": True}, target_aims=inside, warps=SPEED_WARPS)

    warp = _fifth_pass(case)["sw45_gm_warp"]
    # the layer at the spec's ankle range (range margin 0) and still steps <= 5 deg: the range margin cost
    # 4 of the 81 smooth witnesses on seed 0's tuning half
    r0 = dataclasses.replace(warp, repair=dict(warp.repair) | {"margins": dict(warp.repair["margins"]) | {"ankle_range": 0.0}},
                             target_aims=(("ankle_rate", 3.5), ("pressure_limit", 3.0)))
    return {"sw45_ta": ta(1.0), "sw45_ta03": ta(0.3), "sw45_gm_warp_r0": r0}


def _seventh_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, seventh pass (base: ``sw45_gm_warp_r0``, the sixth-pass default): the layer's step limit
    becomes state-dependent, 5 deg unless the policy's allowance output raises it, up to the spec's 8 deg
    (``guard_rate_floor`` 5, ankle_rate margin 0): the 5 deg layer's ceiling without an 8 deg layer's
    jaggedness everywhere. ``sw45_ar_w`` / ``sw45_ar_wm`` also supervise the allowance from the targets
    (``guard_rate_weight`` 1): raised where the target plan steps beyond 5 deg, else held at the floor."""
    r0 = _sixth_pass(case)["sw45_gm_warp_r0"]
    ar = dataclasses.replace(r0, repair=dict(r0.repair) | {
        "margins": dict(r0.repair["margins"]) | {"ankle_rate": 0.0}, "guard_rate_floor": 5.0})
    # sw45_ar_w's stored run (commit 02a9ab3) had the supervision unscaled; since then guard_rate_weight is
    # scaled by mu, so a re-run of sw45_ar_w is the same as sw45_ar_wm
    # the runs stored for these candidates supervised the nominal states only (guard_rate_perturbed False)
    nominal = {"guard_rate_perturbed": False}
    w = dataclasses.replace(ar, repair=dict(ar.repair) | {"guard_rate_weight": 1.0} | nominal)
    # pressure_partial's re01 (the 8 deg layer) with the supervised adaptive limit and targets inside 5 deg
    re = dataclasses.replace(THIRD[case], repair=dict(THIRD[case].repair) | {"guard_rate_floor": 5.0, "guard_rate_weight": 1.0}
                             | nominal,
                             target_aims=(("ankle_rate", 3.5), ("pressure_limit", 3.0)))
    w10 = dataclasses.replace(ar, repair=dict(ar.repair) | {"guard_rate_weight": 10.0} | nominal)
    # the supervision at the PGD copies too: 43 % of the unsafe train states ended jagged with nominal-only
    # supervision, though only 4-5 % of them have no <= 5 deg witness
    wmp = dataclasses.replace(ar, repair=dict(ar.repair) | {"guard_rate_weight": 1.0})
    wmp10 = dataclasses.replace(ar, repair=dict(ar.repair) | {"guard_rate_weight": 10.0})
    wmp100 = dataclasses.replace(ar, repair=dict(ar.repair) | {"guard_rate_weight": 100.0})
    # the allowance starts at -1 deg, below its ReLU's kink: only the supervision can lift it
    dead10 = dataclasses.replace(wmp10, repair=dict(wmp10.repair) | {"guard_rate_init": -1.0})
    # targets searched first at steps <= 5 deg without a pressure aim: fewer of them step beyond the floor
    wa5 = dataclasses.replace(w, target_aims=(("ankle_rate", 3.0),))
    w45 = dataclasses.replace(w, repair=dict(w.repair) | {"guard_rate_floor": 4.5})
    # pressure_partial's re01 with a wider pressure margin or PGD box (more room on new walks)
    third = THIRD[case]
    def margin(m: float) -> CaseSettings:
        return dataclasses.replace(third, repair=dict(third.repair) | {
            "margins": dict(third.repair["margins"]) | {"pressure_limit": m}})

    m5, m8 = margin(5.0), margin(8.0)
    eps9 = dataclasses.replace(third, augment_eps_scale=9.0)
    # a stronger search for the repair targets (the smooth witnesses): 24 x 400 found 86 instead of 81 smooth
    # witnesses at seed 0's unsafe tuning windows (a one-off probe)
    ts24 = dataclasses.replace(r0, target_search=(("restarts", 24), ("steps", 400)))
    ts12 = dataclasses.replace(r0, target_search=(("restarts", 12), ("steps", 300)))
    return {"sw45_gm_warp_r0_ts24": ts24, "sw45_gm_warp_r0_ts12": ts12, "sw45_ar": ar, "sw45_ar_w": w,
            "sw45_ar_wm": w, "sw45_ar_wm10": w10, "sw45_ar45_wm": w45, "sw45_ar_wm_a5": wa5, "re01_ar_wm": re,
            "sw45_ar_wmp": wmp, "sw45_ar_wmp10": wmp10, "sw45_ar_wmp100": wmp100, "sw45_ar_dead10": dead10,
            "re01_m5": m5, "re01_eps9": eps9, "re01_m8": m8}


def _eighth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, eighth pass: a predictor switch (`sarpdsl.certification.switch`) between the sixth-pass default
    (``sw45_gm_warp_r0``: the 5 deg layer) as the primary and an 8 deg repair as the fallback. The switch plays
    the primary's plan unless the predictor says it breaks the pressure limit, then the fallback's if the
    predictor says that one meets it: steps above 5 deg only where the smooth plan fails and the other one
    does not. ``r0_sw_p3``: the fallback is ``sw45_p3`` (the fixed 8 deg layer with targets inside 4.5 deg);
    ``r0_sw_wmp100``: ``sw45_ar_wmp100`` (the adaptive layer, allowance supervised at 100 x mu)."""
    r0 = _sixth_pass(case)["sw45_gm_warp_r0"]
    fb = {"p3": _fourth_pass(case)["sw45_p3"], "wmp100": _seventh_pass(case)["sw45_ar_wmp100"]}
    return {f"r0_sw_{k}": dataclasses.replace(r0, fallback=v, switch_ramp=0.1) for k, v in fb.items()}


def _ninth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, ninth pass: the eighth-pass default (``r0_sw_p3``) with ``switch_loop``: the fallback is repaired
    first and the primary's repair-certify loop certifies and replays the switch, so the switch's counterexamples
    join the primary's repair set. Meaningful only with ``--loop``."""
    return {"r0_sw_p3_loop": dataclasses.replace(_eighth_pass(case)["r0_sw_p3"], switch_loop=True)}


def _tenth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, tenth pass: a cascade. The eighth-pass default (``r0_sw_p3``) whose fallback has a fallback of its
    own, ``sw45_p3`` with pressure margin 8 and witness targets 5 below the limit: where the predictor says both the
    primary's and the first fallback's plans break the limit, the second fallback's plan is played if it meets it.
    (At the tuning half's witnessed windows the two plans fail, most are near misses: the first fallback's
    predicted maximum force is 50.0-50.6 at 7 of the 11 on seeds 0 and 1.)"""
    sw = _eighth_pass(case)["r0_sw_p3"]
    assert sw.fallback is not None
    fb = sw.fallback
    fb2 = dataclasses.replace(fb, repair=dict(fb.repair) | {"margins": dict(fb.repair["margins"]) | {"pressure_limit": 8.0}},
                              target_aims=(("ankle_rate", 3.5), ("pressure_limit", 5.0)))
    return {"r0_sw_p3_m8": dataclasses.replace(sw, fallback=dataclasses.replace(fb, fallback=fb2, switch_ramp=sw.switch_ramp)),
            # the fallback repaired on the speed warps too (the primary has had them since the fifth pass)
            "r0_sw_p3w": dataclasses.replace(sw, fallback=dataclasses.replace(fb, warps=SPEED_WARPS))}


def _eleventh_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, eleventh pass: the default switch with a third plan candidate and no extra training, the blend
    ``guard(a_P + 1.5 (a_F - a_P))`` (one and a half steps from the primary's plan towards the fallback's), played
    where the predictor says the switch's plan breaks the limit and the blend's meets it (``blend_weight``). A probe
    on the tuning half (blends 1.25-3 and steps past the fallback away from the original) rescued 4 of seed 0's 6
    witnessed failures and 0 of seed 1's 6 with this one."""
    return {"r0_sw_p3_b15": dataclasses.replace(DEFAULT_SETTINGS[case], blend_weight=1.5)}


def _twelfth_pass(case: str) -> dict[str, CaseSettings]:
    """Issue 10, twelfth pass: a predictor switch for pressure_partial, whose recipe (``re01``) has had none. The
    primary is ``re01``; the fallback is ``re01`` with pressure margin 8 and witness targets searched 5 below the limit
    (``p_sw_m8``: room for the near misses on new windows), or ``re01`` on the speed warps (``p_sw_w``: more gait)."""
    third = THIRD[case]
    margins = dict(third.repair["margins"]) | {"pressure_limit": 8.0}
    m8 = dataclasses.replace(third, repair=dict(third.repair) | {"margins": margins}, target_aims=(("pressure_limit", 5.0),))
    return {"p_sw_m8": dataclasses.replace(third, fallback=m8, switch_ramp=0.1),
            "p_sw_w": dataclasses.replace(third, fallback=dataclasses.replace(third, warps=SPEED_WARPS), switch_ramp=0.1)}


def run_candidate(case: str, policy: torch.nn.Sequential, predictor: torch.nn.Module, seed: int, st: CaseSettings,
                  train_walk: Any, validation_walk: Any,
                  loop: bool = False) -> tuple[torch.nn.Sequential, dict[str, Any], dict[str, Any]]:
    """One repair of ``case`` with recipe ``st`` (guarded variant; no certification; the repair-certify loop with
    closed-loop replay feedback only with ``loop``, as the demo runs it):
    -> (repaired policy, `run_case`'s result, wall / CPU seconds and machine load)."""
    t0, c0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()
    repaired, res, _ = P.run_case(case, policy, predictor, seed=seed, variant="guarded", settings=st,
                                  train_walk=train_walk, validation_walk=validation_walk, do_certify=False,
                                  do_replay=loop, do_loop=loop)
    cost = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "load_before": list(load0),
            "load_after": list(os.getloadavg())}
    return repaired, res, cost


def _diagnose(case: str, st: CaseSettings, policy: torch.nn.Sequential, predictor: torch.nn.Module,
              repaired: torch.nn.Sequential, seed: int) -> dict[str, Any]:
    """Why do unsafe-before witnessed tuning windows stay unsafe? (tuning half and repair set only)."""
    spec = load_spec(str(P.spec_path(case, "guarded")))
    obs = P.CASE_OBSERVATION[case]
    va = window_walk(P.load_walk("validation"), obs)
    tune, _ = split_tune_heldout(va)
    tr = window_walk(P.load_walk("train"), obs)
    guard = action_guard(spec, float(st.repair.get("guard_slack", 1e-3)))
    head = repaired[: len(policy)]
    out: dict[str, Any] = {}
    for name, w in (("tune", tune), ("train", tr)):
        s = torch.from_numpy(np.ascontiguousarray(w.states, dtype=np.float32))
        with torch.no_grad():
            pre = head(s).numpy()[:, : spec.layout.action.size]  # without any step-allowance outputs
            post = repaired(s).numpy()
        outside = ~guard.inside(pre, spec=False)
        pre_rate = np.abs(np.diff(pre, axis=1)).max(axis=1)
        post_rate = np.abs(np.diff(post, axis=1)).max(axis=1)
        d: dict[str, Any] = {"n": len(w), "pre_layer_outside_guards_pct": 100.0 * float(outside.mean()),
                             "pre_layer_max_rate_median": float(np.median(pre_rate)),
                             "pre_layer_max_rate_p90": float(np.percentile(pre_rate, 90)),
                             "post_rate_at_limit_pct": 100.0 * float(np.mean(post_rate > 7.9))}
        if name == "tune":
            before = constraint_safe(spec, policy, predictor, w.states)["all"]
            after = constraint_safe(spec, repaired, predictor, w.states)["all"]
            unsafe = ~before
            wit = np.zeros(len(w), dtype=bool)
            if unsafe.any():
                wit[unsafe], _, _ = witness_search(spec, predictor, w.states[unsafe], w.actions[unsafe], policy, seed, False)
            fail = unsafe & wit & ~after
            with torch.no_grad():
                z = predictor(torch.cat([s, torch.from_numpy(post)], dim=1)).numpy().reshape(len(w), 30, 8)[:, :, 4:]
            fmax = z.max(axis=(1, 2))
            d |= {"unsafe_before": int(unsafe.sum()), "witnessed": int((unsafe & wit).sum()),
                  "witnessed_still_unsafe": int(fail.sum()),
                  "still_unsafe_force_excess": sorted(float(x) for x in (fmax[fail] - 50.0)),
                  "still_unsafe_pre_outside_pct": 100.0 * float(outside[fail].mean()) if fail.any() else None,
                  "fixed_pre_outside_pct": (100.0 * float(outside[unsafe & wit & after].mean())
                                            if (unsafe & wit & after).any() else None),
                  "still_unsafe_post_rate_at_limit_pct": (100.0 * float(np.mean(post_rate[fail] > 7.9))
                                                          if fail.any() else None),
                  "newly_unsafe": int((before & ~after).sum())}
        out[name] = d
    return out


def main() -> int:
    ap = tuning_parser(__doc__)
    ap.add_argument("--no-diagnose", action="store_true")
    ap.add_argument("--loop", action="store_true", help="run the repair-certify loop with replay feedback, as the demo does")
    args = ap.parse_args()
    if any(not c.startswith("pressure") for c in args.cases):  # the candidates vary the pressure cases' margins
        ap.error(f"the recipe candidates are for the pressure cases only, got --cases {' '.join(args.cases)}")
    tw, vw = P.load_walk("train"), P.load_walk("validation")
    for seed, case, policy, predictor in seed_case_models(args):
        cands = _candidates(case)
        for name in args.configs or list(cands):
            st = cands[name]
            repaired, res, cost = run_candidate(case, policy, predictor, seed, st, tw, vw, loop=args.loop)
            lp = res.get("loop") or {}
            row = {"seed": seed, "case": case, "config": name + ("+loop" if args.loop else ""), "settings": st.to_json(),
                   "loop": {k: lp.get(k) for k in ("rounds", "certified", "stop_reason", "certifies", "final_repair_set")}
                   if args.loop else None,
                   "train": _digest(res["train"]), "tune": _digest(res["tune"]),
                   "repair": {k: res["repair"][k] for k in ("safe_on_repair_set", "stop_reason", "outer_iterations",
                                                           "violations_before", "violations_after", "per_constraint")},
                   "repair_history_last": res["repair"]["history"][-1] if res["repair"]["history"] else None} | cost
            wall, cpu = cost["wall_s"], cost["cpu_s"]
            if not args.no_diagnose and st.fallback is None:  # the diagnosis reads one guard layer's policy
                row["diagnosis"] = _diagnose(case, st, policy, predictor, repaired, seed)
            runs = merged_runs(OUT, row)
            t, g = row["tune"], row["tune"]["signals"]["repaired"]
            dg = row.get("diagnosis", {}).get("tune", {})
            print(f"seed {seed} {case:16s} {row['config']:28s} tune E {t['E']:.1f} E_w {t['E_witnessed']} "
                  f"wit {t['witnessed_pct']} inside {g['pct_windows_inside_guards']:.1f}% "
                  f"rate>5 {g['pct_windows_plan_rate_gt_5']:.1f}% "
                  f"(orig {row['tune']['signals']['original']['pct_windows_plan_rate_gt_5']:.1f}%) "
                  f"pre-outside {dg.get('pre_layer_outside_guards_pct')} still-unsafe {dg.get('witnessed_still_unsafe')} "
                  f"train viol {row['repair']['violations_after']} wall {wall:.0f}s cpu {cpu:.0f}s", flush=True)
            write_runs(OUT, "bench_prosthesis_recipe",
                       "guard-layer prosthesis recipes scored on the tuning part only (train + first half of "
                       "validation), with a diagnosis of the witnessed windows that stay unsafe", runs, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
