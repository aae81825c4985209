"""Red-team findings (session 11): output paths, signals, API errors, array dtypes, messages.

Each bad input is one line on stderr (exit 2) or a `SarpError` from Python, with no traceback;
output paths are checked before the work starts. All fast: no training, no demo run.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import sarpdsl
from sarpdsl.cli import build_parser, main

SPEC_TEXT = """\
state  x[4]
action a[2]
constraint a_max: a <= 0
certify box:
    over x in [-0.5, 0.5]
    ensure a_max
"""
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
