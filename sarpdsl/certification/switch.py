"""A predictor switch: one MLP that plays a primary policy's plan unless the predictor says it breaks
the spec, and then a fallback policy's plan if the predictor says that one meets it.

For a state s, let ``r_P(s)``, ``r_F(s)`` (R,) be the residuals of the spec's constraints that the
action guard does not enforce (the ones that read the predictor, typically) for the primary's plan
``a_P = P(s)`` and the fallback's ``a_F = F(s)``; a plan meets them iff every residual is <= 0. With
the excesses ``e_P = sum relu(r_P + m)`` and ``e_F = sum relu(r_F + m)`` (``m`` = ``gate_margin``)
and the ramp width ``delta``::

    g_P = min(1, e_P / delta)                 1 where the primary misses by delta in total, 0 where it meets with room m
    g_F = 1 - min(1, e_F / delta)             1 where the fallback meets with room m
    g   = min(g_P, g_F)                       in [0, 1]
    a   = guard(a_P + clip(a_F - a_P, -K g, K g))

``K`` (Da,) is the width of each action entry's box, so with both plans inside the box ``g = 0``
gives exactly ``a_P`` and ``g = 1`` gives ``a_F`` (up to float rounding at the box's scale); in
between, each entry moves from ``a_P`` towards ``a_F`` by at most ``K g``. ``guard`` is the spec's
action guard layer (`guard_layer.guard_layers`): the box and rate constraints hold by construction
for every input, also on the ramp. Everything is ReLU: ``min(x, y) = x - relu(x - y)``,
``clip(d, -c, c) = c - relu(2c - relu(d + c))`` for c >= 0, and values are carried past ReLU
layers as ``relu(v) - relu(-v)`` (exact in float). The predictor's residuals come from the
certification compiler (`compile_constraints`), so any constraint the certifier lowers can gate.

The result is an ordinary ``nn.Sequential`` MLP on the state: it is saved, exported to ONNX,
scored and certified (CROWN / MILP / the float32 budget) like any policy; the compiler reads its
carried pairs back as exact identity neurons. It is deep (both policies, the predictor twice, the
gate and the guard), and the certificate's float error budget grows with depth, so boxes the primary
alone certifies can come out UNKNOWN for the switch. It runs the predictor twice per step on the
device. What it guarantees: the action guards, everywhere. What it does not: that the plan meets
the predictor's constraints (where neither plan does, it plays the primary's, or a mix on the
ramps); that is measured, and certified over boxes, as for any policy.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.certification.compiler import ACT_IDENTITY, ACT_RELU, Layer, compile_constraints, fuse_identity
from sarpdsl.errors import RepairError
from sarpdsl.ir import Constraint, Gather, SpecIR
from sarpdsl.ir.span import Span
from sarpdsl.networks.compose import joint_forward
from sarpdsl.repairing.guard_layer import DEFAULT_GUARD_SLACK, ActionGuard, action_guard, frozen_linear, guard_layers
from sarpdsl.repairing.penalty import compile_penalty

__all__ = ["predictor_switch", "SwitchInfo", "switch_gate", "plan_blend"]


@dataclass(frozen=True)
class SwitchInfo:
    """What a switch was built from (recorded in reports): the gating constraints, ``gate_margin``,
    ``ramp`` (delta), the box widths K and the guard it ends with."""

    gate_constraints: tuple[str, ...]
    gate_margin: float
    ramp: float
    guard: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        return {"gate_constraints": list(self.gate_constraints), "gate_margin": self.gate_margin, "ramp": self.ramp,
                "guard_constraints": list(self.guard)}


def _gate_constraints(spec: SpecIR, guard: ActionGuard) -> list[Constraint]:
    cons = [c for c in spec.constraints if c.role == "repair" and c.name not in guard.names]
    if not cons:
        raise RepairError("the switch needs a constraint the action guard does not enforce (e.g. one on the predictor's "
                          f"outputs); every repair constraint of the spec ({', '.join(guard.names)}) is a guard")
    return cons


def _plan_readout(spec: SpecIR) -> Constraint:
    """A pseudo-constraint whose residual rows are the plan itself (``a <= 0``: residual = a)."""
    lay = spec.layout
    idx = np.arange(lay.action_offset, lay.action_offset + lay.action.size)
    return Constraint(name="<plan>", quantity=Gather(idx, "plan"), sense="<=", bound=0.0, span=Span.unknown())


def _branch(spec: SpecIR, policy: nn.Module, predictor: nn.Module | None, cons: list[Constraint],
            what: str) -> list[Layer]:
    """s (Ds) -> [gate residuals (R), plan (Da)] as generalised layers (identity / ReLU neurons)."""
    net = compile_constraints(spec.layout, policy, predictor, [*cons, _plan_readout(spec)], monotone_rewrite=False)
    if not net.relu_only:
        raise RepairError(f"the switch needs ReLU-only models; the {what} with the predictor compiles to "
                          f"{net.describe()} (sigmoid / tanh layers)")
    return net.layers


def _identity(n: int) -> Layer:
    return Layer(np.eye(n), np.zeros(n), np.full(n, ACT_IDENTITY, dtype=np.int64))


def _parallel(a: list[Layer], b: list[Layer]) -> list[Layer]:
    """Two layer stacks on the same input, side by side: output [out_a, out_b]."""
    depth = max(len(a), len(b))
    a = a + [_identity(a[-1].out_dim) for _ in range(depth - len(a))]
    b = b + [_identity(b[-1].out_dim) for _ in range(depth - len(b))]
    out = []
    for k, (la, lb) in enumerate(zip(a, b)):
        if k == 0:
            w = np.concatenate([la.weight, lb.weight], 0)
        else:
            w = np.zeros((la.out_dim + lb.out_dim, la.in_dim + lb.in_dim))
            w[: la.out_dim, : la.in_dim] = la.weight
            w[la.out_dim :, la.in_dim :] = lb.weight
        out.append(Layer(w, np.concatenate([la.bias, lb.bias]), np.concatenate([la.act, lb.act])))
    return out


class _Stage:
    """One layer of the gate: units are (row over the previous layer's output, bias, act)."""

    def __init__(self, n_in: int) -> None:
        self.n_in = n_in
        self.rows: list[np.ndarray] = []
        self.bias: list[float] = []
        self.act: list[int] = []

    def add(self, rows: np.ndarray, bias: float | np.ndarray, act: int) -> np.ndarray:
        """Units act(rows @ h + bias) -> their indices; rows (k, n_in)."""
        rows = np.atleast_2d(rows)
        start = len(self.rows)
        self.rows += list(rows)
        self.bias += list(np.broadcast_to(np.asarray(bias, dtype=np.float64), (rows.shape[0],)))
        self.act += [act] * rows.shape[0]
        return np.arange(start, start + rows.shape[0])

    def layer(self) -> Layer:
        return Layer(np.stack(self.rows), np.asarray(self.bias), np.asarray(self.act, dtype=np.int64))

    def unit(self, idx: np.ndarray) -> np.ndarray:
        """Selector rows (len(idx), n_out) over this stage's output."""
        out = np.zeros((len(idx), len(self.rows)))
        out[np.arange(len(idx)), idx] = 1.0
        return out


def _gate_layers(n_res: int, da: int, width: np.ndarray, margin: float, ramp: float) -> list[Layer]:
    """[r_P (R), a_P (Da), r_F (R), a_F (Da)] -> a_P + clip(a_F - a_P, -K g, K g) (Da), five ReLU layers."""
    n_in = 2 * (n_res + da)
    e = np.eye(n_in)
    r_p, a_p = e[:n_res], e[n_res : n_res + da]
    r_f, a_f = e[n_res + da : 2 * n_res + da], e[2 * n_res + da :]
    s1 = _Stage(n_in)
    u_p = s1.add(r_p, margin, ACT_RELU)  # excess of the primary's residuals over -m
    u_f = s1.add(r_f, margin, ACT_RELU)
    ap1 = s1.add(a_p, 0.0, ACT_IDENTITY)
    d1 = s1.add(a_f - a_p, 0.0, ACT_IDENTITY)
    h1 = s1.layer()
    s2 = _Stage(h1.out_dim)
    p = s2.add(-s1.unit(u_p).sum(0) / ramp, 1.0, ACT_RELU)  # p = 1 - g_P
    q = s2.add(-s1.unit(u_f).sum(0) / ramp, 1.0, ACT_RELU)  # q = g_F
    ap2 = s2.add(s1.unit(ap1), 0.0, ACT_IDENTITY)
    d2 = s2.add(s1.unit(d1), 0.0, ACT_IDENTITY)
    h2 = s2.layer()
    s3 = _Stage(h2.out_dim)
    v = s3.add(-(s2.unit(p) + s2.unit(q)), 1.0, ACT_RELU)  # relu(g_P - g_F)
    p3 = s3.add(s2.unit(p), 0.0, ACT_IDENTITY)
    ap3 = s3.add(s2.unit(ap2), 0.0, ACT_IDENTITY)
    d3 = s3.add(s2.unit(d2), 0.0, ACT_IDENTITY)
    h3 = s3.layer()
    g_row = -(s3.unit(p3) + s3.unit(v))[0]  # g = 1 - p - v = min(g_P, g_F), plus the constant 1
    s4 = _Stage(h3.out_dim)
    w = s4.add(s3.unit(d3) + np.outer(width, g_row), width, ACT_RELU)  # relu(d + K g)
    g4 = s4.add(g_row, 1.0, ACT_RELU)  # g >= 0 (rounding aside)
    ap4 = s4.add(s3.unit(ap3), 0.0, ACT_IDENTITY)
    h4 = s4.layer()
    s5 = _Stage(h4.out_dim)
    y = s5.add(2.0 * np.outer(width, s4.unit(g4)[0]) - s4.unit(w), 0.0, ACT_RELU)  # relu(2 K g - relu(d + K g))
    g5 = s5.add(s4.unit(g4), 0.0, ACT_RELU)
    ap5 = s5.add(s4.unit(ap4), 0.0, ACT_IDENTITY)
    h5 = s5.layer()
    # a = a_P + K g - y
    out = s5.unit(ap5) + np.outer(width, s5.unit(g5)[0]) - s5.unit(y)
    h6 = Layer(out, np.zeros(da), np.full(da, ACT_IDENTITY, dtype=np.int64))
    return [h1, h2, h3, h4, h5, h6]


def _relu_modules(layers: list[Layer], head: tuple[np.ndarray, np.ndarray] | None,
                  dtype: torch.dtype) -> list[nn.Module]:
    """Generalised layers (identity / ReLU neurons, the last one all identity) -> Linear / ReLU modules:
    each hidden identity neuron becomes the pair relu(v), relu(-v), read back as their difference.
    ``head`` (W, b): an affine map folded into the last Linear."""
    mods: list[nn.Module] = []
    carry: np.ndarray | None = None  # (n_prev_converted, n_prev) : original neuron j = carry @ converted
    for k, lay in enumerate(layers):
        w = lay.weight if carry is None else lay.weight @ carry
        b = lay.bias
        last = k == len(layers) - 1
        if last:
            if not np.all(lay.act == ACT_IDENTITY):
                raise RepairError("internal: the switch's last layer must be affine")
            if head is not None:
                w, b = head[0] @ w, head[0] @ b + head[1]
            mods.append(frozen_linear(w, b, dtype))
            break
        ident = lay.act == ACT_IDENTITY
        rows = [w[~ident], w[ident], -w[ident]]
        bias = [b[~ident], b[ident], -b[ident]]
        n_r, n_i = int((~ident).sum()), int(ident.sum())
        back = np.zeros((lay.out_dim, n_r + 2 * n_i))
        back[np.flatnonzero(~ident), np.arange(n_r)] = 1.0
        back[np.flatnonzero(ident), n_r + np.arange(n_i)] = 1.0
        back[np.flatnonzero(ident), n_r + n_i + np.arange(n_i)] = -1.0
        carry = back
        mods += [frozen_linear(np.concatenate(rows, 0), np.concatenate(bias), dtype), nn.ReLU()]
    return mods


def _ending_in_guard(layers: list[Layer], guard: ActionGuard, dtype: torch.dtype) -> nn.Sequential:
    """Generalised layers whose last (affine) one gives the plan -> a frozen ``nn.Sequential`` ending in ``guard``'s
    layer: the guard's first Linear is folded into that last map in float64, the rest appended in ``dtype``."""
    first = guard_layers(guard, torch.float64)[0]
    assert isinstance(first, nn.Linear)
    head = (first.weight.detach().numpy(), first.bias.detach().numpy())
    net = nn.Sequential(*_relu_modules(layers, head, dtype), *guard_layers(guard, dtype)[1:])
    net.eval()
    return net


def predictor_switch(spec: SpecIR, primary: nn.Module, fallback: nn.Module, predictor: nn.Module | None, *,
                     gate_margin: float = 0.0, ramp: float = 0.5, dtype: torch.dtype = torch.float32,
                     guard_slack: float | None = None) -> tuple[nn.Sequential, SwitchInfo]:
    """The switch of the module docstring as one frozen ``nn.Sequential``: states (N, Ds) -> plans (N, Da).

    ``primary`` / ``fallback``: policies (N, Ds) -> (N, Da) (``nn.Sequential`` ReLU MLPs, e.g. two repairs
    of one policy with different guard layers); ``predictor`` the spec's predictive model (ReLU MLP).
    ``gate_margin`` (>= 0, in the gating constraints' units): the primary's plan is kept only where it
    meets them with this much room, and the fallback's taken only where it has it. ``ramp`` (> 0): the
    total excess over which the switch moves from one plan to the other. Every action entry needs a
    finite box in the spec (the mix is clipped to the box width). Returns (switch, `SwitchInfo`).
    """
    if not (math.isfinite(gate_margin) and gate_margin >= 0.0):
        raise RepairError(f"gate_margin must be finite and >= 0, got {gate_margin!r}")
    if not (math.isfinite(ramp) and ramp > 0.0):
        raise RepairError(f"ramp must be finite and > 0, got {ramp!r}")
    guard = action_guard(spec, DEFAULT_GUARD_SLACK if guard_slack is None else guard_slack)
    lo, hi = guard.spec_bounds[0], guard.spec_bounds[1]
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        missing = [int(j) for j in np.flatnonzero(~(np.isfinite(lo) & np.isfinite(hi)))]
        raise RepairError(f"the switch needs a box (lo <= a <= hi) on every action entry; the spec's guards leave "
                          f"entries {missing[:5]}{' ...' if len(missing) > 5 else ''} of `{spec.layout.action.name}` "
                          "without one")
    cons = _gate_constraints(spec, guard)
    n_res = sum(c.count for c in cons)
    da = spec.layout.action.size
    body = _parallel(_branch(spec, primary, predictor, cons, "primary"),
                     _branch(spec, fallback, predictor, cons, "fallback"))
    net = _ending_in_guard(fuse_identity(body + _gate_layers(n_res, da, hi - lo, float(gate_margin), float(ramp))),
                           guard, dtype)
    info = SwitchInfo(tuple(c.name for c in cons), float(gate_margin), float(ramp), guard.names)
    return net, info


def plan_blend(spec: SpecIR, primary: nn.Module, fallback: nn.Module, predictor: nn.Module | None, weight: float, *,
               dtype: torch.dtype = torch.float32, guard_slack: float | None = None) -> nn.Sequential:
    """``guard(a_P + weight (a_F - a_P))`` as one frozen ``nn.Sequential``: states (N, Ds) -> plans (N, Da).

    ``primary`` / ``fallback``: policies (N, Ds) -> (N, Da) (ReLU ``nn.Sequential`` MLPs); ``predictor``: the
    spec's predictive model (the compiler checks the layout with it; the blend does not read it); ``weight`` (finite):
    0 gives the primary's plan, 1 the fallback's, > 1 extrapolates past the fallback, away from the primary
    (a further step in the direction the fallback's repair moved the plan). ``guard`` is the spec's action guard
    layer, as at the end of `predictor_switch`, so the blend's plans keep the box and rate constraints for every
    input. A plan candidate for a cascade: ``predictor_switch(spec, switch, plan_blend(...), predictor)`` plays it
    where the switch's plan breaks the gating constraints and the blend's meets them.
    """
    if not math.isfinite(weight):
        raise RepairError(f"the blend weight must be finite, got {weight!r}")
    guard = action_guard(spec, DEFAULT_GUARD_SLACK if guard_slack is None else guard_slack)
    da = spec.layout.action.size
    body = _parallel(_branch(spec, primary, predictor, [], "primary"), _branch(spec, fallback, predictor, [], "fallback"))
    eye = np.eye(da)
    mix = Layer(np.concatenate([(1.0 - weight) * eye, weight * eye], 1), np.zeros(da),
                np.full(da, ACT_IDENTITY, dtype=np.int64))
    return _ending_in_guard(fuse_identity([*body, mix]), guard, dtype)


@torch.no_grad()
def switch_gate(spec: SpecIR, primary: nn.Module, fallback: nn.Module, predictor: nn.Module | None,
                states: np.ndarray, *, gate_margin: float = 0.0, ramp: float = 0.5) -> np.ndarray:
    """The gate g (N,) in [0, 1] of the module docstring at (N, Ds) ``states``, computed directly (float64,
    without the MLP): 0 plays the primary's plan, 1 the fallback's. For reports and tests."""
    guard = action_guard(spec)
    cons = _gate_constraints(spec, guard)
    names = {c.name for c in cons}
    pen = compile_penalty(spec)
    s = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float64))

    def excess(pol: nn.Module) -> torch.Tensor:
        p64 = _as64(pol)
        pr64 = None if predictor is None else _as64(predictor)
        r = pen.residuals(joint_forward(spec.layout, p64, pr64, s))
        cols = np.concatenate([np.arange(sl.start, sl.stop) for n, sl in pen.slices.items() if n in names])
        return torch.relu(r[:, torch.from_numpy(cols)] + gate_margin).sum(1)

    g_p = torch.clamp(excess(primary) / ramp, max=1.0)
    g_f = 1.0 - torch.clamp(excess(fallback) / ramp, max=1.0)
    return torch.minimum(g_p, g_f).numpy()


def _as64(m: nn.Module) -> nn.Module:
    return copy.deepcopy(m).to(torch.float64)
