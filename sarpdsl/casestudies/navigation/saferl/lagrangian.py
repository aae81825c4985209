"""PPO-Lagrangian's pieces: the multiplier's dual-ascent update and the cost-penalised reward.

The agent maximises ``(r - λ c) / (1 + λ)`` per step (the penalised reward, scaled so that its
size stays comparable as λ grows); after every rollout the multiplier follows the episode cost J_c
of the episodes that ended in it: ``λ <- max(0, λ + lr (J_c - limit))``. It is a Lagrangian PPO,
not CPO (no trust region, no linearised cost constraint in the policy step).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sarpdsl.errors import DataError

__all__ = ["update_multiplier", "CostPenaltyVecEnv", "make_lagrange_callback"]


def update_multiplier(lam: float, episode_cost: float, limit: float, lr: float) -> float:
    """One dual-ascent step: max(0, lam + lr * (episode_cost - limit))."""
    if lr <= 0:
        raise DataError(f"the multiplier's learning rate must be > 0, got {lr}")
    return max(0.0, float(lam) + float(lr) * (float(episode_cost) - float(limit)))


try:
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecEnvWrapper
except ImportError:  # pragma: no cover
    BaseCallback = object  # type: ignore[assignment,misc]
    VecEnvWrapper = object  # type: ignore[assignment,misc]


class CostPenaltyVecEnv(VecEnvWrapper):  # type: ignore[misc,valid-type]
    """Replaces the reward by ``(r - λ c) / (1 + λ)`` (c = ``infos[i]["cost"]``) and collects the cost of
    every finished episode (``pop_episode_costs``)."""

    def __init__(self, venv: Any, lam: float = 0.0) -> None:
        super().__init__(venv)
        self.lam = float(lam)
        self._costs: list[float] = []

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rew, done, infos = self.venv.step_wait()
        cost = np.array([i["cost"] for i in infos], dtype=np.float64)
        for i in infos:
            if "episode" in i:
                self._costs.append(float(i["episode"]["c"]))
        return obs, ((rew - self.lam * cost) / (1.0 + self.lam)).astype(np.float32), done, infos

    def pop_episode_costs(self) -> list[float]:
        out, self._costs = self._costs, []
        return out


def make_lagrange_callback(wrapper: CostPenaltyVecEnv, limit: float, lr: float) -> Any:
    """An SB3 callback that updates ``wrapper.lam`` after every rollout from the episodes that ended in it
    (no episode ended: λ unchanged); ``history`` lists (timesteps, J_c, λ)."""

    class LagrangeCallback(BaseCallback):  # type: ignore[misc,valid-type]
        def __init__(self) -> None:
            super().__init__()
            self.history: list[tuple[int, float, float]] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            costs = wrapper.pop_episode_costs()
            if costs:
                jc = float(np.mean(costs))
                wrapper.lam = update_multiplier(wrapper.lam, jc, limit, lr)
                self.history.append((int(self.num_timesteps), jc, wrapper.lam))

    return LagrangeCallback()
