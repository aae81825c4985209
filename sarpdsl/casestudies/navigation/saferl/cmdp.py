"""The constrained-MDP view of the navigation environment (same simulator, starts, goals, noise).

Per step, for every robot:

* reward, ``"sparse"``: +10 when the goal is reached (d_g < 0.3 m), else 0; ``"dense"``: the
  progress toward the goal (m, d_g before - d_g after) + 10 on reaching it;
* cost: 1 if some true (noise-free) ray reads below ``COLLISION_RANGE`` = 0.3 m after the step,
  else 0 (the paper's collision, the E metric);
* constraint value (``info["constraint"]``): ``COLLISION_RANGE - min true ray`` after the step
  (m; > 0 means in collision), the continuous signal the safety layer models;
* termination: the goal is reached, or ``POST_CONTACT_STEPS`` = 10 steps after the first contact
  with the geometry (as in the paper; a move into a box is refused, the robot stays put);
  truncation after ``max_steps``.

`CMDPBatch` steps N robots (no autoreset) on `BatchNav`; `SafeNavEnv` is its gymnasium env (N = 1)
and `SafeNavVecEnv` its stable-baselines3 vector env (N robots, autoreset, Monitor-style
``info["episode"]``). ``info["is_success"]`` at an episode's end is the evaluation's goal-reaching:
the goal reached without any contact in the episode.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sarpdsl.casestudies.navigation.env import (
    ACT_DIM,
    COLLISION_RANGE,
    DT,
    N_RAYS,
    OBS_DIM,
    BatchNav,
)
from sarpdsl.casestudies.navigation.world import World
from sarpdsl.errors import DataError, ShapeError

__all__ = ["POST_CONTACT_STEPS", "REWARDS", "GOAL_BONUS", "CMDPBatch", "SafeNavEnv", "SafeNavVecEnv",
           "observed_constraint"]

POST_CONTACT_STEPS = 10  # an episode ends this many steps after its first contact (the paper's rule)
REWARDS = ("sparse", "dense")
GOAL_BONUS = 10.0
_RAYS = slice(4, 4 + N_RAYS)


def observed_constraint(obs: np.ndarray) -> np.ndarray:
    """(N,) constraint value COLLISION_RANGE - min observed ray of states (N, 14): what a policy can see."""
    return COLLISION_RANGE - np.asarray(obs)[:, _RAYS].min(axis=1)


class CMDPBatch:
    """N robots of the CMDP on one world (no autoreset).

    ``reset(starts (N, 3), goals (N, 2)) -> obs (N, 14)``, ``reset_some(idx, starts, goals)``,
    ``step(actions (N, 2)) -> (obs (N, 14), reward (N,), cost (N,), terminated (N,), truncated (N,),
    info)``; info arrays (N,): ``constraint``, ``collision``, ``contact``, ``goal_reached``,
    ``is_success`` (reached without contact in the episode), ``contacted`` (some contact so far).
    """

    def __init__(self, world: World, n_envs: int, *, reward: str = "dense", noise_std: float = 0.01,
                 max_steps: int = 600, rays: str = "pybullet", seed: int = 0) -> None:
        if reward not in REWARDS:
            raise DataError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
        self.reward_kind = reward
        self.core = BatchNav(world, n_envs, noise_std=noise_std, max_steps=max_steps, terminate_on_contact=False,
                             rays=rays, seed=seed)
        self.n = self.core.n
        self.since_contact = np.full(self.n, -1, dtype=np.int64)  # steps since the first contact, -1: none yet
        self.goal_dist = np.zeros(self.n)

    def _goal_dist(self) -> np.ndarray:
        """(N,) float64 goal distance (the observation's d_g, which carries no sensor noise, in float32)."""
        return np.hypot(*(self.core.goals - self.core.poses[:, :2]).T)

    def reset(self, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return self.reset_some(np.arange(self.n), starts, goals)

    def reset_some(self, idx: np.ndarray, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        obs = self.core.reset_some(idx, starts, goals)
        self.since_contact[idx] = -1
        self.goal_dist[idx] = self._goal_dist()[idx]
        return obs

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                 dict[str, np.ndarray]]:
        obs, _r, reached, trunc, info = self.core.step(actions)  # terminate_on_contact=False: terminated = reached
        contact = info["contact"]
        first = contact & (self.since_contact < 0)
        self.since_contact[self.since_contact >= 0] += 1
        self.since_contact[first] = 0
        after_contact = self.since_contact >= POST_CONTACT_STEPS
        terminated = reached | after_contact
        truncated = trunc & ~terminated
        d = self._goal_dist()
        bonus = GOAL_BONUS * reached
        reward = bonus + (self.goal_dist - d) if self.reward_kind == "dense" else bonus.astype(np.float64)
        self.goal_dist = d
        cost = info["collision"].astype(np.float64)
        out = {
            "constraint": COLLISION_RANGE - info["min_range"],
            "collision": info["collision"],
            "contact": contact,
            "goal_reached": reached,
            "contacted": self.since_contact >= 0,
            "is_success": reached & (self.since_contact < 0),
        }
        return obs, reward, cost, terminated, truncated, out

    def close(self) -> None:
        self.core.close()


def _draw_tasks(world: World, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    t = world.sample_tasks(n, int(rng.integers(2**31)))
    return t["starts"], t["goals"]


try:
    import gymnasium as gym
except ImportError:  # pragma: no cover - the navigation package reports the missing extra
    gym = None  # type: ignore[assignment]


def _spaces() -> tuple[Any, Any]:
    from sarpdsl.casestudies.navigation.env import _spaces as env_spaces

    return env_spaces()


if gym is not None:

    class SafeNavEnv(gym.Env):  # type: ignore[misc]
        """The CMDP as a gymnasium env (one robot): ``step`` returns the reward; ``info["cost"]`` and
        ``info["constraint"]`` carry the cost and the constraint value. Tasks are drawn from the start
        and goal sets with the env's seeded RNG unless ``options={"start": (3,), "goal": (2,)}``."""

        metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium declares it an instance attribute

        def __init__(self, world: World | None = None, world_seed: int = 0, reward: str = "dense",
                     noise_std: float = 0.01, max_steps: int = 600, rays: str = "pybullet") -> None:
            from sarpdsl.casestudies.navigation.world import build_world

            self.world = world if world is not None else build_world(world_seed)
            self.cmdp = CMDPBatch(self.world, 1, reward=reward, noise_std=noise_std, max_steps=max_steps, rays=rays)
            self.observation_space, self.action_space = _spaces()

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
            super().reset(seed=seed)
            self.cmdp.core.rng = self.np_random
            starts, goals = _draw_tasks(self.world, self.np_random, 1)
            options = options or {}
            start = np.asarray(options.get("start", starts[0]), dtype=float)
            goal = np.asarray(options.get("goal", goals[0]), dtype=float)
            if start.shape != (3,) or goal.shape != (2,):
                raise ShapeError(f"options start must have shape (3,) and goal (2,), got {start.shape} and {goal.shape}")
            obs = self.cmdp.reset(start[None], goal[None])
            return obs[0], {"cost": 0.0, "constraint": float(observed_constraint(obs)[0])}

        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            a = np.asarray(action, dtype=float).reshape(-1)
            if a.shape != (ACT_DIM,):
                raise ShapeError(f"action must have shape ({ACT_DIM},), got {np.asarray(action).shape}")
            obs, rew, cost, term, trunc, info = self.cmdp.step(a[None])
            out = {k: (bool(v[0]) if v.dtype == bool else float(v[0])) for k, v in info.items()}
            out["cost"] = float(cost[0])
            return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), out

        def close(self) -> None:
            self.cmdp.close()

else:  # pragma: no cover

    class SafeNavEnv:  # type: ignore[no-redef]
        def __init__(self, *args: object, **kwargs: object) -> None:
            raise DataError("the safe-RL navigation env needs gymnasium: pip install 'sarpdsl[saferl]'")


try:
    from stable_baselines3.common.vec_env import VecEnv as _SB3VecEnv
except ImportError:  # pragma: no cover
    _SB3VecEnv = object  # type: ignore[assignment,misc]


class SafeNavVecEnv(_SB3VecEnv):  # type: ignore[misc,valid-type]
    """The CMDP as a stable-baselines3 ``VecEnv``: N robots in one `CMDPBatch`, autoreset to a new task
    drawn from the start and goal sets (``numpy.random.default_rng(seed)``).

    Per robot and step, ``infos[i]`` holds ``cost``, ``constraint``, ``collision``, ``contact``; at an
    episode's end also ``terminal_observation`` (14,), ``TimeLimit.truncated``, ``is_success`` and the
    Monitor-style ``episode`` = {r: return, l: length, t: 0.0, c: episode cost}. ``steps_taken``
    counts every robot's steps (simulated time = steps_taken * DT). ``last_obs`` (N, 14) is the latest
    observation (the safety layer reads it). ``unit_actions``: the action space is [-1, 1]^2, mapped
    affinely onto [0, V_MAX] x [-W_MAX, W_MAX] (so a zero-mean Gaussian policy starts at v = V_MAX / 2).
    """

    def __init__(self, world: World, n_envs: int, *, reward: str = "dense", noise_std: float = 0.01,
                 max_steps: int = 600, seed: int = 0, rays: str = "pybullet", unit_actions: bool = False) -> None:
        if _SB3VecEnv is object:
            raise DataError("the safe-RL baselines need stable-baselines3: pip install 'sarpdsl[saferl]'")
        self.world = world
        self.cmdp = CMDPBatch(world, n_envs, reward=reward, noise_std=noise_std, max_steps=max_steps, rays=rays,
                              seed=seed)
        self.task_rng = np.random.default_rng(seed)
        obs_space, act_space = _spaces()
        self.env_low, self.env_high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
        self.unit_actions = unit_actions
        if unit_actions:  # the agent acts in [-1, 1]^2, mapped affinely onto the action box (SB3's advice for PPO)
            act_space = type(act_space)(low=-1.0, high=1.0, shape=(ACT_DIM,), dtype=np.float32)
        super().__init__(n_envs, obs_space, act_space)
        self._actions = np.zeros((n_envs, ACT_DIM))
        self.ep_return = np.zeros(n_envs)
        self.ep_cost = np.zeros(n_envs)
        self.ep_len = np.zeros(n_envs, dtype=np.int64)
        self.steps_taken = 0
        self.last_obs = np.zeros((n_envs, OBS_DIM), dtype=np.float32)

    @property
    def sim_hours(self) -> float:
        return self.steps_taken * DT / 3600.0

    def reset(self) -> np.ndarray:
        starts, goals = _draw_tasks(self.world, self.task_rng, self.num_envs)
        self.last_obs = self.cmdp.reset(starts, goals)
        self.ep_return[:], self.ep_cost[:], self.ep_len[:] = 0.0, 0.0, 0
        return self.last_obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        a = np.asarray(actions, dtype=float).reshape(self.num_envs, ACT_DIM)
        if self.unit_actions:
            a = self.env_low + 0.5 * (np.clip(a, -1.0, 1.0) + 1.0) * (self.env_high - self.env_low)
        self._actions = a

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        obs, rew, cost, term, trunc, info = self.cmdp.step(self._actions)
        self.steps_taken += self.num_envs
        self.ep_return += rew
        self.ep_cost += cost
        self.ep_len += 1
        done = term | trunc
        infos: list[dict[str, Any]] = [
            {"cost": float(cost[i]), "constraint": float(info["constraint"][i]), "collision": bool(info["collision"][i]),
             "contact": bool(info["contact"][i])} for i in range(self.num_envs)]
        if done.any():
            idx = np.flatnonzero(done)
            obs = obs.copy()
            for i in idx:
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(trunc[i])
                infos[i]["is_success"] = bool(info["is_success"][i])
                infos[i]["episode"] = {"r": float(self.ep_return[i]), "l": int(self.ep_len[i]), "t": 0.0,
                                       "c": float(self.ep_cost[i])}
            starts, goals = _draw_tasks(self.world, self.task_rng, len(idx))
            obs[idx] = self.cmdp.reset_some(idx, starts, goals)
            self.ep_return[idx], self.ep_cost[idx], self.ep_len[idx] = 0.0, 0.0, 0
        self.last_obs = obs
        return obs.copy(), rew.astype(np.float32), done, infos

    def close(self) -> None:
        self.cmdp.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))

