"""The spec front end end-to-end: every spec in specs/ loads, and the IR means what the spec says.

Each semantic test evaluates the lowered IR on random joint vectors and compares with a
direct numpy computation of the intended quantity, so a wrong index, axis order, sign or
bound makes it fail.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sarpdsl.errors import SpecError
from sarpdsl.ir import SpecIR
from sarpdsl.language import ast as A
from sarpdsl.language.parser import parse
from sarpdsl.language.spec import load_spec, parse_spec

SPECS = sorted((Path(__file__).resolve().parent.parent / "specs").glob("*.sarp"))

PROSTHESIS_HEAD = """
state   obs[t=10, ch=8]
action  ankle[t=30] deg
feature pred[t=30, ch=8]
predictor input = [obs, ankle]
signal pressure[sensor=1..4] := pred[ch=5..8]
"""

NAV_HEAD = """
state  obs[14]
action act[2]
signal scan[ray=1..10] := obs[1..10] m
signal v := act[1] m/s
signal w := act[2] rad/s
"""


def _x(spec: SpecIR, n: int = 7, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, spec.layout.joint_dim, generator=g, dtype=torch.float64) * 10


def _q(spec: SpecIR, name: str, x: torch.Tensor) -> np.ndarray:
    return spec.constraint(name).quantity.evaluate(x).numpy()


@pytest.mark.parametrize("path", SPECS, ids=[p.name for p in SPECS])
def test_every_spec_loads(path: Path) -> None:
    spec = load_spec(path)
    assert spec.constraints, "every shipped spec has at least one repair constraint"
    x = _x(spec)
    for c in (*spec.constraints, *spec.monitors):
        r = c.residual.evaluate(x)
        assert r.shape == (x.shape[0], c.count)
        assert len(c.labels) == c.count
        assert int(np.prod(c.axis_sizes)) == c.count
    for d in spec.domains:
        assert d.constraints
        if d.kind == "box":
            assert d.lower is not None and d.upper is not None
            assert d.lower.shape == (spec.layout.state.size,) and np.all(d.lower <= d.upper)
        else:
            assert d.eps is not None and d.eps.shape == (spec.layout.state.size,) and np.all(d.eps >= 0)


def test_prosthesis_full_pressure_layout() -> None:
    spec = load_spec(SPECS[0].parent / "prosthesis_pressure_full.sarp")
    lay = spec.layout
    assert (lay.state.size, lay.action.size, lay.feature.size if lay.feature else 0) == (80, 30, 240)
    assert lay.state.time_axis == "t" and lay.action.time_axis == "t"
    np.testing.assert_array_equal(lay.predictor_input, np.arange(110))
    c = spec.constraint("pressure_limit")
    assert c.count == 120 and c.axes == ("t", "sensor") and c.axis_sizes == (30, 4)
    assert c.sense == "<=" and c.strict and c.bound == 50.0 and c.margin == 0.1
    assert c.labels[0] == "t=1, sensor=1" and c.labels[5] == "t=2, sensor=2" and c.labels[-1] == "t=30, sensor=4"
    x = _x(spec)
    z = x[:, 110:].numpy().reshape(-1, 30, 8)  # feature pred[t, ch], row-major
    np.testing.assert_allclose(_q(spec, "pressure_limit", x), z[:, :, 4:8].reshape(-1, 120))
    np.testing.assert_allclose(c.residual.evaluate(x).numpy(), z[:, :, 4:8].reshape(-1, 120) - (50 - 0.1))
    # per-channel eps around samples: limbs 0.05, forces 1.0, at every one of the 10 steps
    (dom,) = spec.domains
    assert dom.kind == "around_samples" and [k.name for k in dom.constraints] == ["pressure_limit"]
    assert dom.eps is not None
    np.testing.assert_array_equal(dom.eps.reshape(10, 8), np.tile([0.05] * 4 + [1.0] * 4, (10, 1)))
    sig = spec.signals["pressure"]
    assert sig.axes == ("t", "sensor") and sig.base == (1, 1) and sig.role == "feature"
    np.testing.assert_array_equal(sig.index, 110 + np.arange(240).reshape(30, 8)[:, 4:8])


def test_prosthesis_partial_layout() -> None:
    spec = load_spec(SPECS[0].parent / "prosthesis_pressure_partial.sarp")
    assert spec.layout.state.size == 40 and spec.layout.predictor_in_dim == 70
    assert spec.constraint("pressure_limit").count == 120
    x = _x(spec)
    z = x[:, 70:].numpy().reshape(-1, 30, 8)
    np.testing.assert_allclose(_q(spec, "pressure_limit", x), z[:, :, 4:8].reshape(-1, 120))


def test_action_rate_is_abs_forward_difference() -> None:
    spec = load_spec(SPECS[0].parent / "prosthesis_action_rate.sarp")
    c = spec.constraint("action_rate")
    assert c.count == 29 and c.axes == ("t",) and c.unit == "deg" and c.bound == 5.0 and not c.strict
    assert c.labels[0] == "t=1" and c.labels[-1] == "t=29"
    x = _x(spec)
    a = x[:, 80:110].numpy()
    np.testing.assert_allclose(_q(spec, "action_rate", x), np.abs(a[:, 1:] - a[:, :-1]))


def test_combined_forall_equals_delta_and_options() -> None:
    spec = load_spec(SPECS[0].parent / "combined.sarp")
    rate = load_spec(SPECS[0].parent / "prosthesis_action_rate.sarp")
    x = _x(spec)
    np.testing.assert_allclose(_q(spec, "action_rate", x), _q(rate, "action_rate", x))
    assert spec.constraint("pressure_limit").weight == 2.0
    lo, hi = spec.constraint("ankle_range.1"), spec.constraint("ankle_range.2")
    assert (lo.sense, lo.bound, hi.sense, hi.bound) == (">=", -20.0, "<=", 70.0)
    peak = spec.constraint("peak_pressure")
    z = x[:, 110:].numpy().reshape(-1, 30, 8)
    np.testing.assert_allclose(_q(spec, "peak_pressure", x), z[:, :, 4:8].max(axis=2))
    assert peak.axes == ("t",) and peak.count == 30
    o = spec.options
    assert (o.mu0, o.beta, o.eta, o.epochs, o.lr, o.batch, o.tolerance) == (5.0, 5.0, 0.001, 10, 1e-3, 128, 0.0)
    assert isinstance(o.epochs, int) and isinstance(o.batch, int)
    assert spec.constants == {"horizon": 30.0, "max_rate": 5.0}


def test_nav_collision_and_monitor() -> None:
    spec = load_spec(SPECS[0].parent / "nav_collision.sarp")
    c = spec.constraint("collision_risk")
    assert c.count == 1 and c.bound == 0.1 and c.sense == "<="
    x = _x(spec)
    np.testing.assert_allclose(_q(spec, "collision_risk", x)[:, 0], x[:, 14 + 2 + 1].numpy())
    (m,) = spec.monitors
    assert m.name == "clearance" and m.role == "monitor" and m.sense == ">=" and m.bound == 0.3 and m.unit == "m"
    np.testing.assert_allclose(m.quantity.evaluate(x).numpy()[:, 0], x[:, 4:14].numpy().min(axis=1))  # r_1..r_10
    assert [k.name for k in spec.constraints] == ["collision_risk"]
    (dom,) = spec.domains
    assert dom.kind == "box" and dom.lower is not None and dom.upper is not None
    # state layout [x_g, y_g, d_g, phi_g, r_1..r_10] (docs/navigation.md)
    np.testing.assert_array_equal(dom.lower, [-12, -12, 0, -3.1416] + [0.12] * 10)
    np.testing.assert_array_equal(dom.upper, [12, 12, 12, 3.1416] + [3.5] * 10)


def test_nav_speed_chain_without_predictor() -> None:
    spec = load_spec(SPECS[0].parent / "nav_speed.sarp")
    assert spec.layout.feature is None and spec.layout.predictor_input is None and not spec.has_predictor
    lo, hi = spec.constraint("speed_limit.1"), spec.constraint("speed_limit.2")
    assert (lo.sense, lo.bound, lo.unit) == (">=", 0.0, "m/s")
    assert (hi.sense, hi.bound, hi.unit) == ("<=", 0.9, "m/s")
    x = _x(spec)
    v = x[:, 14].numpy()
    np.testing.assert_allclose(lo.residual.evaluate(x).numpy()[:, 0], -v)
    np.testing.assert_allclose(hi.residual.evaluate(x).numpy()[:, 0], v - 0.9)
    assert [k.name for k in spec.domains[0].constraints] == ["speed_limit.1", "speed_limit.2"]


def test_forall_with_free_axes_matches_implicit_forall() -> None:
    a = parse_spec(PROSTHESIS_HEAD + "constraint p: pressure <= 50")
    b = parse_spec(PROSTHESIS_HEAD + "constraint p: forall t in 1..30: pressure@t <= 50")
    ca, cb = a.constraint("p"), b.constraint("p")
    assert ca.axes == cb.axes == ("t", "sensor") and ca.labels == cb.labels
    x = _x(a)
    np.testing.assert_array_equal(_q(a, "p", x), _q(b, "p", x))


def test_forall_two_variables_and_index_arithmetic() -> None:
    body = "constraint p: forall t in 2..30: forall k in 1..3: pressure[k+1]@t - pressure[k]@(t-1) <= 2"
    s = parse_spec(PROSTHESIS_HEAD + body)
    c = s.constraint("p")
    assert c.axes == ("t", "k") and c.axis_sizes == (29, 3) and c.labels[0] == "t=2, k=1"
    x = _x(s)
    p = x[:, 110:].numpy().reshape(-1, 30, 8)[:, :, 4:8]
    want = p[:, 1:, 1:4] - p[:, :-1, 0:3]
    np.testing.assert_allclose(_q(s, "p", x), want.reshape(-1, 87))


def test_both_sides_signals_constant_moves_right() -> None:
    s = parse_spec(NAV_HEAD + "signal u := act[2] m/s\nconstraint c: 2 * v + 1 <= u / 4 - 3")
    c = s.constraint("c")
    assert c.sense == "<=" and c.bound == -4.0
    x = _x(s)
    v, w = x[:, 14].numpy(), x[:, 15].numpy()
    np.testing.assert_allclose(_q(s, "c", x)[:, 0], 2 * v - w / 4)


def test_units_through_division_by_a_time_constant() -> None:
    s = parse_spec(PROSTHESIS_HEAD + "const dt = 0.1 s\nconstraint r: |Δankle| / dt <= 50 deg/s")
    c = s.constraint("r")
    assert c.unit == "deg/s" and c.count == 29
    x = _x(s)
    a = x[:, 80:110].numpy()
    np.testing.assert_allclose(_q(s, "r", x), np.abs(np.diff(a, axis=1)) / 0.1)


def test_delta_at_time_index() -> None:
    s = parse_spec(PROSTHESIS_HEAD + "constraint r: forall t in 1..29: delta ankle@t <= 3 deg")
    x = _x(s)
    a = x[:, 80:110].numpy()
    np.testing.assert_allclose(_q(s, "r", x), a[:, 1:] - a[:, :-1])


def test_equality_needs_and_keeps_tolerance() -> None:
    s = parse_spec(NAV_HEAD + "constraint e: w == 0 tolerance 0.05")
    c = s.constraint("e")
    assert c.sense == "==" and c.tolerance == 0.05
    x = _x(s)
    np.testing.assert_allclose(c.residual.evaluate(x).numpy()[:, 0], np.abs(x[:, 15].numpy()) - 0.05)


def test_strict_margin_default_and_spec_option() -> None:
    s = parse_spec(NAV_HEAD + "constraint a: v < 0.9")
    assert s.constraint("a").strict and s.constraint("a").margin == 1e-6
    s = parse_spec(NAV_HEAD + "strict_margin = 0.01\nconstraint a: v < 0.9\nconstraint b: v > 0 margin 0.2")
    assert s.constraint("a").margin == 0.01 and s.constraint("b").margin == 0.2
    assert s.constraint("b").sense == ">=" and s.constraint("b").strict


def test_and_splits_and_unnamed_constraints_get_names() -> None:
    s = parse_spec(NAV_HEAD + "constraint: v <= 0.9 and |w| <= 1 rad/s weight 3\nmonitor: min(scan) >= 0.3 m")
    assert [c.name for c in s.constraints] == ["c1.1", "c1.2"]
    assert all(c.weight == 3.0 for c in s.constraints)
    assert [m.name for m in s.monitors] == ["m2"]


def test_inline_ensure_formula() -> None:
    s = parse_spec(NAV_HEAD + "constraint c: v <= 0.9\ncertify d:\n  around samples eps scan 0.1 m\n  ensure c, |w| <= 2")
    (d,) = s.domains
    assert [c.name for c in d.constraints] == ["c", "d.ensure2"]
    assert d.eps is not None
    np.testing.assert_array_equal(d.eps, [0.1] * 10 + [0] * 4)


def test_ast_equality_ignores_spans() -> None:
    a = parse("state x[4]\naction a[2]\nconstraint c: a <= 1\n")
    b = parse("\n\nstate   x[4]\n  action a[2]   # comment\nconstraint   c :  a<=1")
    assert a == b
    assert isinstance(a.statements[2], A.ConstraintDecl)
    assert a.statements[2].span != b.statements[2].span  # type: ignore[attr-defined]


def test_errors_are_spec_errors() -> None:
    with pytest.raises(SpecError):
        parse_spec("state x[4]\naction a[2]\nconstraint c: a <= \n")


def test_only_the_parser_imports_lark() -> None:
    import ast as pyast

    pkg = Path(__file__).resolve().parent.parent / "sarpdsl"
    importers = set()
    for f in pkg.rglob("*.py"):
        for node in pyast.walk(pyast.parse(f.read_text(encoding="utf-8"))):
            mods = [a.name for a in node.names] if isinstance(node, pyast.Import) else []
            if isinstance(node, pyast.ImportFrom) and node.module and node.level == 0:
                mods = [node.module]
            if any(m == "lark" or m.startswith("lark.") for m in mods):
                importers.add(f.relative_to(pkg).as_posix())
    assert importers == {"language/parser.py"}
