"""Readable repair report: a self-contained HTML page (via `sarpdsl.reports.html`) and the JSON body.

`report_json` is what ``sarp repair`` writes to ``repair.json``: the result (`RepairResult.to_dict`),
the spec's constraints, optionally the metrics on a held-out evaluation split, and provenance
(versions, torch threads, configuration, seeds). `report_html` renders the same content with a
loss and a violation plot.
"""

from __future__ import annotations

from typing import Any

from sarpdsl.ir import SpecIR
from sarpdsl.repairing.result import RepairResult, _jsonable
from sarpdsl.reports import html as _html
from sarpdsl.reports.provenance import provenance

__all__ = ["report_json", "report_html"]


# what each metric of `sarpdsl.repairing.metrics.evaluate` means, for the report's tables
METRIC_HELP = {
    "n": "samples in the split",
    "safe_pct_before": "% of samples satisfying every constraint, original policy",
    "safe_pct_after": "% of samples satisfying every constraint, repaired policy",
    "E": "efficacy: % of the originally unsafe samples that are safe after repair",
    "newly_unsafe": "samples safe before and unsafe after repair (must be 0 on the repair set)",
    "RC_action": "relative change of the actions, 100·‖A_after − A_before‖/‖A_before‖ (%)",
    "RC_feature": "relative change of the predicted features (%)",
    "SE_action": "side effect: relative change of the action MSE vs the expert labels, originally safe samples (%)",
    "SE_state": "side effect: relative change of the predicted-state MSE vs the true features, originally safe samples (%)",
}


