"""The prosthesis demo report: ``report.json`` (stable keys) and a self-contained ``report.html``.

JSON layout (``format = "sarpdsl-prosthesis-report"``, ``version = 1``; every key is documented
in ``docs/prosthesis.md``)::

    cases.<case>.validation         the whole validation split: table (Table II analogue), E,
                                    E_witnessed, witnessed_pct, signals.{original,repaired},
                                    certification_verdict, certification_boxes
    cases.<case>.tune / .heldout    the same (without certification) on the first half of
                                    validation (tuning part) and on the second half (held out)
    cases.<case>.train              the same on the repair (train) split
    cases.<case>.loop               the repair-certify loop: rounds, certified, history per round
    cases.<case>.certification      {repaired, original}: verdict, box counts, bounds
    cases.<case>.feasibility        witness search summaries per split
    cases.<case>.replay             {original, repaired}: closed-loop replay summaries
    cases.<case>.repair             the last round's repair: stop reason, iterations, seconds, ...
    eval.<case>                     only with --eval-data: the Table II keys, E_witnessed,
                                    witnessed_pct, signals, certification_verdict and box counts
    models.<observation>            training info and predictor accuracy
    noise                           per-channel sensor-noise estimate and the certify eps
    timing                          wall and CPU seconds per stage
    provenance                      versions, torch threads, configuration (seeds included)

``<case>`` is ``pressure_full``, ``pressure_partial`` or ``action_rate``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sarpdsl.casestudies.harness import clean_json, provenance_html, write_json_and_html
from sarpdsl.casestudies.prosthesis.data import CHANNELS
from sarpdsl.casestudies.prosthesis.settings import CASE_TITLES
from sarpdsl.reports.html import esc, figure_img, new_figure, page, table

__all__ = ["REPORT_FORMAT", "EVAL_KEYS", "TABLE_KEYS", "WITNESS_KEYS", "SIGNAL_KEYS", "protocol_rows", "loop_rows",
           "write_report", "render_html", "weak_predictor_warnings",
           "cert_sentences", "replay_sentence", "side_effect_warnings"]

REPORT_FORMAT = "sarpdsl-prosthesis-report"
TABLE_KEYS = ("E", "RC_pressure", "RC_action", "SE_state", "SE_action", "safe_pct_before", "safe_pct_after")
WITNESS_KEYS = ("E_witnessed", "witnessed_pct")
SIGNAL_KEYS = ("pct_windows_plan_rate_gt_5", "max_plan_rate", "ankle_min", "ankle_max", "max_predicted_force")
EVAL_KEYS = TABLE_KEYS + WITNESS_KEYS + ("signals", "certification_verdict", "certification_boxes")
WEAK_R2 = 0.5  # predictor groups with validation R² below this are flagged as weak


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def weak_predictor_warnings(models: dict[str, Any]) -> list[str]:
    """Plain-language warnings for predictor groups whose validation R² is below `WEAK_R2`."""
    out = []
    for obs, info in models.items():
        acc = info.get("predictor_accuracy", {}).get("validation")
        if not acc:
            continue
        for group in ("limbs", "forces"):
            r2 = acc[group]["r2"]
            if r2 < WEAK_R2:
                out.append(
                    f"The {obs}-observation predictor is weak on {group}: validation MSE {acc[group]['mse']:.3g} "
                    f"against a target variance of {acc[group]['var']:.3g} (R² = {r2:.2f}). 'Safe' in this report means "
                    f"safe according to this predictor; where it is wrong, the repaired policy can be unsafe in reality, "
                    f"and repair may exploit the predictor's errors."
                )
    return out


def side_effect_warnings(cases: dict[str, Any]) -> list[str]:
    """Warnings when a repair breaks the *other* constraint far more often than the original policy
    on validation (e.g. a pressure repair that makes the ankle plan jagged to fool the predictor)."""
    out = []
    for case, res in cases.items():
        sg = res.get("validation", {}).get("signals")
        if not sg:
            continue
        o, r = sg["original"], sg["repaired"]
        if case.startswith("pressure") and r["pct_windows_plan_rate_gt_5"] > o["pct_windows_plan_rate_gt_5"] + 10.0:
            out.append(
                f"{case}: the repaired policy plans ankle changes of more than 5 deg per step in "
                f"{r['pct_windows_plan_rate_gt_5']:.0f}% of the validation windows (original: "
                f"{o['pct_windows_plan_rate_gt_5']:.0f}%; largest {r['max_plan_rate']:.0f} deg per step). Lower predicted "
                "forces are bought with jagged plans no ankle can follow, far from the smooth recorded ankle trajectories the "
                "predictor was trained on: the repair is "
                "exploiting the predictor. " + ("The guards of the guarded spec allow up to 8 deg per step; a stricter "
                                                "rate repair margin or a larger smoothness weight is needed."
                                                if str(res.get("variant", "")).startswith("guarded") else
                                                "The paper's pressure spec does not limit the action rate; run the "
                                                "guarded variant (--variant guarded)."))
        gi_o, gi_r = o.get("pct_windows_inside_guards"), r.get("pct_windows_inside_guards")
        if case.startswith("pressure") and gi_o is not None and gi_r is not None and gi_r < min(99.0, gi_o - 1.0):
            out.append(
                f"{case}: only {gi_r:.1f}% of the repaired policy's validation plans stay inside the guards "
                f"(-20..70 deg, at most 8 deg per step; original policy: {gi_o:.1f}%), largest step "
                f"{r['max_plan_rate']:.0f} deg. Plans outside the guards are ones the predictor was not trained on; "
                "do not trust the predicted forces of those plans.")
        if case == "action_rate" and r["pct_windows_force_ge_50"] > o["pct_windows_force_ge_50"] + 10.0:
            out.append(
                f"{case}: the repaired policy's predicted force reaches 50 in {r['pct_windows_force_ge_50']:.0f}% of the "
                f"validation windows (original: {o['pct_windows_force_ge_50']:.0f}%).")
    return out


def _hist(before: np.ndarray, after: np.ndarray, line: float, xlabel: str, title: str) -> str:
    fig, ax = new_figure(5.6, 3.0)
    lo = float(min(before.min(), after.min()))
    hi = float(max(before.max(), after.max(), line))
    bins = np.linspace(lo, hi, 50)
    ax.hist(before, bins=bins, alpha=0.55, label="original")
    ax.hist(after, bins=bins, alpha=0.55, label="repaired")
    ax.axvline(line, color="k", ls="--", lw=1, label=f"bound {line:g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("validation windows")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    return figure_img(fig, title)


def _signals(arrays: dict[str, Any], n: int = 240) -> str:
    """Paper-style signals over a few strides: the first planned ankle angle and the horizon-max
    predicted force of each validation window, original vs repaired."""
    b, a = arrays["validation_before"], arrays["validation_after"]
    n = min(n, b["ankle"].shape[0])
    t = np.arange(n)
    fig, axes = new_figure(9.0, 4.6)
    fig.clf()
    ax1 = fig.add_subplot(2, 1, 1)
    ax1.plot(t, arrays["validation_expert_ankle"][:n, 0], color="0.5", lw=1, label="recorded ankle")
    ax1.plot(t, b["ankle"][:n, 0], lw=1, label="original policy")
    ax1.plot(t, a["ankle"][:n, 0], lw=1, label="repaired policy")
    ax1.set_ylabel("ankle (deg), 1st step")
    ax1.legend(fontsize=7, ncol=3)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    ax2.plot(t, arrays["validation_true_forces"][:n].max(axis=(1, 2)), color="0.5", lw=1, label="recorded max force")
    ax2.plot(t, b["max_force"][:n], lw=1, label="predicted, original")
    ax2.plot(t, a["max_force"][:n], lw=1, label="predicted, repaired")
    ax2.axhline(50, color="k", ls="--", lw=1)
    ax2.set_ylabel("max force over 30 steps")
    ax2.set_xlabel("validation window (time step)")
    ax2.legend(fontsize=7, ncol=3)
    del axes
    return figure_img(fig, "signals before and after repair")


def _replay_plot(rp: dict[str, Any], n: int = 300) -> str:
    """Closed-loop replay over the first ``n`` steps: executed ankle, horizon-max predicted force
    (bound 50) and executed ankle rate (bound 5), original vs repaired."""
    o, r = rp["original"], rp["repaired"]
    n = min(n, o["ankle_executed"].shape[0])
    t = np.arange(n)
    fig, _ = new_figure(9.0, 6.0)
    fig.clf()
    ax1 = fig.add_subplot(3, 1, 1)
    ax1.plot(t, rp["recorded_ankle"][:n], color="0.5", lw=1, label="recorded ankle")
    ax1.plot(t, o["ankle_executed"][:n], lw=1, label="original policy (PD-tracked)")
    ax1.plot(t, r["ankle_executed"][:n], lw=1, label="repaired policy (PD-tracked)")
    ax1.set_ylabel("ankle (deg)")
    ax1.legend(fontsize=7, ncol=3)
    ax2 = fig.add_subplot(3, 1, 2, sharex=ax1)
    ax2.plot(t, o["horizon_max_force"][:n], lw=1, label="original")
    ax2.plot(t, r["horizon_max_force"][:n], lw=1, label="repaired")
    ax2.axhline(50, color="k", ls="--", lw=1)
    ax2.set_ylabel("max predicted force")
    ax2.legend(fontsize=7, ncol=2)
    ax3 = fig.add_subplot(3, 1, 3, sharex=ax1)
    ax3.plot(t, o["action_rate"][:n], lw=1, label="original")
    ax3.plot(t, r["action_rate"][:n], lw=1, label="repaired")
    ax3.axhline(5, color="k", ls="--", lw=1)
    ax3.set_ylabel("|Δankle| (deg/step)")
    ax3.set_xlabel("replay step")
    return figure_img(fig, "closed-loop replay of the validation walk")


def _summary_row(case: str, res: dict[str, Any]) -> list[Any]:
    t = res["validation"]["table"]
    cert = res.get("certification", {}).get("repaired")
    counts = "not run"
    if cert:
        b = [e["boxes"] for e in cert["entries"]]
        counts = " / ".join(str(sum(x.get(k, 0) for x in b)) for k in ("holds", "violated", "unknown"))
    rp = res.get("replay")
    force = rate = "not run"
    if rp:
        force = f"{_fmt(rp['original']['max_predicted_force'], 1)} → {_fmt(rp['repaired']['max_predicted_force'], 1)}"
        rate = f"{_fmt(rp['original']['max_action_rate'])} → {_fmt(rp['repaired']['max_action_rate'])}"
    held = res.get("heldout", {})
    loop = res.get("loop")
    rounds = f"{loop['rounds']} ({'certified' if loop['certified'] else 'not certified'})" if loop else "off"
    return [case, _fmt(res["paper_E"], 0), _fmt(t["E"]), _fmt(res["validation"].get("E_witnessed")),
            _fmt(held.get("E")), _fmt(held.get("E_witnessed")), _fmt(res["validation"].get("witnessed_pct")),
            t["newly_unsafe"], rounds, cert["verdict"] if cert else "not run", counts, force, rate]


# column headers for the open-loop signal and closed-loop replay tables (the JSON keys stay as they are)
_HEADERS = {
    "max_predicted_force": "max predicted force (30-step horizon)",
    "pct_windows_force_ge_50": "windows with force ≥ 50 (%)",
    "max_plan_rate": "largest ankle step in a plan (deg)",
    "pct_windows_plan_rate_gt_5": "windows with a plan step > 5 deg (%)",
    "max_rolled_force": "max rolled-out force (1 step, fed back)",
    "pct_steps_force_ge_50": "steps with force ≥ 50 (%)",
    "max_action_rate": "largest executed ankle step (deg)",
    "pct_steps_plan_rate_gt_5": "steps with a plan step > 5 deg (%)",
    "ankle_tracking_rmse_vs_recorded": "ankle RMSE vs recorded walk (deg)",
}


def _headers(keys: list[str]) -> list[str]:
    return [_HEADERS.get(k, k.replace("_", " ")) for k in keys]


def replay_sentence(case: str, rp: dict[str, Any]) -> str:
    """Plain reading of one case's closed-loop replay (original vs repaired)."""
    o, r = rp["original"], rp["repaired"]
    if case.startswith("pressure"):
        what, key = "a predicted force of 50 or more", "pct_steps_force_ge_50"
    else:
        what, key = "a plan changing by more than 5 deg in one step", "pct_steps_plan_rate_gt_5"
    text = (f"In closed loop, {what} occurs in {o[key]:.1f}% of the steps with the original policy and {r[key]:.1f}% "
            "with the repaired one.")
    if r[key] > 0:
        why = ("the predictor is fed the ankle trajectory the PD loop actually executes, not the plan itself"
               if case.endswith("partial") else
               "the policy sees the predicted forces fed back into its state instead of the recorded ones, and the "
               "predictor is fed the ankle trajectory the PD loop actually executes, not the plan itself")
        text += (f" Efficacy (E) is measured open loop on recorded states; here {why}, situations repair never saw, so "
                 "the repaired policy can still break the constraint.")
    return text


