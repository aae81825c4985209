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
from sarpdsl.files import plain_message
from sarpdsl.networks.models import atomic_write_bytes, refused_pickled_code, safe_torch_load

__all__ = ["CHECKPOINT_TAG", "save_checkpoint", "load_checkpoint"]

CHECKPOINT_TAG = "sarpdsl-repair-checkpoint"


def save_checkpoint(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (tensors, numbers, strings, lists/dicts of those) to ``path``."""
    body = {"format": CHECKPOINT_TAG, "version": 1, **payload}
    buf = io.BytesIO()
    torch.save(body, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike[str], what: str = "repair checkpoint") -> dict[str, Any]:
    """Load a checkpoint written by `save_checkpoint`, without executing pickled code.

    ``what`` names the kind of checkpoint in errors ("repair checkpoint", "feasibility checkpoint", ...).
    """
    path = Path(path)
    if not path.is_file():
        raise RepairError(f"{path}: no such {what} file")
    try:
        body = safe_torch_load(path)
    except Exception as exc:  # UnpicklingError, RuntimeError, EOFError, ...
        if refused_pickled_code(exc):  # torch's advice to load it unsafely is not passed on
            raise RepairError(f"{path}: not a readable sarpdsl {what}: it holds pickled Python objects; "
                              "refusing to execute pickled code") from None
        raise RepairError(f"{path}: not a readable sarpdsl {what}: {plain_message(exc)}") from None
    if not isinstance(body, dict) or body.get("format") != CHECKPOINT_TAG:
        raise RepairError(f"{path}: not a sarpdsl {what} (missing format tag {CHECKPOINT_TAG!r})")
    return body
