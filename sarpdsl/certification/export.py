"""Export certification problems for third-party verifiers: composed ONNX + VNN-LIB 1.0 queries.

The composed network maps a batch of flat states s (N, Ds) to the *oriented constraint
quantities* Y (N, K_total): for every certified constraint c, its K_c instances in order,
``quantity`` for ``<=``, ``-quantity`` for ``>=`` and ``|quantity - bound|`` for ``==`` (the
same orientation as the certificate's ``upper_bound``). Instance k of c is violated iff
``Y_j > threshold_c`` with ``threshold_c`` the certificate's threshold (``bound - margin``,
``-(bound + margin)`` or the tolerance).

The graph is built here directly from the IR and the MLP weights with ``onnx.helper`` (an
encoding independent of the certifier's compiler, so a re-check by another tool is also a
check of our lowering), using only operators common verifiers read: ``Gemm``/``MatMul``,
``Add``, ``Relu``, ``Tanh``, ``Sigmoid`` and ``Identity`` (and ``Softmax`` for a softmax over
more than two classes). Concatenations are written as sums of MatMuls with 0/1 blocks (exact),
because some verifiers (e.g. Marabou) do not read ``Concat``. The piecewise-linear IR lowers
to affine maps and ReLUs exactly as the IR docstrings state: ``|e| = relu(e) + relu(-e)``,
``max(a, b) = b + relu(a - b)``, ``min(a, b) = a - relu(a - b)`` folded pairwise; gathers and broadcasts are 0/1 matrices.
A two-class softmax output is written as ``p_k = sigmoid(l_k - l_other)`` (exact).

Each query (constraint x domain x box) is one VNN-LIB 1.0 file asserting the **unsafe**
set, as VNN-COMP expects: the input box, and ``(or (and (>= Y_j thr)) ...)`` over the
constraint's instances. A verifier answering *unsat* proves the constraint on that box
(strictly: ``Y_j < thr``); *sat* comes with a witness that violates or sits exactly on the
threshold. `export_queries` checks the written ONNX with onnxruntime against the plain
torch pipeline (``joint_forward`` + IR evaluation) before it reports success.

Layout of the output directory::

    network.onnx        the composed network, input "s" (N, Ds), output "Y" (N, K_total)
    vnnlib/qNNNNN_<constraint>_<domain>_bB.vnnlib
    instances.csv       VNN-COMP style: onnx path, vnnlib path, timeout (s)
    manifest.json       outputs (index -> constraint, instance label, threshold), queries, hashes, self-check
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import CertificationError, DataError, ModelFormatError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Linear, Reduce, SpecIR
from sarpdsl.networks.compose import check_models, joint_forward
from sarpdsl.networks.models import architecture, atomic_write_bytes, model_hash
from sarpdsl.reports.provenance import provenance

__all__ = [
    "OutputSlice",
    "ExportResult",
    "composed_onnx",
    "oriented",
    "certified_constraints",
    "vnnlib_query",
    "export_queries",
    "reference_outputs",
]

OPSET = 13
IR_VERSION = 8


@dataclass(frozen=True)
class OutputSlice:
    """Where constraint ``name``'s K instances sit in the composed network's output Y."""

    name: str
    start: int
    count: int
    threshold: float
    sense: str
    labels: tuple[str, ...]
    unit: str | None


@dataclass
class ExportResult:
    out_dir: Path
    onnx_path: Path
    queries: list[dict[str, Any]]
    outputs: list[OutputSlice]
    skipped_boxes: dict[str, int] = field(default_factory=dict)
    max_abs_error: float = 0.0
    manifest: dict[str, Any] = field(default_factory=dict)


def oriented(c: Constraint) -> tuple[Expr, float]:
    """(oriented quantity, threshold): c holds iff oriented <= threshold (elementwise, shape (K,)).

    Derived from the residual ``r = oriented - threshold`` (see sarpdsl/ir/constraint.py).
    """
    r = c.residual
    if not isinstance(r, Linear):  # pragma: no cover - Constraint.residual always builds a Linear
        raise CertificationError(f"constraint {c.name!r}: unexpected residual form {type(r).__name__}")
    return Linear(r.terms, 0.0), -float(r.offset)


def certified_constraints(spec: SpecIR) -> list[Constraint]:
    """The constraints any certify domain proves (first occurrence order), or all repair constraints if none."""
    seen: dict[int, Constraint] = {}
    for d in spec.domains:
        for c in d.constraints:
            seen.setdefault(id(c), c)
    if not seen:
        return list(spec.constraints)
    return list(seen.values())


# ----------------------------------------------------------------------------- graph building


class _Graph:
    """Accumulates ONNX nodes and initializers. Values are (N, width) tensors named by strings."""

    def __init__(self, dtype: torch.dtype) -> None:
        from onnx import TensorProto

        self.np_dtype = np.float32 if dtype == torch.float32 else np.float64
        self.elem = TensorProto.FLOAT if dtype == torch.float32 else TensorProto.DOUBLE
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self._count = 0

    def _fresh(self, prefix: str) -> str:
        self._count += 1
        return f"{prefix}_{self._count}"

    def const(self, arr: np.ndarray, prefix: str = "c") -> str:
        from onnx import numpy_helper

        name = self._fresh(prefix)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(arr, dtype=self.np_dtype), name))
        return name

    def op(self, op_type: str, inputs: Sequence[str], prefix: str | None = None, **attrs: Any) -> str:
        from onnx import helper

        out = self._fresh(prefix or op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], name=out, **attrs))
        return out

    def matmul(self, x: str, m: np.ndarray) -> str:
        return self.op("MatMul", [x, self.const(m, "M")])

    def add_const(self, x: str, b: np.ndarray) -> str:
        return self.op("Add", [x, self.const(b, "b")])

    def place(self, parts: Sequence[tuple[str, int]], m: np.ndarray) -> str:
        """``concat(parts) @ m`` without a Concat node (some verifiers lack it): sum of per-part MatMuls.

        Exact: each output entry adds one product by 1 to products by 0.
        """
        terms = []
        row = 0
        for name, width in parts:
            block = m[row : row + width]
            row += width
            if np.any(block != 0):
                terms.append(self.matmul(name, block))
        if row != m.shape[0]:  # pragma: no cover - internal invariant
            raise CertificationError(f"internal: parts cover {row} rows of a ({m.shape[0]}, {m.shape[1]}) matrix")
        if not terms:
            terms.append(self.matmul(parts[0][0], np.zeros((parts[0][1], m.shape[1]))))
        out = terms[0]
        for t in terms[1:]:
            out = self.op("Add", [out, t])
        return out

    def stack(self, parts: Sequence[tuple[str, int]]) -> str:
        """``concat(parts, axis=1)``, written as `place` with an identity matrix."""
        total = sum(w for _, w in parts)
        return self.place(parts, np.eye(total))


def _mlp_graph(g: _Graph, model: nn.Module, x: str, what: str) -> tuple[str, int]:
    """Append an MLP's layers to the graph; returns (output name, output width)."""
    try:
        architecture(model)
    except ModelFormatError as exc:
        raise CertificationError(f"{what}: cannot export: {exc}") from exc
    assert isinstance(model, nn.Sequential)  # architecture() checked it
    width = -1
    layers = list(model)
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.Linear):
            w = layer.weight.detach().cpu().double().numpy()
            b = layer.bias.detach().cpu().double().numpy() if layer.bias is not None else np.zeros(layer.out_features)
            x = g.op("Gemm", [x, g.const(w, "W"), g.const(b, "B")], transB=1)
            width = layer.out_features
        elif isinstance(layer, nn.ReLU):
            x = g.op("Relu", [x])
        elif isinstance(layer, nn.Tanh):
            x = g.op("Tanh", [x])
        elif isinstance(layer, nn.Sigmoid):
            x = g.op("Sigmoid", [x])
        elif isinstance(layer, nn.Softmax):
            if width == 2:
                # softmax(l)_0 = sigmoid(l0 - l1), softmax(l)_1 = sigmoid(l1 - l0): exact, and every verifier reads it
                x = g.op("Sigmoid", [g.matmul(x, np.array([[1.0, -1.0], [-1.0, 1.0]]))])
            else:
                x = g.op("Softmax", [x], axis=-1)
        else:  # pragma: no cover - architecture() rejects anything else
            raise CertificationError(f"{what}: layer {i} ({type(layer).__name__}) cannot be exported")
    if width < 0:
        raise CertificationError(f"{what}: has no Linear layer")
    return x, width


