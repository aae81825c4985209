"""Tensor layouts: how the three SARP tensors are declared, flattened and wired.

* state   ``s``: the policy input,                 flat shape (N, Ds)
* action  ``a``: the policy output,                flat shape (N, Da)
* feature ``z``: the predictive model's output,     flat shape (N, Dz)  (absent without a predictor)

Every tensor is declared with named axes and sizes and flattened in row-major (C) order
over those axes, in the declared order. The predictive model's input is
``concat(s_flat, a_flat)[:, predictor_input]``.

The *joint vector* that IR expressions read is ``x = concat(s_flat, a_flat, z_flat)``,
shape (N, D) with D = Ds + Da + Dz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from sarpdsl.errors import SarpError, ShapeError
from sarpdsl.ir.span import Span

__all__ = ["TensorDecl", "SignalInfo", "Layout", "Role"]

Role = Literal["state", "action", "feature"]


@dataclass(frozen=True)
class TensorDecl:
    """One declared tensor, e.g. ``state obs[t=10, ch=8]``.

    ``time_axis`` names the axis that ``Δ`` and ``@t`` act on (None if the tensor has none).
    """

    role: Role
    name: str
    axes: tuple[str, ...]
    sizes: tuple[int, ...]
    time_axis: str | None
    span: Span

    @property
    def size(self) -> int:
        return int(math.prod(self.sizes))

    def shape_str(self) -> str:
        return "[" + ", ".join(f"{a}={n}" for a, n in zip(self.axes, self.sizes)) + "]"

    def flat_rows(self, values: np.ndarray, what: str = "values", error: type[SarpError] = ShapeError) -> np.ndarray:
        """(N, size) or (N, *sizes) -> (N, size), row-major; any other shape (even one with as many entries,
        e.g. the axes swapped) raises ``error`` naming both shapes."""
        arr = np.asarray(values)
        if arr.ndim == 2 and arr.shape[1] == self.size:
            return arr
        if arr.ndim >= 2 and arr.shape[1:] == self.sizes:
            return arr.reshape(arr.shape[0], self.size)
        forms = f"(N, {self.size})" + (f" or (N, {', '.join(map(str, self.sizes))})" if len(self.sizes) > 1 else "")
        raise error(f"{what} have shape {tuple(arr.shape)}, but {self.role} `{self.name}`{self.shape_str()} needs {forms}")


@dataclass(frozen=True, eq=False)
class SignalInfo:
    """A named signal: a slice of one tensor with its own axes.

    ``index`` holds flat positions in the *joint* vector, shape ``sizes`` (one entry per
    element of the signal, axes in ``axes`` order). ``base`` gives each signal axis's
    first user-facing index (e.g. 1 for ``pressure[1..4]``).
    """

    name: str
    role: Role
    axes: tuple[str, ...]
    sizes: tuple[int, ...]
    base: tuple[int, ...]
    index: np.ndarray
    unit: str | None
    time_axis: str | None
    span: Span


@dataclass(frozen=True, eq=False)
class Layout:
    state: TensorDecl
    action: TensorDecl
    feature: TensorDecl | None = None
    predictor_input: np.ndarray | None = None  # int (P,), indices into concat(s_flat, a_flat)
    predictor_span: Span | None = None
    state_offset: int = field(default=0, init=False)
    action_offset: int = field(init=False)
    feature_offset: int = field(init=False)
    joint_dim: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "action_offset", self.state.size)
        object.__setattr__(self, "feature_offset", self.state.size + self.action.size)
        dz = self.feature.size if self.feature is not None else 0
        object.__setattr__(self, "joint_dim", self.state.size + self.action.size + dz)
        if (self.feature is None) != (self.predictor_input is None):
            raise ValueError("a feature tensor and a predictor input must be declared together")
        if self.predictor_input is not None:
            pi = np.asarray(self.predictor_input, dtype=np.int64)
            pi.setflags(write=False)
            object.__setattr__(self, "predictor_input", pi)

    @property
    def has_predictor(self) -> bool:
        return self.feature is not None

    @property
    def predictor_in_dim(self) -> int:
        return 0 if self.predictor_input is None else int(self.predictor_input.size)

    def predictor_inputs(self, s_flat: torch.Tensor, a_flat: torch.Tensor) -> torch.Tensor:
        """(N, Ds), (N, Da) -> (N, P): the predictive model's input."""
        if self.predictor_input is None:
            raise ShapeError("this spec declares no predictive model")
        sa = torch.cat([s_flat, a_flat], dim=1)
        return sa.index_select(1, torch.from_numpy(self.predictor_input.copy()).to(sa.device))

    def check_batch(self, what: str, t: torch.Tensor, decl: TensorDecl) -> None:
        if t.dim() != 2 or t.shape[1] != decl.size:
            raise ShapeError(
                f"{what} has shape {tuple(t.shape)}, but the spec declares {decl.role} `{decl.name}`"
                f"{decl.shape_str()} at {decl.span}, i.e. shape (N, {decl.size})"
            )

    def joint(self, s_flat: torch.Tensor, a_flat: torch.Tensor, z_flat: torch.Tensor | None = None) -> torch.Tensor:
        """Build the joint vector x = concat(s, a, z), shape (N, D). Checks every shape."""
        self.check_batch("state batch", s_flat, self.state)
        self.check_batch("action batch", a_flat, self.action)
        parts = [s_flat, a_flat]
        if self.feature is not None:
            if z_flat is None:
                raise ShapeError("the spec declares a feature tensor, but no predictor output was given")
            self.check_batch("feature batch", z_flat, self.feature)
            parts.append(z_flat)
        return torch.cat(parts, dim=1)
