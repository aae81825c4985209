"""`as_mlp`: a plain nn.Module chain of layers becomes an nn.Sequential of the same layers; the rest is refused."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from sarpdsl.errors import ModelFormatError
from sarpdsl.networks.models import mlp
from sarpdsl.networks.tracing import as_mlp


class Mixed(nn.Module):
    """Modules, torch./F. functions, tensor methods, no-ops and a nested Sequential."""

    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(3, 8), nn.Tanh())
        self.drop = nn.Dropout(0.5)
        self.mid = nn.Linear(8, 8)
        self.head = nn.Linear(8, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.drop(self.body(x))
        h = torch.flatten(F.relu(self.mid(h)), 1).sigmoid()
        return F.softmax(self.head(h), dim=-1)


def test_a_supported_sequential_is_returned_as_is() -> None:
    seq = mlp(3, [4], 2)
    assert as_mlp(seq) is seq


def test_mixed_forms_trace_to_the_same_function_with_the_same_layers() -> None:
    model = Mixed().eval()
    seq = as_mlp(model)
    assert [type(m).__name__ for m in seq] == ["Linear", "Tanh", "Linear", "ReLU", "Sigmoid", "Linear", "Softmax"]
    assert seq[0] is model.body[0] and seq[5] is model.head  # shared, not copied
    x = torch.randn(16, 3)
    assert torch.equal(seq(x), model(x))


def test_float64_modules_stay_float64() -> None:
    model = Mixed().double().eval()
    seq = as_mlp(model)
    x = torch.randn(5, 3, dtype=torch.float64)
    assert seq(x).dtype == torch.float64 and torch.equal(seq(x), model(x))


class TwoInputs(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 2)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self.fc(x) + y


class Branch(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Linear(3, 3)
        self.b = nn.Linear(3, 2)
        self.c = nn.Linear(3, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.a(x)
        self.b(h)
        return self.c(h)  # reads h again: a branch, not a chain


class RawWeight(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.randn(2, 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.w)


class DataDependent(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x) if x.sum() > 0 else -self.fc(x)


class SoftmaxDim0(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.fc(x), dim=0)


@pytest.mark.parametrize(
    ("model", "words"),
    [
        (TwoInputs(), "takes more than one input"),
        (Branch(), "`self.c` (Linear) does not continue the single chain"),
        (RawWeight(), "direct use of the parameter or buffer `w`"),
        (DataDependent(), "cannot be traced into a chain of layers with torch.fx"),
        (SoftmaxDim0(), "`torch.softmax` (function call)"),
        (nn.Sequential(nn.Linear(3, 2), nn.LeakyReLU()), "layer 1: unsupported layer type LeakyReLU"),
        ("not a module", "must be a torch nn.Module"),
    ],
)
def test_refusals_name_the_first_unsupported_operation(model: object, words: str) -> None:
    with pytest.raises(ModelFormatError) as exc:
        as_mlp(model, "policy")
    assert words in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value)
