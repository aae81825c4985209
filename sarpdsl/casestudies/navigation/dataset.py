"""`Dataset`: arrays collected in the navigation environment, with their simulated time (the paper's ST).

Fields (N samples, E episodes):

* ``states`` (N, 14) float32 in the env's layout [x_g, y_g, d_g, phi_g, r_1..r_10];
* ``actions`` (N, 2) float32 commanded (v, w) (after clipping to the action box);
* ``episode`` (N,) int64 episode id of each sample; ``poses`` (N, 3) the robot pose (x, y, theta)
  at each state;
* ``sim_seconds``: simulated time of every step taken (N * dt);
* ``extra``: named arrays, (N, ...) per sample or (E, ...) per episode (keys in ``meta["per_episode"]``);
* ``meta``: JSON-able description (collector, seed, world seed, dt, counts).

`save` writes one ``.npz`` atomically; `Dataset.load` reads it back (no pickles).
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sarpdsl.errors import DataError
from sarpdsl.networks.models import atomic_write_bytes

__all__ = ["Dataset"]


@dataclass
class Dataset:
    states: np.ndarray
    actions: np.ndarray
    episode: np.ndarray
    poses: np.ndarray
    sim_seconds: float
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.states)

    @property
    def sim_hours(self) -> float:
        """Simulated time in hours (the paper's ST column)."""
        return self.sim_seconds / 3600.0

    @property
    def n_episodes(self) -> int:
        return len(np.unique(self.episode))

    def save(self, path: str | Path) -> None:
        """Write all arrays and the metadata to one ``.npz`` file (atomically)."""
        arrays = {"states": self.states, "actions": self.actions, "episode": self.episode, "poses": self.poses}
        arrays.update({f"extra__{k}": v for k, v in self.extra.items()})
        header = {"sim_seconds": self.sim_seconds, "meta": self.meta}
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a file written by `save`; DataError if it is missing or malformed."""
        try:
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(bytes(z["header"]).decode())
                extra = {k[len("extra__") :]: z[k] for k in z.files if k.startswith("extra__")}
                arrays = (z["states"], z["actions"], z["episode"], z["poses"])
                return cls(*arrays, float(header["sim_seconds"]), extra, header["meta"])
        except (OSError, KeyError, ValueError) as e:
            raise DataError(f"cannot read navigation dataset {path}: {e}") from None
