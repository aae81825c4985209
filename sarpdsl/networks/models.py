"""Policies and predictive models: MLPs as ``nn.Sequential`` and a safe file format.

Every model sarpdsl handles is an ``nn.Sequential`` of ``nn.Linear`` and activation
layers (ReLU, Tanh, Sigmoid, Softmax(dim=-1)). Models take flat inputs (N, in_dim) and
return flat outputs (N, out_dim).

Safe format (``.sarpmodel``): a ``torch.save``d dict holding only tensors, strings and
numbers: ``{"format": "sarpdsl-model", "version": 1, "arch": <json string>,
"state_dict": {...}}``. It is loaded with ``torch.load(weights_only=True)``, which never
executes pickled code; a file that needs pickled code is rejected with ModelFormatError.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import tempfile
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sarpdsl.errors import ModelFormatError, OutputError
from sarpdsl.files import check_input_file, plain_message

__all__ = ["mlp", "architecture", "forward_override", "type_name", "LAYER_TYPES", "from_architecture", "save_model", "load_model",
           "model_hash", "safe_torch_load", "refused_pickled_code", "atomic_write_bytes", "model_dtype", "CONVERT_HINT"]

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "sigmoid": nn.Sigmoid,
}
FORMAT_TAG = "sarpdsl-model"


def mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    *,
    activation: str = "relu",
    out_activation: str | None = None,
) -> nn.Sequential:
    """A multilayer perceptron (N, in_dim) -> (N, out_dim).

    ``out_activation`` is None, ``"softmax"`` (over the last dim), ``"sigmoid"`` or ``"tanh"``.
    """
    if activation not in _ACTIVATIONS:
        raise ModelFormatError(f"unknown activation {activation!r}; expected one of {sorted(_ACTIVATIONS)}")
    layers: list[nn.Module] = []
    prev = in_dim
    for h in hidden:
        layers += [nn.Linear(prev, h), _ACTIVATIONS[activation]()]
        prev = h
    layers.append(nn.Linear(prev, out_dim))
    if out_activation == "softmax":
        layers.append(nn.Softmax(dim=-1))
    elif out_activation is not None:
        if out_activation not in _ACTIVATIONS:
            raise ModelFormatError(f"unknown output activation {out_activation!r}")
        layers.append(_ACTIVATIONS[out_activation]())
    return nn.Sequential(*layers)


def forward_override(module: nn.Module) -> str | None:
    """Why ``module`` may not compute what its type and parameters say, or None: a forward hook or
    pre-hook (on it, or registered globally), or a ``forward`` / ``__call__`` set on the instance.
    sarpdsl reads a layer's weights and its type; torch runs its forward, so these must agree."""
    from torch.nn.modules import module as torch_module

    if getattr(module, "_forward_hooks", None):
        return "it has a forward hook"
    if getattr(module, "_forward_pre_hooks", None):
        return "it has a forward pre-hook"
    if getattr(torch_module, "_global_forward_hooks", None) or getattr(torch_module, "_global_forward_pre_hooks", None):
        return "a global forward hook is registered (torch.nn.modules.module.register_module_forward_hook)"
    if "forward" in vars(module) or "__call__" in vars(module):
        return "its forward is replaced on the instance"
    return None


LAYER_TYPES: dict[type[nn.Module], str] = {nn.Linear: "linear", **{cls: name for name, cls in _ACTIVATIONS.items()},
                                           nn.Softmax: "softmax"}
"""The layer types a model may hold, exactly (not subclasses), and their `architecture` names."""


def type_name(cls: type) -> str:
    return cls.__name__ if cls.__module__.startswith("torch.nn.modules") else f"{cls.__module__}.{cls.__qualname__}"


def architecture(model: nn.Module) -> list[dict[str, Any]]:
    """Describe an ``nn.Sequential`` MLP as a JSON-able layer list. Raises ModelFormatError otherwise.

    Layers must be exactly ``nn.Linear``, ``nn.ReLU``, ``nn.Tanh``, ``nn.Sigmoid`` or ``nn.Softmax`` (not
    subclasses: a subclass, e.g. a quantisation-aware or parametrised Linear, may compute something else than
    its weights say), with no forward hooks."""
    if type(model) is not nn.Sequential:
        kind = "a subclass of nn.Sequential" if isinstance(model, nn.Sequential) else "not an nn.Sequential"
        raise ModelFormatError(f"expected an nn.Sequential MLP, got {type_name(type(model))} ({kind})")
    why = forward_override(model)
    if why is not None:
        raise ModelFormatError(f"the model's forward may differ from its layers: {why}; remove it")
    arch: list[dict[str, Any]] = []
    for i, layer in enumerate(model):
        layer_kind = LAYER_TYPES.get(type(layer))
        if layer_kind is None:
            base = next((b for b in LAYER_TYPES if isinstance(layer, b)), None)
            sub = f" (a subclass of {base.__name__}, whose forward may differ from its weights; use a plain " \
                  f"nn.{base.__name__})" if base is not None else ""
            raise ModelFormatError(f"layer {i}: unsupported layer type {type_name(type(layer))}{sub}")
        why = forward_override(layer)
        if why is not None:
            raise ModelFormatError(f"layer {i} ({type(layer).__name__}): its forward may differ from its weights: {why}; "
                                   "remove it")
        if isinstance(layer, nn.Linear):
            arch.append({"type": "linear", "in": layer.in_features, "out": layer.out_features, "bias": layer.bias is not None})
        elif isinstance(layer, nn.Softmax):
            if layer.dim not in (-1, 1):
                raise ModelFormatError(f"layer {i}: Softmax must act on the last dim, got dim={layer.dim}")
            arch.append({"type": "softmax"})
        else:
            arch.append({"type": layer_kind})
    return arch