def _table_rows(res: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for split in ("train", "validation"):
        t = res[split]["table"]
        rows.append([split, *[_fmt(t[k]) for k in TABLE_KEYS], t["newly_unsafe"], t["n"]])
    if "eval" in res:
        t = res["eval"]["table"]
        rows.append(["your walk (--eval-data)", *[_fmt(t[k]) for k in TABLE_KEYS], t["newly_unsafe"], t["n"]])
    rows.append(["paper (Table II)", _fmt(res["paper_E"], 0), "", "", "", "", "", "", "", ""])
    return rows


_VERDICT_HELP = (
    "<p><b>HOLDS</b>: proved by sound bound propagation: for every state inside the box the constraint is "
    "satisfied (according to the predictor). <b>VIOLATED</b>: a concrete state inside the box was found "
    "whose predicted outcome breaks the constraint; it is a real counterexample of the models, so do not "
    "rely on the policy near that state. <b>UNKNOWN</b>: the time budget ran out before either a proof or a "
    "counterexample was found; treat it as not certified (neither safe nor unsafe is known).</p>"
)


def cert_sentences(cert: dict[str, Any], where: str = "validation") -> list[str]:
    """Plain-language reading of one case's certification digest (``{original, repaired}``)."""
    from sarpdsl.certification.certificate import GUARD_TAIL_METHOD

    out = []
    for who in ("repaired", "original"):
        c = cert.get(who)
        if not c:
            continue
        for e in c["entries"]:
            b = e["boxes"]
            n = b.get("total", 0)
            text = f"The {who} policy, constraint {e['constraint']}: "
            if e["verdict"] == "HOLDS" and set(e.get("proved_by") or {}) == {GUARD_TAIL_METHOD}:
                text += (f"proved in all {n} boxes from the policy's final guard layer, which enforces it by "
                         "construction: it holds wherever the model's values are finite, not only near these "
                         "states, in the float arithmetic the model runs in.")
            elif e["verdict"] == "HOLDS":
                text += (f"proved in all {n} boxes: for every state within ± eps (the sensor-noise level) of these "
                         f"{n} {where} states, the constraint holds for the models as they run (through the predictor where "
                         "it reads the predicted forces).")
            else:
                bits = []
                if b.get("violated", 0):
                    cx = e.get("counterexample") or {}
                    row = None
                    if isinstance(cx.get("box"), int) and cx["box"] < len(c.get("sample_rows", [])):
                        row = c["sample_rows"][cx["box"]]
                    worst = ""
                    if cx.get("value") is not None:
                        worst = (f" (worst found: {cx['value']:.2f} against the limit {e['threshold']:.2f} at "
                                 f"{cx.get('instance', '?')}" + (f", near {where} window {row}" if row is not None else "") + ")")
                    bits.append(
                        f"VIOLATED in {b['violated']} of {n} boxes: a sensor-noise-sized change of those states makes the "
                        f"models break the constraint{worst}. Do not rely on this policy near such states; repair with "
                        "these counterexamples (or a larger margin) before deploying it.")
                if b.get("unknown", 0):
                    bits.append(
                        f"UNKNOWN in {b['unknown']} of {n} boxes: neither a proof nor a counterexample within the time "
                        "budget; these states are not certified (more time, or a smaller eps, may settle them).")
                if b.get("holds", 0):
                    bits.append(f"HOLDS (proved) in {b['holds']} of {n} boxes.")
                text += " ".join(bits)
            out.append(text)
    return out


def _cert_section(cert: dict[str, Any], where: str = "validation") -> str:
    from sarpdsl.certification.certificate import methods_text

    rows = []
    for who in ("original", "repaired"):
        c = cert.get(who)
        if not c:
            continue
        for e in c["entries"]:
            b = e["boxes"]
            rows.append([who, e["constraint"], e["verdict"], b.get("holds", 0), b.get("violated", 0), b.get("unknown", 0),
                         b.get("total", 0), methods_text(e.get("proved_by") or {}, empty="-"),
                         _fmt(e["upper_bound"]), _fmt(e["threshold"]), _fmt(c.get("seconds"), 1)])
    return table(["policy", "constraint", "verdict", "HOLDS", "VIOLATED", "UNKNOWN", "boxes", "proof leaves by method",
                  "max upper bound (sound; loose on UNKNOWN boxes)", "threshold", "seconds"], rows, left_cols=3) + (
        "<ul>" + "".join(f"<li>{esc(t)}</li>" for t in cert_sentences(cert, where)) + "</ul>")


_PROTOCOL_HELP = (
    "<p><b>Which numbers are in-sample.</b> The guarded recipe was chosen on the <i>tuning part</i>: the train split "
    "and the first half of the validation walk. The second half (<i>held out</i>) was not used to choose it (later "
    "passes were chosen knowing earlier passes' held-out results; docs/prosthesis.md says where); its numbers are the "
    "honest estimate for a new stretch of walking. The <i>paper</i> variant's recipe was tuned on the whole "
    "validation split, so its validation numbers are in-sample. E witnessed: efficacy over the unsafe-before windows "
    "at which a feasibility search found an admissible plan that satisfies the spec through the predictor (a witness); "
    "witnessed %: the share of unsafe-before windows with a witness, i.e. what any repair can reach at all.</p>"
)


def _arrow(sg: dict[str, Any], key: str, digits: int = 1) -> str:
    return f"{_fmt(sg['original'].get(key), digits)} → {_fmt(sg['repaired'].get(key), digits)}"


def protocol_rows(res: dict[str, Any]) -> list[list[Any]]:
    """One row per split (train, tune, held out, whole validation, your walk) of one case."""
    rows = []
    for key, label in (("train", "train (repair set)"), ("tune", "validation, 1st half (tuning part)"),
                       ("heldout", "validation, 2nd half (held out)"), ("validation", "validation, whole"),
                       ("eval", "your walk (--eval-data)")):
        b = res.get(key)
        if not b or "signals" not in b:
            continue
        sg = b["signals"]
        r = sg["repaired"]
        rows.append([label, b.get("n", b["table"]["n"]), _fmt(b["table"]["E"]), _fmt(b.get("E_witnessed")),
                     _fmt(b.get("witnessed_pct")), _arrow(sg, "pct_windows_inside_guards"),
                     _arrow(sg, "pct_windows_plan_rate_gt_5"), _arrow(sg, "max_plan_rate"),
                     f"{_fmt(r.get('ankle_min'), 1)} .. {_fmt(r.get('ankle_max'), 1)} deg"])
    return rows


def loop_rows(loop: dict[str, Any]) -> list[list[Any]]:
    """One row per round of the repair-certify loop."""
    return [[h["round"], h["repair_set"], h["verdict"], f"{h['holds']} / {h['violated']} / {h['unknown']}",
             h["added_counterexamples"], h.get("added_feedback_states", 0), h.get("replay_violating_steps", "n/a"),
             _fmt(h.get("repair_s"), 1), _fmt(h.get("certify_s"), 1)] for h in loop["history"]]


def render_html(report: dict[str, Any], arrays: dict[str, dict[str, Any]]) -> str:
    """The self-contained HTML page (inline PNG plots, every value escaped)."""
    parts: list[str] = ["<h1>Prosthesis case study: SARP repair and certification on real gait data</h1>"]
    cfg = report["config"]
    parts.append(
        f"<p>Seed {esc(cfg['seed'])}; variant <b>{esc(cfg.get('variant', 'paper'))}</b>; "
        f"{'quick (CI-scale) run: numbers are NOT representative' if cfg['quick'] else 'full run'}; "
        f"total wall time {esc(_fmt(report['timing']['total_wall_s'], 1))} s, "
        f"CPU {esc(_fmt(report['timing']['total_cpu_s'], 1))} s. "
        "Repair on the train split, scores on the validation split (never used to train, early-stop or repair "
        "a model; the recipe was chosen on part of it: see <i>Which numbers are in-sample</i>).</p>"
    )
    parts.append(
        "<p><b>\"Safe\" in this report means safe according to the predictive model.</b> The force constraint is "
        "about predicted forces; where the predictor is wrong, a policy that is safe by this definition can be unsafe "
        "in reality, and repair can exploit the predictor's errors. See the model-accuracy table below.</p>"
    )
    side = side_effect_warnings(report["cases"])
    if side:
        parts.append("<div class=\"note\"><b>Side-effect warning.</b><ul>" + "".join(f"<li>{esc(w)}</li>" for w in side)
                     + "</ul></div>")
    warnings = weak_predictor_warnings(report["models"])
    if warnings:
        parts.append("<div class=\"note\"><b>Predictor warning.</b><ul>" + "".join(f"<li>{esc(w)}</li>" for w in warnings)
                     + "</ul></div>")
    parts.append("<h2>Summary (validation split)</h2>")
    parts.append(table(
        ["case", "paper E %", "E %", "E witnessed %", "held-out E %", "held-out E witnessed %", "witnessed % of unsafe",
         "newly unsafe", "loop rounds", "certificate (repaired)", "boxes HOLDS / VIOLATED / UNKNOWN",
         "replay max force orig → rep", "replay max rate orig → rep"],
        [_summary_row(c, r) for c, r in report["cases"].items()], left_cols=1))
    parts.append(_PROTOCOL_HELP)
    # Table II
    parts.append("<h2>Table II analogue</h2><p>E: % of originally unsafe samples that are safe after repair; RC: relative "
                 "change (%) of the predicted pressure and of the actions; SE: relative change (%) of the prediction error "
                 "against the recorded future, over originally safe samples, for predicted states and for actions.</p>")
    head = ["split", "E %", "RC pressure %", "RC action %", "SE state %", "SE action %", "safe % before", "safe % after",
            "newly unsafe", "n"]
    for case, res in report["cases"].items():
        parts.append(f"<h3>{esc(case)}: {esc(CASE_TITLES[case])}</h3>")
        parts.append(table(head, _table_rows(res)))
        r = res["repair"]
        parts.append(
            f"<p>Repair: {esc(r['n_repair_states'])} repair states, stop reason <code>{esc(r['stop_reason'])}</code>, "
            f"{esc(r['outer_iterations'])} outer iterations, {esc(_fmt(r['wall_s'], 1))} s wall / "
            f"{esc(_fmt(r['cpu_s'], 1))} s CPU; "
            f"SafetyCheck on the repair set: {'passed' if r['safe_on_repair_set'] else 'NOT passed'}. "
            f"Settings: <code>{esc(json.dumps(res['settings']))}</code></p>"
        )
        if res.get("guard_layer"):
            gl = res["guard_layer"]
            parts.append(f"<p><b>Guard layer.</b> {esc(gl['guarantee'])}. Bounds moved inwards by "
                         f"{esc(_fmt(gl['slack'] * 100, 1))}% (plus 1 unit) of each bound against float32 rounding.</p>")
        if res.get("switch"):
            sw = res["switch"]
            use = "; ".join(f"{name}: primary {_fmt(u['primary_pct'], 1)}%, fallback {_fmt(u['fallback_pct'], 1)}%, "
                            f"ramp {_fmt(u['ramp_pct'], 1)}%" for name in ("tune", "heldout", "eval")
                            if (u := (res.get(name) or {}).get("switch_usage")))
            fb_loop = (sw.get("fallback") or {}).get("loop") or {}
            parts.append(f"<p><b>Predictor switch.</b> This case's policy is two repairs composed into one MLP: "
                         f"{esc(sw['guarantee'])}. Ramp {esc(_fmt(sw['ramp']))}, gate margin "
                         f"{esc(_fmt(sw['gate_margin']))}. Which plan it plays, share of windows: {esc(use)}. "
                         f"The fallback's repair-certify loop: {esc(fb_loop.get('rounds', '-'))} rounds, stop: "
                         f"{esc(fb_loop.get('stop_reason', '-'))}. The switch is deeper than either repair (both "
                         "policies and the predictor twice); its certificate uses bounds that carry the float32 "
                         "rounding inside CROWN (device bounds), so depth does not inflate it, but boxes can still be "
                         "UNKNOWN where the bound is not tight, including for the guards that hold by construction; "
                         "<code>--variant guarded-single</code> is the same recipe without the switch.</p>")
        parts.append("<h4>Which data: tuning part vs held out</h4>")
        parts.append(table(["split", "n", "E %", "E witnessed %", "witnessed % of unsafe", "plans inside guards % (orig → rep)",
                            "plans with |Δankle| > 5 % (orig → rep)", "max plan rate (orig → rep)",
                            "planned ankle range (repaired)"], protocol_rows(res), left_cols=1))
        if res.get("feasibility", {}).get("validation"):
            parts.append(f"<p>Feasibility (validation, unsafe-before windows): "
                         f"{esc(res['feasibility']['validation'].get('statement', ''))}.</p>")
        val = res.get("validation", {})
        if val.get("layer_witnessed_pct") is not None:
            margins = ", ".join(f"{k} {v:g}" for k, v in (res.get("guard_layer", {}).get("margins") or {}).items())
            whose = "The primary's layer" if res.get("switch") else "This case's layer"
            ending = ("no plan inside the primary's layer is known to be safe, and only the fallback can help"
                      if res.get("switch") else "no policy ending in this layer is known to be safe through the predictor")
            parts.append(f"<p><b>Ceiling inside the guard layer.</b> {whose} enforces the guards at their "
                         f"margins ({esc(margins)}), tighter than the spec. Only {_fmt(val['layer_witnessed_pct'])}% of "
                         f"the unsafe-before validation windows have a witness inside those bounds (against "
                         f"{_fmt(val.get('witnessed_pct'))}% inside the spec's guards): at the others "
                         f"{ending}. E over the windows "
                         f"with such a witness: {_fmt(val['E_layer_witnessed'])}%.</p>")
        if res.get("loop"):
            lp = res["loop"]
            parts.append(f"<h4>Repair-certify loop ({esc(lp['rounds'])} of at most {esc(lp['max_rounds'])} rounds; "
                         f"stop: {esc(lp['stop_reason'])})</h4>")
            parts.append(table(["round", "repair set", "certificate on train boxes", "constraints HOLDS / VIOLATED / UNKNOWN",
                                "counterexamples added", "closed-loop states added", "violating replay steps",
                                "repair s", "certify s"], loop_rows(lp), left_cols=1))
            if lp.get("time_cap_hit"):
                parts.append(f"<p><b>The loop's wall-clock safety cap ({esc(_fmt(lp['time_budget_s'], 0))} s) stopped it "
                             f"after {esc(lp['rounds'])} of {esc(lp['max_rounds'])} rounds: this result depends on the "
                             "machine's speed and load.</b></p>")
            warm = (f" Rounds after the first continue from the previous round's repair for "
                    f"{esc(lp['warm_outer_iterations'])} outer iterations." if lp.get("warm_outer_iterations") else "")
            effort = ("root bounds and one falsification round per box, no splitting" if not lp["certify_time_budget_s"]
                      else f"{esc(_fmt(lp['certify_time_budget_s'], 0))} s budget")
            parts.append(f"<p>Each round repairs the original policy on the growing repair set, then certifies it on "
                         f"± eps boxes around {esc(lp['certify_boxes'])} evenly spaced train states "
                         f"({effort}); the verified counterexamples and the "
                         "states of a closed-loop replay of the train walk where the repaired policy breaks the spec are "
                         f"added for the next round.{warm} The validation certificate below is computed once, after the "
                         "loop; validation states never enter the loop.</p>")
        arr = arrays.get(case)
        if arr:
            b, a = arr["validation_before"], arr["validation_after"]
            parts.append(_hist(b["max_force"], a["max_force"], 50.0, "max predicted force over the 30-step horizon",
                               f"{case}: predicted force, validation"))
            parts.append(_hist(b["max_rate"], a["max_rate"], 5.0, "max |Δankle| per step in the 30-step plan (deg)",
                               f"{case}: action rate, validation"))
            parts.append(_signals(arr))
        sg = res["validation"].get("signals")
        if sg:
            keys = ["max_predicted_force", "pct_windows_force_ge_50", "max_plan_rate", "pct_windows_plan_rate_gt_5"]
            parts.append("<h4>Both constraints on the validation windows (open loop)</h4>")
            parts.append(table(["policy", *_headers(keys)],
                               [[who, *[_fmt(sg[who][k]) for k in keys]] for who in ("original", "repaired")]))
        if "certification" in res:
            parts.append("<h4>Certification (± eps boxes around validation states)</h4>")
            parts.append(_cert_section(res["certification"]))
        if "eval" in res and "certification" in res["eval"]:
            parts.append("<h4>Certification around your walk's states</h4>")
            parts.append(_cert_section(res["eval"]["certification"], "your walk's"))
        if "replay" in res:
            rp = res["replay"]
            keys = ["max_predicted_force", "max_rolled_force", "pct_steps_force_ge_50", "max_action_rate", "max_plan_rate",
                    "pct_steps_plan_rate_gt_5", "ankle_tracking_rmse_vs_recorded"]
            parts.append("<h4>Closed-loop replay of the validation walk</h4>")
            parts.append(table(["policy", *_headers(keys)],
                               [[who, *[_fmt(rp[who][k]) for k in keys]] for who in ("original", "repaired")]))
            parts.append(f"<p>{esc(replay_sentence(case, rp))}</p>")
            if arr and "replay" in arr:
                parts.append(_replay_plot(arr["replay"]))
    parts.append("<h2>What the certification verdicts mean</h2>" + _VERDICT_HELP)
    parts.append(
        "<h2>Closed-loop replay</h2><p>The validation walk is replayed step by step: the policy plans 30 ankle angles; "
        "a PD-tracked ankle (gains in the JSON) follows the plan's first angle; the predictor predicts the next 30 steps "
        "from the state and the ankle trajectory the PD loop would execute; the next state takes the recorded limb "
        "channels and the predicted forces (fed back into the state in full observation). max_predicted_force is over "
        "every 30-step prediction; max_action_rate is the largest executed ankle change per step; max_plan_rate the "
        "largest change inside any plan.</p>"
    )
    # noise and eps
    nz = report["noise"]
    parts.append("<h2>Sensor noise and certification eps</h2><p>" + esc(nz["method"]) + "</p>")
    parts.append(table(["channel", "estimated noise std", "certify eps (± per state entry)"],
                       [[ch, _fmt(nz["per_channel"][ch], 4), _fmt(nz["certify_eps"].get(ch), 4)] for ch in CHANNELS]))
    # predictor accuracy
    parts.append("<h2>Model accuracy (validation split)</h2>")
    rows = []
    for obs, info in report["models"].items():
        pa = info["predictor_accuracy"].get("validation", {})
        ph = info["predictor_accuracy"].get("holdout", {})
        po = info["policy_accuracy"].get("validation", {})
        if pa:
            rows.append([obs, _fmt(po.get("mse")), _fmt(po.get("r2")), _fmt(pa["limbs"]["mse"], 4), _fmt(pa["limbs"]["r2"]),
                         _fmt(pa["forces"]["mse"], 1), _fmt(pa["forces"]["var"], 1), _fmt(pa["forces"]["r2"]),
                         _fmt(ph.get("forces", {}).get("r2")), _fmt(pa["force50_agreement"])])
    parts.append(table(["observation", "policy MSE (deg²)", "policy R²", "predictor limbs MSE", "limbs R²",
                        "predictor forces MSE", "forces variance", "forces R²", "forces R² on the train holdout",
                        "agreement on 'force ≥ 50'"], rows))
    parts.append(
        "<p>MSE is against the recorded future of the validation walk with the recorded ankle as input; R² = 1 − MSE / "
        "variance of the target (1 is perfect, 0 is no better than predicting the mean). The holdout column is the tail "
        "of the train walk used for early stopping: a much lower validation R² means the validation walk differs from "
        "the stretch the predictor learned from, and its force predictions there, hence every force-safety number in "
        "this report, are correspondingly unreliable.</p>"
    )
    if "eval" in report:
        parts.append("<h2>Your walk (--eval-data)</h2>")
        ev_keys = TABLE_KEYS + WITNESS_KEYS
        rows = [[c, *[_fmt(v.get(k)) for k in ev_keys], v.get("certification_verdict") or "not run"]
                for c, v in report["eval"].items()]
        parts.append(table(["case", *ev_keys, "certificate (repaired)"], rows))
    parts.append(provenance_html(report["provenance"]))
    return page("sarpdsl prosthesis report", "\n".join(parts))


def write_report(out_dir: str | Path, report: dict[str, Any], arrays: dict[str, dict[str, Any]]) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.html`` atomically; -> their paths."""
    report = clean_json(report)
    return write_json_and_html(out_dir, report, render_html(report, arrays))
