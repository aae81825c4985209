"""`sarp --version`, `--help` on every command, and `sarp check` exit codes and error format."""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

import sarpdsl
import sarpdsl.cli.commands
from sarpdsl.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
SPECS = sorted((ROOT / "specs").glob("*.sarp"))
# discovered independently of sarpdsl.cli, so a command module the CLI fails to register is caught
COMMANDS = sorted(m.name for m in pkgutil.iter_modules(sarpdsl.cli.commands.__path__) if not m.name.startswith("_"))


def _sarp(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "sarpdsl", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=120)


def test_version_matches_the_package(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"sarp {sarpdsl.__version__}"
    assert sarpdsl.__version__ == importlib.metadata.version("sarpdsl")


def test_every_command_module_is_registered() -> None:
    assert {"check", "certify", "report", "export"} <= set(COMMANDS)
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sorted(sub.choices) == COMMANDS  # type: ignore[arg-type]
    for name in COMMANDS:
        mod = importlib.import_module(f"sarpdsl.cli.commands.{name}")
        assert mod.NAME == name and mod.HELP and callable(mod.run) and callable(mod.add_arguments)


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert re.search(rf"^\s+{name}\s", out, re.M), f"`{name}` missing from sarp --help"


@pytest.mark.parametrize("name", COMMANDS)
def test_help_on_every_command(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: sarp {name}")
    mod = importlib.import_module(f"sarpdsl.cli.commands.{name}")
    assert " ".join(mod.HELP.split()) in " ".join(out.split())


def test_check_accepts_every_shipped_spec() -> None:
    proc = _sarp("check", *(str(p.relative_to(ROOT)) for p in SPECS))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    for p in SPECS:
        assert f"specs/{p.name}: ok (" in proc.stdout


def test_check_rejects_a_bad_spec_with_position_and_caret(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.sarp"
    bad.write_text("state obs[14]\naction act[2]\nsignal v := act[1] m/s\nconstraint s: v <= 0.9 m/s\nconstraint c: vv <= 1\n")
    good = SPECS[0]
    assert main(["check", str(good), str(bad)]) == 1
    out, stderr = capsys.readouterr()
    assert f"{good}: ok" in out  # the valid file is still reported
    err = stderr.splitlines()
    assert err[0] == f"{bad}:5:15: error: unknown signal `vv`"
    assert err[1] == "    constraint c: vv <= 1"
    assert err[2] == " " * (4 + 14) + "^^"
    assert err[3] == "hint: did you mean `v`?"
    assert "Traceback" not in stderr


def test_check_missing_file_and_quiet_mode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(tmp_path / "nope.sarp")]) == 1
    assert "cannot read spec file" in capsys.readouterr().err
    assert main(["check", "--quiet", str(SPECS[0])]) == 0
    assert capsys.readouterr().out == f"{SPECS[0]}: ok\n"


def test_no_command_prints_help_and_fails(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage: sarp" in capsys.readouterr().out


def test_check_shows_a_partial_predictor_input() -> None:
    from sarpdsl.cli.commands.check import describe
    from sarpdsl.language.spec import parse_spec
    text = "state obs[t=3, ch=4]\naction a[2]\nfeature z[1]\npredictor input = [a, obs[ch=1..2]]\nconstraint c: z <= 1\n"
    out = describe(parse_spec(text, "p.sarp"))
    assert "predictor input: 8 entries taken from concat(state, action) at joint positions 12..13, 0..1, 4..5, 8..9" in out
