"""Repair checkpoints in the safe format: a ``torch.save``d dict of tensors and plain types.

Loaded with ``torch.load(weights_only=True)``, so a checkpoint can never execute pickled
code; written atomically (temp file + fsync + rename), so an interrupted write leaves the
previous checkpoint intact and no partial file behind.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from sarpdsl.errors import RepairError
from sarpdsl.networks.models import atomic_write_bytes

__all__ = ["CHECKPOINT_TAG", "save_checkpoint", "load_checkpoint"]

CHECKPOINT_TAG = "sarpdsl-repair-checkpoint"


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (tensors, numbers, strings, lists/dicts of those) to ``path``."""
    body = {"format": CHECKPOINT_TAG, "version": 1, **payload}
    buf = io.BytesIO()
    torch.save(body, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a checkpoint written by `save_checkpoint`, without executing pickled code."""
    path = Path(path)
    if not path.is_file():
        raise RepairError(f"{path}: no such checkpoint file")
    try:
        body = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError, RuntimeError, EOFError, ...
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RepairError(f"{path}: not a readable sarpdsl repair checkpoint: {msg}") from exc
    if not isinstance(body, dict) or body.get("format") != CHECKPOINT_TAG:
        raise RepairError(f"{path}: not a sarpdsl repair checkpoint (missing format tag {CHECKPOINT_TAG!r})")
    return body
