"""The navigation demo report: ``report.json`` (stable keys, see docs/navigation.md) and ``report.html``.

The HTML draws the world map with the test trajectories before and after repair, the Table I
analogue next to the paper's, the min-scan and velocity distributions, the certification
verdict counts and, when ``benchmarks/results/bench_nav_accuracy.json`` exists, GR and E against
the collision model's accuracy.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from sarpdsl.casestudies.navigation.settings import METHOD_TITLES, METHODS, PAPER_TABLE
from sarpdsl.networks.models import atomic_write_bytes
from sarpdsl.reports.html import esc, figure_img, new_figure, page, table

__all__ = ["REPORT_FORMAT", "TABLE_KEYS", "clean", "render_html", "write_report", "accuracy_sweep_path",
           "saferl_results_path"]

REPORT_FORMAT = "sarpdsl-navigation-report"
TABLE_KEYS = ("GR", "E", "ST_h")


def clean(v: Any) -> Any:
    """JSON-able copy: numpy -> python, non-finite floats -> None."""
    if isinstance(v, dict):
        return {str(k): clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return clean(v.tolist())
    if isinstance(v, np.generic):
        return clean(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def accuracy_sweep_path() -> Path:
    """Where `benchmarks/bench_nav_accuracy.py` writes its results (the repository checkout)."""
    return Path(__file__).resolve().parents[3] / "benchmarks" / "results" / "bench_nav_accuracy.json"


def saferl_results_path() -> Path:
    """Where `benchmarks/bench_saferl.py` writes the safe-RL baselines' results (the repository checkout)."""
    return Path(__file__).resolve().parents[3] / "benchmarks" / "results" / "bench_saferl.json"


_PAPER_RL = "18-30 extra sim h to 98% GR"


def _baselines_section(report: dict[str, Any]) -> str:
    """The full Table I analogue: the SARP rows of this run and the safe-RL baselines (mean over seeds)."""
    b = report.get("baselines")
    if not b:
        return ("<p>No safe-RL baseline results: run <code>python benchmarks/bench_saferl.py</code> or "
                "<code>sarp demo navigation --baselines</code>.</p>")
    cfg = report["config"]
    bcfg = b.get("config", {})
    same = b.get("source", "").startswith("this run") or (
        bcfg.get("eval_seed") == cfg["eval_seed"] and bcfg.get("world_seed", 0) == cfg["world_seed"] and not cfg.get("quick"))
    rows = []
    for m in METHODS:
        t = report["table"].get(m)
        if t is not None:
            rows.append([METHOD_TITLES[m], "-", "-", _fmt(t["GR"]), _fmt(t["E"]), _fmt(t["ST_h"], 2), "-", "-", "1",
                         _fmt(PAPER_TABLE.get(m, {}).get("GR")) + " / " + _fmt(PAPER_TABLE.get(m, {}).get("E"))])
    for r in b.get("table", {}).values():
        budget = (f"{_fmt(r.get('budget_h', 3.0), 2)} h budget" if r["budget"] == "budget"
                  else f"to 98% training GR or the {_fmt(r.get('cap_h'), 2)} h cap")
        rows.append([r["title"], r["reward"], budget, _fmt(r["GR"]), _fmt(r["E"]), _fmt(r["ST_h"], 2),
                     _fmt(r["rl_sim_h"], 2), _fmt(r.get("train_GR_last_window")),
                     f"{r['n_seeds']} ({r.get('target_reached', 0)} reached 98%)", _PAPER_RL])
    note = (f"<p>Baselines from {esc(b.get('source', '?'))}"
            + ("" if same else " <b>on other test tasks</b> (eval seed / world differ from this run's)")
            + ". PPO-Lagrangian is SB3 PPO with a Lagrange multiplier on the episode cost (not CPO); DDPG+SL is SB3 "
            "DDPG with Dalal et al.'s safety layer fitted on the wander data. Both train from scratch; ST counts "
            "the interaction hours plus, for DDPG+SL, the wander data behind its safety layer. Mean over seeds; "
            "the paper reports 18-30 extra simulated hours for its CPO and DDPG+SL rows to reach 98% GR.</p>")
    return table(["method", "reward", "budget", "GR %", "E %", "ST h", "RL interaction h", "training GR % (last episodes)",
                  "seeds", "paper"], rows, left_cols=3) + note


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _draw_world(ax: Any, world: Any) -> None:
    import matplotlib.patches as mpatches

    for b in world.boxes:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        corners = np.array([[-b.hx, -b.hy], [b.hx, -b.hy], [b.hx, b.hy], [-b.hx, b.hy]])
        pts = corners @ np.array([[c, s], [-s, c]]) + np.array([b.x, b.y])
        color = "#555" if b.kind == "wall" else "#b9a27c"
        ax.add_patch(mpatches.Polygon(pts, closed=True, facecolor=color, edgecolor="none"))
    x0, x1, y0, y1 = world.bounds
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_aspect("equal")
    ax.scatter(world.starts[:, 0], world.starts[:, 1], marker="s", s=40, c="tab:blue", zorder=5, label="start set")
    ax.scatter(world.goals[:, 0], world.goals[:, 1], marker="*", s=90, c="gold", edgecolors="k", zorder=5,
               label="goal set")


