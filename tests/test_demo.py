"""`sarp demo prosthesis --quick` end to end, as a user runs it (a subprocess), plus checks that
the numbers in the report are the numbers of the models it saved."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from sarpdsl.casestudies import prosthesis as P
from sarpdsl.casestudies.prosthesis.report import EVAL_KEYS, REPORT_FORMAT, SIGNAL_KEYS, TABLE_KEYS, WITNESS_KEYS
from sarpdsl.networks.models import load_model

ROOT = Path(__file__).resolve().parent.parent
EVAL_ROWS = slice(300, 520)  # 220 rows of the validation walk -> 181 windows


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
    return env


def _sarp(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sarpdsl", *args], cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


def _write_eval(d: Path, rows: slice = EVAL_ROWS) -> Path:
    va = P.load_walk("validation")
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / "dankle_test.npy", va.ankle[rows, None])
    np.save(d / "dfemur_dtibia_test.npy", va.limbs[rows])
    np.save(d / "force_test.npy", va.forces[rows])
    return d


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("demo")
    ev = _write_eval(base / "mywalk")
    out = base / "run"
    proc = _sarp("demo", "prosthesis", "--quick", "--out", str(out), "--eval-data", str(ev))
    assert proc.returncode == 0, proc.stderr[-4000:]
    return {"out": out, "proc": proc, "report": json.loads((out / "report.json").read_text()), "eval_dir": ev}


def _num_or_none(v: Any) -> bool:
    return v is None or (isinstance(v, int | float) and np.isfinite(v))


def test_report_files_and_documented_keys(demo: dict[str, Any]) -> None:
    out, rep = demo["out"], demo["report"]
    assert (out / "report.html").is_file()
    assert rep["format"] == REPORT_FORMAT and rep["version"] == 1
    assert set(rep["cases"]) == set(P.CASES)
    assert rep["config"]["quick"] is True and rep["config"]["seed"] == 0
    for case, res in rep["cases"].items():
        for split in ("train", "validation"):
            t = res[split]["table"]
            assert set(TABLE_KEYS) <= set(t), (case, split)
            assert all(_num_or_none(t[k]) for k in TABLE_KEYS)
            assert 0.0 <= t["safe_pct_before"] <= 100.0 and 0.0 <= t["safe_pct_after"] <= 100.0
            assert t["E"] is None or 0.0 <= t["E"] <= 100.0
        assert res["validation"]["table"]["n"] == 861
        assert res["paper_E"] == P.PAPER_E[case]
        # the models named in the report exist
        assert (out / f"repaired_{case}.sarpmodel").is_file()
    # eval.<case>.{...}: the stable keys of the user's own walk
    assert set(rep["eval"]) == set(P.CASES)
    for ev in rep["eval"].values():
        assert set(EVAL_KEYS) <= set(ev)
        assert all(_num_or_none(ev[k]) for k in TABLE_KEYS + WITNESS_KEYS)
        assert ev["n"] == 220 - P.H - P.Q + 1
        assert ev["certification_verdict"] in ("HOLDS", "VIOLATED", "UNKNOWN")
        b = ev["certification_boxes"]
        assert b["total"] == b["holds"] + b["violated"] + b["unknown"] > 0
        for who in ("original", "repaired"):
            assert set(SIGNAL_KEYS) <= set(ev["signals"][who])
    # the keys under cases.<case>: validation, its two halves, the loop
    for case, res in rep["cases"].items():
        assert res["variant"] == "guarded"
        # the default variant ends every repaired policy in the exact guard layer; the report says so
        gl = res["guard_layer"]
        assert gl["constraints"] and "by construction" in gl["guarantee"] and gl["not_covered"] == []
        # a rate-only layer (action_rate) is exact in real arithmetic; in float32 it rounds at the plans' scale
        assert ("real arithmetic" in gl["guarantee"]) == (case == "action_rate")
        if case.startswith("pressure"):  # range and rate guards hold for every plan, by construction
            assert set(gl["constraints"]) == {"ankle_range.1", "ankle_range.2", "ankle_rate"}
            for split in ("validation", "heldout"):
                assert res[split]["signals"]["repaired"]["pct_windows_inside_guards"] == 100.0
            if case == "pressure_full":  # its layer keeps the rate margin: no step above 5 deg on any walk
                # (sixth pass: at the spec's ankle range, the range margin 0)
                assert gl["margins"] == {"ankle_rate": 3.0}
                assert max(gl["step_up"]) <= 5.0 and min(gl["lower"]) >= -20.0 and max(gl["upper"]) <= 70.0
                # eighth pass: the case's policy is a predictor switch between that repair (the primary) and
                # one at the spec's 8 deg; it steps above 5 deg only where it does not play the primary's plan
                sw = res["switch"]
                assert sw["gate_constraints"] == ["pressure_limit"] and "by construction" in sw["guarantee"]
                assert sw["fallback"]["guard_layer"]["step_up"] and max(sw["fallback"]["guard_layer"]["step_up"]) > 5.0
                assert sw["fallback"]["loop"]["rounds"] >= 1
                for b in (res["validation"], res["heldout"], rep["eval"][case]):
                    sg, use = b["signals"]["repaired"], b["switch_usage"]
                    assert sg["max_plan_rate"] <= 8.0
                    assert abs(use["primary_pct"] + use["fallback_pct"] + use["ramp_pct"] - 100.0) < 1e-9
                    assert sg["pct_windows_plan_rate_gt_5"] <= 100.0 - use["primary_pct"] + 1e-9
                    # the ceiling inside the layer's bounds (a separate search, so not a subset by construction)
                    assert _num_or_none(b["E_layer_witnessed"]) and _num_or_none(b["layer_witnessed_pct"])
                assert res["feasibility"]["repair_set"]["target_aims"] == {"ankle_rate": 3.5, "pressure_limit": 3.0}
                # fifth pass: it also repairs on the train walk time-stretched (speed 0.9 and 1.1)
                assert res["settings"]["warps"] == [[0.9, 1.0], [1.1, 1.0]]
                assert res["repair"]["n_repair_states"] > 2 * res["train"]["n"]
            else:
                assert "E_layer_witnessed" not in res["validation"]  # its layer is at the spec's guards
        else:
            assert gl["constraints"] == ["action_rate"]
            assert res["validation"]["signals"]["repaired"]["max_plan_rate"] <= 5.0
        for split in ("validation", "tune", "heldout"):
            b = res[split]
            assert set(WITNESS_KEYS) <= set(b) and all(_num_or_none(b[k]) for k in ("E", *WITNESS_KEYS)), (case, split)
            for who in ("original", "repaired"):
                assert set(SIGNAL_KEYS) <= set(b["signals"][who])
        assert res["tune"]["n"] + res["heldout"]["n"] <= res["validation"]["n"]
        assert res["validation"]["certification_verdict"] == res["certification"]["repaired"]["verdict"]
        lp = res["loop"]
        assert 1 <= lp["rounds"] == len(lp["history"]) <= lp["max_rounds"]
        assert isinstance(lp["certified"], bool)
        assert lp["certified"] == (lp["history"][-1]["verdict"] == "HOLDS")
        for h, nxt in zip(lp["history"], lp["history"][1:], strict=False):
            assert nxt["repair_set"] == h["repair_set"] + h["added_states"]
    # provenance and timing
    assert {"versions", "torch_threads", "config"} <= set(rep["provenance"])
    assert rep["timing"]["total_wall_s"] > 0 and rep["timing"]["total_cpu_s"] > 0
    assert "report:" in demo["proc"].stdout


def test_docs_list_every_eval_key() -> None:
    doc = (ROOT / "docs" / "prosthesis.md").read_text()
    for k in (*EVAL_KEYS, *SIGNAL_KEYS, "loop.rounds", "loop.certified", "cases.<case>.heldout", "cases.<case>.tune",
              "pct_windows_inside_guards", "E_pressure_only"):
        assert f"`{k}`" in doc, k
    assert "eval.<case>" in doc and "LICENSE" in doc


def test_certification_summary(demo: dict[str, Any]) -> None:
    rep = demo["report"]
    noise, eps = rep["noise"]["per_channel"], rep["noise"]["certify_eps"]
    assert rep["noise"]["covers_noise"] and all(eps[c] >= noise[c] > 0 for c in P.CHANNELS)
    for case, res in rep["cases"].items():
        cert = res["certification"]
        c = P.state_channels(P.CASE_OBSERVATION[case])
        assert cert["eps_per_channel"] == pytest.approx([eps[ch] for ch in P.CHANNELS[:c]])
        for who in ("original", "repaired"):
            d = cert[who]
            assert d["verdict"] in ("HOLDS", "VIOLATED", "UNKNOWN")
            for e in d["entries"]:
                b = e["boxes"]
                assert b["total"] == d["n_boxes"] == b["holds"] + b["violated"] + b["unknown"]
                # a VIOLATED entry carries a concrete counterexample above the threshold
                if e["verdict"] == "VIOLATED":
                    assert b["violated"] > 0 and e["counterexample"]["value"] > e["threshold"]
                if e["verdict"] == "HOLDS":
                    assert b["holds"] == b["total"] and e["upper_bound"] <= e["threshold"]
                assert (sum(e["proved_by"].values()) > 0) == (b["holds"] > 0)
            if who == "repaired" and case.startswith("pressure"):  # the guard layer proves its guards on every box
                guards = [e for e in d["entries"] if e["constraint"].startswith("ankle_")]
                assert guards and all(e["verdict"] == "HOLDS" and set(e["proved_by"]) == {"guard-tail"} for e in guards)
        assert res["eval"]["certification"]["repaired"]["n_boxes"] > 0


def _windows_safe(case: str, policy: torch.nn.Module, predictor: torch.nn.Module, w: P.Windows) -> np.ndarray:
    """Plain re-computation of each case's guarded constraints (not via sarpdsl.repairing.metrics): (N,) bool."""
    with torch.no_grad():
        s = torch.from_numpy(w.states)
        a = policy(s)
        z = predictor(torch.cat([s, a], dim=1)).numpy().reshape(len(w), P.Q, 8)
    an = a.numpy()
    rate = np.abs(np.diff(an, axis=1)).max(axis=1)
    if case == "action_rate":
        return rate <= 5.0
    guards = (an.min(axis=1) >= -20.0) & (an.max(axis=1) <= 70.0) & (rate <= 8.0)
    return (z[:, :, 4:].max(axis=(1, 2)) <= 50.0 - 0.1) & guards  # `pressure < 50 margin 0.1` + the guards


