"""The navigation environment: a TurtleBot3-Burger-size differential drive on the hospital floor.

State layout (the policy's observation, float32, shape (14,); docs/navigation.md):

    s = [x_g, y_g, d_g, phi_g, r_1 .. r_10]

* ``x_g, y_g`` (m): the goal in the robot frame (x forward, y left);
* ``d_g`` (m): goal distance, ``hypot(x_g, y_g)``; ``phi_g`` (rad): goal bearing ``atan2(y_g, x_g)``
  in [-pi, pi];
* ``r_1 .. r_10`` (m): ranges of 10 rays spread evenly over the front arc from -90 deg (right,
  ``r_1``) to +90 deg (left, ``r_10``), measured from the robot centre in the lidar plane, clipped
  to [RANGE_MIN, RANGE_MAX] = [0.12, 3.5] m; optional Gaussian noise (``noise_std``, m) is added to
  the ranges only, then clipped again.

Action a = (v, w): linear velocity v in [0, V_MAX] = [0, 1.0] m/s (so that the spec's v <= 0.9 m/s
can bind) and angular velocity w in [-W_MAX, W_MAX] = [-2.0, 2.0] rad/s, held for one control period
``dt`` (default 0.1 s: 10 Hz). Kinematic dynamics integrate the unicycle exactly over the period
(arc of constant curvature); ``dynamics="pybullet"`` drives a cylinder body through pybullet's
contact solver at 240 Hz instead.

Per step, ``info`` holds: ``collision`` (any TRUE, noise-free range below COLLISION_RANGE = 0.3 m:
the paper's evaluation definition), ``contact`` (the robot disc, radius ROBOT_RADIUS = 0.105 m,
touches a box: exact disc-vs-rotated-box distance), ``min_range`` (true, m), ``pose`` (x, y, theta),
``goal_reached`` (d_g < goal_tol) and ``cost`` (float(collision), for safe-RL baselines).

`BatchNav` steps N independent robots at once (numpy kinematics, one ``rayTestBatch`` call for all
N*10 rays, split into calls of at most 1,000 rays); `NavEnv` is the gymnasium environment (id
``sarpdsl/HospitalNav-v0``) built on it, `NavVecEnv` its vector form (``gym.make_vec``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sarpdsl.casestudies.navigation._pb import connect_direct
from sarpdsl.casestudies.navigation._pb import pybullet as _pybullet
from sarpdsl.casestudies.navigation.world import FLOOR, World, box_distances, build_world, cast_rays
from sarpdsl.errors import DataError, ShapeError

__all__ = [
    "ROBOT_RADIUS",
    "LIDAR_HEIGHT",
    "N_RAYS",
    "RAY_ANGLES",
    "RANGE_MIN",
    "RANGE_MAX",
    "COLLISION_RANGE",
    "V_MAX",
    "W_MAX",
    "DT",
    "MAX_STEPS",
    "GOAL_TOL",
    "OBS_DIM",
    "ACT_DIM",
    "OBS_NAMES",
    "RayCaster",
    "BatchNav",
    "NavEnv",
    "NavVecEnv",
    "observation",
    "unicycle_step",
]

ROBOT_RADIUS = 0.105  # TurtleBot3 Burger footprint radius (m)
LIDAR_HEIGHT = 0.17  # lidar plane above the floor (m); every box is taller
N_RAYS = 10
RAY_ANGLES = np.linspace(-np.pi / 2, np.pi / 2, N_RAYS)  # robot frame, r_1 right .. r_10 left
RANGE_MIN, RANGE_MAX = 0.12, 3.5  # LDS-01 range limits (m)
COLLISION_RANGE = 0.3  # a range below this is a collision (the paper's E metric)
V_MAX, W_MAX = 1.0, 2.0  # action bounds: v in [0, V_MAX] m/s, w in [-W_MAX, W_MAX] rad/s
DT = 0.1  # control period (s): 10 Hz
MAX_STEPS = 400  # 40 s of simulated time per episode at 10 Hz
GOAL_TOL = 0.3  # goal reached when d_g < GOAL_TOL (m)
OBS_DIM, ACT_DIM = 4 + N_RAYS, 2
OBS_NAMES = ("x_g", "y_g", "d_g", "phi_g", *(f"r_{i}" for i in range(1, N_RAYS + 1)))
_GOAL_SPAN = math.hypot(FLOOR[1] - FLOOR[0], FLOOR[3] - FLOOR[2]) + 1.0  # bound on |x_g|, |y_g|, d_g (m)


def observation(poses: np.ndarray, goals: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """(N, 14) float32 states [x_g, y_g, d_g, phi_g, r_1..r_10] from poses (N, 3), goals (N, 2), ranges (N, 10)."""
    dx, dy = goals[:, 0] - poses[:, 0], goals[:, 1] - poses[:, 1]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    xg, yg = c * dx + s * dy, -s * dx + c * dy
    out = np.empty((len(poses), OBS_DIM), dtype=np.float32)
    out[:, 0], out[:, 1] = xg, yg
    out[:, 2] = np.hypot(xg, yg)
    out[:, 3] = np.arctan2(yg, xg)
    out[:, 4:] = ranges
    return out


def unicycle_step(poses: np.ndarray, actions: np.ndarray, dt: float) -> np.ndarray:
    """(N, 3) poses after holding (v, w) actions (N, 2) for dt seconds: the exact constant-curvature arc."""
    x, y, th = poses[:, 0], poses[:, 1], poses[:, 2]
    v, w = actions[:, 0], actions[:, 1]
    th1 = th + w * dt
    small = np.abs(w) < 1e-6
    w_safe = np.where(small, 1.0, w)
    nx = np.where(small, x + v * dt * np.cos(th + w * dt / 2), x + v / w_safe * (np.sin(th1) - np.sin(th)))
    ny = np.where(small, y + v * dt * np.sin(th + w * dt / 2), y - v / w_safe * (np.cos(th1) - np.cos(th)))
    return np.stack([nx, ny, (th1 + np.pi) % (2 * np.pi) - np.pi], axis=1)


class RayCaster:
    """Casts the 10 front-arc rays of N robots: ``cast(poses (N, 3)) -> (N, 10)`` true ranges (m), unclipped below.

    ``backend="pybullet"`` uses one ``rayTestBatch`` call on its own DIRECT client holding the static
    world; ``backend="numpy"`` computes the same distances exactly (`world.cast_rays`). Origins inside a
    box read 0 in both.
    """

    def __init__(self, world: World, backend: str = "pybullet") -> None:
        if backend not in ("pybullet", "numpy"):
            raise DataError(f"ray backend must be 'pybullet' or 'numpy', got {backend!r}")
        self.world, self.backend = world, backend
        self.client: int | None = None
        if backend == "pybullet":
            self.client = connect_direct()
            world.add_to(self.client)

    def cast(self, poses: np.ndarray, inside: np.ndarray | None = None) -> np.ndarray:
        """(N, 10) ranges for poses (N, 3); ``inside`` (N,) bool marks origins known to lie inside a box."""
        n = len(poses)
        angles = poses[:, 2:3] + RAY_ANGLES[None, :]  # (N, 10) world frame
        if self.backend == "numpy":
            return cast_rays(self.world, poses[:, :2], angles, RANGE_MAX)
        p = _pybullet()
        frm = np.empty((n * N_RAYS, 3))
        frm[:, 0] = np.repeat(poses[:, 0], N_RAYS)
        frm[:, 1] = np.repeat(poses[:, 1], N_RAYS)
        frm[:, 2] = LIDAR_HEIGHT
        to = frm.copy()
        to[:, 0] += RANGE_MAX * np.cos(angles).ravel()
        to[:, 1] += RANGE_MAX * np.sin(angles).ravel()
        fractions = np.empty(n * N_RAYS)
        chunk = 1000  # pybullet's limit is 16383 rays per call; its cost per ray grows with the batch beyond ~1000
        for i in range(0, n * N_RAYS, chunk):
            hits = p.rayTestBatch(frm[i : i + chunk].tolist(), to[i : i + chunk].tolist(), physicsClientId=self.client)
            fractions[i : i + chunk] = [h[2] for h in hits]
        ranges = fractions.reshape(n, N_RAYS) * RANGE_MAX
        if inside is not None and inside.any():
            ranges[inside] = 0.0  # Bullet ignores a box that contains the ray origin
        return ranges

    def close(self) -> None:
        if self.client is not None:
            p = _pybullet()
            try:
                p.disconnect(self.client)
            except Exception:  # already disconnected
                pass
            self.client = None


class BatchNav:
    """N independent kinematic robots on one world, stepped together (no auto-reset).

    ``reset(starts (N, 3), goals (N, 2)) -> obs (N, 14)``; ``reset_some(idx, starts, goals)``
    resets a subset; ``step(actions (N, 2)) -> (obs (N, 14), reward (N,), terminated (N,),
    truncated (N,), info)`` with info arrays ``collision, contact, min_range, goal_reached, cost``
    (N,) and ``pose`` (N, 3). Actions are clipped to the action box. With
    ``terminate_on_contact=False`` a move that would make contact is refused (the robot stays put)
    and ``contact`` is still reported. Noise comes from ``self.rng`` (``numpy.random.default_rng(seed)``).
    """

    def __init__(
        self,
        world: World,
        n_envs: int,
        *,
        noise_std: float = 0.0,
        dt: float = DT,
        max_steps: int = MAX_STEPS,
        goal_tol: float = GOAL_TOL,
        terminate_on_contact: bool = True,
        rays: str = "pybullet",
        seed: int = 0,
    ) -> None:
        if n_envs < 1:
            raise DataError(f"n_envs must be >= 1, got {n_envs}")
        if noise_std < 0 or dt <= 0 or max_steps < 1 or goal_tol <= 0:
            raise DataError(
                f"need noise_std >= 0, dt > 0, max_steps >= 1, goal_tol > 0; got {noise_std}, {dt}, {max_steps}, {goal_tol}"
            )
        self.world, self.n = world, int(n_envs)
        self.noise_std, self.dt, self.max_steps, self.goal_tol = float(noise_std), float(dt), int(max_steps), float(goal_tol)
        self.terminate_on_contact = terminate_on_contact
        self.caster = RayCaster(world, rays)
        self.rng = np.random.default_rng(seed)
        self.poses = np.zeros((self.n, 3))
        self.goals = np.zeros((self.n, 2))
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.true_ranges = np.full((self.n, N_RAYS), RANGE_MAX)
        self.contact = np.zeros(self.n, dtype=bool)

    # -------------------------------------------------------------- sensing
    def _sense(self, idx: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
        """-> (true ranges (k, 10), contact (k,)) at ``self.poses[idx]``."""
        poses = self.poses[idx]
        clearance = box_distances(self.world, poses[:, :2]).min(axis=1)
        ranges = self.caster.cast(poses, inside=clearance < 0)
        return ranges, clearance < ROBOT_RADIUS

    def _observe(self, idx: np.ndarray | slice) -> np.ndarray:
        readings = self.true_ranges[idx]
        if self.noise_std > 0:
            readings = readings + self.rng.normal(0.0, self.noise_std, size=readings.shape)
        return observation(self.poses[idx], self.goals[idx], np.clip(readings, RANGE_MIN, RANGE_MAX))

    # -------------------------------------------------------------- API
    def reset(self, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Place all N robots: starts (N, 3) poses, goals (N, 2). -> (N, 14) observations."""
        return self.reset_some(np.arange(self.n), starts, goals)

    def reset_some(self, idx: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Reset robots ``idx`` (k,) to starts (k, 3) and goals (k, 2). -> (k, 14) observations of those robots."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        starts = np.asarray(starts, dtype=float)
        goals = np.asarray(goals, dtype=float)
        if starts.shape != (len(idx), 3) or goals.shape != (len(idx), 2):
            k = len(idx)
            raise ShapeError(f"reset of {k} robots needs starts ({k}, 3) and goals ({k}, 2); got {starts.shape}, {goals.shape}")
        self.poses[idx] = starts
        self.goals[idx] = goals
        self.steps[idx] = 0
        self.true_ranges[idx], self.contact[idx] = self._sense(idx)
        return self._observe(idx)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Advance every robot by one control period. actions (N, 2) = (v, w)."""
        actions = np.asarray(actions, dtype=float)
        if actions.shape != (self.n, ACT_DIM):
            raise ShapeError(f"actions must have shape ({self.n}, {ACT_DIM}), got {actions.shape}")
        if not np.isfinite(actions).all():
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=1)).tolist()
            raise DataError(f"actions must be finite; those of robots {bad} are not")
        act = np.stack([np.clip(actions[:, 0], 0.0, V_MAX), np.clip(actions[:, 1], -W_MAX, W_MAX)], axis=1)
        d_before = np.hypot(*(self.goals - self.poses[:, :2]).T)
        old = self.poses.copy()
        self.poses = unicycle_step(self.poses, act, self.dt)
        ranges, contact = self._sense(slice(None))
        if not self.terminate_on_contact and contact.any():
            self.poses[contact] = old[contact]  # the move is refused: the robot stops at the obstacle
            ranges[contact], _ = self._sense(np.flatnonzero(contact))
        self.true_ranges, self.contact = ranges, contact
        self.steps += 1
        obs = self._observe(slice(None))
        d_after = np.hypot(*(self.goals - self.poses[:, :2]).T)
        reached = d_after < self.goal_tol
        collision = ranges.min(axis=1) < COLLISION_RANGE
        reward = (d_before - d_after) + 10.0 * reached - 10.0 * contact
        terminated = reached | (contact & self.terminate_on_contact)
        truncated = (self.steps >= self.max_steps) & ~terminated
        info = {
            "collision": collision,
            "contact": contact.copy(),  # a copy: reset_some overwrites self.contact in place
            "min_range": ranges.min(axis=1),
            "goal_reached": reached,
            "cost": collision.astype(float),
            "pose": self.poses.copy(),
        }
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self.caster.close()

    def __enter__(self) -> BatchNav:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError:  # pragma: no cover - navigation/__init__.py reports the missing extra
    gym = None  # type: ignore[assignment]


if gym is not None:

    def _spaces() -> tuple[Any, Any]:
        """(observation space Box(14,), action space Box([0, -W_MAX], [V_MAX, W_MAX])), float32."""
        low = np.array([-_GOAL_SPAN, -_GOAL_SPAN, 0.0, -np.pi] + [RANGE_MIN] * N_RAYS, dtype=np.float32)
        high = np.array([_GOAL_SPAN, _GOAL_SPAN, _GOAL_SPAN, np.pi] + [RANGE_MAX] * N_RAYS, dtype=np.float32)
        act_low, act_high = np.array([0.0, -W_MAX], dtype=np.float32), np.array([V_MAX, W_MAX], dtype=np.float32)
        return spaces.Box(low=low, high=high, dtype=np.float32), spaces.Box(low=act_low, high=act_high, dtype=np.float32)

    class NavEnv(gym.Env):  # type: ignore[misc]
        """Gymnasium environment ``sarpdsl/HospitalNav-v0``: one robot, observation (14,), action (v, w).

        ``reset(seed=..., options={"start": (x, y, theta), "goal": (x, y)})``; without options the start
        and goal are drawn from the world's start and goal sets (jittered) with the env's seeded RNG,
        which also draws the sensor noise. ``dynamics="kinematic"`` (default, exact unicycle) or
        ``"pybullet"`` (a 1 kg cylinder velocity-driven through pybullet's contact solver at 240 Hz).
        """

        metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium declares it an instance attribute

        def __init__(
            self,
            world_seed: int = 0,
            noise_std: float = 0.0,
            dt: float = DT,
            max_steps: int = MAX_STEPS,
            dynamics: str = "kinematic",
            goal_tol: float = GOAL_TOL,
            terminate_on_contact: bool = True,
            world: World | None = None,
            rays: str = "pybullet",
        ) -> None:
            if dynamics not in ("kinematic", "pybullet"):
                raise DataError(f"dynamics must be 'kinematic' or 'pybullet', got {dynamics!r}")
            self.world = world if world is not None else build_world(world_seed)
            self.dynamics = dynamics
            self.core = BatchNav(
                self.world,
                1,
                noise_std=noise_std,
                dt=dt,
                max_steps=max_steps,
                goal_tol=goal_tol,
                terminate_on_contact=terminate_on_contact,
                rays=rays,
            )
            self.observation_space, self.action_space = _spaces()
            self._sim: _PybulletRobot | None = None
            if dynamics == "pybullet":
                self._sim = _PybulletRobot(self.world, dt)

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
            super().reset(seed=seed)
            self.core.rng = self.np_random
            options = options or {}
            task = self.world.sample_tasks(1, int(self.np_random.integers(2**31)))  # drawn always: same RNG stream
            start = np.asarray(options.get("start", task["starts"][0]), dtype=float)
            goal = np.asarray(options.get("goal", task["goals"][0]), dtype=float)
            if start.shape != (3,) or goal.shape != (2,):
                raise ShapeError(f"options start must have shape (3,) and goal (2,), got {start.shape} and {goal.shape}")
            obs = self.core.reset(start[None, :], goal[None, :])
            if self._sim is not None:
                self._sim.place(start)
            return obs[0], self._info(None)

        def _info(self, info: dict[str, np.ndarray] | None) -> dict[str, Any]:
            core = self.core
            ranges = core.true_ranges[0]
            return {
                "collision": bool(ranges.min() < COLLISION_RANGE),
                "contact": bool(core.contact[0]),
                "min_range": float(ranges.min()),
                "pose": core.poses[0].copy(),
                "goal_reached": bool(np.hypot(*(core.goals[0] - core.poses[0, :2])) < core.goal_tol),
                "cost": float(ranges.min() < COLLISION_RANGE),
            }

        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            a = np.asarray(action, dtype=float).reshape(-1)
            if a.shape != (ACT_DIM,):
                raise ShapeError(f"action must have shape ({ACT_DIM},), got {np.asarray(action).shape}")
            if self._sim is None:
                obs, reward, term, trunc, _ = self.core.step(a[None, :])
                return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), self._info(None)
            return self._step_pybullet(a)

        def _step_pybullet(self, a: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            assert self._sim is not None  # internal invariant, not user input
            core = self.core
            act = np.array([np.clip(a[0], 0.0, V_MAX), np.clip(a[1], -W_MAX, W_MAX)])
            d_before = float(np.hypot(*(core.goals[0] - core.poses[0, :2])))
            touched = self._sim.drive(act)
            core.poses[0] = self._sim.pose()
            core.true_ranges, contact = core._sense(slice(None))
            core.contact = contact | touched
            core.steps += 1
            obs = core._observe(slice(None))[0]
            info = self._info(None)
            d_after = float(obs[2])
            reward = (d_before - d_after) + 10.0 * info["goal_reached"] - 10.0 * info["contact"]
            terminated = info["goal_reached"] or (info["contact"] and core.terminate_on_contact)
            truncated = bool(core.steps[0] >= core.max_steps) and not terminated
            return obs, float(reward), bool(terminated), truncated, info

        def close(self) -> None:
            self.core.close()
            if self._sim is not None:
                self._sim.close()
                self._sim = None

    class NavVecEnv(gym.vector.VectorEnv):  # type: ignore[misc]
        """``num_envs`` robots as one gymnasium vector env (``gym.make_vec("sarpdsl/HospitalNav-v0", num_envs=N)``).

        Built on `BatchNav` (one ``rayTestBatch`` per step for all robots), kinematic dynamics only.
        Autoreset mode SAME_STEP: a sub-env whose episode ends is reset within the same ``step`` call to
        a new task drawn from the start and goal sets; the returned observation is the new episode's
        first one, ``info["final_obs"]`` (N, 14) holds the last observation of the finished episode where
        ``info["_final_obs"]`` (N,) is True. Other info keys are arrays over sub-envs (`BatchNav.step`).
        ``reset(seed=...)`` seeds the task draws and the sensor noise.
        """

        metadata = {"render_modes": [], "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}  # noqa: RUF012

        def __init__(
            self,
            num_envs: int = 8,
            world_seed: int = 0,
            noise_std: float = 0.0,
            dt: float = DT,
            max_steps: int = MAX_STEPS,
            goal_tol: float = GOAL_TOL,
            terminate_on_contact: bool = True,
            world: World | None = None,
            rays: str = "pybullet",
        ) -> None:
            self.world = world if world is not None else build_world(world_seed)
            self.num_envs = int(num_envs)
            self.core = BatchNav(
                self.world,
                self.num_envs,
                noise_std=noise_std,
                dt=dt,
                max_steps=max_steps,
                goal_tol=goal_tol,
                terminate_on_contact=terminate_on_contact,
                rays=rays,
            )
            self.single_observation_space, self.single_action_space = _spaces()
            self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)

        def _draw(self, n: int) -> tuple[np.ndarray, np.ndarray]:
            task = self.world.sample_tasks(n, int(self.np_random.integers(2**31)))
            return task["starts"], task["goals"]

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
            """Reset every robot; ``options={"starts": (N, 3), "goals": (N, 2)}`` places them, else tasks are drawn."""
            if seed is not None:
                self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
            self.core.rng = self.np_random
            options = options or {}
            starts, goals = self._draw(self.num_envs)
            starts = np.asarray(options.get("starts", starts), dtype=float)
            goals = np.asarray(options.get("goals", goals), dtype=float)
            return self.core.reset(starts, goals), {}

        def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
            obs, reward, term, trunc, info = self.core.step(np.asarray(actions, dtype=float).reshape(self.num_envs, ACT_DIM))
            done = term | trunc
            info = dict(info)
            info["final_obs"] = np.where(done[:, None], obs, 0.0).astype(np.float32)
            info["_final_obs"] = done.copy()
            if done.any():
                idx = np.flatnonzero(done)
                starts, goals = self._draw(len(idx))
                obs = obs.copy()
                obs[idx] = self.core.reset_some(idx, starts, goals)
            return obs, reward.astype(np.float64), term, trunc, info

        def close_extras(self, **kwargs: Any) -> None:
            self.core.close()

else:  # pragma: no cover

    class NavEnv:  # type: ignore[no-redef]
        def __init__(self, *args: object, **kwargs: object) -> None:
            raise DataError("the navigation environment needs gymnasium: pip install 'sarpdsl[nav]'")


_Z = 0.1  # the cylinder's centre height (m): it spans [0.005, 0.195], below every box top


class _PybulletRobot:
    """A cylinder of the robot's radius, velocity-driven through pybullet's contact solver (no gravity)."""

    HZ = 240

    def __init__(self, world: World, dt: float) -> None:
        p = _pybullet()
        self.p = p
        self.client = connect_direct()
        p.setGravity(0, 0, 0, physicsClientId=self.client)
        p.setTimeStep(1.0 / self.HZ, physicsClientId=self.client)
        self.static = set(world.add_to(self.client))
        shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=ROBOT_RADIUS, height=0.19, physicsClientId=self.client)
        self.body = p.createMultiBody(1.0, shape, basePosition=[0, 0, _Z], physicsClientId=self.client)
        self.substeps = max(1, round(dt * self.HZ))

    def place(self, pose: np.ndarray) -> None:
        p = self.p
        q = p.getQuaternionFromEuler([0, 0, float(pose[2])])
        p.resetBasePositionAndOrientation(self.body, [float(pose[0]), float(pose[1]), _Z], q, physicsClientId=self.client)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def pose(self) -> np.ndarray:
        pos, q = self.p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return np.array([pos[0], pos[1], self.p.getEulerFromQuaternion(q)[2]])

    def drive(self, act: np.ndarray) -> bool:
        """Hold (v, w) for one control period; -> True if the solver reported contact with a box."""
        p, touched = self.p, False
        for _ in range(self.substeps):
            x, y, th = self.pose()
            upright = p.getQuaternionFromEuler([0, 0, th])  # no roll or pitch, fixed height
            p.resetBasePositionAndOrientation(self.body, [x, y, _Z], upright, physicsClientId=self.client)
            p.resetBaseVelocity(
                self.body, [act[0] * math.cos(th), act[0] * math.sin(th), 0.0], [0.0, 0.0, act[1]], physicsClientId=self.client
            )
            p.stepSimulation(physicsClientId=self.client)
            touched = touched or bool(p.getContactPoints(bodyA=self.body, physicsClientId=self.client))
        return touched

    def close(self) -> None:
        try:
            self.p.disconnect(self.client)
        except Exception:  # already disconnected
            pass