def report_json(result: RepairResult, spec: SpecIR, *, inputs: dict[str, Any] | None = None,
                evaluation: dict[str, Any] | None = None, loop: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON body of ``repair.json`` (stable top-level keys: format, spec, constraints, inputs,
    result, evaluation, loop, provenance). ``evaluation``: `sarpdsl.repairing.metrics.evaluate` on a
    held-out split, or None. ``loop``: `LoopResult.summary()` of a repair-certify loop, or None.
    Each constraint entry has the weight and repair margin the repair used."""
    pc = result.per_constraint
    return {
        "format": "sarpdsl-repair-report",
        "version": 1,
        "spec": spec.path,
        "constraints": [
            {"name": c.name, "count": c.count, "residual": str(c.residual)[:500], "threshold": c.threshold_text(),
             "unit": c.unit, "weight": pc.get(c.name, {}).get("weight", c.weight),
             "repair_margin": pc.get(c.name, {}).get("margin", result.margin)}
            for c in spec.constraints
        ],
        "inputs": dict(inputs or {}),
        "result": result.to_dict(),
        "evaluation": None if evaluation is None else _jsonable(evaluation),
        "loop": None if loop is None else _jsonable(loop),
        "provenance": provenance(result.config),
    }


def _metrics_table(m: dict[str, Any]) -> str:
    rows = [[k, "n/a" if m.get(k) is None else m[k], text] for k, text in METRIC_HELP.items()]
    return _html.table(["metric", "value", "meaning"], rows, left_cols=1)


def _plots(history: list[dict[str, Any]]) -> str:
    if not history or all(h.get("loss") is None for h in history):
        return "<p>No iteration history (single-shot repair).</p>"
    it = [h["iteration"] for h in history]
    fig, ax = _html.new_figure()
    ax.plot(it, [h["loss"] for h in history], marker="o", label="fidelity loss L")
    ax.plot(it, [max(h["penalty"], 1e-12) for h in history], marker="s", label="penalty terms")
    ax.set_yscale("log")
    ax.set_xlabel("outer iteration")
    ax.set_ylabel("value on the repair set")
    ax.legend()
    loss_img = _html.figure_img(fig, "loss per outer iteration")
    fig, ax = _html.new_figure()
    ax.plot(it, [h["violations"] for h in history], marker="o", color="#c00", label="violating samples")
    ax.plot(it, [h["margin_violations"] for h in history], marker=".", color="#e0b000", label="samples short of the margin")
    ax.set_xlabel("outer iteration")
    ax.set_ylabel("samples")
    ax.set_ylim(bottom=0)
    ax.legend()
    viol_img = _html.figure_img(fig, "violations per outer iteration")
    return loss_img + viol_img


def _loop_section(loop: dict[str, Any]) -> str:
    e = _html.esc
    verdict = "HOLDS" if loop["certified"] else "not certified"
    parts = ["<h2>Repair-certify loop</h2>",
             f"<p>{e(verdict)} after {int(loop['rounds'])} round(s); stop reason <code>{e(loop['stop_reason'])}</code>. "
             "Each round repairs the original policy on the repair set, certifies the spec's domains, and adds the "
             "verified counterexamples (and any sampled UNKNOWN points) to the repair set. The policy in this "
             "report is the last round's.</p>"]
    rows = [[h["round"], h["repair_set"], h.get("added_states", h["added_counterexamples"]), h["verdict"], h["holds"],
             h["violated"], h["unknown"], f"{h['boxes']['holds']}/{h['boxes']['total']}" if "boxes" in h else "-",
             h["repair_s"], h["certify_s"], h.get("time_s", h["repair_s"] + h["certify_s"])] for h in loop["history"]]
    parts.append(_html.table(["round", "repair set", "states added", "verdict", "HOLDS", "VIOLATED", "UNKNOWN",
                              "boxes holding", "repair (s)", "certify (s)", "round (s)"], rows, left_cols=0))
    return "\n".join(parts)


def _margin_section(result: RepairResult) -> str:
    pc = result.per_constraint
    if not pc or all(d["margin"] == 0 for d in pc.values()):
        return ""
    rows = [[name, d["unit"] or "-", d["weight"], d["margin"], d["achieved_margin"], d["margin_violations"],
             "reached" if d["margin_reached"] else "NOT reached"] for name, d in pc.items()]
    short = result.margins_not_reached()
    text = ("every constraint reached its margin on every repair sample" if not short else
            f"not reached for {', '.join(short)}: those samples satisfy the constraint, but with less room than asked")
    return ("<h2>Repair margins per constraint</h2>"
            f"<p>Repair aims for residual &lt;= tolerance - margin, each constraint in its own unit; {_html.esc(text)}.</p>"
            + _html.table(["constraint", "unit", "weight", "margin", "achieved margin (tolerance - max residual)",
                           "samples short of the margin", "margin"], rows))


def report_html(result: RepairResult, spec: SpecIR, *, inputs: dict[str, Any] | None = None,
                evaluation: dict[str, Any] | None = None, loop: dict[str, Any] | None = None) -> str:
    """A self-contained HTML report of one repair (``evaluation``: metrics on a held-out split;
    ``loop``: `LoopResult.summary()` when the repair ran in the repair-certify loop)."""
    e = _html.esc
    m = result.metrics
    verdict = "HOLDS" if result.safe else "VIOLATED"
    parts = [f"<h1>Repair report: {e(spec.path)}</h1>"]
    if result.interrupted:
        parts.append('<p class="note">The run was interrupted (Ctrl-C); this is the best result found so far. '
                     "Resume with <code>--resume</code>.</p>")
    parts.append(
        f"<p>SafetyCheck on the repair set ({m['n']} samples, tolerance {result.tolerance:g}): "
        f'<span class="{verdict}">{"PASSED" if result.safe else "FAILED"}</span>; '
        f"{result.violations_before} violating samples before, {result.violations_after} after. "
        f"Method <code>{e(result.method)}</code>, stop reason <code>{e(result.stop_reason)}</code>, "
        f"best iterate {result.best_iteration}, {result.elapsed:.2f} s wall, {result.cpu_time:.2f} s CPU.</p>"
    )
    if not result.safe:
        parts.append('<p class="note">Some repair samples still violate the spec: do not deploy this policy as repaired. '
                     "Try more outer iterations, a larger time budget, or a different method.</p>")
    if result.margin > 0 and len({d["margin"] for d in result.per_constraint.values()}) <= 1:
        parts.append(f"<p>Safety margin {result.margin:g}: {'reached' if result.margin_reached else 'not reached'} "
                     "on every repair sample (residual &lt;= tolerance - margin).</p>")
    if loop is not None:
        parts.append(_loop_section(loop))
    parts.append(_margin_section(result))
    parts.append("<h2>Constraints</h2>")
    rows = []
    for c in spec.constraints:
        pc = m.get("constraints", {}).get(c.name, {})
        rows.append([c.name, c.count, c.threshold_text(), pc.get("safe_pct_before"), pc.get("safe_pct_after"),
                     pc.get("max_residual_before"), pc.get("max_residual_after")])
    parts.append(_html.table(["constraint", "scalars", "threshold", "% safe before", "% safe after",
                              "max residual before", "max residual after"], rows))
    parts.append("<h2>Metrics on the repair set</h2>")
    parts.append(_metrics_table(m))
    if evaluation is not None:
        parts.append("<h2>Metrics on the evaluation split</h2>")
        parts.append("<p>Samples the repair never saw: how far the repair generalises.</p>")
        parts.append(_metrics_table(evaluation))
    parts.append("<h2>Progress</h2>")
    parts.append(_plots(result.history))
    hist_rows = [[h["iteration"], h["loss"], h["violations"], h["max_residual"], h["lambda_max"], h["mu"], h["time"]]
                 for h in result.history]
    parts.append(_html.table(["iteration", "loss", "violating samples", "max residual", "λ max", "μ", "time (s)"],
                             hist_rows, left_cols=0))
    parts.append("<h2>Inputs and configuration</h2>")
    parts.append(_html.table(["input", "value"], [[k, v] for k, v in (inputs or {}).items()]))
    import json

    parts.append(f"<pre>{e(json.dumps(provenance(result.config), indent=1, default=str))}</pre>")
    return _html.page(f"sarp repair: {spec.path}", "\n".join(parts))
