"""The identity and state of one repair run: hashes that key its checkpoint, and the warm start taken
from an earlier result."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from sarpdsl.errors import RepairError
from sarpdsl.networks.models import model_hash
from sarpdsl.repairing.penalty import CompiledPenalty
from sarpdsl.repairing.result import _jsonable


def _hash_tensor(t: torch.Tensor | None) -> str:
    if t is None:
        return "none"
    return hashlib.sha256(t.detach().cpu().contiguous().numpy().tobytes()).hexdigest()


def _hash_state(state: Mapping[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(_hash_tensor(state[k]).encode())
    return h.hexdigest()


def _warm_state(warm_start: Any, pen: CompiledPenalty) -> tuple[dict[str, torch.Tensor], torch.Tensor | None, float | None]:
    """A warm start (a `RepairResult`, or anything with ``.policy`` and optionally ``.lambdas``
    {constraint: [λ per scalar]} and ``.mu``) -> (policy state dict, λ (C_total,) or None, μ or None)."""
    pol = getattr(warm_start, "policy", None)
    if not isinstance(pol, nn.Module):
        raise RepairError(f"warm_start must be a RepairResult (with a .policy), got {type(warm_start).__name__}")
    state = {k: v.detach().clone() for k, v in pol.state_dict().items()}
    lambdas = getattr(warm_start, "lambdas", None) or None
    lam = None
    if lambdas is not None:
        lam = torch.zeros(pen.total, dtype=torch.float64)
        for name, sl in pen.slices.items():
            vals = lambdas.get(name)
            if vals is None or len(vals) != sl.stop - sl.start:
                raise RepairError(f"warm_start: its multipliers do not match the spec's constraint {name!r}")
            lam[sl] = torch.as_tensor(vals, dtype=torch.float64)
    mu = getattr(warm_start, "mu", None)
    return state, lam, None if mu is None or not mu else float(mu)


def _rng_state(g: torch.Generator) -> torch.Tensor:
    return g.get_state()


def _config_key(config: Mapping[str, Any], policy: nn.Module, predictor: nn.Module | None,
                s: torch.Tensor, a_star: torch.Tensor | None) -> str:
    h = hashlib.sha256(json.dumps(_jsonable(config), sort_keys=True).encode())
    h.update(model_hash(policy).encode())
    h.update((model_hash(predictor) if predictor is not None else "none").encode())
    h.update(_hash_tensor(s).encode())
    h.update(_hash_tensor(a_star).encode())
    return h.hexdigest()