def _size(shape: tuple[int, ...]) -> int:
    return int(np.prod(shape, dtype=np.int64)) if shape else 1


class _Lowering:
    """IR expression -> graph value (N, size(shape)), flattened row-major; memoised per node."""

    def __init__(self, g: _Graph, x: str, joint_dim: int) -> None:
        self.g = g
        self.x = x
        self.joint_dim = joint_dim
        # Keyed by identity; the node is kept alive beside its value so that an id freed by a
        # temporary expression (e.g. each constraint's oriented Linear) is never reused for another.
        self.memo: dict[int, tuple[Expr, str]] = {}

    def __call__(self, e: Expr) -> str:
        hit = self.memo.get(id(e))
        if hit is None or hit[0] is not e:
            hit = (e, self._lower(e))
            self.memo[id(e)] = hit
        return hit[1]

    def _lower(self, e: Expr) -> str:
        g = self.g
        if isinstance(e, Gather):
            idx = e.index.reshape(-1)
            m = np.zeros((self.joint_dim, idx.size))
            m[idx, np.arange(idx.size)] = 1.0
            return g.matmul(self.x, m)
        if isinstance(e, Const):
            zero = g.matmul(self.x, np.zeros((self.joint_dim, 1)))
            return g.add_const(zero, np.array([float(e.value)]))
        if isinstance(e, Linear):
            return self._linear(e)
        if isinstance(e, Abs):
            k = _size(e.shape)
            eye = np.eye(k)
            h = g.op("Relu", [g.matmul(self(e.arg), np.hstack([eye, -eye]))])
            return g.matmul(h, np.vstack([eye, eye]))
        if isinstance(e, Reduce):
            return self._reduce(e)
        raise CertificationError(f"cannot export IR node {type(e).__name__} ({e})")

    def _linear(self, e: Linear) -> str:
        g = self.g
        out_size = _size(e.shape)
        offset = float(e.offset)
        parts: list[str] = []
        for c, t in e.terms:
            if isinstance(t, Const):
                offset += c * float(t.value)
                continue
            t_size = _size(t.shape)
            # where each output entry reads its term entry under numpy broadcasting
            src = np.broadcast_to(np.arange(t_size).reshape(t.shape), e.shape).reshape(-1)
            m = np.zeros((t_size, out_size))
            m[src, np.arange(out_size)] = c
            parts.append(g.matmul(self(t), m))
        if not parts:
            zero = g.matmul(self.x, np.zeros((self.joint_dim, out_size)))
            return g.add_const(zero, np.full(out_size, offset))
        out = parts[0]
        for p in parts[1:]:
            out = g.op("Add", [out, p])
        if offset != 0.0:
            out = g.add_const(out, np.full(out_size, offset))
        return out

    def _reduce(self, e: Reduce) -> str:
        g = self.g
        v = self(e.arg)
        n = e.arg.shape[-1]
        groups = _size(e.arg.shape[:-1])
        if e.op == "sum" or n == 1:
            m = np.zeros((groups * n, groups))
            for p in range(groups):
                m[p * n : (p + 1) * n, p] = 1.0
            return g.matmul(v, m)
        sign = 1.0 if e.op == "max" else -1.0
        m_cur = n
        while m_cur > 1:
            pairs, odd = divmod(m_cur, 2)
            m_new = pairs + odd
            diff = np.zeros((groups * m_cur, groups * pairs))  # a - b per pair
            base = np.zeros((groups * m_cur, groups * m_new))  # b (max) or a (min), and carried odd entries
            lift = np.zeros((groups * pairs, groups * m_new))  # +relu for max, -relu for min
            for p in range(groups):
                for j in range(pairs):
                    a, b = p * m_cur + 2 * j, p * m_cur + 2 * j + 1
                    diff[a, p * pairs + j] = 1.0
                    diff[b, p * pairs + j] = -1.0
                    base[b if sign > 0 else a, p * m_new + j] = 1.0
                    lift[p * pairs + j, p * m_new + j] = sign
                if odd:
                    base[p * m_cur + m_cur - 1, p * m_new + pairs] = 1.0
            r = g.op("Relu", [g.matmul(v, diff)])
            v = g.op("Add", [g.matmul(v, base), g.matmul(r, lift)])
            m_cur = m_new
        return v


