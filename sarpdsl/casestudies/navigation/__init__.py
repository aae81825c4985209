"""The navigation case study: a TurtleBot3-size robot on a pybullet hospital floor (issue 11).

* `world`: `build_world(world_seed)`, the box geometry, occupancy grid, start and goal sets;
* `env`: `NavEnv` (gymnasium id ``sarpdsl/HospitalNav-v0``), `NavVecEnv` (its vector env, ``gym.make_vec``),
  `BatchNav` (N robots per step), constants;
* `expert`: grid A* + pure pursuit demonstrations (`collect_expert`);
* `wander`: Reynolds-style wander data for the collision predictor (`collect_wander`).

State layout s = [x_g, y_g, d_g, phi_g, r_1..r_10], action (v, w): docs/navigation.md.
Needs the ``nav`` extra (pybullet, gymnasium); importing without them raises a one-line SarpError.
"""

from __future__ import annotations

from sarpdsl.casestudies.navigation._pb import pybullet as _pybullet
from sarpdsl.errors import SarpError

try:
    import gymnasium as _gym
except ImportError:  # one-line hint instead of a traceback deep in the env
    raise SarpError("the navigation case study needs gymnasium: pip install 'sarpdsl[nav]'") from None
_pybullet()  # SarpError with the same hint if pybullet is missing

ENV_ID = "sarpdsl/HospitalNav-v0"

if ENV_ID not in _gym.registry:
    _gym.register(
        id=ENV_ID,
        entry_point="sarpdsl.casestudies.navigation.env:NavEnv",
        vector_entry_point="sarpdsl.casestudies.navigation.env:NavVecEnv",
        max_episode_steps=None,
    )

__all__ = ["ENV_ID"]