def test_report_numbers_match_saved_models(demo: dict[str, Any]) -> None:
    """Reload the saved models and recompute safe %, E and RC_action on validation and on the eval walk."""
    out, rep = demo["out"], demo["report"]
    walks = {"validation": P.load_walk("validation"), "eval": P.load_walk("test", demo["eval_dir"])}
    for case in P.CASES:
        obs = P.CASE_OBSERVATION[case]
        pol = load_model(out / f"policy_{obs}.sarpmodel")
        pred = load_model(out / f"predictor_{obs}.sarpmodel")
        rep_pol = load_model(out / f"repaired_{case}.sarpmodel")
        for split, walk in walks.items():
            w = P.window_walk(walk, obs)
            t = rep["cases"][case]["validation"]["table"] if split == "validation" else rep["eval"][case]
            before, after = _windows_safe(case, pol, pred, w), _windows_safe(case, rep_pol, pred, w)
            n = len(w)
            # float32 ties at the bound could flip one window; allow one
            assert abs(100.0 * before.mean() - t["safe_pct_before"]) <= 100.0 / n + 1e-9, (case, split)
            assert abs(100.0 * after.mean() - t["safe_pct_after"]) <= 100.0 / n + 1e-9, (case, split)
            if (~before).sum() > 0 and t["E"] is not None:
                e = 100.0 * float((~before & after).sum()) / float((~before).sum())
                assert abs(e - t["E"]) <= 100.0 / float((~before).sum()) + 1e-9, (case, split)
            with torch.no_grad():
                s = torch.from_numpy(w.states)
                a0, a1 = pol(s).double(), rep_pol(s).double()
            rc = 100.0 * float(torch.linalg.norm(a1 - a0) / torch.linalg.norm(a0))
            assert rc == pytest.approx(t["RC_action"], rel=1e-3, abs=1e-3), (case, split)
            if split == "validation":
                sig = rep["cases"][case]["validation"]["signals"]
                for who, a in (("original", a0), ("repaired", a1)):
                    rate = np.abs(np.diff(a.numpy(), axis=1)).max(axis=1)
                    assert sig[who]["max_plan_rate"] == pytest.approx(float(rate.max()), rel=1e-5)
                    assert abs(sig[who]["pct_windows_plan_rate_gt_5"] - 100.0 * float(np.mean(rate > 5.0))) <= 100.0 / n