def composed_onnx(
    spec: SpecIR,
    policy: nn.Module,
    predictor: nn.Module | None = None,
    *,
    constraints: Sequence[Constraint] | None = None,
    dtype: torch.dtype = torch.float64,
) -> tuple[Any, list[OutputSlice]]:
    """Build the composed network s (N, Ds) -> Y (N, K_total) as an ``onnx.ModelProto``.

    ``constraints`` defaults to `certified_constraints(spec)`. Returns the model and where
    each constraint's instances sit in Y.
    """
    try:
        import onnx
        from onnx import helper
    except ImportError as exc:  # pragma: no cover
        raise CertificationError("export needs the `onnx` package: pip install 'sarpdsl[onnx]'") from exc
    if dtype not in (torch.float32, torch.float64):
        raise CertificationError(f"export dtype must be float32 or float64, got {dtype}")
    layout = spec.layout
    check_models(layout, policy, predictor)
    cons = list(certified_constraints(spec) if constraints is None else constraints)
    if not cons:
        raise CertificationError(f"{spec.path}: the spec has no constraints to export")
    g = _Graph(dtype)
    ds = layout.state.size
    a, da = _mlp_graph(g, policy, "s", "policy")
    if da != layout.action.size:  # check_models covers MLPs; keep the invariant explicit
        raise CertificationError(f"policy returns shape (N, {da}), but the spec's action has shape (N, {layout.action.size})")
    parts: list[tuple[str, int]] = [("s", ds), (a, da)]
    if layout.feature is not None and predictor is not None and layout.predictor_input is not None:
        pin = layout.predictor_input
        sel = np.zeros((ds + da, pin.size))
        sel[pin, np.arange(pin.size)] = 1.0
        z_in = g.place([("s", ds), (a, da)], sel)
        z, dz = _mlp_graph(g, predictor, z_in, "predictor")
        parts.append((z, dz))
    x = g.stack(parts)
    low = _Lowering(g, x, layout.joint_dim)
    outputs: list[OutputSlice] = []
    ys: list[tuple[str, int]] = []
    start = 0
    for c in cons:
        q, thr = oriented(c)
        ys.append((low(q), c.count))
        labels = tuple(c.labels) if len(c.labels) == c.count else tuple(str(k) for k in range(c.count))
        outputs.append(OutputSlice(c.name, start, c.count, thr, c.sense, labels, c.unit))
        start += c.count
    y = g.stack(ys) if len(ys) > 1 else ys[0][0]
    g.nodes.append(helper.make_node("Identity", [y], ["Y"], name="Y"))
    graph = helper.make_graph(
        g.nodes,
        "sarpdsl_composed",
        [helper.make_tensor_value_info("s", g.elem, ["N", ds])],
        [helper.make_tensor_value_info("Y", g.elem, ["N", start])],
        initializer=g.inits,
    )
    proto = helper.make_model(graph, producer_name="sarpdsl", opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = IR_VERSION
    onnx.checker.check_model(proto)
    return proto, outputs


def reference_outputs(
    spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, constraints: Sequence[Constraint], s: np.ndarray
) -> np.ndarray:
    """The plain torch pipeline in float64: s (N, Ds) -> oriented quantities (N, K_total) of ``constraints``."""
    pol = copy.deepcopy(policy).double().eval()
    pred = copy.deepcopy(predictor).double().eval() if predictor is not None else None
    with torch.no_grad():
        x = joint_forward(spec.layout, pol, pred, torch.from_numpy(np.asarray(s, dtype=np.float64)))
        cols = [oriented(c)[0].evaluate(x).reshape(x.shape[0], -1) for c in constraints]
    return torch.cat(cols, dim=1).numpy()


# ----------------------------------------------------------------------------- VNN-LIB


def _dec(v: float) -> str:
    """A VNN-LIB decimal literal: the *exact* value of the float64 (positional, never an exponent).

    Every binary float has a finite decimal expansion (``Decimal(float)`` is exact), so a verifier
    reading the literal as an exact rational gets the same box the certifier used; the shortest
    round-trip decimal would be up to half an ulp off.
    """
    f = float(v)
    if not np.isfinite(f):
        raise DataError(f"cannot write the non-finite number {f!r} into a VNN-LIB query")
    text = format(Decimal(f), "f")
    return text if "." in text else text + ".0"


def _comment(text: str) -> str:
    return "; " + " ".join(str(text).split())


def vnnlib_query(
    lower: np.ndarray,
    upper: np.ndarray,
    out_slice: OutputSlice,
    n_outputs: int,
    comments: Sequence[str] = (),
) -> str:
    """VNN-LIB 1.0 text: input box ``lower <= X <= upper`` (both (Ds,)) and the unsafe set of one constraint.

    The unsafe set is ``OR_k (Y_{start+k} >= threshold)`` over the constraint's K instances.
    """
    lower = np.asarray(lower, dtype=np.float64).reshape(-1)
    upper = np.asarray(upper, dtype=np.float64).reshape(-1)
    if lower.shape != upper.shape:
        raise DataError(f"box lower bound has shape {lower.shape}, upper bound {upper.shape}")
    if np.any(lower > upper):
        raise DataError("box has lower > upper in some dimension")
    lines = [_comment(c) for c in comments]
    lines.append(_comment(f"unsafe set: some instance of {out_slice.name!r} has oriented quantity >= {out_slice.threshold!r}"))
    lines += [f"(declare-const X_{i} Real)" for i in range(lower.size)]
    lines += [f"(declare-const Y_{j} Real)" for j in range(n_outputs)]
    lines.append("; input box")
    for i, (lo, hi) in enumerate(zip(lower, upper)):
        lines.append(f"(assert (>= X_{i} {_dec(lo)}))")
        lines.append(f"(assert (<= X_{i} {_dec(hi)}))")
    lines.append("; unsafe outputs")
    thr = _dec(out_slice.threshold)
    atoms = [f"(>= Y_{out_slice.start + k} {thr})" for k in range(out_slice.count)]
    if len(atoms) == 1:
        lines.append(f"(assert {atoms[0]})")
    else:
        lines.append("(assert (or")
        lines += [f"    (and {a})" for a in atoms]
        lines.append("))")
    return "\n".join(lines) + "\n"


def _safe_name(s: str, limit: int = 40) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)[:limit].strip("._") or "x"


