"""Red-team findings (session 11): output paths, signals, API errors, array dtypes, messages.

Each bad input is one line on stderr (exit 2) or a `SarpError` from Python, with no traceback;
output paths are checked before the work starts. All fast: no training, no demo run.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import sarpdsl
from sarpdsl.cli import build_parser, main
from sarpdsl.language.spec import as_spec

SPEC_TEXT = """\
state  x[4]
action a[2]
constraint a_max: a <= 0
certify box:
    over x in [-0.5, 0.5]
    ensure a_max
"""
ROOT = Path(__file__).resolve().parent.parent
# a directory that exists and that os.access calls writable for root, but where nothing can be created
UNCREATABLE = Path("/proc")


def _policy() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    spec = tmp_path / "limits.sarp"
    spec.write_text(SPEC_TEXT)
    policy = tmp_path / "policy.sarpmodel"
    sarpdsl.save_model(_policy(), policy)
    states = tmp_path / "states.npy"
    np.save(states, np.random.default_rng(0).uniform(-0.5, 0.5, (32, 4)))
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory\n")
    return {"spec": spec, "policy": policy, "states": states, "file": a_file, "dir": tmp_path}


def _one_line_error(status: int, captured: pytest.CaptureResult[str], *words: str) -> str:
    assert status == 2, (status, captured.err)
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("error: ") and "Traceback" not in captured.err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("work started before the output path was checked")
    build_parser()  # the command modules import their names before the patching, not while it lasts
    import sarpdsl.certification
    import sarpdsl.certification.ceiling
    import sarpdsl.certification.export
    import sarpdsl.language.spec
    import sarpdsl.repairing.sarp
    monkeypatch.setattr(sarpdsl.certification, "certify", boom)
    monkeypatch.setattr(sarpdsl.certification.ceiling, "feasibility", boom)
    monkeypatch.setattr(sarpdsl.certification.export, "export_queries", boom)
    monkeypatch.setattr(sarpdsl.repairing.sarp, "repair", boom)
    monkeypatch.setattr(sarpdsl.language.spec, "load_spec", boom)


# ----------------------------------------------------------------------------- 1. output paths


@pytest.mark.skipif(not (UNCREATABLE.is_dir() and os.access(UNCREATABLE, os.W_OK)), reason="needs /proc as root")
def test_out_that_cannot_be_created_fails_before_the_work(files: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    _no_work(monkeypatch)
    nope = str(UNCREATABLE / "nope")
    common = [str(files["spec"]), "--policy", str(files["policy"])]
    for argv in (["certify", *common, "--out", nope],
                 ["repair", *common, "--data", str(files["states"]), "--out", nope],
                 ["export", *common, "--out", nope],
                 ["feasible", str(files["spec"]), "--samples", str(files["states"]), "--out", nope],
                 ["demo", "prosthesis", "--quick", "--out", nope],
                 ["demo", "navigation", "--quick", "--out", nope]):
        _one_line_error(main(argv), capsys.readouterr(), f"--out {nope}: cannot be created")
    cdir = files["dir"] / "c"
    cdir.mkdir()
    (cdir / "certificate.json").write_text("{}")
    _one_line_error(main(["report", str(cdir / "certificate.json"), "--out", nope + ".html"]), capsys.readouterr(),
                    "cannot be created")
    assert not any(p.name.startswith(".sarp-probe-") for p in files["dir"].rglob("*"))


def test_feasible_out_naming_a_file_fails_before_the_work(files: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    _no_work(monkeypatch)
    argv = ["feasible", str(files["spec"]), "--samples", str(files["states"]), "--out"]
    _one_line_error(main([*argv, str(files["file"])]), capsys.readouterr(), "is a file, expected a directory")
    _one_line_error(main([*argv, str(files["file"] / "sub")]), capsys.readouterr(), "is a file, not a directory")


def test_an_os_error_during_a_command_is_one_line_naming_the_path(capsys: pytest.CaptureFixture[str],
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    import sarpdsl.cli.commands.check as check

    def fail(args: object) -> int:
        raise IsADirectoryError(21, "Is a directory", "/some/where/out.json")
    monkeypatch.setattr(check, "run", fail)
    _one_line_error(main(["check", "x.sarp"]), capsys.readouterr(), "/some/where/out.json: Is a directory")


# ----------------------------------------------------------------------------- 2. SIGTERM as Ctrl-C


class _Unhandled(Exception):
    pass


def _unhandled(signum: int, frame: object) -> None:
    raise _Unhandled("SIGTERM reached the test: the command did not handle it")


@pytest.fixture()
def sigterm_fallback() -> Iterator[None]:
    """Without the fix a SIGTERM would kill pytest itself: this handler fails the test instead."""
    old = signal.signal(signal.SIGTERM, _unhandled)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _sigterm_self() -> None:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(1)  # the handler raises here, before this sleep ends


def test_sigterm_during_certify_is_an_interruption_exit_143(files: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                                            monkeypatch: pytest.MonkeyPatch, sigterm_fallback: None) -> None:
    build_parser()
    import sarpdsl.certification

    def certify(*args: object, **kwargs: object) -> None:
        _sigterm_self()
        raise AssertionError("SIGTERM did not interrupt")
    monkeypatch.setattr(sarpdsl.certification, "certify", certify)
    status = main(["certify", str(files["spec"]), "--policy", str(files["policy"]), "--out", str(files["dir"] / "c")])
    err = capsys.readouterr().err
    assert status == 143 and err.splitlines() == ["interrupted (SIGTERM)"], (status, err)
    assert signal.getsignal(signal.SIGTERM) is _unhandled  # restored after the command


def test_sigterm_during_repair_writes_the_best_result_and_resumes(
        files: dict[str, Path], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        sigterm_fallback: None) -> None:
    import sarpdsl.repairing.outer as outer

    torch.manual_seed(0)
    policy = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 2))
    with torch.no_grad():
        policy[-1].bias.add_(1.0)  # every state starts out violating a <= 0
    sarpdsl.save_model(policy, files["policy"])
    saves: list[int] = []
    real_save = outer.save_checkpoint

    def save_then_term(path: Path, state: dict[str, object]) -> None:
        real_save(path, state)
        saves.append(int(state["iteration"]))  # type: ignore[call-overload]
        if len(saves) == 2:  # after the first outer iteration's checkpoint
            os.kill(os.getpid(), signal.SIGTERM)
    monkeypatch.setattr(outer, "save_checkpoint", save_then_term)
    out = files["dir"] / "r"
    argv = ["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(files["states"]),
            "--out", str(out), "--no-progress", "--epochs", "1", "--outer-iterations", "6"]
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 143, err
    assert "continue with --resume" in err and "Traceback" not in err
    report = json.loads((out / "repair.json").read_text())
    assert report["result"]["interrupted"] is True
    monkeypatch.setattr(outer, "save_checkpoint", real_save)
    assert main([*argv, "--resume"]) in (0, 1)
    capsys.readouterr()
    report = json.loads((out / "repair.json").read_text())
    assert report["result"]["interrupted"] is False and report["result"]["info"]["resumed_from_iteration"] >= 1


SLEEPER = '''
import os, time
def job(job, threads=None):
    (open(os.path.join(job["dir"], f"{os.getpid()}.pid"), "w")).close()
    time.sleep(60)
'''
DRIVER = '''
import sys
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from sleeper import job
from sarpdsl.casestudies.prosthesis.pipeline import _run_cases
from sarpdsl.interrupts import sigterm_as_interrupt
with sigterm_as_interrupt():
    try:
        list(_run_cases({"a": {"dir": sys.argv[1]}, "b": {"dir": sys.argv[1]}}, 2, 1, Path(sys.argv[1]), False, job))
    except KeyboardInterrupt as exc:
        print("stopped:", type(exc).__name__, flush=True)
        sys.exit(143)
'''


def test_sigterm_stops_the_demo_case_workers(tmp_path: Path) -> None:
    (tmp_path / "sleeper.py").write_text(SLEEPER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    t0 = time.monotonic()
    while len(list(tmp_path.glob("*.pid"))) < 2:
        assert proc.poll() is None and time.monotonic() - t0 < 30, proc.stdout.read() if proc.stdout else ""
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 143 and "stopped: Terminated" in out and "Traceback" not in out, out
    for pid in (int(p.stem) for p in tmp_path.glob("*.pid")):  # no orphan left running
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


# ----------------------------------------------------------------------------- 3. the Python API raises SarpError


def test_model_writers_raise_output_error(files: dict[str, Path]) -> None:
    from sarpdsl.errors import OutputError

    with pytest.raises(OutputError, match="is a directory"):
        sarpdsl.save_model(_policy(), files["dir"])
    with pytest.raises(OutputError, match="cannot be written"):
        sarpdsl.export_onnx(_policy(), files["file"] / "x.onnx")  # under a file
    with pytest.raises(OutputError, match="cannot be written"):
        sarpdsl.save_model(_policy(), files["file"] / "sub" / "p.sarpmodel")


@pytest.mark.parametrize(("arg", "words"), [(None, "got NoneType"), (42, "got int"), (b"x.sarp", "got bytes"),
                                            ("", "the spec path is empty"), ("  ", "the spec path is empty")])
def test_load_spec_of_a_non_path(arg: object, words: str) -> None:
    from sarpdsl.errors import SpecError

    with pytest.raises(SpecError) as exc:
        sarpdsl.load_spec(arg)  # type: ignore[arg-type]
    assert words in str(exc.value) and "directory" not in str(exc.value)


@pytest.mark.parametrize("seed", ["x", 1.5, True, -1, 2**64])
def test_bad_seed_is_a_repair_error(seed: object) -> None:
    from sarpdsl.errors import RepairError

    states = np.zeros((4, 4))
    for call in (lambda: sarpdsl.repair(SPEC_TEXT, _policy(), None, states, progress=False, seed=seed),
                 lambda: sarpdsl.feasibility(SPEC_TEXT, None, states, seed=seed),
                 lambda: sarpdsl.repair_until_certified(SPEC_TEXT, _policy(), None, states, seed=seed)):
        with pytest.raises(RepairError, match="seed must be an integer"):
            call()
    from sarpdsl.errors import CertificationError

    with pytest.raises(CertificationError, match="seed must be an integer"):
        sarpdsl.certify(SPEC_TEXT, _policy(), None, seed=seed, time_budget=1)


# ----------------------------------------------------------------------------- 4. one rule for array dtypes


def _arrays(rng: np.random.Generator, n: int, d: int) -> dict[str, np.ndarray]:
    ok = rng.uniform(-0.5, 0.5, (n, d))
    huge = ok.copy()
    huge[3, 1] = 1e300
    return {"ok": ok, "be": ok.astype(">f8"), "complex": ok + 0.5j, "bool": ok > 0, "huge": huge}


@pytest.mark.parametrize(("kind", "words"), [("complex", "dtype complex128, expected real numbers"),
                                             ("bool", "dtype bool, expected real numbers"),
                                             ("huge", "beyond float32's range")])
def test_repair_and_certify_refuse_the_same_arrays(kind: str, words: str, files: dict[str, Path],
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from sarpdsl.cli.commands.certify import load_samples
    from sarpdsl.errors import DataError

    arr = _arrays(np.random.default_rng(0), 32, 4)[kind]
    np.save(files["dir"] / "a.npy", arr)
    status = main(["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(files["dir"] / "a.npy"),
                   "--out", str(files["dir"] / "r"), "--no-progress"])
    line = _one_line_error(status, capsys.readouterr(), words)
    assert "non-finite" not in line
    if kind == "huge":
        assert "first at row 3" in line
    with pytest.raises(DataError, match=words):
        load_samples(files["dir"] / "a.npy", as_spec(SPEC_TEXT).layout.state)
    with pytest.raises(DataError, match=words):
        sarpdsl.repair(SPEC_TEXT, _policy(), None, torch.as_tensor(arr) if kind != "huge" else arr, progress=False)
    with pytest.raises(DataError, match=words):
        sarpdsl.feasibility(SPEC_TEXT, None, arr)
    with pytest.raises(DataError, match=words):
        sarpdsl.repair(SPEC_TEXT, _policy(), None, arr, method="qp", progress=False)


def test_big_endian_arrays_are_accepted_everywhere(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    from sarpdsl.cli.commands.certify import load_samples
    from sarpdsl.repairing.metrics import as_tensor

    arrays = _arrays(np.random.default_rng(0), 32, 4)
    be = arrays["be"]
    assert be.dtype.byteorder == ">"
    np.save(files["dir"] / "be.npy", be)
    assert np.array_equal(load_samples(files["dir"] / "be.npy", as_spec(SPEC_TEXT).layout.state), arrays["ok"])
    assert torch.equal(as_tensor("states", be, torch.float64), torch.as_tensor(arrays["ok"]))
    status = main(["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(files["dir"] / "be.npy"),
                   "--out", str(files["dir"] / "r"), "--no-progress", "--outer-iterations", "1", "--epochs", "1"])
    assert status in (0, 1), capsys.readouterr().err


# ----------------------------------------------------------------------------- 5. messages


class _Evil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("pickled code ran",))


def test_a_raw_pickle_as_policy_is_one_line_without_torch_warnings(files: dict[str, Path],
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import pickle
    import warnings

    raw = files["dir"] / "raw.sarpmodel"
    raw.write_bytes(pickle.dumps(_Evil(), protocol=4))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        status = main(["certify", str(files["spec"]), "--policy", str(raw), "--out", str(files["dir"] / "c")])
    _one_line_error(status, capsys.readouterr(), str(raw))
    assert [str(w.message) for w in seen] == []


def test_a_pickled_checkpoint_is_refused_naming_its_kind_without_torch_advice(files: dict[str, Path]) -> None:
    from sarpdsl.errors import RepairError

    ckpt = files["dir"] / "feasibility.sarpckpt"
    torch.save({"obj": _Evil()}, ckpt)
    with pytest.raises(RepairError) as exc:
        sarpdsl.feasibility(SPEC_TEXT, None, np.zeros((4, 4)), checkpoint=ckpt, resume=True, progress=False)
    text = str(exc.value)
    assert "feasibility checkpoint" in text and "repair checkpoint" not in text
    assert "pickled Python objects" in text and "weights_only" not in text and "will likely succeed" not in text
    assert len(text.splitlines()) == 1


def test_certify_samples_errors_name_the_file(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    bad = files["dir"] / "nan.npy"
    arr = np.zeros((4, 4))
    arr[2, 1] = np.nan
    np.save(bad, arr)
    status = main(["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(files["states"]),
                   "--out", str(files["dir"] / "r"), "--no-progress", "--until-certified", "--certify-samples", str(bad)])
    _one_line_error(status, capsys.readouterr(), f"{bad}: states contain non-finite values", "first at row 2")


def test_report_refuses_a_certificate_whose_numbers_are_not_numbers(files: dict[str, Path],
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from sarpdsl.certification.report import FORMAT_TAG

    entry = {"name": "a_max", "domain": "box", "verdict": "HOLDS", "upper_bound": -0.5, "threshold": 0.0}
    cert = {"format": FORMAT_TAG, "version": 2, "verdict": "HOLDS", "constraints": [entry]}
    path = files["dir"] / "certificate.json"
    path.write_text(json.dumps(cert))
    assert main(["report", str(path), "--out", str(files["dir"] / "ok.html")]) == 0
    capsys.readouterr()
    for key, value in (("upper_bound", "hello"), ("threshold", None), ("upper_bound", True)):
        path.write_text(json.dumps({**cert, "constraints": [{**entry, key: value}]}))
        _one_line_error(main(["report", str(path), "--out", str(files["dir"] / "bad.html")]), capsys.readouterr(),
                        f"constraints[0].{key} is {value!r}, not a number")
        assert not (files["dir"] / "bad.html").exists()
    path.write_text(json.dumps({**cert, "constraints": [{**entry, "upper_bound": "-inf"}]}))  # non-finite: a string
    assert main(["report", str(path), "--out", str(files["dir"] / "ok.html")]) == 0


def test_samples_with_swapped_axes_are_refused_by_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """(M, 8, 10) samples for obs[t=10, ch=8] have the right entry count but not the layout: the loader flattened
    them into scrambled states and certified those. Now a one-line error naming both shapes."""
    spec = tmp_path / "obs.sarp"
    spec.write_text("state obs[t=10, ch=8]\naction a[1]\nconstraint c: a <= 5.0\n"
                    "certify near:\n    around samples eps 0.1\n    ensure c\n")
    pol = tmp_path / "p.sarpmodel"
    sarpdsl.save_model(nn.Sequential(nn.Linear(80, 1)), pol)
    good = np.random.default_rng(0).random((3, 10, 8))
    np.save(tmp_path / "good.npy", good)
    np.save(tmp_path / "swapped.npy", good.transpose(0, 2, 1))
    base = ["certify", str(spec), "--policy", str(pol), "--no-progress", "--time-budget", "1", "--no-html"]
    assert main([*base, "--samples", str(tmp_path / "good.npy"), "--out", str(tmp_path / "c1")]) in (0, 1)
    capsys.readouterr()
    line = _one_line_error(main([*base, "--samples", str(tmp_path / "swapped.npy"), "--out", str(tmp_path / "c2")]),
                           capsys.readouterr(), "(3, 8, 10)")
    assert "(N, 80) or (N, 10, 8)" in line