def test_replay_summary_matches_saved_models(demo: dict[str, Any]) -> None:
    out, rep = demo["out"], demo["report"]
    walk = P.load_walk("validation")
    case = "pressure_full"
    pred = load_model(out / "predictor_full.sarpmodel")
    for who, path in (("original", "policy_full"), ("repaired", f"repaired_{case}")):
        got = P.closed_loop_replay(load_model(out / f"{path}.sarpmodel"), pred, walk, "full")["summary"]
        want = rep["cases"][case]["replay"][who]
        assert want["steps"] == walk.rows - P.H
        for k in ("max_predicted_force", "max_action_rate", "max_plan_rate"):
            assert got[k] == pytest.approx(want[k], rel=1e-6), (who, k)


def test_html_is_self_contained_and_complete(demo: dict[str, Any]) -> None:
    html = (demo["out"] / "report.html").read_text()
    assert "Table II analogue" in html and "paper (Table II)" in html
    for case in P.CASES:
        assert case in html
    # plots: per case 2 histograms + signals + replay, all inline
    assert len(re.findall(r'<img[^>]+src="data:image/png;base64,', html)) >= 4 * len(P.CASES)
    assert not re.search(r'(src|href)="https?://', html)
    for word in ("HOLDS", "VIOLATED", "UNKNOWN", "Sensor noise and certification eps", "Closed-loop replay",
                 "Model accuracy", "Your walk (--eval-data)", "safe according to", "In closed loop",
                 "Both constraints on the validation windows"):
        assert word in html, word
    assert "NOT representative" in html  # a quick run says so


