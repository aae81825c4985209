"""pybullet access with a one-line install hint (pybullet's own "build time" banner goes to stderr)."""

from __future__ import annotations

from typing import Any

from sarpdsl.errors import SarpError

__all__ = ["pybullet", "connect_direct"]


def pybullet() -> Any:
    """The pybullet module; SarpError with the install hint if it is missing."""
    try:
        import pybullet as module
    except ImportError:
        raise SarpError("the navigation case study needs pybullet: pip install 'sarpdsl[nav]'") from None
    return module


def connect_direct() -> int:
    """A new pybullet DIRECT (headless) client id."""
    p = pybullet()
    return int(p.connect(p.DIRECT))
