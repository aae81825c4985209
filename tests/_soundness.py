"""Soundness of the bound engine on a small compiled network: CROWN >= exact MILP >= dense samples."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from sarpdsl.certification.backend import make_backend, preactivation_bounds
from sarpdsl.certification.milp import milp_max_rows


def check_crown_milp_samples(net: Any, lo: np.ndarray, hi: np.ndarray, seed: int = 3, n_rows: int = 6) -> Any:
    """Over the box [lo, hi] (Ds,): CROWN's upper bound of every residual row dominates the exact
    MILP maximum of the ``n_rows`` rows CROWN finds hardest (which keeps the MILP short), which
    dominates 50 000 samples (20 000 of them box corners); every row's CROWN bound dominates the
    samples too. -> the MILP result (``.upper`` per chosen row)."""
    pre = preactivation_bounds(net, lo[None], hi[None])
    crown = make_backend("crown").upper(net, lo[None], hi[None])[0]
    rows = np.sort(np.argsort(-crown)[:n_rows])
    exact = milp_max_rows(net, rows, lo, hi, [(p[0][0], p[1][0]) for p in pre], time_limit=120)
    assert exact.exact
    rng = np.random.default_rng(seed)
    s = torch.from_numpy(rng.uniform(lo, hi, (50_000, lo.size)))
    s[:20_000] = torch.from_numpy(np.where(rng.random((20_000, lo.size)) < 0.5, lo, hi))
    with torch.no_grad():
        smax = net.raw(s).amax(0).numpy()
    assert np.all(exact.upper >= smax[rows] - 1e-7)  # the MILP bound dominates every sample
    assert np.all(crown[rows] >= exact.upper - 1e-6)  # CROWN dominates the exact maximum
    assert np.all(crown >= smax - 1e-7)
    return exact