def export_queries(
    spec: SpecIR | str | os.PathLike[str],
    policy: nn.Module,
    predictor: nn.Module | None,
    out_dir: str | os.PathLike[str],
    *,
    samples: np.ndarray | None = None,
    max_boxes: int = 100,
    dtype: torch.dtype = torch.float64,
    timeout: float = 120.0,
    check: bool = True,
    check_points: int = 64,
    seed: int = 0,
    model_paths: dict[str, str | None] | None = None,
) -> ExportResult:
    """Write network.onnx, one VNN-LIB file per (constraint, domain, box), instances.csv and manifest.json.

    ``samples`` (M, Ds) are required by ``around samples`` domains. At most ``max_boxes``
    boxes per domain are written (the first ones; the rest are counted in ``skipped_boxes``).
    With ``check`` the ONNX file is run with onnxruntime on ``check_points`` random points of
    each written box (plus its centre) and compared with the plain torch pipeline; a mismatch
    raises CertificationError. Every file is written atomically, manifest.json last;
    query files of an earlier export into the same directory that this one does not
    rewrite are removed, so vnnlib/, instances.csv and manifest.json always agree.
    """
    from sarpdsl.language.spec import as_spec
    from sarpdsl.networks.tracing import as_mlp

    spec = as_spec(spec)
    policy = as_mlp(policy, "policy")
    predictor = None if predictor is None else as_mlp(predictor, "predictor")
    out = Path(out_dir)
    if max_boxes < 1:
        raise DataError(f"max_boxes must be >= 1, got {max_boxes}")
    if not spec.domains:
        raise CertificationError(f"{spec.path}: the spec declares no `certify` domain, so there is nothing to export")
    ds = spec.layout.state.size
    if samples is not None:
        samples = np.asarray(samples, dtype=np.float64)
        if samples.ndim != 2 or samples.shape[1] != ds:
            raise DataError(
                f"samples have shape {samples.shape}, but the spec's state `{spec.layout.state.name}` needs shape (M, {ds})"
            )
        if not np.all(np.isfinite(samples)):
            raise DataError("samples contain NaN or infinite values")
    cons = certified_constraints(spec)
    proto, outputs = composed_onnx(spec, policy, predictor, constraints=cons, dtype=dtype)
    onnx_bytes = proto.SerializeToString()
    slice_of = {id(c): o for c, o in zip(cons, outputs)}  # by identity: inline constraints may reuse a name
    n_out = sum(o.count for o in outputs)

    # every box first, so that bad input fails before anything is written
    plan: list[tuple[Any, np.ndarray, np.ndarray, int]] = []
    skipped: dict[str, int] = {}
    for dom in spec.domains:
        if dom.kind == "around_samples" and samples is None:
            raise DataError(f"domain `{dom.name}` ({dom.span}) is `around samples`; pass the samples (--samples S.npy)")
        try:
            lo_all, hi_all = dom.boxes(samples)
        except ValueError as exc:
            raise DataError(f"domain `{dom.name}`: {exc}") from exc
        n_boxes = lo_all.shape[0]
        if n_boxes > max_boxes:
            skipped[dom.name] = n_boxes - max_boxes
        for b in range(min(n_boxes, max_boxes)):
            plan.append((dom, lo_all[b], hi_all[b], b))

    # check the network before writing it: a wrong export is worse than none
    max_err = float("nan")
    if check:
        boxes = [(lo, hi) for _, lo, hi, _ in plan]
        max_err = _self_check(spec, policy, predictor, cons, onnx_bytes, boxes, check_points, seed, dtype)

    onnx_path = out / "network.onnx"
    atomic_write_bytes(onnx_path, onnx_bytes)
    spec_sha = hashlib.sha256(spec.source.encode("utf-8")).hexdigest()
    queries: list[dict[str, Any]] = []
    for dom, lo, hi, b in plan:
        for c in dom.constraints:
            o = slice_of[id(c)]
            qi = len(queries)
            fname = f"q{qi:05d}_{_safe_name(c.name)}_{_safe_name(dom.name)}_b{b}.vnnlib"
            text = vnnlib_query(
                lo,
                hi,
                o,
                n_out,
                comments=(
                    f"sarpdsl query {qi}: constraint {c.name!r} on certify domain {dom.name!r}, box {b}",
                    f"spec {spec.path} sha256 {spec_sha}",
                    f"network network.onnx: input s = X_0..X_{ds - 1}, outputs Y_0..Y_{n_out - 1} (oriented quantities)",
                    f"instances Y_{o.start}..Y_{o.start + o.count - 1}; the constraint holds on the box iff this is unsat",
                ),
            )
            atomic_write_bytes(out / "vnnlib" / fname, text.encode("utf-8"))
            queries.append(
                {"index": qi, "file": f"vnnlib/{fname}", "constraint": c.name, "domain": dom.name, "box": b,
                 "outputs": [o.start, o.start + o.count], "threshold": o.threshold}
            )  # fmt: skip

    # a previous export into the same directory may have left more queries: drop our own stale files
    written = {Path(q["file"]).name for q in queries}
    for stale in (out / "vnnlib").glob("q[0-9][0-9][0-9][0-9][0-9]_*.vnnlib"):
        if stale.name not in written:
            stale.unlink()

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    for q in queries:
        writer.writerow(["network.onnx", q["file"], f"{timeout:g}"])
    atomic_write_bytes(out / "instances.csv", buf.getvalue().encode("utf-8"))

    manifest = {
        "format": "sarpdsl-vnnlib-export",
        "version": 1,
        "spec": {"path": spec.path, "sha256": spec_sha},
        "models": {
            "policy": {"sha256": model_hash(policy), "path": (model_paths or {}).get("policy")},
            "predictor": None
            if predictor is None
            else {"sha256": model_hash(predictor), "path": (model_paths or {}).get("predictor")},
        },
        "network": {"file": "network.onnx", "input": "s", "input_dim": ds, "output": "Y", "output_dim": n_out,
                    "dtype": "float32" if dtype == torch.float32 else "float64", "opset": OPSET},
        "orientation": "Y = quantity for '<=', -quantity for '>=', |quantity - bound| for '=='; "
        "an instance is violated iff Y > threshold; each query asserts the unsafe set OR_k Y_k >= threshold",
        "outputs": [
            {"constraint": o.name, "start": o.start, "count": o.count, "threshold": o.threshold, "sense": o.sense,
             "unit": o.unit, "labels": list(o.labels)}
            for o in outputs
        ],
        "queries": queries,
        "skipped_boxes": skipped,
        "self_check": {"done": check, "max_abs_error": None if not check else max_err, "points_per_box": check_points},
        "provenance": provenance({"max_boxes": max_boxes, "timeout": timeout, "seed": seed}),
    }  # fmt: skip
    atomic_write_bytes(out / "manifest.json", (json.dumps(manifest, indent=2) + "\n").encode("utf-8"))
    return ExportResult(out, onnx_path, queries, outputs, skipped, max_err, manifest)


