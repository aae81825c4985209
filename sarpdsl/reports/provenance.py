"""What every report records: package versions, platform, seeds and configuration."""

from __future__ import annotations

import platform
import sys
from importlib import metadata
from typing import Any

__all__ = ["versions", "provenance"]

_PACKAGES = (
    "sarpdsl", "torch", "numpy", "lark", "bound-propagation", "cvxpy", "clarabel", "highspy", "onnx", "onnxruntime",
    "pybullet", "gymnasium",
)


def versions() -> dict[str, str]:
    """Installed versions of sarpdsl's dependencies ("not installed" when absent)."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in _PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def provenance(config: dict[str, Any] | None = None) -> dict[str, Any]:
    """A JSON-able block for reports: versions plus the configuration (seeds included) used."""
    import torch

    return {"versions": versions(), "torch_threads": torch.get_num_threads(), "config": dict(config or {})}
