"""The demo repairs a case's fallback in a worker of its own (`case.repair_fallback`): the result it leaves
beside the case's checkpoint is reused, a waiting worker picks it up, and the demo's report is the same as
when one process repairs both."""

from __future__ import annotations

import json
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
    model_path, json_path = C.fallback_result_paths(ck)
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