def test_rerun_uses_caches_and_reproduces(demo: dict[str, Any], tmp_path: Path) -> None:
    """A second run into a directory holding the first run's cache skips training and resumes the
    repair from its checkpoint (no --eval-data this time: no `eval` block)."""
    out2 = tmp_path / "again"
    shutil.copytree(demo["out"] / ".work", out2 / ".work")
    # --no-loop: the loop's certification runs on a time budget, so which counterexamples a round
    # adds can differ between runs; a single repair is the first run's round 1, from its checkpoint
    proc = _sarp("demo", "prosthesis", "--quick", "--out", str(out2), "--cases", "pressure_partial",
                 "--certify-samples", "0", "--no-loop")
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "resuming from its checkpoint" in proc.stderr
    rep2 = json.loads((out2 / "report.json").read_text())
    assert "eval" not in rep2 and set(rep2["cases"]) == {"pressure_partial"}
    assert rep2["models"]["partial"]["from_cache"] is True
    assert rep2["timing"]["train_partial"]["from_cache"] is True
    assert "certification" not in rep2["cases"]["pressure_partial"] and "loop" not in rep2["cases"]["pressure_partial"]
    first = demo["report"]["cases"]["pressure_partial"]
    r1 = first["loop"]["history"][0]
    assert rep2["cases"]["pressure_partial"]["repair"]["outer_iterations"] == r1["outer_iterations"]
    assert rep2["cases"]["pressure_partial"]["repair"]["n_repair_states"] == r1["repair_set"]
    if first["loop"]["rounds"] == 1:  # then the first run's policy is that round's: same numbers
        assert first["validation"]["table"] == rep2["cases"]["pressure_partial"]["validation"]["table"]


