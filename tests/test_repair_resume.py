"""Checkpoints, interruption and resume: no partial files, the resumed run ends safe."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from _repair_toys import toy_models, toy_spec, toy_states
from torch import nn

from sarpdsl.errors import RepairError
from sarpdsl.networks.models import load_model, mlp, model_hash, save_model
from sarpdsl.repairing.checkpoint import load_checkpoint
from sarpdsl.repairing.sarp import repair, safety_check

ROOT = Path(__file__).resolve().parent.parent


class _StopAfter:
    """A progress callback that simulates Ctrl-C after outer iteration k."""

    def __init__(self, k: int) -> None:
        self.k = k

    def __call__(self, entry: dict[str, Any]) -> None:
        if entry["iteration"] == self.k:
            raise KeyboardInterrupt


def _no_temp_files(d: Path) -> None:
    assert not list(d.glob("*.tmp")) and not list(d.glob(".*.tmp"))


def test_interrupt_keeps_best_and_resume_matches_uninterrupted_run(tmp_path: Path) -> None:
    spec = toy_spec(rate=True)
    policy, _ = toy_models()
    s = toy_states(300)
    straight = repair(spec, policy, None, s, seed=5, progress=False)
    assert straight.safe and len(straight.history) >= 3

    ckpt = tmp_path / "run.ckpt"
    part = repair(spec, policy, None, s, seed=5, progress=False, checkpoint=ckpt, callback=_StopAfter(2))
    assert part.interrupted and part.stop_reason == "interrupted" and len(part.history) == 2
    # best-so-far: no more violating samples than any completed iteration
    assert part.violations_after == min(h["violations"] for h in part.history)
    assert safety_check(spec, part.policy, None, s)["violations"] == part.violations_after
    body = load_checkpoint(ckpt)  # loads with weights_only=True
    assert body["iteration"] == 2 and not body["finished"]
    _no_temp_files(tmp_path)

    resumed = repair(spec, policy, None, s, seed=5, progress=False, checkpoint=ckpt, resume=True)
    assert resumed.safe and not resumed.interrupted
    assert resumed.info["resumed_from_iteration"] == 2
    assert [h["violations"] for h in resumed.history] == [h["violations"] for h in straight.history]
    # optimiser, multipliers, penalty weight and RNG state all came back: bit-identical result
    assert model_hash(resumed.policy) == model_hash(straight.policy)
    _no_temp_files(tmp_path)

    again = repair(spec, policy, None, s, seed=5, progress=False, checkpoint=ckpt, resume=True)
    assert again.safe and model_hash(again.policy) == model_hash(straight.policy)  # finished run: nothing to redo


def test_resume_refuses_a_different_run_and_corrupt_files(tmp_path: Path) -> None:
    spec = toy_spec()
    policy, _ = toy_models()
    s = toy_states(100)
    ckpt = tmp_path / "c.ckpt"
    repair(spec, policy, None, s, progress=False, checkpoint=ckpt, outer_iterations=1)
    with pytest.raises(RepairError, match="different repair"):
        repair(spec, policy, None, s, progress=False, checkpoint=ckpt, resume=True, outer_iterations=1, lr=0.01)
    ckpt.write_bytes(b"garbage, not a checkpoint")
    with pytest.raises(RepairError, match="not a readable"):
        repair(spec, policy, None, s, progress=False, checkpoint=ckpt, resume=True, outer_iterations=1)
    torch.save({"format": "something-else"}, ckpt)
    with pytest.raises(RepairError, match="format tag"):
        load_checkpoint(ckpt)


def _cli_inputs(tmp_path: Path, n: int) -> list[str]:
    torch.manual_seed(0)
    policy = mlp(4, [64, 64], 2)
    with torch.no_grad():
        policy[-1].bias.add_(1.0)  # every sample of the box starts out violating a <= 1
    save_model(policy, tmp_path / "policy_in.sarpmodel")
    states = np.random.default_rng(0).uniform(-1, 1, size=(n, 4)).astype(np.float32)
    np.save(tmp_path / "states.npy", states)
    return [str(ROOT / "specs" / "toy_box.sarp"), "--policy", str(tmp_path / "policy_in.sarpmodel"),
            "--data", str(tmp_path / "states.npy"), "--no-progress"]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}


def _default_sigint() -> None:
    # a shell without job control starts background jobs with SIGINT ignored, and the child would inherit it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    """Start ``cmd`` with its output in ``log`` (a file, not a pipe: a full pipe would block the child),
    with SIGINT at its default disposition whatever this process's is (the child is what Ctrl-C tests)."""
    with log.open("wb") as fh:
        return subprocess.Popen(cmd, env=_env(), stdout=fh, stderr=subprocess.STDOUT, preexec_fn=_default_sigint)