def _self_check(
    spec: SpecIR,
    policy: nn.Module,
    predictor: nn.Module | None,
    constraints: Sequence[Constraint],
    onnx_bytes: bytes,
    boxes: Sequence[tuple[np.ndarray, np.ndarray]],
    n_points: int,
    seed: int,
    dtype: torch.dtype,
) -> float:
    """Run the written ONNX with onnxruntime against the torch pipeline; return the max abs error."""
    try:
        import onnxruntime as ort
    except ImportError as exc:  # pragma: no cover
        raise CertificationError(
            "the export self-check needs onnxruntime (pip install 'sarpdsl[onnx]'), or pass check=False"
        ) from exc
    rng = np.random.default_rng(seed)
    pts = []
    for lo, hi in boxes:
        pts.append(((lo + hi) / 2.0)[None, :])
        pts.append(lo + (hi - lo) * rng.random((n_points, lo.size)))
    s = np.concatenate(pts) if pts else np.zeros((0, spec.layout.state.size))
    if s.shape[0] == 0:
        return 0.0
    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    with np.errstate(over="ignore", invalid="ignore"):  # states past float32's range: reported below
        s_run = s.astype(np_dtype)
        got = sess.run(None, {"s": s_run})[0].astype(np.float64)
        ref = reference_outputs(spec, policy, predictor, constraints, s_run.astype(np.float64))
    if not (np.all(np.isfinite(got)) and np.all(np.isfinite(ref))):
        raise CertificationError(
            f"the export self-check computed non-finite outputs (inf or NaN: {np_dtype.__name__} overflows on the boxes, "
            f"whose states reach |x| = {float(np.abs(s).max()):.3g}); nothing was written")
    err = np.abs(got - ref)
    rtol, atol = (1e-4, 1e-4) if dtype == torch.float32 else (1e-9, 1e-9)
    bad = ~(err <= atol + rtol * np.abs(ref))  # NaN counts as a disagreement
    if np.any(bad):
        j = int(np.argmax(err))
        raise CertificationError(
            f"exported network disagrees with the torch models: max |error| {err.max():.3g} "
            f"(output {j % err.shape[1]}); nothing was written"
        )
    return float(err.max())
