"""What a new user runs into (issue 9): each mistake is one line on stderr with exit status 2, no traceback.

Also: the Python API takes a path, a text or a SpecIR everywhere; float64 policies and plain
``nn.Module`` subclasses repair and certify; ignored input is said on stderr; stdout carries only
results (no HiGHS banner); ``sarp certify`` shows progress on stderr.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import sarpdsl
from sarpdsl.cli import main
from sarpdsl.errors import ModelFormatError, OutputError, SpecError

ROOT = Path(__file__).resolve().parent.parent

SPEC_TEXT = """\
state  x[4]
action a[2]
constraint a_max: a <= 0
certify box:
    over x in [-0.5, 0.5]
    ensure a_max
"""
LOCAL_SPEC = SPEC_TEXT.replace("over x in [-0.5, 0.5]", "around samples eps 0.01")
NO_DOMAIN_SPEC = "state  x[4]\naction a[2]\nconstraint a_max: a <= 0\n"


class Policy(nn.Module):
    """What most people write: a module subclass chaining Linear layers and activations."""

    def __init__(self) -> None:
        super().__init__()
        self.hidden = nn.Linear(4, 16)
        self.out = nn.Linear(16, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(F.relu(self.hidden(x)))


class SkipPolicy(Policy):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.hidden(x))
        return self.out(h) + x[:, :2]


class NormPolicy(Policy):
    def __init__(self) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(16)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.norm(self.hidden(x)))


def _policy(seed: int = 0) -> Policy:
    torch.manual_seed(seed)
    return Policy()


def _states(n: int = 128) -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.5, 0.5, (n, 4))


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    spec = tmp_path / "limits.sarp"
    spec.write_text(SPEC_TEXT)
    local = tmp_path / "local.sarp"
    local.write_text(LOCAL_SPEC)
    nodom = tmp_path / "nodomain.sarp"
    nodom.write_text(NO_DOMAIN_SPEC)
    policy = tmp_path / "policy.sarpmodel"
    sarpdsl.save_model(_policy(), policy)
    states = tmp_path / "states.npy"
    np.save(states, _states())
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory\n")
    return {"spec": spec, "local": local, "nodomain": nodom, "policy": policy, "states": states, "file": a_file,
            "dir": tmp_path}


def _one_line_error(status: int, captured: pytest.CaptureResult[str], *words: str) -> str:
    assert status == 2, (status, captured.err)
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("error: ") and "Traceback" not in captured.err and "\x1b" not in captured.err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# ----------------------------------------------------------------------------- spec: path, text or SpecIR


def test_every_spec_taking_function_accepts_path_text_and_specir(files: dict[str, Path], tmp_path: Path) -> None:
    policy = sarpdsl.load_model(files["policy"])
    ir = sarpdsl.load_spec(files["spec"])
    verdicts = {sarpdsl.certify(s, policy, time_budget=5).verdict for s in (str(files["spec"]), files["spec"], SPEC_TEXT, ir)}
    assert len(verdicts) == 1  # the same spec, the same deterministic answer
    from sarpdsl.certification.export import export_queries
    res = export_queries(str(files["spec"]), policy, None, tmp_path / "exp", check=False)
    assert res.onnx_path.is_file()
    from sarpdsl.language.spec import as_spec
    assert as_spec(ir) is ir
    with pytest.raises(SpecError, match=r"a spec must be a SpecIR, a path to a \.sarp file or the spec text"):
        sarpdsl.certify(42, policy)  # type: ignore[arg-type]
    with pytest.raises(SpecError, match=r"no such file|cannot read spec file"):
        sarpdsl.certify(str(tmp_path / "missing.sarp"), policy)


# ----------------------------------------------------------------------------- float64 and nn.Module subclasses


def test_float64_policy_repairs_and_certifies_from_python(files: dict[str, Path]) -> None:
    policy = _policy().double()
    result = sarpdsl.repair(SPEC_TEXT, policy, None, _states(), progress=False, outer_iterations=10)
    assert result.violations_before > 0
    assert result.policy[0].weight.dtype == torch.float64
    assert result.metrics["n"] == 128 and result.metrics["safe_pct_after"] >= result.metrics["safe_pct_before"]
    cert = sarpdsl.certify(SPEC_TEXT, result.policy, time_budget=5)
    assert cert.verdict in ("HOLDS", "VIOLATED", "UNKNOWN")
    from sarpdsl.repairing.metrics import evaluate
    from sarpdsl.repairing.sarp import safety_check
    ev = evaluate(sarpdsl.load_spec(files["spec"]), policy, result.policy, None, _states())
    assert ev["n_unsafe_after"] == result.violations_after
    assert safety_check(SPEC_TEXT, result.policy, None, _states())["violations"] == result.violations_after


def test_float64_onnx_policy_repairs_and_certifies_from_the_cli(files: dict[str, Path],
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    onnx64 = files["dir"] / "policy64.onnx"
    sarpdsl.export_onnx(_policy().double(), onnx64)
    assert sarpdsl.load_any_model(onnx64)[0].weight.dtype == torch.float64
    out = files["dir"] / "rep"
    status = main(["repair", str(files["spec"]), "--policy", str(onnx64), "--data", str(files["states"]),
                   "--out", str(out), "--no-progress", "--outer-iterations", "10"])
    captured = capsys.readouterr()
    assert status in (0, 1), captured.err
    assert "SafetyCheck" in captured.out and "dtype" not in captured.err
    status = main(["certify", str(files["spec"]), "--policy", str(onnx64), "--out", str(files["dir"] / "c"),
                   "--time-budget", "5", "--no-progress"])
    assert status in (0, 1)
    assert "overall:" in capsys.readouterr().out


def test_plain_module_subclass_repairs_certifies_and_saves(files: dict[str, Path]) -> None:
    policy = _policy()
    x = torch.as_tensor(_states(), dtype=torch.float32)
    result = sarpdsl.repair(str(files["spec"]), policy, None, _states(), progress=False, outer_iterations=10)
    assert isinstance(result.policy, nn.Sequential)
    assert torch.equal(result.original_policy(x), policy(x))  # the user's module is untouched
    cert = sarpdsl.certify(str(files["spec"]), result.policy, time_budget=5)
    assert cert.verdict in ("HOLDS", "VIOLATED", "UNKNOWN")
    cert0 = sarpdsl.certify(str(files["spec"]), policy, time_budget=5)  # the module itself, traced
    assert cert0.verdict == "VIOLATED"  # 0 is exceeded on the sample states already
    path = files["dir"] / "mine.sarpmodel"
    sarpdsl.save_model(policy, path)
    assert torch.equal(sarpdsl.load_model(path)(x), policy(x))


@pytest.mark.parametrize(("cls", "words"), [(SkipPolicy, "`[...] (indexing)` (Python operator)"),
                                            (NormPolicy, "`self.norm` (LayerNorm)")])
def test_untraceable_module_names_the_first_unsupported_operation(cls: type[nn.Module], words: str,
                                                                   files: dict[str, Path]) -> None:
    with pytest.raises(ModelFormatError, match="unsupported operation") as exc:
        sarpdsl.certify(SPEC_TEXT, cls())
    assert words in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(ModelFormatError, match="unsupported operation"):
        sarpdsl.save_model(cls(), files["dir"] / "x.sarpmodel")


def test_torch_onnx_export_default_exporter_works_with_the_onnx_extra(tmp_path: Path) -> None:
    pytest.importorskip("onnxscript")  # in the `onnx` extra
    policy = _policy()
    path = tmp_path / "policy.onnx"
    torch.onnx.export(policy.eval(), (torch.zeros(1, 4),), str(path))
    loaded = sarpdsl.load_any_model(path)
    x = torch.as_tensor(_states(), dtype=torch.float32)
    assert torch.allclose(loaded(x), policy(x), atol=1e-6)


# ----------------------------------------------------------------------------- wrong words in errors


def test_directory_where_a_model_or_data_file_is_expected(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["certify", str(files["spec"]), "--policy", str(files["dir"]), "--out", str(files["dir"] / "c")])
    _one_line_error(status, capsys.readouterr(), "is a directory", "model file")
    status = main(["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(files["dir"]),
                   "--out", str(files["dir"] / "r")])
    _one_line_error(status, capsys.readouterr(), "is a directory", "data file")
    status = main(["certify", str(files["local"]), "--policy", str(files["policy"]), "--samples", str(files["dir"]),
                   "--out", str(files["dir"] / "c")])
    _one_line_error(status, capsys.readouterr(), "is a directory", "samples file")
    _one_line_error(main(["report", str(files["dir"])]), capsys.readouterr(), "is a directory", "certificate file")
    status = main(["certify", str(files["dir"]), "--policy", str(files["policy"]), "--out", str(files["dir"] / "c")])
    line = capsys.readouterr().err
    assert status == 2 and "is a directory" in line and "Traceback" not in line


def test_text_file_named_npy(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    text = files["dir"] / "states.txt.npy"
    text.write_text("0.1 0.2 0.3 0.4\n")
    status = main(["certify", str(files["local"]), "--policy", str(files["policy"]), "--samples", str(text),
                   "--out", str(files["dir"] / "c")])
    line = _one_line_error(status, capsys.readouterr(), "not a NumPy .npy file")
    assert "pickle" not in line
    status = main(["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(text),
                   "--out", str(files["dir"] / "r")])
    _one_line_error(status, capsys.readouterr(), "not a NumPy .npy file")


def test_whole_torch_saved_module(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    whole = files["dir"] / "whole.pt"
    torch.save(_policy(), whole)
    status = main(["certify", str(files["spec"]), "--policy", str(whole), "--out", str(files["dir"] / "c")])
    line = _one_line_error(status, capsys.readouterr(), "sarpdsl.save_model(module, path)", "ONNX", ".sarpmodel",
                           "torch.save")
    assert "Weights only load failed" not in line  # torch's long text (with its ANSI codes) is not repeated


# ----------------------------------------------------------------------------- output paths, before any work


def _no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("work started before the output path was checked")
    import sarpdsl.certification
    import sarpdsl.certification.export
    import sarpdsl.repairing.sarp
    monkeypatch.setattr(sarpdsl.certification, "certify", boom)
    monkeypatch.setattr(sarpdsl.certification.export, "export_queries", boom)
    monkeypatch.setattr(sarpdsl.repairing.sarp, "repair", boom)
    monkeypatch.setattr(sarpdsl.language.spec, "load_spec", boom)


def test_out_naming_an_existing_file(files: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    _no_work(monkeypatch)
    common = [str(files["spec"]), "--policy", str(files["policy"])]
    for argv in (["certify", *common, "--out", str(files["file"])],
                 ["export", *common, "--out", str(files["file"])],
                 ["repair", *common, "--data", str(files["states"]), "--out", str(files["file"])]):
        _one_line_error(main(argv), capsys.readouterr(), f"--out {files['file']}: is a file, expected a directory")
    _one_line_error(main(["certify", *common, "--out", str(files["file"] / "sub")]), capsys.readouterr(),
                    "cannot be created", "is a file, not a directory")
    (files["dir"] / "cdir" / "certificate.json").mkdir(parents=True)
    _one_line_error(main(["certify", *common, "--out", str(files["dir"] / "cdir")]), capsys.readouterr(),
                    "certificate.json is a directory")
    _one_line_error(main(["demo", "prosthesis", "--out", str(files["file"])]), capsys.readouterr(), "is a file")


def test_report_out_naming_a_directory(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    cdir = files["dir"] / "c"
    assert main(["certify", str(files["spec"]), "--policy", str(files["policy"]), "--out", str(cdir),
                 "--time-budget", "5", "--no-progress"]) in (0, 1)
    capsys.readouterr()
    status = main(["report", str(cdir / "certificate.json"), "--out", str(cdir)])
    _one_line_error(status, capsys.readouterr(), "is a directory, expected a file name")
    (cdir / "certificate.html").unlink()
    (cdir / "certificate.html").mkdir()  # the default output is a directory
    status = main(["report", str(cdir / "certificate.json")])
    _one_line_error(status, capsys.readouterr(), "is a directory")
    with pytest.raises(OutputError):
        from sarpdsl.files import check_output_file
        check_output_file(cdir)


# ----------------------------------------------------------------------------- silently ignored input, progress


def test_samples_for_a_spec_without_around_samples_is_said(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["certify", str(files["spec"]), "--policy", str(files["policy"]), "--samples", str(files["states"]),
                   "--out", str(files["dir"] / "c"), "--time-budget", "5", "--no-progress"])
    assert status in (0, 1)
    err = capsys.readouterr().err.splitlines()
    notes = [x for x in err if "--samples" in x]
    assert len(notes) == 1 and "no `around samples` certify domain" in notes[0]
    # a spec that uses them: no note
    main(["certify", str(files["local"]), "--policy", str(files["policy"]), "--samples", str(files["states"]),
          "--out", str(files["dir"] / "c2"), "--time-budget", "5", "--no-progress"])
    assert "--samples" not in capsys.readouterr().err


def test_unreached_repair_margin_is_said(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["repair", str(files["spec"]), "--policy", str(files["policy"]), "--data", str(files["states"]),
                   "--out", str(files["dir"] / "r"), "--no-progress", "--margin", "5", "--outer-iterations", "1",
                   "--epochs", "1"])
    assert status in (0, 1)
    err = capsys.readouterr().err.splitlines()
    notes = [x for x in err if "margin" in x]
    assert len(notes) == 1 and notes[0].startswith("note: repair margin 5 not reached"), err


def test_nothing_to_certify_is_one_message_exit_2(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["certify", str(files["nodomain"]), "--policy", str(files["policy"]), "--out", str(files["dir"] / "c")])
    _one_line_error(status, capsys.readouterr(), "declares no `certify` domain; nothing to certify")


def test_certify_progress_on_stderr_and_no_progress(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["certify", str(files["local"]), "--policy", str(files["policy"]), "--samples", str(files["states"]),
            "--out", str(files["dir"] / "c"), "--time-budget", "5"]
    assert main(argv) in (0, 1)
    captured = capsys.readouterr()
    lines = [x for x in captured.err.splitlines() if x.startswith("certify: ")]
    assert lines[0].startswith("certify: 128 root boxes in 2 chunks (domain `box`)")
    assert lines[1].startswith("certify: 64/128 boxes (chunk 1/2, ")
    assert lines[-1].startswith("certify: 128/128 boxes (chunk 2/2, ")
    assert all(w in lines[-1] for w in ("HOLDS", "VIOLATED", "UNKNOWN"))
    assert "certify:" not in captured.out
    assert main([*argv, "--no-progress"]) in (0, 1)
    assert "certify: " not in capsys.readouterr().err


def test_certify_progress_heartbeat_while_a_chunk_works() -> None:
    import io
    import time as _time

    from sarpdsl.certification.progress import ChunkProgress
    from sarpdsl.certification.queue import InProcessExecutor

    class R:
        verdict = "HOLDS"

    stream = io.StringIO()
    tracker = ChunkProgress([3, 2], stream=stream)
    with tracker.heartbeat(0.05):
        InProcessExecutor().map(lambda n: (_time.sleep(0.3), [R()] * n)[1], [3, 2], on_result=tracker)
    lines = stream.getvalue().splitlines()
    assert any("(chunk 1/2 running, " in x and x.startswith("certify: 0/5 boxes") for x in lines), lines
    assert any(x.startswith("certify: 3/5 boxes (chunk 1/2, ") for x in lines), lines
    assert lines[-1].startswith("certify: 5/5 boxes (chunk 2/2, ")
    assert "5 HOLDS, 0 VIOLATED, 0 UNKNOWN" in stream.getvalue()


# ----------------------------------------------------------------------------- stdout carries only results


_HIGHS_SCRIPT = """
import numpy as np, torch
from torch import nn
from sarpdsl.certification.backend import preactivation_bounds
from sarpdsl.certification.compiler import compile_constraints
from sarpdsl.certification.milp import milp_max_rows
from sarpdsl.language.spec import as_spec
spec = as_spec(SPEC_TEXT)
torch.manual_seed(0)
policy = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Linear(16, 2))
net = compile_constraints(spec.layout, policy, None, list(spec.constraints))
lo, hi = -0.5 * np.ones(4), 0.5 * np.ones(4)
pre = preactivation_bounds(net, lo[None], hi[None])
print("before")
res = milp_max_rows(net, np.arange(1), lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=10.0)
print("after")
assert res.exact
import os
from sarpdsl.stdout import stdout_to_stderr
with stdout_to_stderr():
    os.write(1, b"fd1 banner\\n")  # what a C++ solver does past sys.stdout
print("end")
"""


def test_highs_banner_does_not_reach_stdout() -> None:
    # a fresh process: HiGHS prints its banner once per process, so an earlier MILP would hide it
    code = f"SPEC_TEXT = {SPEC_TEXT!r}\n" + _HIGHS_SCRIPT
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "before\nafter\nend\n"  # nothing HiGHS wrote reached stdout
    # highspy <= 1.16.0 printed its banner to fd 1 (it then showed up here, on stderr); 1.16.1 with
    # cvxpy 1.9.4 prints none. So a raw write to fd 1 checks the redirect itself (and lets this fail).
    assert "fd1 banner" in proc.stderr, proc.stderr


# ----------------------------------------------------------------------------- real processes


def test_cli_subprocess_one_line_exit_2(files: dict[str, Path]) -> None:
    # a real process: exit status 2, one line on stderr, nothing on stdout (in-process cases above cover the rest)
    argv = ["certify", str(files["spec"]), "--policy", str(files["dir"]), "--out", str(files["file"])]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "sarpdsl", *argv], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr
    assert "is a file, expected a directory" in proc.stderr  # the output path is checked first