def from_architecture(arch: Sequence[dict[str, Any]]) -> nn.Sequential:
    """Inverse of `architecture` (weights uninitialised-random)."""
    layers: list[nn.Module] = []
    try:
        for i, spec in enumerate(arch):
            kind = spec["type"]
            if kind == "linear":
                layers.append(nn.Linear(int(spec["in"]), int(spec["out"]), bias=bool(spec.get("bias", True))))
            elif kind == "softmax":
                layers.append(nn.Softmax(dim=-1))
            elif kind in _ACTIVATIONS:
                layers.append(_ACTIVATIONS[kind]())
            else:
                raise ModelFormatError(f"layer {i}: unsupported layer type {kind!r}")
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFormatError(f"malformed architecture description: {exc}") from exc
    return nn.Sequential(*layers)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()  # read once at import: os.umask can only be read by setting it


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same dir, fsync, rename).

    A path that cannot be written (a directory, a missing or read-only place) is an `OutputError` naming it.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a directory, expected a file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputError(f"{path}: cannot be written: {exc.strerror or exc}") from None
    try:
        # mkstemp creates the file 0600; give the result the mode a plain open() would (0666 & ~umask)
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):  # a full disk, a directory appearing at path
            raise OutputError(f"{path}: cannot be written: {exc.strerror or exc}") from None
        raise


def save_model(model: nn.Module, path: str | os.PathLike[str]) -> None:
    """Save an MLP in the safe format, atomically.

    ``model``: an ``nn.Sequential`` MLP, or any ``nn.Module`` whose forward is a chain of Linear
    layers and activations (traced into that form; see `sarpdsl.networks.tracing.as_mlp`).
    """
    import io

    from sarpdsl.networks.tracing import as_mlp

    model = as_mlp(model)
    payload = {
        "format": FORMAT_TAG,
        "version": 1,
        "arch": json.dumps(architecture(model)),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())


CONVERT_HINT = (
    "supported: the safe .sarpmodel format (write it with sarpdsl.save_model(module, path)) "
    "or an ONNX MLP (.onnx, e.g. sarpdsl.export_onnx(module, path))"
)
_PICKLE_STREAM = "a Python pickle stream"


def _what_file(path: Path) -> str:
    """A few words on what a file that is not a torch archive holds."""
    try:
        with path.open("rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        return exc.strerror or str(exc)
    if head[:1] == b"\x80":  # pickle protocol >= 2 opcode
        return _PICKLE_STREAM
    if head.startswith(b"\x93NUMPY"):
        return "it is a NumPy .npy file"
    if head.startswith(b"\x08") or b"onnx" in head.lower():
        return "it looks like an ONNX file; give it the .onnx suffix"
    return "not a torch archive"


def refused_pickled_code(exc: BaseException) -> bool:
    """Whether `safe_torch_load` failed because the file needs pickled Python code to load (torch's
    "Weights only load failed"), rather than because it is not a readable archive."""
    return isinstance(exc, pickle.UnpicklingError) and "weights only load failed" in str(exc).lower()


def safe_torch_load(path: str | os.PathLike[str]) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU: never executes pickled code. torch's warnings (about odd
    pickle protocols, before it refuses them) are silenced; its errors pass through for the caller to word."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.load(path, map_location="cpu", weights_only=True)


def load_model(path: str | os.PathLike[str]) -> nn.Sequential:
    """Load a model saved by `save_model` without executing any pickled code."""
    path = check_input_file(path, "model file", ModelFormatError)
    is_archive = zipfile.is_zipfile(path)  # torch.save writes a zip archive
    try:
        payload = safe_torch_load(path)
    except pickle.UnpicklingError as exc:
        pickled = is_archive or _what_file(path) == _PICKLE_STREAM  # a zip archive or a legacy torch pickle stream
        if pickled and refused_pickled_code(exc):
            raise ModelFormatError(
                f"{path}: holds pickled Python objects (a whole module saved with torch.save(module, path)?); "
                f"refusing to execute pickled code; {CONVERT_HINT}"
            ) from None
        raise ModelFormatError(f"{path}: not a safe sarpdsl model file ({_what_file(path)}); {CONVERT_HINT}") from None
    except Exception as exc:  # RuntimeError, EOFError, KeyError, ... for files that are not torch archives
        detail = plain_message(exc) if is_archive else _what_file(path)
        raise ModelFormatError(f"{path}: not a safe sarpdsl model file ({detail}); {CONVERT_HINT}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_TAG:
        if isinstance(payload, dict) and payload and all(isinstance(v, torch.Tensor) for v in payload.values()):
            raise ModelFormatError(
                f"{path}: holds a bare state_dict (weights without the architecture); load it into your module and "
                f"{CONVERT_HINT}"
            )
        raise ModelFormatError(f"{path}: not a sarpdsl model file (missing format tag {FORMAT_TAG!r}); {CONVERT_HINT}")
    try:
        arch = json.loads(payload["arch"])
        model = from_architecture(arch)
        model.load_state_dict(payload["state_dict"])
    except ModelFormatError:
        raise
    except Exception as exc:
        raise ModelFormatError(f"{path}: corrupt model file: {plain_message(exc)}") from exc
    model.eval()
    return model


def model_dtype(model: nn.Module) -> torch.dtype:
    """The floating dtype of the model's parameters (float32 for a model without parameters)."""
    for p in model.parameters():
        return p.dtype
    return torch.float32


def model_hash(model: nn.Module) -> str:
    """sha256 over the architecture and the exact parameter bytes (for reports and certificates)."""
    h = hashlib.sha256(json.dumps(architecture(model)).encode())
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