def _wait_for_checkpoint(proc: subprocess.Popen[bytes], ckpt: Path, newer_than: int, timeout: float = 180) -> None:
    """Block until ``ckpt`` has been (re)written after ``newer_than`` (st_mtime_ns) or the run ends."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < deadline:
        if ckpt.exists() and ckpt.stat().st_mtime_ns > newer_than:
            return
        time.sleep(0.02)
    if proc.poll() is not None:
        pytest.fail(f"repair finished (status {proc.returncode}) before it could be interrupted")
    proc.kill()
    pytest.fail(f"no checkpoint after {timeout} s")


@pytest.mark.skipif(not (ROOT / "specs" / "toy_box.sarp").is_file(), reason="specs/toy_box.sarp missing")
def test_cli_killed_then_interrupted_then_resumed(tmp_path: Path) -> None:
    """SIGKILL mid-run, resume and Ctrl-C (SIGINT) that, resume again: ends safe, no partial files.

    One test for both signals: each `sarp repair` subprocess pays ~3 s of torch import.
    """
    out = tmp_path / "out"
    # 4000 samples, 4 epochs per outer iteration: ~9 outer iterations of ~0.2 s each
    args = [*_cli_inputs(tmp_path, 4000), "--out", str(out), "--seed", "1", "--epochs", "4"]
    cmd = [sys.executable, "-m", "sarpdsl", "repair", *args]
    ckpt = out / "checkpoint.sarpckpt"

    # 1. SIGKILL right after the first checkpoint: nothing can be cleaned up by the process itself
    proc = _start(cmd, tmp_path / "run1.log")
    _wait_for_checkpoint(proc, ckpt, newer_than=-1)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    killed_at = int(load_checkpoint(ckpt)["iteration"])  # whatever moment the kill hit, the checkpoint is complete
    assert killed_at >= 1
    assert not (out / "repair.json").exists()
    # what a kill in the middle of an atomic write leaves behind: the next run removes it
    stale = out / ".checkpoint.sarpckpt.abc123.tmp"
    stale.write_bytes(b"partial")

    # 2. resume, then Ctrl-C after at least one more outer iteration: the best result so far is written
    mtime = ckpt.stat().st_mtime_ns
    proc = _start([*cmd, "--resume"], tmp_path / "run2.log")
    _wait_for_checkpoint(proc, ckpt, newer_than=mtime)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    output = (tmp_path / "run2.log").read_text()
    assert proc.returncode == 130, output
    assert "continue with --resume" in output
    report = json.loads((out / "repair.json").read_text())  # complete JSON, not a partial write
    assert report["result"]["interrupted"] is True
    assert report["result"]["info"]["resumed_from_iteration"] == killed_at
    interrupted_at = int(load_checkpoint(ckpt)["iteration"])
    assert interrupted_at > killed_at
    load_model(out / "policy.sarpmodel")
    assert (out / "repair.html").read_text().rstrip().endswith("</html>")
    _no_temp_files(out)

    # 3. resume to the end
    done = subprocess.run([*cmd, "--resume"], env=_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    _no_temp_files(out)
    report = json.loads((out / "repair.json").read_text())
    assert report["result"]["safe"] is True and report["result"]["interrupted"] is False
    assert report["result"]["stop_reason"] == "safety_check_passed"
    assert report["result"]["info"]["resumed_from_iteration"] == interrupted_at
    assert len(report["result"]["history"]) > interrupted_at  # the history carried over the interruptions
    repaired = load_model(out / "policy.sarpmodel")
    states = np.load(tmp_path / "states.npy")
    from sarpdsl.language.spec import load_spec
    assert safety_check(load_spec(str(ROOT / "specs" / "toy_box.sarp")), repaired, None, states)["passed"]


def test_warm_start_continues_from_an_earlier_repair() -> None:
    """A warm-started repair starts from the earlier result's policy, multipliers and μ; the
    earlier policy is iterate 0, so the result is never worse on the repair set."""
    from sarpdsl.certification.examples import constraint, toy_layout
    from sarpdsl.certification.examples import toy_spec as box_spec
    from sarpdsl.ir import Gather

    layout = toy_layout(2, 1)
    spec = box_spec(layout, [constraint("a_max", Gather(np.array([layout.action_offset]), "a"), "<=", 1.0)],
                    lower=-np.ones(2), upper=np.ones(2))
    torch.manual_seed(0)
    policy = nn.Sequential(nn.Linear(2, 8), nn.ReLU(), nn.Linear(8, 1))
    with torch.no_grad():
        policy[2].bias.fill_(1.5)  # most states violate a <= 1
    states = np.random.default_rng(0).uniform(-1.0, 1.0, (200, 2))
    opts: dict[str, Any] = {"epochs": 2, "lr": 1e-2, "progress": False}
    first = repair(spec, policy, None, states, outer_iterations=3, **opts)
    assert first.mu > 5.0 and max(max(v) for v in first.lambdas.values()) > 0.0
    more = np.concatenate([states, np.random.default_rng(1).uniform(-1.0, 1.0, (5, 2))])
    warm = repair(spec, policy, None, more, outer_iterations=1, warm_start=first, **opts)
    h = warm.history[0]
    assert h["mu"] == first.mu  # continues the penalty schedule instead of restarting at mu0
    assert h["lambda_max"] == pytest.approx(max(max(v) for v in first.lambdas.values()))
    assert warm.violations_after <= safety_check(spec, first.policy, None, more)["violations"]
    assert warm.config["warm_start"]["mu"] == first.mu
    cold = repair(spec, policy, None, more, outer_iterations=1, **opts)
    assert cold.history[0]["mu"] == 5.0 and cold.history[0]["lambda_max"] == 0.0
    wide = repair(spec, nn.Sequential(nn.Linear(2, 4), nn.ReLU(), nn.Linear(4, 1)), None, states, outer_iterations=1,
                  **opts)
    with pytest.raises(RepairError, match="warm_start"):
        repair(spec, policy, None, states, outer_iterations=1, warm_start=wide, **opts)
