"""Bring your own model: turn a plain ``nn.Module`` MLP into the ``nn.Sequential`` form sarpdsl handles.

Most people write a policy as an ``nn.Module`` subclass whose ``forward`` applies Linear layers
and activations in turn. `as_mlp` traces such a module with ``torch.fx`` and rebuilds it as an
``nn.Sequential`` of the *same* layer objects (no weights are copied), so the result computes
exactly what ``module.forward`` computes in eval mode:

* modules: ``nn.Linear``, ``nn.ReLU``, ``nn.Tanh``, ``nn.Sigmoid``, ``nn.Softmax`` over the last
  dim, and the no-ops on (N, D) tensors ``nn.Identity``, ``nn.Flatten()``, ``nn.Dropout`` (eval);
* functions and methods: ``torch.relu`` / ``F.relu`` / ``x.relu()``, the same for ``tanh`` and
  ``sigmoid``, ``softmax(dim=-1)``.

The graph must be one chain from the single input to the output. Anything else (a branch, a
skip connection, ``torch.cat``, a parameter used directly, control flow on tensor values) is
refused with a `ModelFormatError` naming the first unsupported operation.
"""

from __future__ import annotations

import operator
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sarpdsl.errors import ModelFormatError
from sarpdsl.networks.models import LAYER_TYPES, forward_override, type_name

__all__ = ["as_mlp", "is_plain_mlp", "SUPPORTED_TEXT"]

SUPPORTED_TEXT = (
    "Linear, ReLU, Tanh, Sigmoid, Softmax(dim=-1) (as modules, torch./F. functions or tensor methods), "
    "Identity, Flatten, Dropout"
)

_NOOP_MODULES: tuple[type[nn.Module], ...] = (nn.Identity, nn.Dropout)
_ACT_FUNCTIONS: dict[Any, type[nn.Module]] = {
    torch.relu: nn.ReLU,
    F.relu: nn.ReLU,
    torch.tanh: nn.Tanh,
    F.tanh: nn.Tanh,
    torch.sigmoid: nn.Sigmoid,
    F.sigmoid: nn.Sigmoid,
}
_ACT_METHODS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh, "sigmoid": nn.Sigmoid}
_SOFTMAX_FUNCTIONS = (torch.softmax, F.softmax)
_OPERATORS: dict[Any, str] = {
    operator.add: "+", operator.sub: "-", operator.mul: "*", operator.truediv: "/", operator.matmul: "@",
    operator.getitem: "[...] (indexing)", operator.neg: "unary -",
}


def is_plain_mlp(model: nn.Module) -> bool:
    """True iff ``model`` already is an ``nn.Sequential`` of supported layers (`architecture` accepts it)."""
    from sarpdsl.networks.models import architecture

    if not isinstance(model, nn.Sequential):
        return False
    try:
        architecture(model)
    except ModelFormatError:
        return False
    return True


def as_mlp(model: Any, what: str = "model") -> nn.Sequential:
    """``model`` as a supported ``nn.Sequential`` MLP (N, in) -> (N, out).

    A supported ``nn.Sequential`` is returned as is (the same object). Any other ``nn.Module``
    is traced with ``torch.fx`` (see the module docstring). ``what`` names the model in errors
    (``"policy"``, ``"predictor"``).
    """
    if not isinstance(model, nn.Module):
        raise ModelFormatError(f"the {what} must be a torch nn.Module, got {type(model).__name__}")
    if is_plain_mlp(model):
        return model  # type: ignore[return-value]
    try:
        return _trace(model, what)
    except ModelFormatError:
        if isinstance(model, nn.Sequential) and not any(isinstance(c, nn.Sequential) for c in model.children()):
            from sarpdsl.networks.models import architecture

            architecture(model)  # a flat Sequential: its message names the layer index and type
        raise


