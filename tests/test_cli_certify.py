"""`sarp certify`, `sarp report` and `sarp export` end to end through sarpdsl.cli.main."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sarpdsl.cli import main
from sarpdsl.networks.models import mlp, save_model

sys.path.insert(0, str(Path(__file__).parent))
from test_report_html import EVIL, example_certificate

TOY_SPEC = """\
# a 4-input, 2-output policy; both outputs at most BOUND on [-1, 1]^4
state  x[4]
action a[2]

constraint a_max: a <= BOUND

certify box:
    over x in [-1, 1]
    ensure a_max
"""

PRED_SPEC = """\
state   x[3]
action  a[1]
feature z[2]
predictor input = [x, a]

constraint z_max: z[1] <= 0.5

certify local:
    around samples eps 0.1
    ensure z_max
"""


def _has_certify() -> bool:
    try:
        from sarpdsl.certification import certify  # noqa: F401
    except ImportError:
        return False
    return True


needs_certify = pytest.mark.skipif(not _has_certify(), reason="sarpdsl.certification.certify (helper C1) not available yet")


def _toy_policy(tmp_path: Path, *, onnx: bool = False) -> tuple[Path, float]:
    """A small ReLU policy; returns its path and the max of its outputs over many box samples."""
    torch.manual_seed(0)
    policy = mlp(4, [8], 2).eval()
    path = tmp_path / ("policy.onnx" if onnx else "policy.sarpmodel")
    if onnx:
        from sarpdsl.networks.onnx_io import export_onnx
        export_onnx(policy, path)
    else:
        save_model(policy, path)
    s = torch.rand(200_000, 4) * 2 - 1
    with torch.no_grad():
        sampled_max = float(policy(s).max())
    return path, sampled_max


def _spec(tmp_path: Path, bound: float) -> Path:
    p = tmp_path / "toy.sarp"
    p.write_text(TOY_SPEC.replace("BOUND", repr(bound)))
    return p


# --------------------------------------------------------------------------- sarp report


def test_report_rerenders_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cert = example_certificate(name=EVIL)
    src = tmp_path / "certificate.json"
    src.write_text(json.dumps(cert))
    assert main(["report", str(src)]) == 0
    html = (tmp_path / "certificate.html").read_text()
    assert "<script" not in html.lower() and "&lt;script&gt;" in html
    assert "VIOLATED" in capsys.readouterr().out
    assert main(["report", str(src), "--out", str(tmp_path / "other.html")]) == 0
    assert (tmp_path / "other.html").is_file()


def test_report_rejects_other_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "repair.json"
    bad.write_text(json.dumps({"format": "sarpdsl-repair", "version": 1}))
    assert main(["report", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not a sarpdsl certificate" in err and "Traceback" not in err
    assert not (tmp_path / "repair.html").exists()
    assert main(["report", str(tmp_path / "missing.json")]) == 2
    src = tmp_path / "c.json"
    src.write_text(json.dumps(example_certificate()))
    assert main(["report", str(src), "--out", str(src)]) == 2  # never overwrite the JSON


# --------------------------------------------------------------------------- sarp export


def test_export_cli_writes_onnx_and_queries(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ort = pytest.importorskip("onnxruntime")
    policy, _ = _toy_policy(tmp_path, onnx=True)
    out = tmp_path / "exp"
    assert main(["export", str(_spec(tmp_path, 1.0)), "--policy", str(policy), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "a_max (unsafe iff some Y >= 1.0)" in text and "self-check" in text
    vnn = sorted((out / "vnnlib").glob("*.vnnlib"))
    assert len(vnn) == 1
    body = vnn[0].read_text()
    assert "(assert (>= X_3 -1.0))" in body and "(assert (<= X_3 1.0))" in body
    assert re.search(r"\(assert \(or\s+\(and \(>= Y_0 1\.0\)\)\s+\(and \(>= Y_1 1\.0\)\)\s+\)\)", body)
    sess = ort.InferenceSession(str(out / "network.onnx"), providers=["CPUExecutionProvider"])
    assert sess.run(None, {"s": np.zeros((2, 4))})[0].shape == (2, 2)


def test_export_cli_samples_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "pred.sarp"
    spec.write_text(PRED_SPEC)
    torch.manual_seed(1)
    save_model(mlp(3, [4], 1), tmp_path / "pi.sarpmodel")
    save_model(mlp(4, [4], 2), tmp_path / "f.sarpmodel")
    args = ["export", str(spec), "--policy", str(tmp_path / "pi.sarpmodel"), "--predictor", str(tmp_path / "f.sarpmodel")]
    out = tmp_path / "o"
    assert main([*args, "--out", str(out)]) == 2
    assert "--samples" in capsys.readouterr().err
    np.save(tmp_path / "bad.npy", np.zeros((5, 4)))
    assert main([*args, "--out", str(out), "--samples", str(tmp_path / "bad.npy")]) == 2
    assert "(N, 3)" in capsys.readouterr().err
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    assert main([*args, "--out", str(out), "--samples", str(tmp_path / "obj.npy")]) == 2
    assert "pickle" in capsys.readouterr().err
    nan = np.zeros((2, 3))
    nan[1, 2] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    assert main([*args, "--out", str(out), "--samples", str(tmp_path / "nan.npy")]) == 2
    assert "NaN" in capsys.readouterr().err
    assert not out.exists()
    np.savez(tmp_path / "ok.npz", states=np.zeros((2, 3)))
    assert main([*args, "--out", str(out), "--samples", str(tmp_path / "ok.npz")]) == 0
    assert len(list((out / "vnnlib").glob("*.vnnlib"))) == 2


# --------------------------------------------------------------------------- sarp certify


@needs_certify
@pytest.mark.parametrize("onnx", [False, True])
def test_certify_holds_exit_0(tmp_path: Path, capsys: pytest.CaptureFixture[str], onnx: bool) -> None:
    policy, sampled_max = _toy_policy(tmp_path, onnx=onnx)
    spec = _spec(tmp_path, round(sampled_max + 5.0, 3))  # far above the true maximum: provable
    out = tmp_path / "cert"
    assert main(["certify", str(spec), "--policy", str(policy), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "HOLDS" in text and "overall: HOLDS" in text
    cert = json.loads((out / "certificate.json").read_text())
    assert cert["format"] == "sarpdsl-certificate" and cert["verdict"] == "HOLDS"
    (c,) = cert["constraints"]
    assert c["name"] == "a_max" and c["domain"] == "box" and c["verdict"] == "HOLDS"
    assert c["counterexample"] is None
    # the certified bound is sound: never below what sampling reaches
    assert c["upper_bound"] >= sampled_max - 1e-9
    assert c["upper_bound"] <= c["threshold"] - c["margin"]
    assert cert["models"]["policy"]["path"] == str(policy)
    html = (out / "certificate.html").read_text()
    assert "<h2>Summary</h2>" in html and "default-src 'none'" in html


@needs_certify
def test_certify_violated_exit_1_with_real_counterexample(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    policy_path, sampled_max = _toy_policy(tmp_path)
    spec = _spec(tmp_path, round(sampled_max - 0.2, 3))  # sampling already breaks it
    out = tmp_path / "cert"
    assert main(["certify", str(spec), "--policy", str(policy_path), "--out", str(out), "--seed", "3"]) == 1
    assert "VIOLATED" in capsys.readouterr().out
    cert = json.loads((out / "certificate.json").read_text())
    (c,) = cert["constraints"]
    assert c["verdict"] == "VIOLATED" and cert["verdict"] == "VIOLATED"
    state = torch.tensor([c["counterexample"]["state"]], dtype=torch.float64)
    assert bool(((state >= -1) & (state <= 1)).all())
    from sarpdsl.networks.models import load_model
    policy = load_model(policy_path).double()
    with torch.no_grad():
        assert float(policy(state).max()) > c["threshold"]  # really violates in the plain model
    assert "Counterexamples" in (out / "certificate.html").read_text()


@needs_certify
def test_certify_around_samples_with_predictor_and_dask(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    spec = tmp_path / "pred.sarp"
    spec.write_text(PRED_SPEC)
    torch.manual_seed(2)
    save_model(mlp(3, [6], 1), tmp_path / "pi.sarpmodel")
    save_model(mlp(4, [6], 2), tmp_path / "f.sarpmodel")
    np.save(tmp_path / "s.npy", np.random.default_rng(0).normal(size=(6, 3)))
    base = ["certify", str(spec), "--policy", str(tmp_path / "pi.sarpmodel"), "--predictor", str(tmp_path / "f.sarpmodel"),
            "--samples", str(tmp_path / "s.npy"), "--no-html"]  # fmt: skip
    rc_local = main([*base, "--out", str(tmp_path / "local")])
    local = json.loads((tmp_path / "local" / "certificate.json").read_text())
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
        env={"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
    )  # fmt: skip
    try:
        rc_dask = main([*base, "--out", str(tmp_path / "dask"), "--scheduler", cluster.scheduler_address])
    finally:
        cluster.close()
    remote = json.loads((tmp_path / "dask" / "certificate.json").read_text())
    assert rc_local == rc_dask
    assert [(c["name"], c["domain"], c["verdict"], c["boxes"]) for c in local["constraints"]] == [
        (c["name"], c["domain"], c["verdict"], c["boxes"]) for c in remote["constraints"]
    ]
    assert [r["verdict"] for r in local["regions"]] == [r["verdict"] for r in remote["regions"]]
    assert not (tmp_path / "local" / "certificate.html").exists()


def test_certify_rejects_bad_inputs_with_status_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = _spec(tmp_path, 1.0)
    assert main(["certify", str(spec), "--policy", str(tmp_path / "nope.sarpmodel"), "--out", str(tmp_path / "o")]) == 2
    assert "no such model file" in capsys.readouterr().err
    wrong = tmp_path / "wrong.sarpmodel"
    save_model(mlp(5, [4], 2), wrong)
    assert main(["certify", str(spec), "--policy", str(wrong), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "(N, 5)" in err and "(N, 4)" in err
    assert main(["certify", str(spec), "--policy", str(wrong), "--margin", "-0.1"]) == 2
    assert "--margin" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