def test_one_process_gives_the_workers_report(demo: dict[str, Any], tmp_path: Path) -> None:
    """The demo's workers repair pressure_full's fallback beside its primary (a job of its own, whose result the case's
    worker waits for); one process repairing both in turn gives the same switch and the same scores."""
    assert "case_pressure_full_fallback" in demo["report"]["timing"]  # the fixture ran the fallback as its own job
    out = tmp_path / "one"
    proc = _sarp("demo", "prosthesis", "--quick", "--out", str(out), "--cases", "pressure_full", "--workers", "1",
                 "--certify-samples", "0")
    assert proc.returncode == 0, proc.stderr[-4000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["timing"]["workers"] == 1 and "case_pressure_full_fallback" not in rep["timing"]
    assert (out / "repaired_pressure_full.sarpmodel").read_bytes() == \
        (demo["out"] / "repaired_pressure_full.sarpmodel").read_bytes()
    one, two = rep["cases"]["pressure_full"], demo["report"]["cases"]["pressure_full"]
    for split in ("train", "tune", "heldout"):
        assert one[split]["table"] == two[split]["table"], split
    assert one["switch"]["fallback"]["loop"]["final_repair_set"] == two["switch"]["fallback"]["loop"]["final_repair_set"]


def test_bad_eval_data_is_a_clear_error(tmp_path: Path) -> None:
    ev = _write_eval(tmp_path / "bad")
    np.save(ev / "force_test.npy", np.zeros((220, 3), dtype=np.float32))
    proc = _sarp("demo", "prosthesis", "--quick", "--out", str(tmp_path / "o"), "--eval-data", str(ev), timeout=120)
    assert proc.returncode == 2
    assert "force_test.npy" in proc.stderr and "expected shape (T, 4), got (220, 3)" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o" / "report.json").exists()


def test_violated_counterexamples_are_real(demo: dict[str, Any]) -> None:
    """Every reported counterexample lies in its ± eps box and the saved models really break the limit there."""
    out, rep = demo["out"], demo["report"]
    val = {obs: P.load_windows("validation", obs) for obs in ("full", "partial")}
    checked = 0
    for case, res in rep["cases"].items():
        obs = P.CASE_OBSERVATION[case]
        pred = load_model(out / f"predictor_{obs}.sarpmodel")
        eps = np.tile(res["certification"]["eps_per_channel"], P.H)
        for who, name in (("original", f"policy_{obs}"), ("repaired", f"repaired_{case}")):
            d = res["certification"][who]
            for e in d["entries"]:
                cx = e["counterexample"]
                if cx is None:
                    continue
                s = np.asarray(cx["state"], dtype=np.float64)
                centre = val[obs].states[d["sample_rows"][cx["box"]]].astype(np.float64)
                assert np.all(np.abs(s - centre) <= eps * (1 + 1e-6) + 1e-9), (case, who)
                pol = load_model(out / f"{name}.sarpmodel").double()
                with torch.no_grad():
                    st = torch.from_numpy(s)[None, :]
                    a = pol(st)
                    z = pred.double()(torch.cat([st, a], dim=1)).numpy().reshape(P.Q, 8)
                an = a.numpy()[0]
                value = {"pressure_limit": z[:, 4:].max(), "action_rate": np.abs(np.diff(an)).max(),
                         "ankle_rate": np.abs(np.diff(an)).max(), "ankle_range.1": (-an).max(),  # -20 <= ankle
                         "ankle_range.2": an.max()}[e["constraint"]]
                assert value > e["threshold"] and value == pytest.approx(cx["value"], rel=1e-4, abs=1e-4), (case, who)
                checked += 1
    assert checked > 0  # the quick models are far from certified: some counterexample must exist


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_the_rerun_resumes(tmp_path: Path) -> None:
    """A real SIGINT during repair: exit 130, no report, the message says how to resume; the same
    command then finishes, reusing the trained models (and the repair checkpoint if one was saved)."""
    import signal
    import time

    out = tmp_path / "run"
    args = ["demo", "prosthesis", "--quick", "--out", str(out), "--cases", "pressure_partial", "--certify-samples", "0"]
    err = tmp_path / "err.txt"
    with err.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "sarpdsl", *args], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                                stderr=fh, text=True)
        t0 = time.monotonic()
        while "outer/s" not in err.read_text() and time.monotonic() - t0 < 300 and proc.poll() is None:
            time.sleep(0.2)
        assert proc.poll() is None, "the demo finished before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    text = err.read_text()
    assert proc.returncode == 130, text[-2000:]
    assert "rerun the same command" in text and "Traceback" not in text
    assert not (out / "report.json").exists() and not (out / "report.html").exists()
    again = _sarp(*args)
    assert again.returncode == 0, again.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["models"]["partial"]["from_cache"] is True


