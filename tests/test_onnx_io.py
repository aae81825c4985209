"""ONNX export/import of MLPs: round trips through onnxruntime, the accepted subset, rejections."""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from sarpdsl.errors import ModelFormatError  # noqa: E402
from sarpdsl.networks.models import mlp, model_hash, save_model  # noqa: E402
from sarpdsl.networks.onnx_io import export_onnx, import_onnx, load_any_model  # noqa: E402


def _run_ort(path: Path, x: np.ndarray) -> np.ndarray:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {sess.get_inputs()[0].name: x})[0]


@pytest.mark.parametrize(
    "activation,out_activation",
    [("relu", None), ("tanh", "softmax"), ("sigmoid", "tanh"), ("relu", "sigmoid")],
)
def test_roundtrip_matches_torch_and_onnxruntime(tmp_path: Path, activation: str, out_activation: str | None) -> None:
    torch.manual_seed(0)
    model = mlp(7, [16, 9], 3, activation=activation, out_activation=out_activation).eval()
    path = tmp_path / "m.onnx"
    export_onnx(model, path)
    x = torch.randn(64, 7) * 3
    with torch.no_grad():
        ref = model(x).numpy()
    out_ort = _run_ort(path, x.numpy())
    np.testing.assert_allclose(out_ort, ref, atol=1e-5, rtol=0)
    back = import_onnx(path)
    with torch.no_grad():
        np.testing.assert_allclose(back(x).numpy(), ref, atol=1e-6, rtol=0)
    # weights are copied exactly, so the re-imported model has the same hash
    assert model_hash(back) == model_hash(model)


def test_float64_export_keeps_dtype(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = mlp(4, [8], 2).double().eval()
    path = tmp_path / "m64.onnx"
    export_onnx(model, path)
    x = torch.randn(10, 4, dtype=torch.float64)
    np.testing.assert_allclose(_run_ort(path, x.numpy()), model(x).detach().numpy(), atol=1e-12, rtol=0)
    back = import_onnx(path)
    assert back[0].weight.dtype == torch.float64
    torch.testing.assert_close(back(x), model(x), atol=0, rtol=0)


def test_export_rejects_wrong_input_dim_and_layers(tmp_path: Path) -> None:
    with pytest.raises(ModelFormatError, match=r"\(N, 4\)"):
        export_onnx(mlp(4, [3], 1), tmp_path / "x.onnx", input_dim=5)
    with pytest.raises(ModelFormatError, match="Conv1d"):
        export_onnx(nn.Sequential(nn.Conv1d(1, 1, 1)), tmp_path / "y.onnx")
    assert not (tmp_path / "x.onnx").exists() and not (tmp_path / "y.onnx").exists()


def test_imports_torch_legacy_exporter_output(tmp_path: Path) -> None:
    torch.manual_seed(2)
    model = mlp(5, [6, 6], 2, activation="tanh", out_activation="softmax").eval()
    path = tmp_path / "legacy.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(1, 5),), str(path), dynamo=False, input_names=["s"], output_names=["a"])
    back = import_onnx(path)
    x = torch.randn(20, 5)
    with torch.no_grad():
        np.testing.assert_allclose(back(x).numpy(), model(x).numpy(), atol=1e-6, rtol=0)


def _write(tmp_path: Path, nodes: list, inits: list, name: str = "g.onnx", in_dim: int = 3, out_dim: int = 2) -> Path:
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", in_dim])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", out_dim])],
        initializer=inits,
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    proto.ir_version = 8
    path = tmp_path / name
    path.write_bytes(proto.SerializeToString())
    return path


