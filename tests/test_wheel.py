"""The wheel ships the grammar and specs, and parses a spec with nothing from the checkout.

Builds a wheel offline (``python -m build --wheel --no-isolation``: needs `build` and the
`hatchling` backend in the environment), unpacks it into a temporary directory and runs a
subprocess with ``PYTHONPATH=<unpacked>`` and its working directory elsewhere, so that the
checkout (``grammar/``, ``specs/``, the editable install) cannot be what gets used.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import sarpdsl

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("build") is None or importlib.util.find_spec("hatchling") is None,
    reason="building the wheel offline needs `build` and `hatchling` installed (pip install build hatchling)",
)

PROBE = r"""
import json, sys
import sarpdsl
from sarpdsl.language import parser
from sarpdsl.language.spec import load_spec
spec = load_spec(sys.argv[1])
print(json.dumps({
    "file": sarpdsl.__file__,
    "grammar": str(parser.grammar_path()),
    "version": sarpdsl.__version__,
    "constraints": [[c.name, c.count] for c in spec.constraints],
}))
"""


@pytest.fixture(scope="module")
def unpacked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    out = tmp / "dist"
    proc = subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PIP_NO_INDEX": "1"},  # offline: nothing may be downloaded
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    wheels = list(out.glob("sarpdsl-*.whl"))
    assert len(wheels) == 1, wheels
    site = tmp / "site"
    with zipfile.ZipFile(wheels[0]) as zf:
        zf.extractall(site)
    return site


def _run(site: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    cwd.mkdir(exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120, cwd=cwd, env=env)


def test_wheel_contents(unpacked: Path) -> None:
    assert (unpacked / "sarpdsl" / "_grammar" / "sarp.lark").read_bytes() == (ROOT / "grammar" / "sarp.lark").read_bytes()
    shipped = sorted(p.name for p in (unpacked / "sarpdsl" / "_specs").glob("*.sarp"))
    assert shipped == sorted(p.name for p in (ROOT / "specs").glob("*.sarp"))
    info = next(unpacked.glob("sarpdsl-*.dist-info"))
    assert "sarp = sarpdsl.cli:main" in (info / "entry_points.txt").read_text()


def test_wheel_parses_a_spec_with_its_packaged_grammar(unpacked: Path, tmp_path: Path) -> None:
    spec = unpacked / "sarpdsl" / "_specs" / "prosthesis_pressure_full.sarp"
    proc = _run(unpacked, tmp_path / "elsewhere", "-c", PROBE, str(spec))
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert Path(got["file"]).resolve().is_relative_to(unpacked.resolve())  # not the checkout's sarpdsl
    assert Path(got["grammar"]).resolve() == (unpacked / "sarpdsl" / "_grammar" / "sarp.lark").resolve()
    assert got["version"] == sarpdsl.__version__
    assert got["constraints"] == [["pressure_limit", 120]]


def test_wheel_cli_checks_packaged_specs(unpacked: Path, tmp_path: Path) -> None:
    specs = sorted(str(p) for p in (unpacked / "sarpdsl" / "_specs").glob("*.sarp"))
    proc = _run(unpacked, tmp_path / "elsewhere", "-m", "sarpdsl", "check", "--quiet", *specs)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count(": ok") == len(specs)
