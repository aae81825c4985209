"""The demo repairs a case's fallback in a worker of its own (`case.repair_fallback`): the result it leaves
beside the case's checkpoint is reused, a waiting worker picks it up, and the demo's report is the same as
when one process repairs both."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from sarpdsl.casestudies.prosthesis import case as C
from sarpdsl.casestudies.prosthesis.settings import DEFAULT_SETTINGS
from sarpdsl.errors import DataError
from sarpdsl.networks.models import mlp, model_hash

SWITCH = DEFAULT_SETTINGS["pressure_full"]  # the default recipe names a fallback


def _fake_run_case(calls: list[dict[str, Any]]) -> Any:
    def run_case(case: str, policy: torch.nn.Module, predictor: torch.nn.Module, **kw: Any) -> Any:
        calls.append(kw)
        torch.manual_seed(len(calls))
        return mlp(3, [4], 2), {"repair": {"wall_s": 1.5, "history": [float("nan")]}}, {}
    return run_case


def test_the_kept_result_is_reused(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls: list[dict[str, Any]] = []
    monkeypatch.setattr(C, "run_case", _fake_run_case(calls))
    ck = tmp_path / "repair_pressure_full_x.ckpt"
    fb1, out1 = C.repair_fallback("pressure_full", mlp(3, [4], 2), mlp(5, [4], 1), settings=SWITCH, checkpoint=ck, seed=0)
    assert len(calls) == 1 and calls[0]["settings"] is SWITCH.fallback and calls[0]["repair_only"] is True
    assert calls[0]["checkpoint"] == tmp_path / "repair_pressure_full_x_fallback.ckpt"  # the fallback's own checkpoint
    (json_path,) = tmp_path.glob("repair_pressure_full_x_fallback_result_*.json")
    model_path = json_path.with_suffix(".sarpmodel")
    assert model_path.is_file() and json.loads(json_path.read_text()) == out1
    assert out1["repair"]["history"] == [None]  # as the report writes it (non-finite -> None)
    fb2, out2 = C.repair_fallback("pressure_full", mlp(3, [4], 2), mlp(5, [4], 1), settings=SWITCH, checkpoint=ck, seed=0)
    assert len(calls) == 1, "a finished fallback was repaired again"
    assert model_hash(fb2) == model_hash(fb1) and out2 == out1
    # without a checkpoint nothing is kept: every call repairs
    C.repair_fallback("pressure_full", mlp(3, [4], 2), mlp(5, [4], 1), settings=SWITCH)
    assert len(calls) == 2


def test_a_waiting_case_picks_up_the_other_workers_result(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls: list[dict[str, Any]] = []
    monkeypatch.setattr(C, "run_case", _fake_run_case(calls))
    ck = tmp_path / "repair_pressure_full_y.ckpt"
    got: dict[str, Any] = {}

    def waiter() -> None:
        got["fb"], got["out"] = C.repair_fallback("pressure_full", mlp(3, [4], 2), mlp(5, [4], 1), settings=SWITCH,
                                                  checkpoint=ck, wait=True, poll_s=0.01)
    t = threading.Thread(target=waiter)
    t.start()
    time.sleep(0.2)
    assert t.is_alive() and not calls, "the waiting case repaired the fallback itself"
    fb, out = C.repair_fallback("pressure_full", mlp(3, [4], 2), mlp(5, [4], 1), settings=SWITCH, checkpoint=ck)
    t.join(timeout=10)
    assert not t.is_alive() and len(calls) == 1
    assert model_hash(got["fb"]) == model_hash(fb) and got["out"] == out


def test_a_recipe_without_fallback_is_refused() -> None:
    with pytest.raises(DataError, match="names no fallback"):
        C.repair_fallback("pressure_partial", mlp(3, [4], 2), mlp(5, [4], 1), settings=DEFAULT_SETTINGS["pressure_partial"])


def test_other_options_or_a_corrupt_result_repair_again(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A fallback kept from a run with other loop / feasibility options is not reused; one that cannot be read is
    repaired again (and overwritten), not a traceback."""
    calls: list[dict[str, Any]] = []
    monkeypatch.setattr(C, "run_case", _fake_run_case(calls))
    ck = tmp_path / "repair_pressure_full_z.ckpt"
    args = ("pressure_full", mlp(3, [4], 2), mlp(5, [4], 1))
    C.repair_fallback(*args, settings=SWITCH, checkpoint=ck, do_loop=False, do_feasibility=False)
    C.repair_fallback(*args, settings=SWITCH, checkpoint=ck)
    assert len(calls) == 2 and calls[0]["do_loop"] is False and calls[1]["do_loop"] is True
    assert len(list(tmp_path.glob("*_fallback_result_*.json"))) == 2
    C.repair_fallback(*args, settings=SWITCH, checkpoint=ck)
    assert len(calls) == 2  # the default options' result is reused
    for suffix in (".json", ".sarpmodel"):
        for f in tmp_path.glob(f"*_fallback_result_*{suffix}"):
            f.write_bytes(f.read_bytes()[:10])  # truncated
        _fb, out = C.repair_fallback(*args, settings=SWITCH, checkpoint=ck)
        assert len(calls) == 3 + (suffix == ".sarpmodel"), suffix
        assert C.repair_fallback(*args, settings=SWITCH, checkpoint=ck)[1] == out  # and kept again, readable


WAITER = """
import os, time
def job(job, threads=None):
    open(os.path.join(job["dir"], f"{os.getpid()}.pid"), "w").close()
    if job["fail"]:
        time.sleep(0.5)
        raise ValueError("the fallback job failed")
    while True:  # the case's worker, waiting for the failed job's result
        time.sleep(0.1)
"""
DRIVER = """
import sys
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from waiter import job
from sarpdsl.casestudies.prosthesis.pipeline import _run_cases
d = sys.argv[1]
try:
    list(_run_cases({"a": {"dir": d, "fail": False}, "a:fallback": {"dir": d, "fail": True}}, 2, 1, Path(d), False, job))
except ValueError as exc:
    print("stopped:", exc, flush=True)
    sys.exit(2)
"""


def test_a_failing_job_stops_the_run_and_its_waiting_worker(tmp_path: Path) -> None:
    """The case's worker waits for its fallback's result; when the fallback job fails, the run stops with that error
    at once (it used to wait on the case's job forever) and no worker is left running."""
    (tmp_path / "waiter.py").write_text(WAITER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    proc = subprocess.run([sys.executable, "-c", DRIVER, str(tmp_path)], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "stopped: the fallback job failed" in proc.stdout, proc.stdout + proc.stderr
    pids = [int(p.stem) for p in tmp_path.glob("*.pid")]
    assert len(pids) == 2
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
