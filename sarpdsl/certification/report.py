"""Self-contained HTML certificate reports, rendered from the certificate JSON alone.

`render_certificate_html(cert)` takes the dict written by ``Certificate.to_json()`` (format
``"sarpdsl-certificate"``, version 1; keys documented in docs/certification.md) and returns
one HTML document: inline PNG plots, a Content-Security-Policy that forbids every network
load, and every user-supplied string (spec path, constraint names, sources, file names,
instance labels, configuration) HTML-escaped through `sarpdsl.reports.html.esc`.

Sections: overall verdict and what the verdicts mean; summary table; bound vs. threshold
per constraint and domain; certified/violated/unknown regions in 2-D projections of the
state space; counterexamples; provenance (spec and model hashes, backend, versions, config).

`validate_certificate(cert)` checks the format tag, version and the keys the report reads
and raises `CertificationError` with a clear message otherwise; `load_certificate(path)`
reads and validates a JSON file.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from sarpdsl.certification.certificate import leaf_methods, methods_text
from sarpdsl.errors import CertificationError
from sarpdsl.reports.html import esc, figure_img, new_figure, page, table

__all__ = ["render_certificate_html", "validate_certificate", "load_certificate", "pick_projection_dims"]

FORMAT_TAG = "sarpdsl-certificate"
VERSION = 2
READABLE_VERSIONS = (1, 2)  # version 2 adds best_found, error_budget, proofs and the new volume keys
VERDICTS = ("HOLDS", "VIOLATED", "UNKNOWN")
_COLORS = {"HOLDS": "#2ca02c", "VIOLATED": "#d62728", "UNKNOWN": "#ff9f1c"}
_MAX_BOUND_PANELS = 30
_MAX_REGION_PANELS = 8
_MAX_REGIONS_DRAWN = 4000
_MAX_CEX_ROWS = 200

_CONSTRAINT_KEYS = ("name", "domain", "verdict", "upper_bound", "threshold")


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, int | float | str):
        return False
    try:
        float(v)
    except ValueError:
        return False
    return True


def validate_certificate(cert: Any, *, source: str = "certificate") -> dict[str, Any]:
    """Check that ``cert`` is a sarpdsl certificate dict (version 1 or 2); return it. Raises CertificationError."""
    if not isinstance(cert, dict):
        raise CertificationError(f"{source}: expected a JSON object, got {type(cert).__name__}")
    tag = cert.get("format")
    if tag != FORMAT_TAG:
        raise CertificationError(f"{source}: not a sarpdsl certificate (format tag is {tag!r}, expected {FORMAT_TAG!r})")
    if cert.get("version") not in READABLE_VERSIONS:
        raise CertificationError(
            f"{source}: certificate version {cert.get('version')!r} is not supported "
            f"(this sarpdsl reads versions {', '.join(map(str, READABLE_VERSIONS))})"
        )
    if cert.get("verdict") not in VERDICTS:
        raise CertificationError(f"{source}: overall verdict {cert.get('verdict')!r} is not one of {', '.join(VERDICTS)}")
    cons = cert.get("constraints")
    if not isinstance(cons, list):
        raise CertificationError(f"{source}: `constraints` must be a list")
    for i, c in enumerate(cons):
        if not isinstance(c, dict):
            raise CertificationError(f"{source}: constraints[{i}] must be an object")
        missing = [k for k in _CONSTRAINT_KEYS if k not in c]
        if missing:
            raise CertificationError(f"{source}: constraints[{i}] lacks key(s) {', '.join(missing)}")
        if c["verdict"] not in VERDICTS:
            raise CertificationError(f"{source}: constraints[{i}] verdict {c['verdict']!r} is not one of {', '.join(VERDICTS)}")
        cex = c.get("counterexample")
        numbers = [(k, c.get(k)) for k in ("upper_bound", "threshold", "margin") if k in c]
        if isinstance(cex, dict):
            numbers += [("counterexample.value", cex.get("value"))]
            numbers += [(f"counterexample.state[{j}]", v) for j, v in enumerate(cex.get("state") or [])]
        for key, v in numbers:  # what Certificate.from_json (recheck) parses: numbers, or "inf" / "nan" strings
            if not _is_number(v):
                raise CertificationError(f"{source}: constraints[{i}].{key} is {v!r}, not a number")
    regions = cert.get("regions", [])
    if not isinstance(regions, list):
        raise CertificationError(f"{source}: `regions` must be a list")
    return cert


def load_certificate(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate a certificate JSON file."""
    from sarpdsl.files import check_input_file

    p = check_input_file(path, "certificate file", CertificationError)  # "no such" vs "is a directory"
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CertificationError(f"{p}: not a JSON file: {exc}") from exc
    return validate_certificate(data, source=str(p))


