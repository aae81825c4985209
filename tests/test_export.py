"""Export: composed ONNX vs the torch pipeline (onnxruntime), VNN-LIB box and unsafe-set orientation."""

from __future__ import annotations

import csv
import json
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

ort = pytest.importorskip("onnxruntime")

from sarpdsl.certification.export import (  # noqa: E402
    _self_check,
    certified_constraints,
    composed_onnx,
    export_queries,
    oriented,
    reference_outputs,
    vnnlib_query,
)
from sarpdsl.errors import CertificationError, DataError  # noqa: E402
from sarpdsl.ir import (  # noqa: E402
    Abs,
    CertifyDomain,
    Const,
    Constraint,
    Gather,
    Layout,
    Linear,
    Reduce,
    Span,
    SpecIR,
    TensorDecl,
)
from sarpdsl.networks.models import mlp  # noqa: E402

SPAN = Span.unknown("<export-test>")
DS, DA, DZ = 6, 3, 2  # state s[6], action a[3], feature z[2] (softmax probabilities)


def make_spec(*, predictor: bool = True, eps: float = 0.05) -> SpecIR:
    """A spec exercising every IR atom: gathers with broadcasting, Δ, abs, max/min/sum, consts, all senses."""
    state = TensorDecl("state", "s", ("i",), (DS,), None, SPAN)
    action = TensorDecl("action", "a", ("t",), (DA,), "t", SPAN)
    feature = TensorDecl("feature", "z", ("k",), (DZ,), None, SPAN) if predictor else None
    pin = np.arange(DS + DA) if predictor else None
    layout = Layout(state, action, feature, pin, SPAN if predictor else None)
    a = Gather(np.arange(DS, DS + DA), "a")  # (3,)
    a_next = Gather(np.arange(DS + 1, DS + DA), "a")  # (2,)
    a_prev = Gather(np.arange(DS, DS + DA - 1), "a")
    rate = Linear(((1.0, a_next), (-1.0, a_prev)))  # Δa, (2,)
    grid = Gather(np.arange(DS).reshape(2, 3), "s")  # (2, 3)
    a_sum = Reduce("sum", Gather(np.array([DS]), "a"))  # a scalar () broadcast against (2, 3)
    cons = [
        Constraint("a_le", Linear(((2.0, a), (1.0, Const(0.5)))), "<=", 1.5, SPAN, margin=0.01,
                   labels=("t=1", "t=2", "t=3")),
        Constraint("rate_abs", Abs(rate), "<=", 0.4, SPAN, labels=("t=1", "t=2")),
        Constraint("row_max", Reduce("max", Linear(((1.0, grid), (0.5, a_sum)))), ">=", -0.2, SPAN),
        Constraint("row_min_sum", Linear(((1.0, Reduce("min", grid)), (0.3, Reduce("sum", grid)))), "<=", 0.9, SPAN),
        Constraint("a_eq", Gather(np.array([DS + 1]), "a"), "==", 0.1, SPAN, tolerance=0.5),
        Constraint("min5", Reduce("min", Gather(np.array([[0, 1, 2, 3, 4]]), "s")), ">=", -0.5, SPAN),  # 3 levels, carries
    ]
    if predictor:
        cons.append(Constraint("collision", Gather(np.array([DS + DA + 1]), "p"), "<=", 0.3, SPAN))
    cons_t = tuple(cons)
    domains = (
        CertifyDomain("global", "box", cons_t, SPAN, lower=np.full(DS, -1.0), upper=np.full(DS, 1.0)),
        CertifyDomain("near", "around_samples", cons_t[:2], SPAN, eps=np.array([eps, eps, 0.0, eps, eps, eps])),
    )
    return SpecIR(path="<export-test>", source="spec text", layout=layout, signals={}, constants={},
                  constraints=cons_t, domains=domains)  # fmt: skip


def make_models(seed: int = 0, activation: str = "relu") -> tuple[torch.nn.Sequential, torch.nn.Sequential]:
    torch.manual_seed(seed)
    policy = mlp(DS, [12, 12], DA, activation=activation).eval()
    predictor = mlp(DS + DA, [10], DZ, activation="tanh", out_activation="softmax").eval()
    return policy, predictor


def _ort(proto: Any, s: np.ndarray) -> np.ndarray:
    sess = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {"s": s})[0]


