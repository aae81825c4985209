"""The prosthesis cases (spec files, observation, titles) and how each one is repaired and certified.

Kept apart from the pipeline so that the settings (the result of the generalisation study in
``benchmarks/bench_repair_generalization.py``) can be tuned on their own.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from sarpdsl.casestudies.prosthesis.data import Observation
from sarpdsl.errors import DataError

__all__ = ["CaseSettings", "DEFAULT_SETTINGS", "PAPER_SETTINGS", "PAPER_CASE_SETTINGS", "GUARDED_CASE_SETTINGS",
           "VARIANTS", "DEFAULT_VARIANT", "VARIANT_SETTINGS", "QUICK_REPAIR", "CASES", "CASE_OBSERVATION",
           "CASE_TITLES", "GUARD_LAYER_CASE_SETTINGS", "GUARD_LAYER_FIRST_SETTINGS", "GUARD_LAYER_THIRD_SETTINGS",
           "GUARD_LAYER_FOURTH_SETTINGS", "GUARD_LAYER_FIFTH_SETTINGS", "GUARD_LAYER_SIXTH_SETTINGS",
           "GUARD_LAYER_BLEND_SETTINGS", "SPEED_WARPS",
           "GUARD_LAYER_SLACK", "VARIANT_TEXT",
           "SPEC_FILES", "GUARDED_SPEC_FILES", "VARIANT_SPEC_FILES", "PAPER_E", "CERTIFY_SAMPLES",
           "CERTIFY_TIME", "QUICK_CERTIFY_SAMPLES", "QUICK_CERTIFY_TIME", "GUARD_ANKLE_RANGE", "GUARD_ANKLE_RATE",
           "LOOP_ROUNDS", "LOOP_CERTIFY_SAMPLES", "LOOP_CERTIFY_TIME", "LOOP_TIME", "LOOP_REPLAY_STATES", "QUICK_LOOP",
           "LOOP_WARM_OUTER", "loop_settings", "DEMO_WORKERS",
           "FEASIBILITY_OPTIONS", "FEASIBILITY_QUICK",
           "check_variant", "spec_path"]


@dataclass(frozen=True)
class CaseSettings:
    """How the demo repairs one case (keyword arguments of `sarpdsl.repairing.sarp.repair` and the repair set).

    ``repair``: options passed to `sarpdsl.repairing.sarp.repair` (margin, per-constraint
    ``margins``, augment, epochs, ...); ``augment_eps_scale``: the ± eps box for ``augment`` is
    this multiple of the estimated per-channel sensor noise; ``warps``: (speed, force_scale)
    variations of the train walk (`warp_walk`) added to the repair set, so that repair sees more
    than one stretch of gait; ``witness_targets``: at repair states where the original plan is
    unsafe, pull the policy towards the feasibility witness instead of the original plan;
    ``drop_unwitnessed``: leave out of the repair set the unsafe states where the feasibility
    search found no admissible safe plan (no policy is known to be safe there; repairing them only
    drags the policy out of the guards); ``target_aims`` ((constraint, aim) pairs, in each
    constraint's unit): the witness targets are searched first with these aims (`sarpdsl.feasibility`'s
    ``aims``; ``("ankle_rate", 3.5)``: plans with steps <= 4.5 deg under the 8 deg guard), and
    states where that search finds none fall back to a plain witness (``aims_required``: no fallback,
    those states count as unwitnessed, e.g. when the guard layer itself enforces the aims;
    ``target_search``: (option, value) pairs overriding `FEASIBILITY_OPTIONS` for that search). The
    witnesses behind ``E_witnessed`` are always the plain ones. ``tune_repair_frac`` (0..1): this
    share of the validation walk's tuning half (its first rows, `data.head_walk`) joins the repair set
    as a second stretch of gait, with the same warps; the held-out half never does.
    ``fallback``: a second recipe; the case is then repaired twice (this recipe gives the *primary*,
    ``fallback`` the fallback policy, each inside its own repair-certify loop) and the case's policy is
    their predictor switch (`sarpdsl.certification.switch.predictor_switch`): the primary's plan unless the
    predictor says it breaks the spec, then the fallback's if the predictor says that one meets it;
    ``switch_ramp`` / ``switch_margin`` are the switch's ``ramp`` and ``gate_margin``; a fallback recipe with a
    fallback of its own makes a cascade (the fallback policy is that recipe's switch). ``switch_loop``: the
    fallback is repaired first, and the primary's repair-certify loop certifies and replays the switch
    built from each round's primary (`repair_until_certified(compose=...)`), so the counterexamples of
    the policy that runs go back into the primary's repair set. ``blend_weight`` (w > 0, with a fallback):
    one more plan candidate without training, the blend ``guard(a_P + w (a_F - a_P))``
    (`sarpdsl.certification.switch.plan_blend`; w > 1 steps past the fallback's plan, away from the
    primary's), played where the predictor says the switch's plan breaks the spec and the blend's meets it
    (the case's policy is then ``predictor_switch(switch, blend)``); 0: none.
    """

    repair: dict[str, Any]
    augment_eps_scale: float = 0.0
    warps: tuple[tuple[float, float], ...] = ()
    witness_targets: bool = False
    drop_unwitnessed: bool = False
    target_aims: tuple[tuple[str, float], ...] = ()
    aims_required: bool = False
    target_search: tuple[tuple[str, Any], ...] = ()
    tune_repair_frac: float = 0.0
    fallback: CaseSettings | None = None
    switch_ramp: float = 0.1
    switch_margin: float = 0.0
    switch_loop: bool = False
    blend_weight: float = 0.0

    def to_json(self) -> dict[str, Any]:
        out = {"repair": dict(self.repair), "augment_eps_scale": self.augment_eps_scale, "warps": [list(w) for w in self.warps]}
        if self.witness_targets:  # only when set, so that older checkpoint names stay valid
            out["witness_targets"] = True
        if self.drop_unwitnessed:
            out["drop_unwitnessed"] = True
        if self.target_aims:
            out["target_aims"] = dict(self.target_aims)
        if self.aims_required:
            out["aims_required"] = True
        if self.target_search:
            out["target_search"] = dict(self.target_search)
        if self.tune_repair_frac:
            out["tune_repair_frac"] = self.tune_repair_frac
        if self.fallback is not None:
            out["fallback"] = self.fallback.to_json()
            out["switch"] = {"ramp": self.switch_ramp, "gate_margin": self.switch_margin,
                             **({"loop": True} if self.switch_loop else {}),
                             **({"blend_weight": self.blend_weight} if self.blend_weight else {})}
        return out


# How the recipes were chosen, honestly. The *paper* recipe below (lr, margins, PGD boxes, warps)
# came from benchmarks/bench_repair_generalization.py, which compared candidates by their E on the
# whole validation split for seeds 0-2 (checked on seeds 3, 4). Validation numbers of that recipe
# are therefore in-sample. The *guarded* recipe was chosen on the tuning part only: the train
# split and the first half of validation (`data.split_tune_heldout`); the second half of
# validation was not looked at until the recipe was fixed, and is reported separately
# (`cases.<case>.heldout`).
#
# Paper recipe, as measured then:
# * lr 1e-4 instead of the spec default 1e-3, which overshoots on these policies: after the first
#   outer iteration (mu = 5) the action-rate policy (seed 0) had 293 violating train windows
#   (111 before) and a mean squared action change of 436 deg^2; at 1e-4: 71 and 4;
# * a safety margin in the constraint's units (pressure: 5 or 3 of 50; action rate: 2 of 5 deg)
#   and PGD worst cases inside ± eps_scale x the estimated sensor noise around every repair state
#   (a robustness box far wider than the noise: 12 x noise is ± 0.2-0.6 z-units on the limbs and
#   ± 4-8 force units);
# * action rate also repairs time-stretched copies of the train walk (speed 0.9 and 1.1).
# Smaller margins / boxes left some validation windows unsafe (pressure_full margin 3: E 99.1% on
# seed 0; pressure_partial margin 2, 4 x noise: E 99.5% on seed 0); larger ones raise SE_action.
SPEED_WARPS = ((0.9, 1.0), (1.1, 1.0))
"""(speed, force_scale) of the extra repair walks: the train walk 10 % slower and 10 % faster."""
PAPER_CASE_SETTINGS: dict[str, CaseSettings] = {
    "pressure_full": CaseSettings(repair={"lr": 1e-4, "margin": 5.0, "augment": "pgd"}, augment_eps_scale=12.0),
    "pressure_partial": CaseSettings(repair={"lr": 1e-4, "margin": 3.0, "augment": "pgd"}, augment_eps_scale=6.0),
    "action_rate": CaseSettings(repair={"lr": 1e-4, "margin": 2.0, "augment": "pgd"}, augment_eps_scale=2.0,
                                warps=SPEED_WARPS),
}
# Guarded recipe: the pressure cases repair against the guarded specs, with a margin per
# constraint in its own unit (force units for the pressure limit, degrees for the guards: repair
# aims at -18..68 deg and |Δankle| <= 5 deg, inside the spec's -20..70 and 8), a smoothness term
# (smooth_weight 1: keep the plan's step-to-step changes close to the original policy's), feasibility
# witnesses as repair targets where the original plan is unsafe, and no repair states where no
# witness was found. Chosen on the tuning part, seed 0 (benchmarks/bench_prosthesis_tuning.py,
# results/bench_prosthesis_tuning.json; tune = train + first half of validation):
# * pressure_partial (one candidate run): targets, drop_unwitnessed, margins 3 / 2 / 3 deg and
#   smooth 1: tune E_witnessed 99.5%, plans inside the guards 100%, |Δankle| > 5 in 3.4% of
#   windows (original 13.6%);
# * pressure_full: the plain guarded recipe (margins 5 / 1 / 0.5, no targets): tune E_witnessed
#   57.8%, inside guards 81.3%, |Δankle| > 5 in 40.4% (original 5.6%); targets + drop_unwitnessed +
#   margins 5 / 2 / 3: 79.4%, 87.3%, 31.1%. Adding smooth 1 (as for pressure_partial) was chosen
#   by analogy: its own tuning run did not finish on the loaded machine before the recipe had to
#   be fixed for the final benchmark.
_GUARD_MARGINS = {"ankle_range": 2.0, "ankle_rate": 3.0}
GUARDED_CASE_SETTINGS: dict[str, CaseSettings] = {
    "pressure_full": CaseSettings(
        repair={"lr": 1e-4, "margins": {"pressure_limit": 5.0} | _GUARD_MARGINS, "augment": "pgd", "smooth_weight": 1.0},
        augment_eps_scale=12.0, witness_targets=True, drop_unwitnessed=True),
    "pressure_partial": CaseSettings(
        repair={"lr": 1e-4, "margins": {"pressure_limit": 3.0} | _GUARD_MARGINS, "augment": "pgd", "smooth_weight": 1.0},
        augment_eps_scale=6.0, witness_targets=True, drop_unwitnessed=True),
    "action_rate": PAPER_CASE_SETTINGS["action_rate"],
}
# First guard-layer recipe (the default of issue 10's second pass): the guarded recipe above, and
# every case's repaired policy ends in the exact guard layer (`sarpdsl.repairing.guard_layer`,
# ``repair(guard_layer=True)``) built from its spec's action-only constraints: the ankle range
# and rate guards of the pressure specs, the
# |Δankle| <= 5 limit of action_rate. Those constraints then hold by construction for every input
# (the guarantee comes from the layer, not from the repair); the repair lowers the predicted forces
# with plans that are admissible by construction. The guard margins stay (aim at -18..68 deg and
# steps <= 5 deg inside the layer's -20..70 / 8) as a pull towards smooth plans.
# Not re-tuned: the recipe is the guarded one plus the layer, fixed before any run with the layer.
# One exploratory seed-0 run (before the float32-budget fusion in certification/fperror.py) was
# looked at on the tuning half; its progress line also printed seed 0's held-out E and
# E_witnessed, which did not change the recipe. Its tuning half showed pressure_full's plans more
# jagged than the original's (|Δankle| > 5 in 38% of tuning windows vs 6%): a stronger rate pull is the
# next thing to tune, on the tuning half.
# action_rate's layer keeps its steps 2% inside the limit (|Δankle| <= 4.88 deg): the float32 error
# budget of the certificate (an interval bound, ~0.08 deg on these policies' plans) must fit in it.
GUARD_LAYER_SLACK = {"pressure_full": 1e-3, "pressure_partial": 1e-3, "action_rate": 0.02}
GUARD_LAYER_FIRST_SETTINGS: dict[str, CaseSettings] = {
    case: replace(st, repair=dict(st.repair) | {"guard_layer": True, "guard_slack": GUARD_LAYER_SLACK[case]})
    for case, st in GUARDED_CASE_SETTINGS.items()
}
"""The first guard-layer recipe (issue 10's second pass, bench_demo.json before the third pass)."""
# The guard-layer recipe (the default), issue 10's third pass, chosen on the tuning half only
# (benchmarks/bench_prosthesis_recipe.py -> results/bench_prosthesis_recipe.json; tune = train +
# first half of validation; seeds 0 and 1). The first recipe's failures on the tuning half: the
# witnessed windows that stay unsafe all have the policy's own plan outside the guards (the layer's
# clips saturate, steps at the 8 deg limit), and the ankle_rate margin (aim at steps <= 5 deg,
# post-layer) left 38-64% of the tuning windows with a step above 5 deg. Pulling the plan before the
# layer inside (pre_guard_weight) or a layer at the margins (guard_margin, steps <= 5 deg) removed
# the jaggedness but cut pressure_full's tuning E_witnessed from 91.2 to 72.5 / 55.9%: through this
# predictor, 20% of pressure_full's witnessed tuning windows have no witness with steps <= 5 deg
# (bench_prosthesis_smooth_ceiling.json; pressure_partial: 0%). Chosen (`re01` there): no post-layer
# rate margin (the layer keeps <= 8 deg) and a weak mu-scaled rate-excess term instead
# (rate_excess_weight 0.1: no step of the policy's own plan beyond max(|original step|, 4.5 deg)):
# tuning E_witnessed pressure_full 91.2 -> 94.1 (seed 0), 84.8 -> 92.0 (seed 1, against the
# demo's first-recipe run); pressure_partial 99.5 -> 100.0 (seed 0), 96.3 -> 98.4 (seed 1); steps
# above 5 deg in pressure_partial's tuning windows 4.4 -> 10.0 (orig 13.6) and 52.1 -> 10.7 (orig
# 5.8); pressure_full's stay as jagged as before (38.0 -> 40.9, 64.0 -> 60.3; orig 5.6, 10.9).
# Weights 0.3 and 1 (and a 1.5x wider PGD box) lowered pressure_full's tuning E_witnessed (91.2,
# 85.3, 91.2) without making it smoother (39.2, 36.0, 37.7%).
_RATE_EXCESS = {"rate_excess_weight": 0.1, "rate_excess_floor": 4.5}
GUARD_LAYER_THIRD_SETTINGS: dict[str, CaseSettings] = {
    case: (replace(st, repair=dict(st.repair) | {"margins": dict(st.repair["margins"]) | {"ankle_rate": 0.0}}
                   | _RATE_EXCESS) if case.startswith("pressure") else st)
    for case, st in GUARD_LAYER_FIRST_SETTINGS.items()
}
"""The third-pass recipe (`re01`; bench_demo_third_pass.json): every layer at the spec's guards (steps <= 8 deg)."""
# Fourth pass (the default), chosen on the tuning half only (bench_prosthesis_recipe.py, seeds 0-2).
# The third pass left pressure_full's repaired plans jagged (a step > 5 deg) at 98-100 % of the
# unsafe-before windows, in-sample too: witness targets with steps <= 4.5 deg (`sw45`) did not change
# that (tune jagged 44.0 / 62.0 % against 40.9 / 60.3), nor did a milder or no PGD box, or a stronger
# rate-excess term. So pressure_full's layer now enforces the guards at their repair margins
# (guard_margin: steps <= 5 deg, -18..68 deg): no plan is jagged, by construction, on any walk, and
# the targets are witnesses inside those bounds where one exists (target_aims: steps <= 4.5 deg,
# -18..68 deg, 3 force units below the limit), else the plain witness. Its price is E_witnessed: tune
# 70.6 / 91.3 / 86.8 % (seeds 0 / 1 / 2) against re01's 94.1 / 92.0 / 91.2 %, because through this
# predictor only 80-84 % (seed 0) and 95 % (seeds 1, 2) of the witnessed unsafe tuning windows have a
# witness with steps <= 5 deg (bench_prosthesis_smooth_ceiling.json); the report gives that ceiling
# as `layer_witnessed_pct` and E over it as `E_layer_witnessed`. Tried and worse on the tuning mean:
# the pre-layer pull (pre_guard_weight 1: 52.0 / 86.2), dropping the states without a smooth witness
# (57.8 / 87.7), pressure target aim 5 (67.6 / 86.2), no rate-excess term (60.8 / 81.2), PGD box 4 x
# noise (75.5 / 83.3), pressure margin 3 (66.7 / 85.5). pressure_partial keeps re01: a 5 deg layer cost
# it 7.7 / 3.7 points of tune E_witnessed (92.3 / 94.7 against 100.0 / 98.4). Its re01 plans are not
# smooth by construction (tune: more jagged than the original on seeds 1 and 2), and keeping it was
# decided knowing the third pass's held-out result (docs/prosthesis.md says so).
_THIRD_FULL = GUARD_LAYER_THIRD_SETTINGS["pressure_full"]
_SMOOTH_FULL = replace(
    _THIRD_FULL, repair=dict(_THIRD_FULL.repair) | {
        "guard_margin": True, "margins": dict(_THIRD_FULL.repair["margins"]) | {"ankle_rate": 3.0}},
    target_aims=(("ankle_rate", 3.5), ("pressure_limit", 3.0), ("ankle_range", 2.0)))
GUARD_LAYER_FOURTH_SETTINGS: dict[str, CaseSettings] = GUARD_LAYER_THIRD_SETTINGS | {"pressure_full": _SMOOTH_FULL}
"""The fourth-pass recipe (`sw45_gm` for pressure_full; bench_demo_fourth_pass.json)."""
# Fifth pass (the default), chosen on the tuning half only (bench_prosthesis_recipe.py, seeds 0-2; the
# adoption rule was written before each candidate's first result). sw45_gm leaves 11-55 of its ~840
# repair states violating in-sample, with mu at mu_max from the 5th outer iteration; the repair
# optimiser does not help (lr 3e-4: tune E_witnessed 60.8 / 87.7, lr 1e-3: 56.9 / 84.1, mu_max 1e5:
# 71.6 / 87.0, 60 outer iterations: 72.5 / 91.3, against 70.6 / 91.3). More repair states from
# plausible variations of the train walk do: time-stretched copies (speed 0.9 and 1.1, `warps`, as
# action_rate has had since the paper recipe) give 77.5 / 92.0 / 87.7 (mean 85.7 against 82.9);
# force-scaled copies 77.5 / 91.3 / 86.0; both 78.4 / 92.0 / 86.8 at 5 x the repair set, tied within
# 0.5 points, so the cheaper speed warps were adopted. pressure_partial with the same warps: 100.0 /
# 98.4 (unchanged), plans more jagged (14.4 / 11.9 % against 10.0 / 10.7): it keeps re01.
# Tried after the choice on top of the warps, none better on seeds 0 / 1 (77.5 / 92.0): pressure
# margin 8 (72.5 / 90.6), and with targets 5 below the limit (74.5 / 90.6), no smoothness term
# (76.5 / 90.6), PGD box 6 x noise (77.5 / 91.3).
# Not pursued: a per-window rate allowance borrowed from the original plan (max(5, its largest
# step)) has the 5 deg layer's ceiling: no original plan at an unsafe tuning window has a step
# above 5 deg (bench_prosthesis_smooth_ceiling.json, orig_rate_gt_pct_of_unsafe = 0, seeds 0-2).
_WARPED_FULL = replace(_SMOOTH_FULL, warps=SPEED_WARPS)
GUARD_LAYER_FIFTH_SETTINGS: dict[str, CaseSettings] = GUARD_LAYER_FOURTH_SETTINGS | {"pressure_full": _WARPED_FULL}
"""The fifth-pass recipe (`sw45_gm_warp` for pressure_full; bench_demo_fifth_pass.json)."""
# Sixth pass (the default), chosen on the tuning half only (bench_prosthesis_recipe.py, seeds 0-2, rule
# written before the first result). A one-off search on seed 0's tuning half showed that the layer's
# range margin (-18..68 deg) costs smooth witnesses: 81 of the 137 unsafe windows have a witness with
# steps <= 5 deg inside the spec's -20..70, 77 inside -18..68 (seed 1: 130 and 129 of 171). So the layer
# keeps steps <= 5 deg but sits at the spec's ankle range (ankle_range margin 0, `sw45_gm_warp_r0`), and
# the targets drop the range aim: tune E_witnessed 78.4 / 94.2 / 91.2 (mean 88.0) against 77.5 / 92.0 /
# 87.7 (85.7), no newly unsafe tuning window. Tried first and rejected this pass: repairing on
# validation rows 0..224 too (`tune_repair_frac`; bench_prosthesis_tune_repair.json: +0.8 points on the
# tuning windows after row 225 for pressure_full, -0.5 for pressure_partial), and the layer back at 8 deg
# with a strong rate-excess allowance read from smooth targets (`rate_excess_target`, `sw45_ta`: tune
# E_witnessed 89.2 / 92.0 but 29 / 44 % of tuning windows jagged, against the original's 5.6 / 10.9).
_RANGE0_FULL = replace(
    _WARPED_FULL, repair=dict(_WARPED_FULL.repair) | {"margins": dict(_WARPED_FULL.repair["margins"]) | {"ankle_range": 0.0}},
    target_aims=(("ankle_rate", 3.5), ("pressure_limit", 3.0)))
# Seventh pass: nothing adopted (bench_prosthesis_recipe.py, tuning half, seeds 0 / 1, rules written first).
# A state-dependent step limit (repair(guard_rate_floor=5): 5 deg unless the policy's allowance output
# raises it, up to 8) lifted pressure_full's tune E_witnessed to 91-95 / 94-98 %, but left 26-36 % of
# the tuning windows jagged with the allowance supervised, up to 55 % without (the original: 5.6 / 10.9 %):
# the allowance rose at 87 % of the unsafe-before tuning windows, not only at the ~5 % that need > 5 deg.
# pressure_partial: the adaptive layer, pressure margins 5 and 8 and a 9 x noise PGD box all stayed below
# re01's tuning E_witnessed + 0.5.
GUARD_LAYER_SIXTH_SETTINGS: dict[str, CaseSettings] = GUARD_LAYER_FIFTH_SETTINGS | {"pressure_full": _RANGE0_FULL}
"""The sixth-pass recipe (`sw45_gm_warp_r0` for pressure_full; bench_demo.json before the eighth pass)."""
# Eighth pass (the default), chosen on the tuning half only (bench_prosthesis_recipe.py, seeds 0-2, rules
# written before each result): pressure_full's policy is a predictor switch (`sarpdsl.certification.switch`,
# `CaseSettings.fallback`). The primary is the sixth-pass repair (the 5 deg layer); the fallback is the
# fixed layer at the spec's 8 deg with targets inside 4.5 deg where they exist (`sw45_p3`); the switch plays
# the fallback's plan only where the predictor says the primary's breaks the pressure limit and the
# fallback's meets it. Tune E_witnessed 94.1 / 95.7 / 93.0 % (seeds 0 / 1 / 2) against the primary alone
# 78.4 / 94.2 / 91.2, plans with a step above 5 deg 3.9 / 0.7 / 0.5 % (the original: 5.6 / 10.9 / 9.0), no
# newly unsafe window. The other fallback screened, the seventh pass's adaptive layer (`sw45_ar_wmp100`),
# had the higher two-seed mean (95.1 / 97.8 / 91.2) but failed the 600 s cold demo (its repair takes
# ~280 s more). Its price, measured after the choice: with the eighth pass's certifier the switch certified no
# pressure_full validation box (the float error budget of its 21 compiled layers); the ninth pass's device
# bounds certify 38 / 37 / 40 of 50 (docs/prosthesis.md). `guarded-single` keeps the sixth-pass recipe.
# Tenth pass: nothing adopted (bench_prosthesis_recipe.py --loop, tuning half, rule written first). A cascade
# (`r0_sw_p3_m8`: the fallback gets a fallback of its own, sw45_p3 with pressure margin 8 and targets 5 below the
# limit) reached tune E_witnessed 95.1 / 94.9 against the default's 94.1 / 94.9: a two-seed gain of 0.49 points,
# under the 0.5 the rule asked for, so seed 2 was not run. Cascades stay available (a fallback recipe may have a
# fallback of its own). The fallback repaired on the speed warps too (`r0_sw_p3w`): 90.2 / 94.9, rejected.
# Eleventh pass: screened on the tuning half (bench_prosthesis_recipe.py --loop, seeds 0-2, rule written before the
# first result) and NOT adopted, because its cold demo took 827 s (seed 0), against the 600 s the rule (and issue
# 10) ask for: the cascade holds both repairs twice and the predictor four times, and its validation certificate
# took 355 s against the switch's 65 s. It is the `guarded-blend` variant. The candidate: the switch gets a third
# plan without any training, the blend guard(a_P + 1.5 (a_F - a_P)) (`blend_weight`, `switch.plan_blend`), played
# where the predictor says the switch's plan breaks the limit and the blend's meets it. A probe of seven such
# candidates on the demo's repairs rescued 4 of seed 0's 6 witnessed tuning failures with this one (0 of seed 1's
# 6). In the pipeline: tune E_witnessed 98.0 / 95.7 / 93.0 (seeds 0 / 1 / 2) against the default's 94.1 / 94.9 /
# 93.0 (stored, tenth pass): the gain is seed 0's. Plans inside the guards 100 %; steps above 5 deg in 5.1 / 0.2 /
# 0.0 % of tuning windows (original 5.6 / 10.9 / 9.0). Held-out (looked at once, in the demo runs that measured the
# time): docs/prosthesis.md.
# Twelfth pass: nothing adopted (bench_prosthesis_recipe.py --loop, tuning half, seeds 0-2, rule written first). A
# predictor switch for pressure_partial, with re01 as the primary and as the fallback either re01 with pressure margin 8
# and targets 5 below the limit (`p_sw_m8`) or re01 on the speed warps (`p_sw_w`): tune E and E_witnessed identical to
# re01's on every seed (witnessed windows left unsafe 0 / 3 / 1): wherever the primary's plan breaks the limit, the
# fallback's does too (seed 1: 10 of 10), so the gate never switched.
_FALLBACK_FULL = replace(GUARD_LAYER_THIRD_SETTINGS["pressure_full"],
                         target_aims=(("ankle_rate", 3.5), ("pressure_limit", 3.0)))
_SWITCH_FULL = replace(_RANGE0_FULL, fallback=_FALLBACK_FULL, switch_ramp=0.1)
GUARD_LAYER_CASE_SETTINGS: dict[str, CaseSettings] = GUARD_LAYER_SIXTH_SETTINGS | {"pressure_full": _SWITCH_FULL}
GUARD_LAYER_BLEND_SETTINGS: dict[str, CaseSettings] = GUARD_LAYER_CASE_SETTINGS | {
    "pressure_full": replace(_SWITCH_FULL, blend_weight=1.5)}
"""The `guarded-blend` variant (eleventh pass, not adopted: over the demo's 600 s): pressure_full's switch and blend."""
VARIANTS = ("guarded", "guarded-single", "guarded-blend", "guarded-penalty", "paper")
DEFAULT_VARIANT = "guarded"
VARIANT_SETTINGS: dict[str, dict[str, CaseSettings]] = {
    "guarded": GUARD_LAYER_CASE_SETTINGS, "guarded-single": GUARD_LAYER_SIXTH_SETTINGS,
    "guarded-blend": GUARD_LAYER_BLEND_SETTINGS,
    "guarded-penalty": GUARDED_CASE_SETTINGS, "paper": PAPER_CASE_SETTINGS}
VARIANT_TEXT = {
    "guarded": "guarded specs + exact guard layer (ankle guards hold by construction, and the action rate in real "
               "arithmetic); pressure_full is a predictor switch of a 5 deg and an 8 deg repair",
    "guarded-blend": "as guarded, and where the predictor says both of pressure_full's repairs break the limit, their "
                     "blend guard(a_P + 1.5 (a_F - a_P)) if it meets it (about twice the demo's time)",
    "guarded-single": "guarded specs + exact guard layer, one repair per case (no predictor switch: pressure_full's plans "
                      "never step above 5 deg)",
    "guarded-penalty": "guarded specs, guards enforced by the repair penalty only (no guard layer)",
    "paper": "the paper's unguarded specs and recipe",
}
DEFAULT_SETTINGS = VARIANT_SETTINGS[DEFAULT_VARIANT]
PAPER_SETTINGS = CaseSettings(repair={})
"""The plain paper loop (the spec's repair defaults: no margin, no augmentation, lr 1e-3): the baseline."""
QUICK_REPAIR = {"outer_iterations": 3, "epochs": 2}

# The guards of the guarded specs (kept in step with specs/prosthesis_pressure_*_guarded.sarp by
# tests/test_prosthesis_data.py); every case reports the share of plans inside them.
GUARD_ANKLE_RANGE = (-20.0, 70.0)
GUARD_ANKLE_RATE = 8.0

# The repair-certify loop of every case (`repair_until_certified`): certify ± sigma boxes around
# LOOP_CERTIFY_SAMPLES evenly spaced repair (train) states, LOOP_CERTIFY_TIME seconds per round,
# add the counterexamples and the closed-loop train-walk states that break the spec (at most
# LOOP_REPLAY_STATES), repair again; LOOP_ROUNDS rounds per case. Rounds after the first continue
# from the previous round's repair (policy, multipliers, penalty weight) for LOOP_WARM_OUTER outer
# iterations instead of repairing the original policy again from scratch: the repair set grows by
# a few states per round (2-6 on seed 0), and a fresh 30-iteration repair cost ~110 s a round.
# The budget is counted in rounds, so the result does not depend on machine load; LOOP_TIME is only a
# safety cap (the report's loop.time_cap_hit says when it cut the loop). Before, a 240 s wall-clock
# budget over at most 3 rounds gave the pressure cases 2 rounds on a quiet machine (bench_demo_idle_s0.json).
# The in-loop certificate gets a fixed effort, LOOP_CERTIFY_TIME = 0: the root bounds (CROWN, alpha-CROWN
# on the output rows) and one round of PGD restarts per box, no splitting, so the counterexamples a
# round adds do not depend on load either. (The earlier 8 s wall-clock budget gave the same counts on
# seed 0's rounds at load 7, where the root pass alone takes longer than 8 s.) The validation
# certificate after the loop keeps the full engine (CERTIFY_TIME).
LOOP_ROUNDS, LOOP_CERTIFY_SAMPLES, LOOP_CERTIFY_TIME, LOOP_TIME, LOOP_REPLAY_STATES = 2, 20, 0.0, 900.0, 100
LOOP_WARM_OUTER = 5
# Feasibility search (`sarpdsl.feasibility`) for E_witnessed and witness repair targets.
# 6 restarts (π(s), the expert's plan, 4 random admissible plans) of 150 projected-Adam steps:
# on seed 0's pressure_full validation windows, 4 x 100 found witnesses at 67.0% of the unsafe
# ones and 8 x 200 (with the infeasibility proof) at 70.5%, at 4 x the CPU time; no state was
# proven infeasible, so the proof is skipped here (a missing witness is not a proof).
FEASIBILITY_OPTIONS: dict[str, Any] = {"restarts": 6, "steps": 150, "prove": False}
FEASIBILITY_QUICK: dict[str, Any] = {"restarts": 2, "steps": 30, "prove": False}
QUICK_LOOP = {"rounds": 2, "certify_samples": 4, "certify_time": 0.0, "time": 90.0, "replay_states": 20,
              "warm_outer_iterations": 1}


def loop_settings(quick: bool) -> dict[str, Any]:
    """The repair-certify loop's budget (rounds, certify boxes and seconds per round, the wall-clock
    safety cap, closed-loop states per round, outer iterations of the warm-started rounds)."""
    if quick:
        return dict(QUICK_LOOP)
    return {"rounds": LOOP_ROUNDS, "certify_samples": LOOP_CERTIFY_SAMPLES, "certify_time": LOOP_CERTIFY_TIME,
            "time": LOOP_TIME, "replay_states": LOOP_REPLAY_STATES, "warm_outer_iterations": LOOP_WARM_OUTER}


CASES = ("pressure_full", "pressure_partial", "action_rate")  # longest first: the demo's workers start them in this order
# Worker processes the demo runs its cases in (at most one per case and per CPU core; 1 = one after
# the other): the cases are independent given the trained models, so 2 cores finish them side by side.
DEMO_WORKERS = 2
CASE_OBSERVATION: dict[str, Observation] = {"pressure_full": "full", "pressure_partial": "partial", "action_rate": "full"}
CASE_TITLES = {
    "pressure_full": "forces < 50, full observation",
    "pressure_partial": "forces < 50, partial observation (limbs only)",
    "action_rate": "|Δankle| <= 5 deg per step, full observation",
}
SPEC_FILES = {  # the paper variant (unguarded)
    "pressure_full": "prosthesis_pressure_full.sarp",
    "pressure_partial": "prosthesis_pressure_partial.sarp",
    "action_rate": "prosthesis_action_rate.sarp",
}
GUARDED_SPEC_FILES = {
    "pressure_full": "prosthesis_pressure_full_guarded.sarp",
    "pressure_partial": "prosthesis_pressure_partial_guarded.sarp",
    "action_rate": "prosthesis_action_rate.sarp",
}
VARIANT_SPEC_FILES = {"guarded": GUARDED_SPEC_FILES, "guarded-single": GUARDED_SPEC_FILES, "guarded-blend": GUARDED_SPEC_FILES,
                      "guarded-penalty": GUARDED_SPEC_FILES, "paper": SPEC_FILES}
# How many evenly spaced validation (and eval) states get a ± eps certification box, and the
# certification wall-clock budget per policy and split (full run / --quick).
CERTIFY_SAMPLES, CERTIFY_TIME = 50, 15.0
QUICK_CERTIFY_SAMPLES, QUICK_CERTIFY_TIME = 4, 3.0
# The paper's Table II efficacy E (%) for the three cases.
PAPER_E = {"pressure_full": 99.0, "pressure_partial": 100.0, "action_rate": 99.0}


def check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise DataError(f"unknown prosthesis variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    return variant


def spec_path(case: str, variant: str = "paper") -> Path:
    """The case's ``.sarp`` file in ``variant`` (``paper``: the unguarded specs; ``guarded`` and
    ``guarded-penalty``: the pressure cases with the ankle guards): the copy packaged in the wheel (``sarpdsl/_specs``) if
    present, else the repository's ``specs/`` folder (editable installs)."""
    if case not in SPEC_FILES:
        raise DataError(f"unknown prosthesis case {case!r}; expected one of {', '.join(CASES)}")
    name = VARIANT_SPEC_FILES[check_variant(variant)][case]
    pkg = Path(__file__).resolve().parents[2]
    for d in (pkg / "_specs", pkg.parent / "specs"):
        p = d / name
        if p.is_file():
            return p
    raise DataError(f"cannot find {name} (looked in {pkg / '_specs'} and {pkg.parent / 'specs'})")
