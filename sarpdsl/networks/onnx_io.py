"""ONNX export and import for sarpdsl's MLPs (``nn.Sequential`` of Linear and activations).

Export builds the ONNX graph directly with ``onnx.helper`` from the Linear weights instead
of tracing with ``torch.onnx.export``: the result is exact (the weights are copied bit for
bit), needs no exporter dependency (torch 2.13's default exporter needs ``onnxscript``) and
uses only operators every verifier reads: ``Gemm`` (transB=1), ``Relu``, ``Tanh``,
``Sigmoid`` and ``Softmax`` (axis -1). Graphs use opset 13 and IR version 8.

Import accepts the MLP subset: a single chain from one input (N, in_dim) to one output
(N, out_dim) made of ``Gemm`` or ``MatMul`` (+ ``Add`` of a constant bias), ``Relu``,
``Tanh``, ``Sigmoid``, ``Softmax`` over the last axis, and ``Flatten``/``Identity`` (which
are no-ops on (N, D) tensors). Anything else raises `ModelFormatError` naming the operator.
Weights come from initializers or ``Constant`` nodes. The imported model keeps the file's
float dtype (float32 or float64). Reading an ONNX file is protobuf parsing; no code runs.

`load_any_model` dispatches on the suffix: ``.onnx`` -> `import_onnx`, anything else ->
the safe ``.sarpmodel`` loader `sarpdsl.networks.models.load_model`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import ModelFormatError
from sarpdsl.files import check_input_file, plain_message
from sarpdsl.networks.models import atomic_write_bytes, load_model

__all__ = ["export_onnx", "import_onnx", "load_any_model", "sequential_to_onnx", "OPSET"]

OPSET = 13
IR_VERSION = 8

_ACT_OPS: dict[type[nn.Module], str] = {nn.ReLU: "Relu", nn.Tanh: "Tanh", nn.Sigmoid: "Sigmoid"}
_OP_ACTS: dict[str, type[nn.Module]] = {v: k for k, v in _ACT_OPS.items()}


def _onnx() -> Any:
    try:
        import onnx
    except ImportError as exc:  # pragma: no cover - onnx is in the `onnx` extra
        raise ModelFormatError("ONNX support needs the `onnx` package: pip install 'sarpdsl[onnx]'") from exc
    return onnx


def _first_linear(model: nn.Module) -> nn.Linear | None:
    return next((m for m in model.modules() if isinstance(m, nn.Linear)), None)


def sequential_to_onnx(
    model: nn.Module,
    input_dim: int | None = None,
    *,
    dtype: torch.dtype | None = None,
    input_name: str = "input",
    output_name: str = "output",
    graph_name: str = "sarpdsl_mlp",
) -> Any:
    """Build an ``onnx.ModelProto`` for an MLP ``nn.Sequential``: (N, input_dim) -> (N, out_dim).

    ``dtype`` (torch.float32 or torch.float64) is the graph's element type; by default the
    dtype of the model's first Linear weight. ``input_dim`` defaults to the first Linear's
    ``in_features`` and must match it when given. Raises ModelFormatError for other layers.
    """
    onnx = _onnx()
    from onnx import TensorProto, helper, numpy_helper

    from sarpdsl.networks.tracing import as_mlp

    model = as_mlp(model)  # a plain nn.Module MLP is traced; anything else raises ModelFormatError
    first = _first_linear(model)
    if first is None:
        if input_dim is None:
            raise ModelFormatError("model has no Linear layer; pass input_dim to export it")
    elif input_dim is not None and input_dim != first.in_features:
        raise ModelFormatError(
            f"input_dim={input_dim} does not match the model's first Linear layer, which takes shape (N, {first.in_features})"
        )
    in_dim = input_dim if input_dim is not None else first.in_features  # type: ignore[union-attr]
    if dtype is None:
        dtype = first.weight.dtype if first is not None else torch.float32
    if dtype not in (torch.float32, torch.float64):
        raise ModelFormatError(f"ONNX export supports float32 or float64, got {dtype}")
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    elem = TensorProto.FLOAT if dtype == torch.float32 else TensorProto.DOUBLE

    nodes: list[Any] = []
    inits: list[Any] = []
    cur = input_name
    width = in_dim
    n_layers = len(model)
    for i, layer in enumerate(model):
        out = output_name if i == n_layers - 1 else f"h{i}"
        if isinstance(layer, nn.Linear):
            w = layer.weight.detach().cpu().numpy().astype(np_dtype)  # (out, in)
            b = (
                layer.bias.detach().cpu().numpy().astype(np_dtype)
                if layer.bias is not None
                else np.zeros(layer.out_features, dtype=np_dtype)
            )
            inits.append(numpy_helper.from_array(w, f"W{i}"))
            inits.append(numpy_helper.from_array(b, f"B{i}"))
            nodes.append(helper.make_node("Gemm", [cur, f"W{i}", f"B{i}"], [out], name=f"gemm{i}", transB=1))
            width = layer.out_features
        elif isinstance(layer, nn.Softmax):
            nodes.append(helper.make_node("Softmax", [cur], [out], name=f"softmax{i}", axis=-1))
        else:
            nodes.append(helper.make_node(_ACT_OPS[type(layer)], [cur], [out], name=f"act{i}"))
        cur = out
    if n_layers == 0 or cur != output_name:
        nodes.append(helper.make_node("Identity", [cur], [output_name], name="identity_out"))
    graph = helper.make_graph(
        nodes,
        graph_name,
        [helper.make_tensor_value_info(input_name, elem, ["N", in_dim])],
        [helper.make_tensor_value_info(output_name, elem, ["N", width])],
        initializer=inits,
    )
    proto = helper.make_model(graph, producer_name="sarpdsl", opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = IR_VERSION
    onnx.checker.check_model(proto)
    return proto


def export_onnx(
    model: nn.Module, path: str | os.PathLike[str], input_dim: int | None = None, *, dtype: torch.dtype | None = None
) -> None:
    """Write an MLP (``nn.Sequential``, or an ``nn.Module`` chain of layers) to ``path`` as ONNX, atomically.

    See `sequential_to_onnx`.
    """
    proto = sequential_to_onnx(model, input_dim, dtype=dtype)
    atomic_write_bytes(path, proto.SerializeToString())


# ----------------------------------------------------------------------------- import


def _attr(node: Any, name: str, default: Any) -> Any:
    from onnx import helper

    for a in node.attribute:
        if a.name == name:
            return helper.get_attribute_value(a)
    return default


def import_onnx(path: str | os.PathLike[str]) -> nn.Sequential:
    """Read an ONNX MLP (see the module docstring for the accepted subset) as an ``nn.Sequential``."""
    onnx = _onnx()
    from onnx import numpy_helper

    path = check_input_file(path, "model file", ModelFormatError)
    try:
        proto = onnx.load(str(path))
    except Exception as exc:  # protobuf DecodeError, external-data errors, ...
        raise ModelFormatError(f"{path}: not a readable ONNX file: {plain_message(exc)}") from None
    graph = proto.graph
    if len(graph.node) == 0 and len(graph.output) == 0:
        raise ModelFormatError(f"{path}: not an ONNX model (empty graph)")

    consts: dict[str, np.ndarray] = {}
    try:
        for init in graph.initializer:
            consts[init.name] = numpy_helper.to_array(init)
        for node in graph.node:
            if node.op_type == "Constant":
                value = _attr(node, "value", None)
                if value is None:
                    raise ModelFormatError(f"{path}: Constant node {node.name!r} has no tensor `value`")
                consts[node.output[0]] = numpy_helper.to_array(value)
    except ModelFormatError:
        raise
    except Exception as exc:
        raise ModelFormatError(f"{path}: unreadable ONNX tensor data: {exc}") from exc

    inputs = [i for i in graph.input if i.name not in consts]
    if len(inputs) != 1 or len(graph.output) != 1:
        raise ModelFormatError(
            f"{path}: an MLP has exactly one input and one output, found {len(inputs)} inputs and {len(graph.output)} outputs"
        )
    elem = inputs[0].type.tensor_type.elem_type
    if elem == onnx.TensorProto.FLOAT:
        dtype = torch.float32
    elif elem == onnx.TensorProto.DOUBLE:
        dtype = torch.float64
    else:
        raise ModelFormatError(
            f"{path}: input element type {onnx.TensorProto.DataType.Name(elem)} is not supported (float or double)"
        )
    dims = inputs[0].type.tensor_type.shape.dim
    declared_in = dims[-1].dim_value if len(dims) >= 1 and dims[-1].HasField("dim_value") else None

    def const(name: str, node: Any) -> np.ndarray:
        if name not in consts:
            raise ModelFormatError(
                f"{path}: node {node.name or node.op_type!r} ({node.op_type}) needs a constant for {name!r}, "
                "but it is computed; only a single-chain MLP is supported"
            )
        return consts[name]

    layers: list[nn.Module] = []
    cur = inputs[0].name
    width = declared_in
    pending: tuple[np.ndarray, Any] | None = None  # MatMul weight (in, out) awaiting an optional Add

    def flush_pending() -> None:
        nonlocal pending, width
        if pending is not None:
            w, _ = pending
            layers.append(_linear(w.T, None, dtype))
            width = w.shape[1]
            pending = None

    for node in graph.node:
        op = node.op_type
        if op == "Constant":
            continue
        data_in = [x for x in node.input if x and x not in consts]
        if op == "Add" and pending is not None:
            if len(node.input) != 2 or data_in != [cur]:
                raise ModelFormatError(f"{path}: node {node.name!r} (Add) is not a bias add on the MLP chain")
            bias_name = node.input[1] if node.input[0] == cur else node.input[0]
            w, _ = pending
            b = const(bias_name, node).reshape(-1)
            if b.size == 1:
                b = np.full(w.shape[1], float(b[0]))
            if b.shape != (w.shape[1],):
                raise ModelFormatError(f"{path}: node {node.name!r} (Add) bias has shape {b.shape}, expected ({w.shape[1]},)")
            layers.append(_linear(w.T, b, dtype))
            width = w.shape[1]
            pending = None
            cur = node.output[0]
            continue
        flush_pending()
        if data_in != [cur] or len(node.output) != 1:
            raise ModelFormatError(
                f"{path}: node {node.name or op!r} ({op}) does not continue the single input->output chain; "
                "only a plain MLP (one path, no branches) is supported"
            )
        if op == "Gemm":
            if _attr(node, "transA", 0) != 0:
                raise ModelFormatError(f"{path}: node {node.name!r} (Gemm) with transA=1 is not supported")
            alpha = float(_attr(node, "alpha", 1.0))
            beta = float(_attr(node, "beta", 1.0))
            w = const(node.input[1], node)
            if w.ndim != 2:
                raise ModelFormatError(f"{path}: node {node.name!r} (Gemm) weight has shape {w.shape}, expected 2-D")
            w = w if _attr(node, "transB", 0) else w.T  # -> (out, in)
            gb: np.ndarray | None = None
            if len(node.input) > 2 and node.input[2]:
                gb = const(node.input[2], node).reshape(-1)
            if gb is not None and gb.size == 1:
                gb = np.full(w.shape[0], float(gb[0]))
            if gb is not None and gb.shape != (w.shape[0],):
                raise ModelFormatError(f"{path}: node {node.name!r} (Gemm) bias has shape {gb.shape}, expected ({w.shape[0]},)")
            if width is not None and w.shape[1] != width:
                raise ModelFormatError(
                    f"{path}: node {node.name!r} (Gemm) takes shape (N, {w.shape[1]}), but its input has shape (N, {width})"
                )
            layers.append(_linear(alpha * w, None if gb is None else beta * gb, dtype))
            width = w.shape[0]
        elif op == "MatMul":
            if node.input[0] != cur:
                raise ModelFormatError(f"{path}: node {node.name!r} (MatMul) must multiply the activations from the left")
            w = const(node.input[1], node)
            if w.ndim != 2:
                raise ModelFormatError(f"{path}: node {node.name!r} (MatMul) weight has shape {w.shape}, expected 2-D")
            if width is not None and w.shape[0] != width:
                raise ModelFormatError(
                    f"{path}: node {node.name!r} (MatMul) takes shape (N, {w.shape[0]}), but its input has shape (N, {width})"
                )
            pending = (w, node)
        elif op in _OP_ACTS:
            layers.append(_OP_ACTS[op]())
        elif op == "Softmax":
            axis = int(_attr(node, "axis", -1 if _proto_opset(proto) >= 13 else 1))
            if axis not in (-1, 1):
                raise ModelFormatError(f"{path}: node {node.name!r} (Softmax) over axis {axis}; only the last axis is supported")
            layers.append(nn.Softmax(dim=-1))
        elif op == "Flatten":
            if int(_attr(node, "axis", 1)) != 1:
                raise ModelFormatError(f"{path}: node {node.name!r} (Flatten) with axis != 1 is not supported")
        elif op == "Identity":
            pass
        else:
            raise ModelFormatError(
                f"{path}: unsupported ONNX operator {op!r} (node {node.name!r}); supported: "
                "Gemm, MatMul+Add, Relu, Tanh, Sigmoid, Softmax(last axis), Flatten, Identity"
            )
        cur = node.output[0]
    flush_pending()
    if cur != graph.output[0].name:
        raise ModelFormatError(f"{path}: the graph output {graph.output[0].name!r} is not the end of the MLP chain")
    model = nn.Sequential(*layers)
    model.eval()
    return model


def _proto_opset(proto: Any) -> int:
    """The default-domain opset version of an ONNX model (1 if none is declared)."""
    for imp in proto.opset_import:
        if imp.domain in ("", "ai.onnx"):
            return int(imp.version)
    return 1


def _linear(w: np.ndarray, b: np.ndarray | None, dtype: torch.dtype) -> nn.Linear:
    """(out, in) weight and (out,) bias -> nn.Linear of ``dtype`` with exactly those values."""
    if not (np.all(np.isfinite(w)) and (b is None or np.all(np.isfinite(b)))):
        raise ModelFormatError("ONNX model has non-finite weights")
    out_f, in_f = w.shape
    lin = nn.Linear(in_f, out_f, bias=True, dtype=dtype)
    with torch.no_grad():
        lin.weight.copy_(torch.from_numpy(np.array(w, copy=True)).to(dtype))
        lin.bias.copy_(torch.zeros(out_f, dtype=dtype) if b is None else torch.from_numpy(np.array(b, copy=True)).to(dtype))
    return lin


def load_any_model(path: str | os.PathLike[str]) -> nn.Sequential:
    """Load a policy or predictor: ``.onnx`` via `import_onnx`, anything else via the safe `load_model`."""
    p = Path(path)
    if p.suffix.lower() == ".onnx":
        return import_onnx(p)
    return load_model(p)