@pytest.mark.parametrize("activation", ["relu", "tanh", "sigmoid"])
def test_composed_onnx_matches_torch_float64(activation: str) -> None:
    spec = make_spec()
    policy, predictor = make_models(1, activation)
    cons = certified_constraints(spec)
    proto, outputs = composed_onnx(spec, policy, predictor, constraints=cons)
    assert [o.name for o in outputs] == [c.name for c in cons]
    assert sum(o.count for o in outputs) == 3 + 2 + 2 + 2 + 1 + 1 + 1
    s = np.random.default_rng(0).uniform(-3, 3, size=(500, DS))
    got = _ort(proto, s)
    ref = reference_outputs(spec, policy, predictor, cons, s)
    np.testing.assert_allclose(got, ref, atol=1e-10, rtol=1e-10)
    # the reference itself is the IR's residual shifted by the threshold (independent of the export code)
    x = torch.from_numpy(s)
    with torch.no_grad():
        from sarpdsl.networks.compose import joint_forward
        xj = joint_forward(spec.layout, policy.double(), predictor.double(), x)
    for c, o in zip(cons, outputs):
        r = c.residual.evaluate(xj).numpy().reshape(len(s), -1)
        np.testing.assert_allclose(got[:, o.start : o.start + o.count] - o.threshold, r, atol=1e-9)
    # only verifier-friendly operators
    ops = {n.op_type for n in proto.graph.node}
    assert ops <= {"Gemm", "MatMul", "Add", "Relu", "Tanh", "Sigmoid", "Identity"}, ops


def test_float32_export_and_policy_only_spec() -> None:
    spec = make_spec(predictor=False)
    policy, _ = make_models(2)
    cons = certified_constraints(spec)
    proto, _ = composed_onnx(spec, policy, None, constraints=cons, dtype=torch.float32)
    s = np.random.default_rng(1).uniform(-1, 1, size=(200, DS))
    got = _ort(proto, s.astype(np.float32))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, reference_outputs(spec, policy, None, cons, s), atol=1e-4, rtol=1e-4)


def test_oriented_thresholds() -> None:
    spec = make_spec()
    by = {c.name: c for c in spec.constraints}
    assert oriented(by["a_le"])[1] == pytest.approx(1.5 - 0.01)
    assert oriented(by["row_max"])[1] == pytest.approx(0.2)  # -(bound) for '>='
    assert oriented(by["a_eq"])[1] == pytest.approx(0.5)  # tolerance for '=='


# --------------------------------------------------------------------------- VNN-LIB reading


def _sexprs(text: str) -> list[Any]:
    """A tiny s-expression reader (comments start with ';')."""
    body = "\n".join(line.split(";", 1)[0] for line in text.splitlines())
    tokens = body.replace("(", " ( ").replace(")", " ) ").split()
    pos = 0

    def read() -> Any:
        nonlocal pos
        tok = tokens[pos]
        pos += 1
        if tok == "(":
            out = []
            while tokens[pos] != ")":
                out.append(read())
            pos += 1
            return out
        if tok == ")":
            raise ValueError("unbalanced )")
        return tok

    forms = []
    while pos < len(tokens):
        forms.append(read())
    return forms


def _holds(expr: Any, env: dict[str, float]) -> bool:
    op = expr[0]
    if op == "or":
        return any(_holds(e, env) for e in expr[1:])
    if op == "and":
        return all(_holds(e, env) for e in expr[1:])
    lhs, rhs = env[expr[1]], float(expr[2])
    return lhs >= rhs if op == ">=" else lhs <= rhs


def _parse_query(text: str) -> tuple[list[str], np.ndarray, np.ndarray, list[Any]]:
    forms = _sexprs(text)
    declared = [f[1] for f in forms if f[0] == "declare-const"]
    assert all(f[2] == "Real" for f in forms if f[0] == "declare-const")
    lo: dict[int, float] = {}
    hi: dict[int, float] = {}
    output_asserts = []
    for f in forms:
        if f[0] != "assert":
            continue
        e = f[1]
        if e[0] in (">=", "<=") and e[1].startswith("X_"):
            (lo if e[0] == ">=" else hi)[int(e[1][2:])] = float(e[2])
        else:
            output_asserts.append(e)
    n = len(lo)
    return declared, np.array([lo[i] for i in range(n)]), np.array([hi[i] for i in range(n)]), output_asserts


