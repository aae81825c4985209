"""Certification compiler: spec IR + policy + predictor -> one float64 layered network.

The compiled computation maps a batch of states to all constraint residuals,

    s (B, Ds) -> [s, pi(s)] -> f(predictor_input) -> residuals (B, R),   R = sum_c K_c

and is expressed as a *generalised MLP*: a list of `Layer`s, each an affine map followed
by a per-neuron activation (identity, ReLU, tanh or sigmoid). Identity neurons carry
values past nonlinear layers (the skip connection that carries s past the policy, the
action past the predictor, operands of ``max``), which is exact for every bound engine.
The IR's piecewise-linear atoms are lowered with ReLUs:

    |e|       = relu(e) + relu(-e)
    max(a, b) = b + relu(a - b)          min(a, b) = a - relu(a - b)   (folded pairwise)

A 2-class softmax is rewritten exactly as ``p = sigmoid(D l)`` with ``D = [[1, -1], [-1, 1]]``.
When a residual row reads a single sigmoid/tanh output affinely (``r = c * p_k + off``,
e.g. ``p_collision <= 0.1``), the network outputs the pre-activation instead (the logit
difference) and a monotone *post-map* ``r = c' * act(u) + off'`` (c' > 0) turns bounds on
u into bounds on r without relaxing the sigmoid: a bound on p is a bound on the logit.

Everything is float64 numpy; `CompiledNet` is plain data (picklable for Dask workers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from sarpdsl.errors import CertificationError, ShapeError
from sarpdsl.ir import Abs, Const, Constraint, Expr, Gather, Layout, Linear, Reduce, SpecIR
from sarpdsl.networks.compose import check_models

__all__ = [
    "ACT_IDENTITY",
    "ACT_RELU",
    "ACT_TANH",
    "ACT_SIGMOID",
    "Layer",
    "RowInfo",
    "CompiledNet",
    "compile_spec",
    "compile_constraints",
    "compile_device",
    "fuse_identity",
    "MixedActivation",
    "PostMap",
]

ACT_IDENTITY, ACT_RELU, ACT_TANH, ACT_SIGMOID = 0, 1, 2, 3
_ACT_NAMES = {ACT_IDENTITY: "identity", ACT_RELU: "relu", ACT_TANH: "tanh", ACT_SIGMOID: "sigmoid"}
POST_NONE, POST_SIGMOID, POST_TANH = 0, ACT_SIGMOID, ACT_TANH


@dataclass
class Layer:
    """``h_out = act(weight @ h_in + bias)``; weight (n_out, n_in), bias (n_out,), act (n_out,) int codes.

    Neurons are sorted by activation code (so each code forms one contiguous group).
    """

    weight: np.ndarray
    bias: np.ndarray
    act: np.ndarray
    # device rounding (`compile_constraints(device_rounding=True)`), each (n_out,) or None:
    # rounded: inner dimension of the plain model's float32 sum that computes the neuron (0: exact);
    # state_copy: an exact copy of a state entry (the models read it rounded to float32);
    # folded: a value carried past a ReLU layer as a relu(v), relu(-v) pair (see `_fold_relu_pairs`)
    rounded: np.ndarray | None = None
    state_copy: np.ndarray | None = None
    folded: np.ndarray | None = None

    @property
    def out_dim(self) -> int:
        return int(self.weight.shape[0])

    def select(self, rows: np.ndarray, cols: np.ndarray | None = None) -> Layer:
        """The layer restricted to output neurons ``rows`` (index or bool mask) and input columns ``cols``."""
        w = self.weight[rows] if cols is None else self.weight[rows][:, cols]
        return Layer(w, self.bias[rows], self.act[rows], *(None if v is None else v[rows] for v in
                                                              (self.rounded, self.state_copy, self.folded)))

    @property
    def in_dim(self) -> int:
        return int(self.weight.shape[1])

    def groups(self) -> list[tuple[int, int]]:
        """[(act code, count)] in neuron order."""
        out: list[tuple[int, int]] = []
        for code in self.act.tolist():
            if out and out[-1][0] == code:
                out[-1] = (code, out[-1][1] + 1)
            else:
                out.append((int(code), 1))
        return out


@dataclass(frozen=True)
class RowInfo:
    """One output row: residual instance ``instance`` of constraint number ``constraint``."""

    constraint: int
    instance: int
    label: str


@dataclass
class CompiledNet:
    """The bounded computation s (B, Ds) -> raw outputs (B, R) -> residuals (B, R).

    ``post_kind/post_scale/post_offset`` (R,) give the monotone post-map per row:
    residual = raw for kind 0, ``scale * act(raw) + offset`` (scale > 0) for sigmoid/tanh.
    The post-map is nondecreasing, so an upper bound on raw gives an upper bound on the residual.
    ``constraint_rows[c]`` = (start, stop) rows of constraint c. ``thresholds[c]``: the oriented
    threshold (see `Certificate`), so oriented quantity = residual + threshold.
    """

    in_dim: int
    layers: list[Layer]
    post_kind: np.ndarray
    post_scale: np.ndarray
    post_offset: np.ndarray
    rows: list[RowInfo]
    constraint_names: list[str]
    constraint_rows: list[tuple[int, int]]
    thresholds: list[float]
    _torch_cache: dict[object, object] = field(default_factory=dict, repr=False, compare=False)

    @property
    def out_dim(self) -> int:
        return len(self.rows)

    @property
    def relu_only(self) -> bool:
        """True if every hidden nonlinearity is a ReLU (then the exact MILP applies)."""
        return all(bool(np.all((lay.act == ACT_IDENTITY) | (lay.act == ACT_RELU))) for lay in self.layers)

    def n_relu(self) -> int:
        return int(sum(int(np.sum(lay.act == ACT_RELU)) for lay in self.layers))

    def describe(self) -> str:
        parts = [str(self.in_dim)]
        for lay in self.layers:
            parts.append("+".join(f"{n}{_ACT_NAMES[c][0]}" for c, n in lay.groups()))
        return " -> ".join(parts)

    def __getstate__(self) -> dict[str, object]:  # the torch caches are rebuilt on demand
        state = self.__dict__.copy()
        state["_torch_cache"] = {}
        return state

    # ---- evaluation -------------------------------------------------------------------------
    def _torch_layers(self) -> list[tuple[torch.Tensor, torch.Tensor, list[tuple[int, int]]]]:
        cached = self._torch_cache.get("layers")
        if cached is None:
            cached = [(torch.from_numpy(lay.weight), torch.from_numpy(lay.bias), lay.groups()) for lay in self.layers]
            self._torch_cache["layers"] = cached
        return cached  # type: ignore[return-value]

    def raw(self, s: torch.Tensor) -> torch.Tensor:
        """s: (B, Ds) float64 -> raw outputs (B, R) (before the post-map). Differentiable in s."""
        if s.dim() != 2 or s.shape[1] != self.in_dim:
            raise ShapeError(f"state batch has shape {tuple(s.shape)}, the compiled network expects (B, {self.in_dim})")
        h = s.to(torch.float64)
        for w, b, groups in self._torch_layers():
            h = h @ w.T + b
            h = _apply_groups(h, groups)
        return h

    def post(self, raw: torch.Tensor) -> torch.Tensor:
        """raw (B, R) -> residuals (B, R), applying the monotone post-map."""
        kind = torch.from_numpy(self.post_kind)
        scale = torch.from_numpy(self.post_scale)
        off = torch.from_numpy(self.post_offset)
        out = torch.where(kind == POST_SIGMOID, scale * torch.sigmoid(raw) + off, raw)
        return torch.where(kind == POST_TANH, scale * torch.tanh(raw) + off, out)

    def post_numpy(self, raw: np.ndarray) -> np.ndarray:
        return self.post(torch.from_numpy(np.asarray(raw, dtype=np.float64))).numpy()

    def residuals(self, s: torch.Tensor) -> torch.Tensor:
        """s: (B, Ds) -> residuals (B, R); the constraints hold at s iff every entry is <= 0."""
        return self.post(self.raw(s))

    def as_module(self, *, include_post: bool = True) -> nn.Sequential:
        """A float64 ``nn.Sequential`` computing s -> raw outputs (or residuals with ``include_post``).

        Built from nn.Linear, nn.ReLU/Tanh/Sigmoid/Identity and `MixedActivation` (for layers
        mixing activation kinds); used by the bound backend and by ONNX export.
        """
        mods: list[nn.Module] = []
        for lay in self.layers:
            lin = nn.Linear(lay.in_dim, lay.out_dim).double()
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(lay.weight))
                lin.bias.copy_(torch.from_numpy(lay.bias))
            lin.requires_grad_(False)
            mods.append(lin)
            groups = lay.groups()
            if len(groups) == 1:
                if groups[0][0] != ACT_IDENTITY:
                    mods.append(_act_module(groups[0][0]))
            else:
                mods.append(MixedActivation(groups))
        if include_post and bool(np.any(self.post_kind != POST_NONE)):
            mods.append(PostMap(self.post_kind, self.post_scale, self.post_offset))
        if not mods:
            mods.append(nn.Identity())
        return nn.Sequential(*mods)


def _act_module(code: int) -> nn.Module:
    return {ACT_IDENTITY: nn.Identity, ACT_RELU: nn.ReLU, ACT_TANH: nn.Tanh, ACT_SIGMOID: nn.Sigmoid}[code]()


def _apply_groups(h: torch.Tensor, groups: list[tuple[int, int]]) -> torch.Tensor:
    if len(groups) == 1:
        return _act_fn(groups[0][0], h)
    parts = []
    start = 0
    for code, n in groups:
        parts.append(_act_fn(code, h[:, start : start + n]))
        start += n
    return torch.cat(parts, dim=1)


def _act_fn(code: int, h: torch.Tensor) -> torch.Tensor:
    if code == ACT_RELU:
        return torch.relu(h)
    if code == ACT_TANH:
        return torch.tanh(h)
    if code == ACT_SIGMOID:
        return torch.sigmoid(h)
    return h


class MixedActivation(nn.Module):
    """Apply activation kinds to consecutive neuron groups: ``groups = [(act code, count), ...]``."""

    def __init__(self, groups: list[tuple[int, int]]) -> None:
        super().__init__()
        self.groups = [(int(c), int(n)) for c, n in groups]

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return _apply_groups(h, self.groups)


class PostMap(nn.Module):
    """Rowwise monotone map raw (B, R) -> residual (B, R): identity, ``scale*sigmoid+offset`` or ``scale*tanh+offset``."""

    def __init__(self, kind: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("kind", torch.from_numpy(np.asarray(kind, dtype=np.int64)))
        self.register_buffer("scale", torch.from_numpy(np.asarray(scale, dtype=np.float64)))
        self.register_buffer("offset", torch.from_numpy(np.asarray(offset, dtype=np.float64)))

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        kind, scale, offset = self.kind, self.scale, self.offset
        assert isinstance(kind, torch.Tensor) and isinstance(scale, torch.Tensor) and isinstance(offset, torch.Tensor)
        out = torch.where(kind == POST_SIGMOID, scale * torch.sigmoid(raw) + offset, raw)
        return torch.where(kind == POST_TANH, scale * torch.tanh(raw) + offset, out)


# ---- model parsing -----------------------------------------------------------------------------

_Step = tuple[np.ndarray, np.ndarray, int]  # (W (out, in), b (out,), activation code after it)


def _model_steps(model: nn.Module, what: str, *, fuse: bool = True) -> list[_Step]:
    """Parse an nn.Sequential MLP into affine steps each followed by one activation (identity if none).

    ``fuse``: two Linear layers in a row become one affine step (else two, the first with identity)."""
    if not isinstance(model, nn.Sequential):
        raise CertificationError(f"the {what} must be an nn.Sequential MLP, got {type(model).__name__}")
    layers = [m for m in model if not isinstance(m, nn.Identity)]
    steps: list[_Step] = []
    pending: tuple[np.ndarray, np.ndarray] | None = None
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.Linear):
            w = layer.weight.detach().cpu().to(torch.float64).numpy().copy()
            b = (
                layer.bias.detach().cpu().to(torch.float64).numpy().copy()
                if layer.bias is not None
                else np.zeros(w.shape[0])
            )
            if pending is None:
                pending = (w, b)
            elif fuse:  # two affine maps in a row: fuse them
                pending = (w @ pending[0], w @ pending[1] + b)
            else:
                steps.append((*pending, ACT_IDENTITY))
                pending = (w, b)
            continue
        if pending is None:
            raise CertificationError(f"{what} layer {i}: an activation must follow a Linear layer")
        if isinstance(layer, nn.ReLU):
            steps.append((*pending, ACT_RELU))
        elif isinstance(layer, nn.Tanh):
            steps.append((*pending, ACT_TANH))
        elif isinstance(layer, nn.Sigmoid):
            steps.append((*pending, ACT_SIGMOID))
        elif isinstance(layer, nn.Softmax):
            if layer.dim not in (-1, 1, None):
                raise CertificationError(f"{what} layer {i}: Softmax must act on the last dimension")
            if i != len(layers) - 1:
                raise CertificationError(f"{what} layer {i}: Softmax is only supported as the output layer")
            w, b = pending
            if w.shape[0] != 2:
                raise CertificationError(
                    f"{what} layer {i}: softmax over {w.shape[0]} classes is not supported by the certifier "
                    "(only the 2-class softmax, which is a sigmoid of the logit difference)"
                )
            d = np.array([[1.0, -1.0], [-1.0, 1.0]])
            steps.append((d @ w, d @ b, ACT_SIGMOID))
        else:
            raise CertificationError(f"{what} layer {i}: unsupported layer type {type(layer).__name__} for certification")
        pending = None
    if pending is not None:
        steps.append((*pending, ACT_IDENTITY))
    if not steps:
        raise CertificationError(f"the {what} has no Linear layer")
    return steps


def _fold_relu_pairs(steps: list[_Step]) -> tuple[list[_Step], list[int]]:
    """Find ReLU neuron pairs ``relu(v), relu(-v)`` that the next step reads back as their difference,
    ``c relu(v) - c relu(-v) = c v`` (how a plain ``nn.Sequential`` carries a value past a ReLU layer,
    e.g. `sarpdsl.certification.switch`), and make each one identity neuron ``v``: the same function in real
    arithmetic, and exact for every bound engine (a pair is relaxed twice where v's bounds straddle 0).
    -> (steps with each folded step's identity neurons moved last, how many per step)."""
    out = list(steps)
    n_carried = [0] * len(out)
    for k in range(len(out) - 1):
        w, bias, code = out[k]
        w2, b2, code2 = out[k + 1]
        if code != ACT_RELU:
            continue
        rows = np.concatenate([w, bias[:, None]], 1) + 0.0  # + 0.0: -0.0 and 0.0 hash alike
        where = {r.tobytes(): i for i, r in enumerate(rows)}
        used: set[int] = set()
        reps: list[int] = []
        for i, r in enumerate(rows):
            j = where.get((-r + 0.0).tobytes())
            if i in used or j is None or j == i or j in used or not np.array_equal(w2[:, j], -w2[:, i]):
                continue
            used.update((i, j))
            reps.append(i)
        if reps:
            order = [i for i in range(rows.shape[0]) if i not in used] + reps
            out[k] = (w[order], bias[order], code)
            out[k + 1] = (w2[:, order], b2, code2)
            n_carried[k] = len(reps)
    return out, n_carried


# ---- the symbolic builder ---------------------------------------------------------------------


class _Builder:
    """Builds layers while tracking values as affine maps over the last committed layer's output h.

    An affine value is (A (P, n), c (P,)) meaning A @ h + c.
    """

    def __init__(self, in_dim: int) -> None:
        self.n = in_dim
        self.kept = np.arange(in_dim)  # the entries of the previous h the last commit carried
        self.layers: list[Layer] = []
        self.state_copy = np.ones(in_dim, dtype=bool)  # which entries of h are exact copies of the state

    def commit(self, pre: list[tuple[np.ndarray, np.ndarray, int]], keep: np.ndarray | None = None,
               rounded: list[int] | None = None, folded: list[bool] | None = None) -> list[np.ndarray]:
        """Add a layer: identity copies of h (all of it, or the entries ``keep`` (n,) bool marks; unused
        copies are pruned later either way) + the given pre-activation groups.

        pre: [(A (P, n), c (P,), act code)] -> for each group, its neuron indices (P,) in the new h.
        Afterwards an old affine value (A, c) is expressed as (`carry(A)`, c); with ``keep``, A may read
        only the kept entries. Keeping only what later layers read keeps a deep model's layers narrow
        (without it every layer carries a copy of every earlier one until the final prune).
        ``rounded`` / ``folded`` (per group): the device-rounding annotations of `Layer` (default 0 / False).
        """
        self.kept = np.arange(self.n) if keep is None else np.flatnonzero(keep)
        ws = [np.eye(self.n)[self.kept]]
        bs = [np.zeros(self.kept.size)]
        acts = [np.full(self.kept.size, ACT_IDENTITY, dtype=np.int64)]
        rnd = [np.zeros(self.kept.size, dtype=np.int64)]
        fold = [np.zeros(self.kept.size, dtype=bool)]
        idx = []
        start = self.kept.size
        for g, (a, c, code) in enumerate(pre):
            ws.append(a)
            bs.append(c)
            acts.append(np.full(a.shape[0], code, dtype=np.int64))
            rnd.append(np.full(a.shape[0], 0 if rounded is None else rounded[g], dtype=np.int64))
            fold.append(np.full(a.shape[0], False if folded is None else folded[g], dtype=bool))
            idx.append(np.arange(start, start + a.shape[0]))
            start += a.shape[0]
        copy = np.concatenate([self.state_copy[self.kept], np.zeros(start - self.kept.size, dtype=bool)])
        self.layers.append(Layer(np.concatenate(ws, 0), np.concatenate(bs), np.concatenate(acts),
                                 np.concatenate(rnd), copy, np.concatenate(fold)))
        self.state_copy = copy
        self.old_n = self.n
        self.n = start
        return idx

    def carry(self, a: np.ndarray) -> np.ndarray:
        """Re-express coefficient rows over the previous h as rows over the new h (identity copies come first)."""
        if self.kept.size != a.shape[1] and np.any(np.delete(a, self.kept, axis=1) != 0.0):
            raise CertificationError("internal: a value reads a neuron the last layer did not carry")
        out = np.zeros((a.shape[0], self.n))
        out[:, : self.kept.size] = a[:, self.kept]
        return out

    def unit(self, idx: np.ndarray) -> np.ndarray:
        out = np.zeros((idx.size, self.n))
        out[np.arange(idx.size), idx] = 1.0
        return out


@dataclass
class _Aff:
    a: np.ndarray  # (*shape, n)
    c: np.ndarray  # shape
    shape: tuple[int, ...]


@dataclass
class _Node:
    kind: str  # "lin" | "abs" | "max" | "min" | "sum"
    shape: tuple[int, ...]
    children: list[object]
    coefs: list[float] = field(default_factory=list)
    offset: float = 0.0


def _to_sym(e: Expr, xmap: _Aff) -> object:
    """IR expression -> symbolic tree with affine leaves over the builder's h."""
    if isinstance(e, Gather):
        idx = e.index
        return _Aff(xmap.a[idx], xmap.c[idx], e.shape)
    if isinstance(e, Const):
        return _Aff(np.zeros((xmap.a.shape[1],)), np.array(float(e.value)), ())
    if isinstance(e, Linear):
        return _Node("lin", e.shape, [_to_sym(t, xmap) for _, t in e.terms], [float(c) for c, _ in e.terms], float(e.offset))
    if isinstance(e, Abs):
        return _Node("abs", e.shape, [_to_sym(e.arg, xmap)])
    if isinstance(e, Reduce):
        return _Node(e.op, e.shape, [_to_sym(e.arg, xmap)])
    raise CertificationError(f"the certifier cannot lower IR node {type(e).__name__} ({e})")


def _simplify(t: object) -> object:
    if isinstance(t, _Aff):
        return t
    assert isinstance(t, _Node)
    t.children = [_simplify(ch) for ch in t.children]
    if not all(isinstance(ch, _Aff) for ch in t.children):
        return t
    if t.kind == "lin":
        first = t.children[0]
        assert isinstance(first, _Aff)
        n = first.a.shape[-1]
        a = np.zeros((*t.shape, n))
        c = np.full(t.shape, t.offset)
        for coef, ch in zip(t.coefs, t.children):
            assert isinstance(ch, _Aff)
            a = a + coef * np.broadcast_to(ch.a, (*t.shape, n))
            c = c + coef * np.broadcast_to(ch.c, t.shape)
        return _Aff(a, c, t.shape)
    if t.kind == "sum":
        ch = t.children[0]
        assert isinstance(ch, _Aff)
        return _Aff(ch.a.sum(axis=-2), ch.c.sum(axis=-1), t.shape)
    if t.kind in ("max", "min"):
        ch = t.children[0]
        assert isinstance(ch, _Aff)
        if ch.shape[-1] == 1:
            return _Aff(ch.a[..., 0, :], ch.c[..., 0], t.shape)
    return t  # abs / max / min with an affine argument: ready for a ReLU round


def _collect_ready(t: object, out: list[_Node]) -> None:
    if isinstance(t, _Node):
        if t.kind in ("abs", "max", "min") and isinstance(t.children[0], _Aff):
            out.append(t)
        else:
            for ch in t.children:
                _collect_ready(ch, out)


def _rewrite(t: object, b: _Builder, results: dict[int, object]) -> object:
    """After a commit: carry every affine leaf into the new h and replace processed nodes."""
    if isinstance(t, _Aff):
        n_old = t.a.shape[-1]
        flat = t.a.reshape(-1, n_old)
        return _Aff(b.carry(flat).reshape((*t.shape, b.n)), t.c, t.shape)
    assert isinstance(t, _Node)
    if id(t) in results:
        return results[id(t)]
    t.children = [_rewrite(ch, b, results) for ch in t.children]
    return t


def _lower_ready_group(nodes: list[_Node], b: _Builder) -> dict[int, object]:
    """Emit one ReLU layer for all ready abs/max/min nodes; replace them in place by their outputs."""
    pre: list[tuple[np.ndarray, np.ndarray, int]] = []
    plans: list[tuple[_Node, _Aff]] = []
    for node in nodes:
        ch = node.children[0]
        assert isinstance(ch, _Aff)
        n = ch.a.shape[-1]
        if node.kind == "abs":
            a2 = ch.a.reshape(-1, n)
            c1 = ch.c.reshape(-1)
            pre.append((np.concatenate([a2, -a2]), np.concatenate([c1, -c1]), ACT_RELU))
        else:
            m = ch.shape[-1]
            a3 = ch.a.reshape(-1, m, n)
            c2 = ch.c.reshape(-1, m)
            half = m // 2
            left_a, right_a = a3[:, 0 : 2 * half : 2], a3[:, 1 : 2 * half : 2]
            left_c, right_c = c2[:, 0 : 2 * half : 2], c2[:, 1 : 2 * half : 2]
            pre.append(((left_a - right_a).reshape(-1, n), (left_c - right_c).reshape(-1), ACT_RELU))
        plans.append((node, ch))
    idx = b.commit(pre)
    replacement: dict[int, object] = {}
    for (node, ch), neurons in zip(plans, idx):
        n_old = ch.a.shape[-1]
        if node.kind == "abs":
            p = neurons.size // 2
            a_new = b.unit(neurons[:p]) + b.unit(neurons[p:])
            replacement[id(node)] = _Aff(a_new.reshape((*node.shape, b.n)), np.zeros(node.shape), node.shape)
            continue
        m = ch.shape[-1]
        outer = ch.shape[:-1]
        a = ch.a.reshape(-1, m, n_old)
        c = ch.c.reshape(-1, m)
        half = m // 2
        q = a.shape[0]
        relu_rows = b.unit(neurons).reshape(q, half, b.n)
        left = b.carry(a[:, 0 : 2 * half : 2].reshape(-1, n_old)).reshape(q, half, b.n)
        right = b.carry(a[:, 1 : 2 * half : 2].reshape(-1, n_old)).reshape(q, half, b.n)
        if node.kind == "max":  # max(l, r) = r + relu(l - r)
            pa, pc = right + relu_rows, c[:, 1 : 2 * half : 2]
        else:  # min(l, r) = l - relu(l - r)
            pa, pc = left - relu_rows, c[:, 0 : 2 * half : 2]
        if m % 2:
            pa = np.concatenate([pa, b.carry(a[:, m - 1]).reshape(q, 1, b.n)], axis=1)
            pc = np.concatenate([pc, c[:, m - 1 : m]], axis=1)
        new_m = pa.shape[1]
        arg = _Aff(pa.reshape((*outer, new_m, b.n)), pc.reshape((*outer, new_m)), (*outer, new_m))
        replacement[id(node)] = _Node(node.kind, node.shape, [arg])
    return replacement


def _prune(in_dim: int, layers: list[Layer]) -> list[Layer]:
    """Remove neurons no later layer reads (dead identity carries, unused copies)."""
    if not layers:
        return layers
    live = np.ones(layers[-1].out_dim, dtype=bool)
    out: list[Layer] = []
    for i in range(len(layers) - 1, -1, -1):
        lay = layers[i]
        w = lay.weight[live]
        used = np.any(w != 0.0, axis=0) if i > 0 else np.ones(lay.in_dim, dtype=bool)
        if not used.any():  # nothing read (an all-zero weight): keep one neuron, the engines need width >= 1
            used[0] = True
        out.append(lay.select(live, used))
        live = used  # the previous layer keeps exactly the neurons this one reads
    out.reverse()
    return out


def fuse_identity(layers: list[Layer]) -> list[Layer]:
    """Fold all-identity hidden layers into the next affine map."""
    out: list[Layer] = []
    for lay in layers:
        if out and bool(np.all(out[-1].act == ACT_IDENTITY)):
            prev = out.pop()
            lay = Layer(lay.weight @ prev.weight, lay.weight @ prev.bias + lay.bias, lay.act)
        out.append(lay)
    return out


def _sort_groups(layers: list[Layer]) -> list[Layer]:
    """Permute each hidden layer's neurons so equal activation codes are contiguous."""
    out = [lay.select(np.arange(lay.out_dim)) for lay in layers]
    for i in range(len(out) - 1):
        perm = np.argsort(out[i].act, kind="stable")
        out[i] = out[i].select(perm)
        out[i + 1] = out[i + 1].select(np.arange(out[i + 1].out_dim), perm)
    return out


def compile_constraints(
    layout: Layout,
    policy: nn.Module,
    predictor: nn.Module | None,
    constraints: list[Constraint] | tuple[Constraint, ...],
    *,
    monotone_rewrite: bool = True,
    device_rounding: bool = False,
) -> CompiledNet:
    """Compile ``constraints`` (their residuals) over ``layout`` with the given models.

    -> `CompiledNet` mapping s (B, Ds) to the residuals of all constraints, rows in constraint
    order, instances in each constraint's own order.

    ``device_rounding`` (ReLU / affine models only): every Linear layer of the models becomes its own
    layer, with its weights unchanged (no fusion of consecutive Linears, of a model's output into the next
    map, or of identity layers), and the layers carry the `Layer` annotations that let
    `backend.NativeCrown(device_rounding=...)` bound the models *as they run in floating point*.
    """
    check_models(layout, policy, predictor)
    if not constraints:
        raise CertificationError("nothing to certify: no constraints given")
    ds = layout.state.size
    b = _Builder(ds)
    # live values, re-expressed after every commit
    s_val = _Aff(np.eye(ds), np.zeros(ds), (ds,))
    live: dict[str, _Aff] = {"s": s_val}

    def run(name: str, inp_key: list[str], inp_index: np.ndarray | None, model: nn.Module) -> None:
        steps, n_carried = _fold_relu_pairs(_model_steps(model, name, fuse=not device_rounding))
        # the float32 sum behind each step: the Linear's own inner dimension (steps and Linears pair up unfused)
        inner = [int(m.in_features) for m in model.modules() if isinstance(m, nn.Linear)]
        if device_rounding and (len(inner) != len(steps) or any(code not in (ACT_RELU, ACT_IDENTITY)
                                                                for _, _, code in steps)):
            raise CertificationError(f"device rounding: the {name} must be an MLP of Linear and ReLU layers")
        parts = [live[k] for k in inp_key]
        a = np.concatenate([p.a for p in parts], 0)
        c = np.concatenate([p.c for p in parts], 0)
        if inp_index is not None:
            a, c = a[inp_index], c[inp_index]
        cur = _Aff(a, c, (a.shape[0],))
        for k, (w, bias, code) in enumerate(steps):
            aa = w @ cur.a
            cc = w @ cur.c + bias
            if code == ACT_IDENTITY and not device_rounding:
                cur = _Aff(aa, cc, (aa.shape[0],))
                continue
            n_id = n_carried[k]  # the step's last n_id neurons are values carried past the ReLU layer
            n_r = aa.shape[0] - n_id
            groups = [(aa[:n_r], cc[:n_r], code)] + ([(aa[n_r:], cc[n_r:], ACT_IDENTITY)] if n_id else [])
            rounded = [inner[k]] * len(groups) if device_rounding else None
            folded = [False, True][: len(groups)] if device_rounding else None
            last = k == len(steps) - 1
            if last and code in (ACT_SIGMOID, ACT_TANH):
                groups.append((aa, cc, ACT_IDENTITY))
            # carry only what a live value reads (the model's earlier layers are dead once read)
            read = np.zeros(b.n, dtype=bool)
            for v in live.values():
                read |= np.any(v.a.reshape(-1, b.n) != 0.0, axis=0)
            idx = b.commit(groups, keep=read, rounded=rounded, folded=folded)
            for key, v in list(live.items()):
                live[key] = _Aff(b.carry(v.a), v.c, v.shape)
            if n_id:
                cur = _Aff(b.unit(np.concatenate(idx)), np.zeros(aa.shape[0]), (aa.shape[0],))
                continue
            cur = _Aff(b.unit(idx[0]), np.zeros(aa.shape[0]), (aa.shape[0],))
            if len(idx) > 1:  # carried like every live value from now on
                live[f"pre:{name}"] = _Aff(b.unit(idx[1]), np.zeros(aa.shape[0]), (aa.shape[0],))
                monotone[name] = code
        live[name] = cur

    monotone: dict[str, int] = {}
    run("policy", ["s"], None, policy)
    if layout.has_predictor:
        assert predictor is not None and layout.predictor_input is not None  # check_models guarantees it
        run("predictor", ["s", "policy"], layout.predictor_input, predictor)
    parts = [live["s"], live["policy"]] + ([live["predictor"]] if layout.has_predictor else [])
    # joint vector x = concat(s, a, z) as an affine map over the current h; pre-activations
    # of monotone outputs ride along so residual rows can read them.
    xa = np.concatenate([p.a for p in parts], 0)
    xc = np.concatenate([p.c for p in parts], 0)
    if xa.shape[0] != layout.joint_dim:
        raise CertificationError(f"internal: joint vector has {xa.shape[0]} entries, layout says {layout.joint_dim}")
    # joint index -> (pre-activation affine row, act code) for monotone model outputs
    mono_rows: dict[int, tuple[np.ndarray, float, int]] = {}
    for name, offset in (("policy", layout.action_offset), ("predictor", layout.feature_offset)):
        if name in monotone:
            pre, code = live[f"pre:{name}"], monotone[name]
            for j in range(pre.a.shape[0]):
                mono_rows[offset + j] = (pre.a[j], float(pre.c[j]), code)
    xmap = _Aff(xa, xc, (layout.joint_dim,))

    # residual trees; monotone rows are split off when the residual is affine in x.
    trees: list[object] = []
    row_post: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per constraint: kind, scale, offset
    x_ident = _Aff(np.eye(layout.joint_dim), np.zeros(layout.joint_dim), (layout.joint_dim,))
    for con in constraints:
        k = con.count
        kind = np.zeros(k, dtype=np.int64)
        scale = np.ones(k)
        off = np.zeros(k)
        tree = _simplify(_to_sym(con.residual, xmap))
        if monotone_rewrite and mono_rows and isinstance(tree, _Aff):
            over_x = _simplify(_to_sym(con.residual, x_ident))
            assert isinstance(over_x, _Aff)
            ax = over_x.a.reshape(k, -1)
            cx = over_x.c.reshape(k)
            ta = tree.a.reshape(k, -1).copy()
            tc = tree.c.reshape(k).copy()
            for r in range(k):
                nz = np.flatnonzero(ax[r])
                if nz.size == 1 and int(nz[0]) in mono_rows:
                    pre_a, pre_c, code = mono_rows[int(nz[0])]
                    coef = float(ax[r, nz[0]])
                    # r = coef * act(u) + cx;  with coef < 0 use act(u) = -act(-u) (tanh) / 1 - act(-u) (sigmoid)
                    sign = 1.0 if coef > 0 else -1.0
                    ta[r] = sign * pre_a
                    tc[r] = sign * pre_c
                    kind[r] = code
                    scale[r] = abs(coef)
                    off[r] = cx[r] + (coef if (coef < 0 and code == ACT_SIGMOID) else 0.0)
            tree = _Aff(ta.reshape((k, -1)), tc, (k,))
        trees.append(tree)
        row_post.append((kind, scale, off))

    while True:
        trees = [_simplify(t) for t in trees]
        ready: list[_Node] = []
        for t in trees:
            _collect_ready(t, ready)
        if not ready:
            break
        replacement = _lower_ready_group(ready, b)
        trees = [_rewrite(t, b, replacement) for t in trees]

    final_a = []
    final_c = []
    rows: list[RowInfo] = []
    spans: list[tuple[int, int]] = []
    thresholds: list[float] = []
    start = 0
    for ci, (con, t) in enumerate(zip(constraints, trees)):
        if not isinstance(t, _Aff) or t.shape != (con.count,):
            raise CertificationError(f"internal: residual of `{con.name}` did not lower to an affine map")
        final_a.append(t.a.reshape(con.count, -1))
        final_c.append(t.c.reshape(con.count))
        labels = con.labels if len(con.labels) == con.count else tuple(f"k={k}" for k in range(con.count))
        rows += [RowInfo(ci, k, labels[k]) for k in range(con.count)]
        spans.append((start, start + con.count))
        start += con.count
        thresholds.append(oriented_threshold(con))
    b.layers.append(
        Layer(np.concatenate(final_a, 0), np.concatenate(final_c), np.full(start, ACT_IDENTITY, dtype=np.int64),
              np.zeros(start, dtype=np.int64), np.zeros(start, dtype=bool), np.zeros(start, dtype=bool))
    )
    layers = _sort_groups(_prune(ds, b.layers if device_rounding else fuse_identity(b.layers)))
    layers = _prune(ds, layers)
    post_kind = np.concatenate([p[0] for p in row_post])
    post_scale = np.concatenate([p[1] for p in row_post])
    post_off = np.concatenate([p[2] for p in row_post])
    for lay in layers:
        if not (np.all(np.isfinite(lay.weight)) and np.all(np.isfinite(lay.bias))):
            raise CertificationError("the models contain non-finite weights; cannot certify")
    if not device_rounding:  # the annotations describe the unfused layers only
        layers = [Layer(lay.weight, lay.bias, lay.act) for lay in layers]
    return CompiledNet(
        in_dim=ds,
        layers=layers,
        post_kind=post_kind,
        post_scale=post_scale,
        post_offset=post_off,
        rows=rows,
        constraint_names=[c.name for c in constraints],
        constraint_rows=spans,
        thresholds=thresholds,
    )


def compile_device(layout: Layout, policy: nn.Module, predictor: nn.Module | None,
                   constraints: list[Constraint] | tuple[Constraint, ...]) -> CompiledNet | None:
    """`compile_constraints(..., device_rounding=True)` where it applies (ReLU / affine models, no post-mapped
    rows), else None: the net `backend.NativeCrown(device_rounding=...)` bounds as the models run."""
    try:
        net = compile_constraints(layout, policy, predictor, constraints, device_rounding=True)
    except CertificationError:
        return None
    return net if net.relu_only and not np.any(net.post_kind != POST_NONE) else None


def oriented_threshold(con: Constraint) -> float:
    """The certificate's oriented limit: bound - margin ('<='), -(bound + margin) ('>='), tolerance ('==')."""
    if con.sense == "<=":
        return float(con.bound - con.margin)
    if con.sense == ">=":
        return float(-(con.bound + con.margin))
    return float(con.tolerance)


def compile_spec(spec: SpecIR, policy: nn.Module, predictor: nn.Module | None = None) -> CompiledNet:
    """Compile every repair constraint of ``spec`` (see `compile_constraints`)."""
    return compile_constraints(spec.layout, policy, predictor, spec.constraints)