# ----------------------------------------------------------------------------- formatting


def _num(v: Any, digits: int = 8) -> str:
    """A number for tables; None -> an em dash, non-finite spelled out."""
    if v is None:
        return "—"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(f):
        return "nan"
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    return f"{f:.{digits}g}"


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _mpl_text(s: Any) -> str:
    """Text for matplotlib: no mathtext interpretation of user strings."""
    return str(s).replace("\\", "\\\\").replace("$", r"\$")


def _pct(v: Any) -> str:
    f = _finite(v)
    return "—" if f is None else f"{100.0 * f:.4g}%"


def _in_spec_terms(c: dict[str, Any]) -> str:
    """The bound stated on the user's quantity (undoing the '>=' / '==' orientation)."""
    ub, thr = _finite(c.get("upper_bound")), _finite(c.get("threshold"))
    unit = f" {c['unit']}" if c.get("unit") else ""
    sense = c.get("sense")
    if ub is None:
        return "no finite bound"
    if sense == ">=":
        lim = "—" if thr is None else _num(-thr)
        return f"min ≥ {_num(-ub)}{unit} (needs ≥ {lim}{unit})"
    if sense == "==":
        lim = "—" if thr is None else _num(thr)
        return f"max |quantity − bound| ≤ {_num(ub)}{unit} (tolerance {lim}{unit})"
    lim = "—" if thr is None else _num(thr)
    return f"max ≤ {_num(ub)}{unit} (needs ≤ {lim}{unit})"


# ----------------------------------------------------------------------------- sections


def _verdict_counts(cons: Sequence[dict[str, Any]]) -> dict[str, int]:
    counts = dict.fromkeys(VERDICTS, 0)
    for c in cons:
        counts[c["verdict"]] += 1
    return counts


def _summary_section(cert: dict[str, Any]) -> str:
    cons = cert["constraints"]
    margin = cert.get("margin")
    rows = []
    for c in cons:
        boxes = c.get("boxes") or {}
        vf = c.get("volume_fraction") or {}
        ub, thr = _finite(c.get("upper_bound")), _finite(c.get("threshold"))
        slack = None if ub is None or thr is None else thr - ub
        rows.append(
            [
                c["name"],
                c["domain"],
                c["verdict"],
                _num(c.get("upper_bound")),
                _num(c.get("threshold")),
                _num(slack),
                _num((c.get("best_found") or {}).get("value")) if isinstance(c.get("best_found"), dict) else "—",
                _num((c.get("error_budget") or {}).get("max_inference")) + " / "
                + _num((c.get("error_budget") or {}).get("max_arithmetic")),
                _num(c.get("margin", margin)),
                _in_spec_terms(c),
                "/".join(str(boxes.get(k, "—")) for k in ("holds", "violated", "unknown")) + f" of {boxes.get('total', '—')}",
                " / ".join(_pct(vf.get(k, vf.get(old))) for k, old in
                           (("holds", "holds"), ("refuted_at_point", "violated"), ("open", "unknown"))),  # v1: violated/unknown
                c.get("worst_instance", "—"),
                methods_text(leaf_methods(c.get("proofs") or [])),
                _num(c.get("time_s"), 4),
            ]
        )
    header = [
        "constraint", "domain", "verdict", "upper bound", "threshold", "slack", "best found",
        "float error budget (inference / arithmetic)", "margin", "in spec terms",
        "boxes H/V/U", "volume proved / refuted at a point / open", "worst instance", "proof leaves by method",
        "time (s)",
    ]  # fmt: skip
    sources = [[c["name"], c["domain"], c.get("sense", "—"), c.get("unit") or "—", c.get("source", "")] for c in cons]
    return (
        "<h2>Summary</h2>"
        "<p>Upper bounds and thresholds are in the oriented form: the quantity itself for <code>&lt;=</code>, "
        "minus the quantity for <code>&gt;=</code>, and |quantity − bound| for <code>==</code>. "
        "HOLDS requires upper bound ≤ threshold − margin. Slack = threshold − upper bound. "
        "Best found: the largest value verified at a concrete input (the true maximum lies between it and "
        "the upper bound). <code>guard-tail</code>: proved from the policy's final guard layer, for every input "
        "whose values stay finite (docs/certification.md, \"Guard-tail proofs\"). "
        "The float error budget (largest terms added to a bound) makes the bound hold for "
        f"the covered arithmetic: {esc(str(cert.get('dtype', 'float64')))} inference (see docs/certification.md).</p>"
        + table(header, rows, left_cols=3)
        + "<h3>Constraint sources</h3>"
        + table(["constraint", "domain", "sense", "unit", "source"], sources, left_cols=5)
    )


