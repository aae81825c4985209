"""README's "Bring your own model" section runs as written: its Python block, then its shell block.

The blocks are extracted from README.md and run in a temporary directory; ``sarp`` is a shim
on PATH that runs this tree's ``python -m sarpdsl``.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from sarpdsl.cli import main

ROOT = Path(__file__).resolve().parent.parent


def _blocks() -> list[tuple[str, str]]:
    text = (ROOT / "README.md").read_text()
    assert "\n## Bring your own model\n" in text
    section = text.split("\n## Bring your own model\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```(\w+)\n(.*?)```", section, re.S)


def test_readme_section_has_a_python_and_a_cli_part() -> None:
    kinds = [k for k, _ in _blocks()]
    assert kinds == ["python", "bash"]
    py, sh = (code for _, code in _blocks())
    assert "class Policy(nn.Module)" in py and "sarpdsl.repair(" in py and "sarpdsl.certify(" in py
    assert "sarp repair" in sh and "sarp certify" in sh


def test_readme_bring_your_own_model_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    # in-process (saves an interpreter start per step); the shell lines go through sarpdsl.cli.main
    (py_code, sh_code) = (code for _, code in _blocks())
    monkeypatch.chdir(tmp_path)
    exec(compile(py_code, "README.md (Bring your own model)", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out.splitlines()
    before, after = re.fullmatch(r"violating repair states: (\d+) -> (\d+)", out[0]).groups()  # type: ignore[union-attr]
    assert int(before) > 0 and int(after) == 0
    assert out[1] in ("certificate: HOLDS", "certificate: VIOLATED", "certificate: UNKNOWN")
    assert out[2].startswith("after repair_until_certified: ")
    assert (tmp_path / "policy.sarpmodel").is_file() and (tmp_path / "states.npy").is_file()

    for line in (x for x in sh_code.splitlines() if x.strip()):
        argv = shlex.split(line)
        assert argv[0] == "sarp", line
        status = main(argv[1:])
        captured = capsys.readouterr()
        allowed = (0, 1) if argv[1] == "certify" else (0,)  # 1 = VIOLATED/UNKNOWN, as the README says
        assert status in allowed, f"{line}: exit {status}\n{captured.err[-2000:]}"
    assert (tmp_path / "repaired" / "policy.sarpmodel").is_file()
    assert (tmp_path / "cert" / "certificate.json").is_file()
    assert (tmp_path / "cert" / "report.html").is_file()


def test_readme_shell_block_runs_as_a_real_command(tmp_path: Path) -> None:
    # one step through a real `sarp` executable on PATH: the block is valid shell, not only argv
    bindir = tmp_path / "bin"
    bindir.mkdir()
    shim = bindir / "sarp"
    shim.write_text(f"#!/bin/sh\nexec {shlex.quote(sys.executable)} -m sarpdsl \"$@\"\n")
    shim.chmod(0o755)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"}
    sh_code = _blocks()[1][1]
    first = next(x for x in sh_code.splitlines() if x.strip())
    step = subprocess.run(first, shell=True, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert step.returncode == 2  # no limits.sarp in an empty directory: a one-line error, no traceback
    assert step.stderr.count("\n") == 1 and "Traceback" not in step.stderr, step.stderr