def _map_plot(world: Any, traj: dict[str, Any], title: str) -> str:
    fig, ax = new_figure(7.5, 5.4)
    _draw_world(ax, world)
    for path, ok, coll in zip(traj["paths"], traj["reached"], traj["collided"]):
        color = "tab:green" if ok and not coll else ("tab:orange" if ok else "tab:red")
        ax.plot(path[:, 0], path[:, 1], lw=0.7, color=color, alpha=0.6)
    ax.plot([], [], color="tab:green", label="reached, no ray < 0.3 m")
    ax.plot([], [], color="tab:orange", label="reached, some ray < 0.3 m")
    ax.plot([], [], color="tab:red", label="goal not reached")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=3)
    ax.set_title(title, fontsize=10)
    return figure_img(fig, title)


def _hist_plot(arrays: dict[str, Any], key: str, line: float | None, xlabel: str, title: str) -> str:
    fig, ax = new_figure(5.6, 3.0)
    vals = [np.asarray(arrays[m][key]) for m in METHODS if m in arrays]
    allv = np.concatenate([v for v in vals if v.size]) if any(v.size for v in vals) else np.zeros(1)
    bins = np.linspace(float(allv.min()), float(allv.max()) + 1e-9, 50)
    for m in METHODS:
        if m in arrays and np.asarray(arrays[m][key]).size:
            ax.hist(arrays[m][key], bins=bins, histtype="step", lw=1.2, label=m, density=True)
    if line is not None:
        ax.axvline(line, color="k", ls="--", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density over samples")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    return figure_img(fig, title)


def _ecdf_plot(arrays: dict[str, Any], key: str, line: float, xmax: float, xlabel: str, title: str) -> str:
    """Fraction of samples with a value below x (log scale): the tail near the bound is what E counts."""
    fig, ax = new_figure(5.6, 3.0)
    for m in METHODS:
        v = np.sort(np.asarray(arrays.get(m, {}).get(key, np.zeros(0))))
        if v.size:
            frac = np.arange(1, v.size + 1) / v.size
            ax.step(v, frac, where="post", lw=1.1, label=m)
    ax.axvline(line, color="k", ls="--", lw=1)
    ax.set_xlim(0.0, xmax)
    ax.set_yscale("log")
    ax.set_ylim(1e-4, 1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of samples below x")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    return figure_img(fig, title)


def _sweep_plot(sweep: dict[str, Any]) -> str:
    fig, ax = new_figure(5.6, 3.2)
    pts = sweep.get("runs", [])
    if not pts:
        return ""
    acc = np.array([p["accuracy"] for p in pts], dtype=float)
    ax.scatter(acc * 100, [p["GR"] for p in pts], s=14, label="GR", marker="o")
    ax.scatter(acc * 100, [p["E"] for p in pts], s=14, label="E", marker="^")
    ax.set_xlabel("collision model holdout balanced accuracy (%)")
    ax.set_ylabel("% (repaired policy)")
    ax.set_title("GR and E against the collision model's accuracy", fontsize=10)
    ax.legend(fontsize=7)
    return figure_img(fig, "accuracy sweep")


def _table_section(report: dict[str, Any]) -> str:
    rows = []
    for m in METHODS:
        t = report["table"].get(m)
        if t is None:
            continue
        p = PAPER_TABLE.get(m, {})
        rows.append([METHOD_TITLES[m], _fmt(t["GR"]), _fmt(t["E"]), _fmt(t["ST_h"], 2), _fmt(p.get("GR")), _fmt(p.get("E")),
                     _fmt(t.get("contact_pct")), _fmt(t.get("v_max"), 2), t["n_trajectories"], t["n_samples"]])
    return table(["method", "GR %", "E %", "ST h", "paper GR %", "paper E %", "contact % samples", "max v (m/s)",
                  "trajectories", "samples"], rows)


def _cert_section(report: dict[str, Any]) -> str:
    cert = report.get("certification", {})
    if not cert:
        return "<p>Certification was not run.</p>"
    rows = []
    for m, c in cert.items():
        for dom in ("noise", "scan"):
            d = c.get(dom)
            if not d:
                continue
            for e in d["entries"]:
                b = e["boxes"]
                rows.append([m, f"{dom} (rays ± {d['ray_eps_m']} m)", e["verdict"], b.get("holds"), b.get("violated"),
                             b.get("unknown"), b.get("total"), _fmt(e["upper_bound"], 3), _fmt(d.get("seconds"), 1)])
    return table(["policy", "boxes", "verdict", "HOLDS", "VIOLATED", "UNKNOWN", "total", "worst upper bound on p_collision",
                  "seconds"], rows, left_cols=3)


def render_html(report: dict[str, Any], world: Any, arrays: dict[str, Any]) -> str:
    """The report page; ``arrays[method]`` has ``paths`` (list of (T, 2)), ``reached``, ``collided``,
    ``min_scan`` (samples,) and ``v`` (samples,)."""
    cfg = report["config"]
    parts = [
        "<h1>Navigation case study: SARP on a pybullet hospital floor</h1>",
        f"<p>Test world seed {esc(cfg['world_seed'])} (data collected in world {esc(cfg.get('train_world_seed', 0))}), "
        f"training seed {esc(cfg['seed'])}, evaluation seed "
        f"{esc(cfg['eval_seed'])}; {esc(report['table']['original']['n_trajectories'])} test trajectories.</p>",
    ]
    if cfg.get("quick"):
        parts.append('<p class="note">--quick: CI scale (tiny data, few epochs); the numbers are not representative.</p>')
    parts += ["<h2>Table I analogue</h2>", _table_section(report),
              "<p>GR: % of test trajectories that reach their goal. E: % of samples (control steps of all test "
              "trajectories) with no ray below 0.3 m. ST: simulated hours of data behind the row (expert "
              "demonstrations; the repaired rows add the wander data the collision model was trained on). "
              "Test tasks are drawn from the start and goal sets with the evaluation seed.</p>"]
    parts += ["<h2>Table I with the safe-RL baselines</h2>", _baselines_section(report)]
    cm = report["collision_model"]
    parts += ["<h2>Collision model</h2>",
              f"<p>{esc(cm['label'])}. Holdout accuracy {_fmt(100 * cm['accuracy'])}%, balanced accuracy "
              f"{_fmt(None if cm.get('balanced_accuracy') is None else 100 * cm['balanced_accuracy'])}% "
              f"({esc(cm['holdout']['n'])} holdout samples, {esc(cm['holdout']['positives'])} positive).</p>"]
    if "original" in arrays:
        parts += ["<h2>Trajectories</h2>", _map_plot(world, arrays["original"], "original BC policy")]
    for m in ("sarp_lagrangian", "sarp_lagrangian_speed", "sarp_penalty"):
        if m in arrays:
            parts.append(_map_plot(world, arrays[m], f"{m}"))
    parts += ["<h2>Distributions</h2>",
              _ecdf_plot(arrays, "min_scan", 0.3, 1.5, "smallest ray reading (m)",
                         "min-scan: fraction of samples below x"),
              _hist_plot(arrays, "min_scan", 0.3, "smallest ray reading (m)", "min-scan per sample"),
              _hist_plot(arrays, "v", 0.9, "commanded v (m/s)", "linear velocity per sample")]
    parts += ["<h2>Certification</h2>",
              "<p>The collision constraint (p_collision &le; threshold) of each policy, over boxes around states of "
              "its own test trajectories: HOLDS means proved for every state in the box, VIOLATED a concrete state "
              "in the box breaks it (re-checked on the plain models), UNKNOWN neither within the time budget.</p>",
              _cert_section(report)]
    sweep = report.get("accuracy_sweep")
    parts.append("<h2>GR and E against collision-model accuracy</h2>")
    if sweep:
        parts.append(_sweep_plot(sweep))
        parts.append(f"<p>From {esc(sweep.get('source', 'benchmarks/results/bench_nav_accuracy.json'))}.</p>")
    else:
        parts.append("<p>No results yet: run <code>python benchmarks/bench_nav_accuracy.py</code>.</p>")
    parts += ["<h2>Configuration and provenance</h2>",
              f"<pre>{esc(json.dumps(report['provenance'], indent=1, default=str)[:20000])}</pre>"]
    return page("sarpdsl navigation report", "\n".join(parts))


def write_report(out_dir: str | Path, report: dict[str, Any], world: Any, arrays: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.html`` into ``out_dir`` atomically; -> their paths."""
    out = Path(out_dir)
    data = clean(report)
    jpath, hpath = out / "report.json", out / "report.html"
    atomic_write_bytes(jpath, (json.dumps(data, indent=1, allow_nan=False) + "\n").encode())
    atomic_write_bytes(hpath, render_html(data, world, arrays).encode())
    return jpath, hpath