def test_imports_matmul_add_flatten_identity_and_constant_nodes(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    w1 = rng.normal(size=(3, 4)).astype(np.float32)  # MatMul weight is (in, out)
    b1 = rng.normal(size=(4,)).astype(np.float32)
    w2 = rng.normal(size=(2, 4)).astype(np.float32)  # Gemm weight, transB=0 -> (in, out) = (4, 2)
    nodes = [
        helper.make_node("Flatten", ["x"], ["f"], axis=1),
        helper.make_node("Constant", [], ["W1"], value=numpy_helper.from_array(w1, "W1")),
        helper.make_node("MatMul", ["f", "W1"], ["m"]),
        helper.make_node("Add", ["B1", "m"], ["h"]),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Identity", ["r"], ["i"]),
        helper.make_node("Gemm", ["i", "W2"], ["y"], transB=0, alpha=2.0),
    ]
    path = _write(tmp_path, nodes, [numpy_helper.from_array(b1, "B1"), numpy_helper.from_array(w2.T.copy(), "W2")])
    model = import_onnx(path)
    x = rng.normal(size=(8, 3)).astype(np.float32)
    with torch.no_grad():
        out = model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(out, _run_ort(path, x), atol=1e-5, rtol=0)


def test_rejects_unsupported_operator_by_name(tmp_path: Path) -> None:
    w = numpy_helper.from_array(np.ones((3, 2), np.float32), "W")
    nodes = [helper.make_node("MatMul", ["x", "W"], ["m"]), helper.make_node("LeakyRelu", ["m"], ["y"])]
    with pytest.raises(ModelFormatError, match="'LeakyRelu'"):
        import_onnx(_write(tmp_path, nodes, [w]))


def test_rejects_branching_graph(tmp_path: Path) -> None:
    w = numpy_helper.from_array(np.ones((3, 3), np.float32), "W")
    nodes = [
        helper.make_node("MatMul", ["x", "W"], ["m"]),
        helper.make_node("Relu", ["m"], ["r"]),
        helper.make_node("Add", ["r", "m"], ["y"]),  # residual connection: not a chain
    ]
    with pytest.raises(ModelFormatError, match="chain"):
        import_onnx(_write(tmp_path, nodes, [w], out_dim=3))


def test_rejects_softmax_on_other_axis_and_bad_shapes(tmp_path: Path) -> None:
    w = numpy_helper.from_array(np.ones((3, 2), np.float32), "W")
    nodes = [helper.make_node("MatMul", ["x", "W"], ["m"]), helper.make_node("Softmax", ["m"], ["y"], axis=0)]
    with pytest.raises(ModelFormatError, match="axis 0"):
        import_onnx(_write(tmp_path, nodes, [w], name="a.onnx"))
    w4 = numpy_helper.from_array(np.ones((4, 2), np.float32), "W")
    with pytest.raises(ModelFormatError, match=r"\(N, 4\).*\(N, 3\)"):
        import_onnx(_write(tmp_path, [helper.make_node("MatMul", ["x", "W"], ["y"])], [w4], name="b.onnx"))


def test_rejects_garbage_and_missing_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00\x01 definitely not protobuf \xff" * 10)
    with pytest.raises(ModelFormatError):
        import_onnx(bad)
    with pytest.raises(ModelFormatError, match="no such"):
        import_onnx(tmp_path / "missing.onnx")


class _Boom:
    def __reduce__(self) -> tuple:
        return (Path.touch, (Path("/tmp/sarpdsl_c2_pickle_executed"),))


def test_load_any_model_dispatches_and_never_unpickles(tmp_path: Path) -> None:
    torch.manual_seed(3)
    model = mlp(3, [4], 2).eval()
    save_model(model, tmp_path / "p.sarpmodel")
    export_onnx(model, tmp_path / "p.onnx")
    a = load_any_model(tmp_path / "p.sarpmodel")
    b = load_any_model(tmp_path / "p.onnx")
    assert model_hash(a) == model_hash(b) == model_hash(model)

    marker = Path("/tmp/sarpdsl_c2_pickle_executed")
    marker.unlink(missing_ok=True)
    evil = tmp_path / "evil.sarpmodel"
    evil.write_bytes(pickle.dumps({"format": "sarpdsl-model", "x": _Boom()}, protocol=2))
    with pytest.raises(ModelFormatError, match="pickled code"):
        load_any_model(evil)
    assert not marker.exists()