def _trace(model: nn.Module, what: str) -> nn.Sequential:
    import torch.fx

    name = type(model).__name__
    try:
        graph_module = torch.fx.symbolic_trace(model)
    except Exception as exc:  # TraceError, TypeError from control flow on traced values, ...
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ModelFormatError(
            f"the {what} ({name}) cannot be traced into a chain of layers with torch.fx: {first}; "
            f"supported: {SUPPORTED_TEXT}"
        ) from None
    modules = dict(graph_module.named_modules())
    layers: list[nn.Module] = []
    chain: Any = None  # the fx node that carries the activations so far
    n_inputs = 0
    for node in graph_module.graph.nodes:
        if node.op == "placeholder":
            n_inputs += 1
            if n_inputs > 1 and not _has_default(node):
                raise ModelFormatError(f"the {what} ({name}) takes more than one input; an MLP takes one (N, in) tensor")
            if chain is None:
                chain = node
            continue
        if node.op == "output":
            if node.args[0] is not chain:
                raise ModelFormatError(f"the {what} ({name}) does not return the end of its layer chain")
            break
        layer = _layer_of(node, modules)
        if layer is None:
            raise ModelFormatError(
                f"the {what} ({name}): unsupported operation {_describe(node, modules)}; supported: {SUPPORTED_TEXT}, "
                "applied one after another"
            )
        if not _only_input(node, chain):
            raise ModelFormatError(
                f"the {what} ({name}): operation {_describe(node, modules)} does not continue the single chain of "
                "layers (a branch, a skip connection or a second input); only a plain MLP is supported"
            )
        if not isinstance(layer, _Skip):
            layers.append(layer)
        chain = node
    seq = nn.Sequential(*layers)
    if not any(isinstance(m, nn.Linear) for m in seq):
        raise ModelFormatError(f"the {what} ({name}) has no Linear layer after tracing; it is not an MLP")
    from sarpdsl.networks.models import architecture

    architecture(seq)  # the rebuilt chain must be in the supported subset (e.g. Softmax's dim)
    seq.train(model.training)
    return seq


class _Skip(nn.Module):
    """Marks a no-op on (N, D) tensors (Identity, Flatten, Dropout in eval mode)."""


def _has_default(node: Any) -> bool:
    return bool(node.args)  # fx stores a placeholder's default value in args


def _only_input(node: Any, chain: Any) -> bool:
    """The node reads the chain's current value and nothing else that is a graph node."""
    import torch.fx

    nodes = [a for a in (*node.args, *node.kwargs.values()) if isinstance(a, torch.fx.Node)]
    return bool(node.args) and node.args[0] is chain and nodes == [chain]


def _softmax_dim(node: Any) -> Any:
    dim = node.kwargs.get("dim", node.args[1] if len(node.args) > 1 else None)
    return dim


def _layer_of(node: Any, modules: dict[str, nn.Module]) -> nn.Module | None:
    """The layer a traced node applies, `_Skip` for a no-op, None if unsupported."""
    if node.op == "call_module":
        mod = modules.get(str(node.target))
        if mod is None or forward_override(mod) is not None:  # a hook: torch would not run what the type says
            return None
        if type(mod) in LAYER_TYPES:  # exact types: a subclass may compute anything
            return mod
        if type(mod) in _NOOP_MODULES:
            return _Skip()
        if type(mod) is nn.Flatten and mod.start_dim == 1 and mod.end_dim == -1:
            return _Skip()
        return None
    if node.op == "call_function":
        if node.target in _ACT_FUNCTIONS and len(node.args) == 1 and not node.kwargs.get("inplace", False):
            return _ACT_FUNCTIONS[node.target]()
        if node.target in _SOFTMAX_FUNCTIONS and _softmax_dim(node) in (-1, 1):
            return nn.Softmax(dim=-1)
        if node.target is torch.flatten and node.args[1:] in ((), (1,)) and not node.kwargs:
            return _Skip()
        return None
    if node.op == "call_method":
        if node.target in _ACT_METHODS and len(node.args) == 1:
            return _ACT_METHODS[node.target]()
        if node.target == "softmax" and _softmax_dim(node) in (-1, 1):
            return nn.Softmax(dim=-1)
        return None
    return None


def _describe(node: Any, modules: dict[str, nn.Module]) -> str:
    if node.op == "call_module":
        sub = modules.get(str(node.target))
        why = None if sub is None else forward_override(sub)
        return f"`self.{node.target}` ({type_name(type(sub))}{'' if why is None else ': ' + why})"
    if node.op == "call_function":
        target = node.target
        if target in _OPERATORS:
            return f"`{_OPERATORS[target]}` (Python operator)"
        mod = getattr(target, "__module__", None) or ""
        short = "torch" if mod.startswith("torch") and not mod.startswith("torch.nn") else mod
        return f"`{short + '.' if short else ''}{getattr(target, '__name__', target)}` (function call)"
    if node.op == "call_method":
        return f"`.{node.target}()` (tensor method)"
    if node.op == "get_attr":
        return f"direct use of the parameter or buffer `{node.target}`"
    return f"`{node.name}` ({node.op})"