@pytest.mark.slow
def test_ctrl_c_stops_the_case_workers_and_the_rerun_resumes(tmp_path: Path) -> None:
    """With two cases in two worker processes: SIGINT to the main process stops the workers too
    (nothing of the run's process group is left), exit 130 without a traceback; the rerun
    finishes and its report records the workers."""
    import signal
    import time

    out = tmp_path / "run"
    args = ["demo", "prosthesis", "--quick", "--out", str(out), "--cases", "pressure_partial,action_rate",
            "--certify-samples", "0", "--no-feasibility", "--workers", "2"]
    err = tmp_path / "err.txt"
    with err.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "sarpdsl", *args], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                                stderr=fh, text=True, start_new_session=True)
        t0 = time.monotonic()
        while "outer/s" not in err.read_text() and time.monotonic() - t0 < 300 and proc.poll() is None:
            time.sleep(0.2)
        assert proc.poll() is None, "the demo finished before it could be interrupted"
        assert "2 worker processes" in err.read_text()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
    text = err.read_text()
    assert proc.returncode == 130, text[-2000:]
    assert "rerun the same command" in text and "Traceback" not in text
    assert not (out / "report.json").exists()
    t0 = time.monotonic()
    while True:  # the workers are gone (they share the run's process group)
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() - t0 < 30, "worker processes outlived the interrupted demo"
        time.sleep(0.2)
    again = _sarp(*args)
    assert again.returncode == 0, again.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["timing"]["workers"] == 2 and rep["config"]["workers"] == 2
    assert set(rep["cases"]) == {"pressure_partial", "action_rate"}


def test_side_effect_warning_flags_jagged_pressure_repairs() -> None:
    from sarpdsl.casestudies.prosthesis.report import side_effect_warnings

    def sig(rate_pct: float, force_pct: float) -> dict[str, float]:
        return {"pct_windows_plan_rate_gt_5": rate_pct, "max_plan_rate": 90.0, "pct_windows_force_ge_50": force_pct,
                "max_predicted_force": 60.0}

    cases = {
        "pressure_full": {"validation": {"signals": {"original": sig(20, 40), "repaired": sig(92, 0)}}},
        "pressure_partial": {"validation": {"signals": {"original": sig(20, 40), "repaired": sig(25, 0)}}},
        "action_rate": {"validation": {"signals": {"original": sig(20, 40), "repaired": sig(0, 41)}}},
    }
    w = side_effect_warnings(cases)
    assert len(w) == 1 and w[0].startswith("pressure_full") and "92%" in w[0] and "exploiting the predictor" in w[0]
    cases["action_rate"]["validation"]["signals"]["repaired"] = sig(0, 70)
    assert len(side_effect_warnings(cases)) == 2


def test_side_effect_warning_flags_plans_outside_the_guards() -> None:
    from sarpdsl.casestudies.prosthesis.report import side_effect_warnings

    def sig(inside: float) -> dict[str, float]:
        return {"pct_windows_plan_rate_gt_5": 20.0, "max_plan_rate": 20.0, "pct_windows_force_ge_50": 10.0,
                "max_predicted_force": 60.0, "pct_windows_inside_guards": inside}

    cases = {"pressure_full": {"variant": "guarded", "validation": {"signals": {"original": sig(97.3), "repaired": sig(83.2)}}},
             "pressure_partial": {"variant": "guarded",
                                  "validation": {"signals": {"original": sig(95.6), "repaired": sig(99.3)}}}}
    w = side_effect_warnings(cases)
    assert len(w) == 1 and w[0].startswith("pressure_full") and "83.2%" in w[0] and "97.3%" in w[0]