def test_export_writes_parsable_queries_with_exact_boxes_and_unsafe_orientation(tmp_path: Path) -> None:
    spec = make_spec()
    policy, predictor = make_models(3)
    samples = np.random.default_rng(2).uniform(-0.5, 0.5, size=(4, DS))
    res = export_queries(spec, policy, predictor, tmp_path, samples=samples, max_boxes=3, check_points=32)
    n_cons = len(spec.constraints)
    assert len(res.queries) == n_cons + 3 * 2  # global: 1 box x 7 constraints; near: 3 boxes (capped) x 2
    assert res.skipped_boxes == {"near": 1}
    assert res.max_abs_error < 1e-9
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["format"] == "sarpdsl-vnnlib-export" and manifest["skipped_boxes"] == {"near": 1}
    rows = list(csv.reader((tmp_path / "instances.csv").open()))
    assert len(rows) == len(res.queries) and all(r[0] == "network.onnx" and (tmp_path / r[1]).is_file() for r in rows)

    sess = ort.InferenceSession(str(tmp_path / "network.onnx"), providers=["CPUExecutionProvider"])
    n_out = manifest["network"]["output_dim"]
    rng = np.random.default_rng(5)
    lo_n, hi_n = spec.domains[1].boxes(samples)
    for q in res.queries:
        declared, lo, hi, out_asserts = _parse_query((tmp_path / q["file"]).read_text())
        assert declared == [f"X_{i}" for i in range(DS)] + [f"Y_{j}" for j in range(n_out)]
        if q["domain"] == "global":
            np.testing.assert_array_equal(lo, -np.ones(DS))
            np.testing.assert_array_equal(hi, np.ones(DS))
        else:
            np.testing.assert_array_equal(lo, lo_n[q["box"]])  # decimals round-trip exactly
            np.testing.assert_array_equal(hi, hi_n[q["box"]])
        assert len(out_asserts) == 1
        start, stop = q["outputs"]
        # orientation: the assertion is true exactly when some instance exceeds the threshold (the unsafe set)
        pts = lo + (hi - lo) * rng.random((400, DS))
        y = sess.run(None, {"s": pts})[0]
        for row in y:
            env = {f"Y_{j}": float(v) for j, v in enumerate(row)}
            unsafe = bool(np.any(row[start:stop] >= q["threshold"]))
            assert _holds(out_asserts[0], env) == unsafe
        # and the unsafe side really means the spec is violated: residual > 0 <=> Y > threshold
        atoms = out_asserts[0][1:] if out_asserts[0][0] == "or" else [["and", out_asserts[0]]]
        assert [a[1][0] for a in atoms] == [">="] * (stop - start)
        assert [a[1][1] for a in atoms] == [f"Y_{j}" for j in range(start, stop)]


def test_reexport_into_same_dir_drops_stale_queries(tmp_path: Path) -> None:
    spec = make_spec()
    policy, predictor = make_models(9)
    samples = np.zeros((5, DS))
    export_queries(spec, policy, predictor, tmp_path, samples=samples, check_points=4)
    (tmp_path / "notes.txt").write_text("user file")
    res = export_queries(spec, policy, predictor, tmp_path, samples=samples, max_boxes=1, check_points=4)
    on_disk = sorted(p.name for p in (tmp_path / "vnnlib").iterdir())
    assert on_disk == sorted(Path(q["file"]).name for q in res.queries)
    assert (tmp_path / "notes.txt").read_text() == "user file"


def test_planted_violation_point_satisfies_the_unsafe_assertion(tmp_path: Path) -> None:
    spec = make_spec()
    policy, predictor = make_models(4)
    with torch.no_grad():
        last = policy[-1]
        assert isinstance(last, torch.nn.Linear)
        last.bias.add_(5.0)  # a >= ~5 everywhere: a_le (2a + 0.5 <= 1.49) is violated on the whole box
    res = export_queries(spec, policy, predictor, tmp_path, samples=np.zeros((1, DS)), check_points=8)
    q = next(q for q in res.queries if q["constraint"] == "a_le" and q["domain"] == "global")
    _, lo, hi, out_asserts = _parse_query((tmp_path / q["file"]).read_text())
    centre = ((lo + hi) / 2)[None, :]
    sess = ort.InferenceSession(str(tmp_path / "network.onnx"), providers=["CPUExecutionProvider"])
    y = sess.run(None, {"s": centre})[0][0]
    assert _holds(out_asserts[0], {f"Y_{j}": float(v) for j, v in enumerate(y)})
    with torch.no_grad():
        a = policy(torch.from_numpy(centre).to(next(policy.parameters()).dtype))
    assert float((2 * a + 0.5).max()) > 1.5 - 0.01  # really violated in the plain model