def _bound_plot(cert: dict[str, Any]) -> str:
    cons = [c for c in cert["constraints"] if _finite(c.get("threshold")) is not None]
    if not cons:
        return "<p>No finite thresholds to plot.</p>"
    shown = cons[:_MAX_BOUND_PANELS]
    # at most 3 panels a row, each ~360 px wide at 90 dpi: readable at 1280 px; the legend gets its
    # own strip below the panels so that it never covers the threshold line
    ncols = min(3, len(shown))
    nrows = math.ceil(len(shown) / ncols)
    # up to 4 legend entries: one row of them under 3 panels, two rows under 2, one per row under 1
    legend_cols = {1: 1, 2: 2}.get(ncols, 4)
    strip = 0.28 * math.ceil(4 / legend_cols) + 0.2
    fig, _ = new_figure(max(4.0 * ncols, 5.0), 3.3 * nrows + strip)
    fig.clf()
    grid = fig.add_gridspec(nrows + 1, ncols, height_ratios=[3.3] * nrows + [strip])
    legend: dict[str, Any] = {}
    margin = _finite(cert.get("margin")) or 0.0
    for i, c in enumerate(shown):
        ax = fig.add_subplot(grid[i // ncols, i % ncols])
        # Plot in the user's terms: for '>=' the oriented quantity is -q, so flip back (a lower bound on q).
        flip = -1.0 if c.get("sense") == ">=" else 1.0
        thr = flip * float(c["threshold"])
        ub_o = _finite(c.get("upper_bound"))
        ub = None if ub_o is None else flip * ub_o
        m = _finite(c.get("margin")) if c.get("margin") is not None else margin
        color = _COLORS[c["verdict"]]
        ys = [thr]
        ax.axhline(thr, color="black", linestyle="--", linewidth=1.2, label="limit (threshold)")
        if m:
            ax.axhline(thr - flip * m, color="gray", linestyle=":", linewidth=1.0, label="limit − margin")
        cex = c.get("counterexample")
        cex_v = _finite(cex.get("value")) if isinstance(cex, dict) else None
        if ub is not None:
            label = "certified bound (lower for ≥, upper otherwise)"
            if cex_v is not None:
                # the true extreme lies between the counterexample's value and the certified bound
                ax.plot([0, 0], [flip * cex_v, ub], color=color, linewidth=3, alpha=0.5)
            ax.plot([0], [ub], marker="o", color=color, markersize=10, linestyle="none", label=label)
            ys.append(ub)
        else:
            ax.text(0, thr, "no finite bound", ha="center", va="bottom", fontsize=8)
        if cex_v is not None:
            ax.plot([0], [flip * cex_v], marker="x", color="black", markersize=9, linestyle="none", label="counterexample")
            ys.append(flip * cex_v)
        lo_y, hi_y = min(ys), max(ys)
        pad = max(0.15 * (hi_y - lo_y), 0.02 * max(abs(lo_y), abs(hi_y)), 1e-9)
        ax.set_ylim(lo_y - pad, hi_y + pad)
        ax.set_xticks([])
        ax.set_xlim(-1, 1)
        kind = "min" if flip < 0 else ("max |q − b|" if c.get("sense") == "==" else "max")
        unit = f" [{c['unit']}]" if c.get("unit") else ""
        ax.set_ylabel(_mpl_text(f"{kind}{unit}"), fontsize=9)
        ax.set_title(_mpl_text(f"{c['name']} @ {c['domain']}\n{c['verdict']}"), fontsize=10)
        ax.tick_params(labelsize=8)
        ax.ticklabel_format(axis="y", useOffset=False)
        for handle, text in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(text, handle)
    key = fig.add_subplot(grid[nrows, :])
    key.axis("off")
    if legend:
        from matplotlib.lines import Line2D

        bound_label = "certified bound (lower for ≥, upper otherwise)"
        if bound_label in legend:  # its colour varies by verdict: show a neutral marker, say what the colour means
            del legend[bound_label]
            legend["certified bound; colour = verdict"] = Line2D([], [], marker="o", color="gray", markersize=8,
                                                                 linestyle="none")
        key.legend(list(legend.values()), list(legend), loc="center", ncol=min(len(legend), legend_cols), fontsize=9,
                   frameon=False)
    note = (
        f"<p class=\"note\">Showing the first {len(shown)} of {len(cons)} constraint/domain pairs.</p>"
        if len(cons) > len(shown)
        else ""
    )
    return (
        "<h2>Bound vs. threshold</h2>"
        "<p>One panel per constraint and domain, in the spec's own orientation (for a <code>&gt;=</code> constraint the "
        "certified value is a lower bound of the quantity): ● = certified bound (colour = verdict), dashed = the limit, "
        "dotted = the limit moved by the certification margin, × = the value the counterexample reaches. For a "
        "VIOLATED constraint the true extreme lies between × and ●.</p>"
        + note
        + figure_img(fig, "bound versus threshold per constraint and domain")
    )


def pick_projection_dims(lower: np.ndarray, upper: np.ndarray, verdicts: Sequence[str]) -> tuple[int, int]:
    """Two state dims that best show how verdicts spread: (R, Ds) region boxes -> (d0, d1).

    Score per dim: the spread (max - min) of the per-verdict mean region centres, relative to
    the dim's extent over all regions (how far apart the verdict classes lie along it), plus a
    small tie-breaker for how many distinct region extents the dim has (where splitting
    happened). Dims of zero extent (e.g. eps = 0) are never picked while others exist.
    """
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    ds = lower.shape[1]
    if ds == 1:
        return 0, 0
    centres = (lower + upper) / 2.0
    extent = upper.max(axis=0) - lower.min(axis=0)
    safe_extent = np.where(extent > 0, extent, 1.0)
    v = np.asarray(verdicts)
    means = [centres[v == k].mean(axis=0) for k in VERDICTS if np.any(v == k)]
    if len(means) >= 2:
        m = np.stack(means)
        between = (m.max(axis=0) - m.min(axis=0)) / safe_extent
    else:
        between = np.zeros(ds)
    distinct = np.array([len(np.unique(np.round(upper[:, d] - lower[:, d], 12))) for d in range(ds)], dtype=np.float64)
    score = between + 1e-3 * distinct / max(1.0, float(distinct.max())) + 1e-6 * extent / max(1e-300, float(extent.max()))
    score = np.where(extent > 0, score, -np.inf)
    order = np.argsort(-score, kind="stable")
    return int(order[0]), int(order[1])


def _region_section(cert: dict[str, Any]) -> str:
    regions = [r for r in cert.get("regions", []) if isinstance(r, dict) and "lower" in r and "upper" in r]
    if not regions:
        return "<h2>Regions</h2><p>The certificate records no regions.</p>"
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in regions:
        groups.setdefault((str(r.get("constraint", "")), str(r.get("domain", ""))), []).append(r)
    cexs: dict[tuple[str, str], list[list[float]]] = {}
    for c in cert["constraints"]:
        cex = c.get("counterexample")
        if isinstance(cex, dict) and isinstance(cex.get("state"), list):
            cexs.setdefault((str(c["name"]), str(c["domain"])), []).append(cex["state"])
    parts = [
        "<h2>Regions</h2>",
        "<p>Leaf boxes of the search, projected onto the two state dimensions along which the verdicts differ most "
        "(green = HOLDS, red = VIOLATED, orange = UNKNOWN; × = counterexample). A projection overlays boxes that differ "
        "in the other dimensions.</p>",
    ]
    keys = list(groups)[:_MAX_REGION_PANELS]
    if len(groups) > len(keys):
        parts.append(f'<p class="note">Showing {len(keys)} of {len(groups)} constraint/domain pairs.</p>')
    from matplotlib.patches import Rectangle

    for key in keys:
        rs = groups[key]
        try:
            lo = np.array([r["lower"] for r in rs], dtype=np.float64)
            hi = np.array([r["upper"] for r in rs], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise CertificationError(f"regions of {key[0]!r} on {key[1]!r} have malformed bounds: {exc}") from exc
        if lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] == 0:
            raise CertificationError(
                f"regions of {key[0]!r} on {key[1]!r}: lower has shape {lo.shape} and upper {hi.shape}; expected equal (R, Ds)"
            )
        verdicts = [str(r.get("verdict", "UNKNOWN")) for r in rs]
        d0, d1 = pick_projection_dims(lo, hi, verdicts)
        n_drawn = min(len(rs), _MAX_REGIONS_DRAWN)
        fig, ax = new_figure(5.5, 4.2)
        # a floor relative to the coordinates' size: at 1e300 an absolute 1e-12 pad leaves the limits identical
        span0 = max(hi[:, d0].max() - lo[:, d0].min(), 1e-9 * max(1.0, float(np.abs(lo[:, d0]).max())))
        span1 = max(hi[:, d1].max() - lo[:, d1].min(), 1e-9 * max(1.0, float(np.abs(lo[:, d1]).max())))
        for j in range(n_drawn):
            w = hi[j, d0] - lo[j, d0]
            h = hi[j, d1] - lo[j, d1]
            # zero-width boxes (eps = 0 in a dim) stay visible as thin slivers
            w = max(w, 0.004 * span0)
            h = max(h, 0.004 * span1)
            color = _COLORS.get(verdicts[j], "#999999")
            ax.add_patch(Rectangle((lo[j, d0], lo[j, d1]), w, h, facecolor=color, edgecolor=color, alpha=0.35, linewidth=0.5))
        for s in cexs.get(key, []):
            if len(s) == lo.shape[1]:
                ax.plot([s[d0]], [s[d1]], marker="x", color="black", markersize=8, linestyle="none")
        pad0, pad1 = 0.05 * span0, 0.05 * span1
        ax.set_xlim(lo[:, d0].min() - pad0, hi[:, d0].max() + pad0)
        ax.set_ylim(lo[:, d1].min() - pad1, hi[:, d1].max() + pad1)
        ax.set_xlabel(f"s[{d0}]")
        ax.set_ylabel(f"s[{d1}]")
        ax.set_title(_mpl_text(f"{key[0]} @ {key[1]}"), fontsize=9)
        counts = {k: verdicts.count(k) for k in VERDICTS}
        caption = (
            f"{esc(key[0])} on {esc(key[1])}: {len(rs)} regions ({counts['HOLDS']} HOLDS, {counts['VIOLATED']} VIOLATED, "
            f"{counts['UNKNOWN']} UNKNOWN), projected on s[{d0}] × s[{d1}]"
            + (f"; first {n_drawn} drawn" if n_drawn < len(rs) else "")
        )
        parts.append(f"<h3>{esc(key[0])} @ {esc(key[1])}</h3><p>{caption}</p>")
        parts.append(figure_img(fig, f"regions of {key[0]} on {key[1]}"))
    return "".join(parts)


def _state_text(state: Any, head: int = 8) -> str:
    if not isinstance(state, list):
        return esc(state)
    vals = ", ".join(_num(v, 6) for v in state[:head])
    more = f", … ({len(state)} values)" if len(state) > head else ""
    return esc(f"[{vals}{more}]")


def _counterexample_section(cert: dict[str, Any]) -> str:
    rows = []
    for c in cert["constraints"]:
        cex = c.get("counterexample")
        if isinstance(cex, dict):
            rows.append((c, cex))
    if not rows:
        return "<h2>Counterexamples</h2><p>None: no constraint is VIOLATED.</p>"
    body = [
        "<h2>Counterexamples</h2>",
        "<p>Concrete states s at which the plain models violate the constraint. "
        "value = oriented quantity at s, compare with the threshold.</p>",
        "<table><tr><th class=\"l\">constraint</th><th class=\"l\">domain</th><th>box</th><th class=\"l\">instance</th>"
        "<th>value</th><th>threshold</th><th class=\"l\">state s</th></tr>",
    ]
    for c, cex in rows[:_MAX_CEX_ROWS]:
        full = esc(json.dumps(cex.get("state"), allow_nan=True))
        body.append(
            f"<tr><td class=\"l\">{esc(c['name'])}</td><td class=\"l\">{esc(c['domain'])}</td><td>{esc(cex.get('box', '—'))}</td>"
            f"<td class=\"l\">{esc(cex.get('instance', '—'))}</td><td>{esc(_num(cex.get('value')))}</td>"
            f"<td>{esc(_num(c.get('threshold')))}</td>"
            f"<td class=\"l\"><details><summary>{_state_text(cex.get('state'))}</summary><pre>{full}</pre></details></td></tr>"
        )
    body.append("</table>")
    if len(rows) > _MAX_CEX_ROWS:
        body.append(f'<p class="note">Showing {_MAX_CEX_ROWS} of {len(rows)} counterexamples; all are in the JSON.</p>')
    return "".join(body)


def _provenance_section(cert: dict[str, Any]) -> str:
    spec = cert.get("spec") or {}
    models = cert.get("models") or {}
    rows: list[list[Any]] = [
        ["spec", spec.get("path", "—"), spec.get("sha256", "—")],
    ]
    for role in ("policy", "predictor"):
        m = models.get(role)
        if isinstance(m, dict):
            rows.append([role, m.get("path") or "(in memory)", m.get("sha256", "—")])
        else:
            rows.append([role, "none", "—"])
    timings = cert.get("timings") or {}
    run = [
        ["backend", cert.get("backend", "—")],
        ["margin", _num(cert.get("margin"))],
        ["dtype", cert.get("dtype", "—")],
        ["seed", cert.get("seed", "—")],
        *[[f"time: {k}", _num(v, 4)] for k, v in timings.items()],
    ]
    prov = cert.get("provenance") or {}
    versions = prov.get("versions") if isinstance(prov, dict) else None
    vrows = [[k, v] for k, v in versions.items()] if isinstance(versions, dict) else []
    rest = {k: v for k, v in prov.items() if k != "versions"} if isinstance(prov, dict) else {"provenance": prov}
    out = (
        "<h2>Provenance</h2><h3>Inputs</h3>"
        + table(["what", "file", "sha256"], rows, left_cols=3)
        + "<h3>Run</h3>"
        + table(["setting", "value"], run, left_cols=2)
    )
    if vrows:
        out += "<h3>Versions</h3>" + table(["package", "version"], vrows, left_cols=2)
    out += "<h3>Configuration</h3><pre>" + esc(json.dumps(rest, indent=2, sort_keys=True, default=str)) + "</pre>"
    return out


def render_certificate_html(cert_json: dict[str, Any]) -> str:
    """Certificate JSON dict -> one self-contained, escaped HTML document (string)."""
    cert = validate_certificate(cert_json)
    cons = cert["constraints"]
    counts = _verdict_counts(cons)
    verdict = cert["verdict"]
    spec_path = (cert.get("spec") or {}).get("path", "")
    has_predictor = isinstance((cert.get("models") or {}).get("predictor"), dict)
    meaning = (
        "<ul>"
        f"<li><span class=\"HOLDS\">HOLDS</span>: proved for every state in the domain: an upper bound of the "
        f"constraint quantity, sound for {esc(str(cert.get('dtype', 'float64')))} inference of the models, is at most "
        "threshold − margin.</li>"
        "<li><span class=\"VIOLATED\">VIOLATED</span>: a concrete state was found at which the plain models break the "
        "constraint (listed under Counterexamples).</li>"
        "<li><span class=\"UNKNOWN\">UNKNOWN</span>: neither proved nor refuted within the time and depth budget; "
        "the undecided volume fraction is reported. UNKNOWN is not a proof of safety.</li></ul>"
    )
    predictor_note = (
        "<p class=\"note\">The constraints read the predictive model's outputs: HOLDS means safe <em>according to the "
        "predictive model</em>, not according to the physical system.</p>"
        if has_predictor
        else ""
    )
    body = (
        f"<h1>Safety certificate: {esc(spec_path)}</h1>"
        f"<p>Overall verdict: <span class=\"{esc(verdict)}\">{esc(verdict)}</span> — "
        f"{counts['HOLDS']} HOLDS, {counts['VIOLATED']} VIOLATED, {counts['UNKNOWN']} UNKNOWN "
        f"(of {len(cons)} constraint/domain pairs).</p>"
        + meaning
        + predictor_note
        + _summary_section(cert)
        + _bound_plot(cert)
        + _region_section(cert)
        + _counterexample_section(cert)
        + _provenance_section(cert)
    )
    return page(f"sarp certificate: {spec_path}", body)