def test_vnnlib_numbers_are_plain_decimals() -> None:
    from sarpdsl.certification.export import OutputSlice
    text = vnnlib_query(np.array([1e-7, -2.5]), np.array([3e5, 0.0]), OutputSlice("c", 0, 1, 1e-6, "<=", ("k",), None), 1)
    body = "\n".join(line for line in text.splitlines() if not line.startswith(";"))
    assert "e" not in body.replace("declare-const", "").replace("Real", "").replace("assert", "")
    # exact decimal values of the float64s (an exact-rational reader gets the certified box)
    thr, x0 = 1e-6, 1e-7
    assert f"(assert (>= Y_0 {Decimal(thr):f}))" in text and "(assert (>= Y_0 0.00000099999999999999995474811" in text
    assert f"(assert (>= X_0 {Decimal(x0):f}))" in text and "(assert (<= X_0 300000.0))" in text
    assert "(assert (>= X_1 -2.5))" in text
    with pytest.raises(DataError, match="lower > upper"):
        vnnlib_query(np.array([1.0]), np.array([0.0]), OutputSlice("c", 0, 1, 0.0, "<=", ("k",), None), 1)


def test_errors_before_anything_is_written(tmp_path: Path) -> None:
    spec = make_spec()
    policy, predictor = make_models(5)
    out = tmp_path / "out"
    with pytest.raises(DataError, match="around samples"):
        export_queries(spec, policy, predictor, out)
    with pytest.raises(DataError, match=r"\(M, 6\)"):
        export_queries(spec, policy, predictor, out, samples=np.zeros((3, 5)))
    assert not out.exists()
    wrong_policy = mlp(DS + 1, [4], DA)
    with pytest.raises(Exception, match=r"\(N, 7\).*\(N, 6\)"):
        export_queries(spec, wrong_policy, predictor, out, samples=np.zeros((1, DS)))
    assert not out.exists()


def test_self_check_detects_a_wrong_network() -> None:
    spec = make_spec()
    policy, predictor = make_models(6)
    other, _ = make_models(7)
    cons = certified_constraints(spec)
    proto, _ = composed_onnx(spec, other, predictor, constraints=cons)
    box = [(np.full(DS, -1.0), np.full(DS, 1.0))]
    with pytest.raises(CertificationError, match="disagrees"):
        _self_check(spec, policy, predictor, cons, proto.SerializeToString(), box, 16, 0, torch.float64)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_export_agrees_with_the_certifiers_own_compiler(activation: str) -> None:
    """Two independent lowerings of the same spec: our ONNX graph and certify.compiler's layered net."""
    from sarpdsl.certification.compiler import compile_constraints
    spec = make_spec()
    policy, predictor = make_models(8, activation)
    cons = certified_constraints(spec)
    proto, outputs = composed_onnx(spec, policy, predictor, constraints=cons)
    net = compile_constraints(spec.layout, policy, predictor, tuple(cons))
    assert net.constraint_rows == [(o.start, o.start + o.count) for o in outputs]
    assert net.thresholds == pytest.approx([o.threshold for o in outputs], abs=0)
    s = np.random.default_rng(3).uniform(-2, 2, size=(400, DS))
    y = _ort(proto, s)
    residuals = net.residuals(torch.from_numpy(s)).numpy()
    thr = np.concatenate([[o.threshold] * o.count for o in outputs])
    np.testing.assert_allclose(y - thr, residuals, atol=1e-12, rtol=0)


def test_lowering_memo_survives_recycled_ids() -> None:
    """A temporary expression's id can be reused by the next one (CPython frees it at once); the
    memo must not hand the second expression the first one's graph value (a flaky wrong export)."""
    from sarpdsl.certification.export import _Graph, _Lowering

    lower = _Lowering(_Graph(torch.float64), "x", DS + DA)
    seen: dict[int, str] = {}
    for k in range(200):
        e = Linear(((1.0, Gather(np.array([k % DS]), "s")),), float(k))
        name = lower(e)
        if id(e) in seen:
            assert name != seen[id(e)], "a recycled id returned another expression's value"
        seen[id(e)] = name
        del e


def test_self_check_refuses_non_finite_outputs(tmp_path: Path) -> None:
    """States past float32's range make the float32 outputs inf / NaN, and NaN compared false against the
    tolerance: the self-check passed with max |error| nan and wrote the export. It now refuses, writing nothing."""
    spec = make_spec()
    policy, predictor = make_models(6)
    cons = certified_constraints(spec)
    proto, _ = composed_onnx(spec, policy, predictor, constraints=cons, dtype=torch.float32)
    box = [(np.full(DS, 1e300), np.full(DS, 1e300))]
    with pytest.raises(CertificationError, match="non-finite outputs"):
        _self_check(spec, policy, predictor, cons, proto.SerializeToString(), box, 4, 0, torch.float32)
    out = tmp_path / "out"
    with pytest.raises(CertificationError, match="non-finite outputs"):
        export_queries(spec, policy, predictor, out, samples=np.full((2, DS), 1e300), dtype=torch.float32)
    assert not (out / "manifest.json").exists()
