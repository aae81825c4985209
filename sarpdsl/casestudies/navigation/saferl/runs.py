"""Training the safe-RL baselines on stable-baselines3 and evaluating them like the SARP rows.

Methods (row names say what they are):

* ``ppo_lagrangian`` ("PPO-Lagrangian"): SB3 PPO on the cost-penalised reward, the multiplier
  updated after every rollout by `lagrangian.make_lagrange_callback` (not CPO);
* ``ddpg_sl`` / ``td3_sl`` ("DDPG+SL" / "TD3+SL"): SB3 DDPG / TD3 whose actions pass through the
  safety layer (`safety_layer.SafetyLayer`, fitted offline on the wander data) before they reach the
  environment: the layer is part of the environment the agent learns in, and of the evaluated policy.

Every run trains from scratch (no BC warm start), seeded by its seed (SB3 ``seed``, task draws and
sensor noise), in the CMDP of `cmdp.SafeNavVecEnv` on the training world, and is evaluated at two
budgets: after ``budget_h`` simulated hours of interaction (the 3 h SARP spent on data), and when its
training goal-reaching over the last ``success_window`` episodes first reaches ``success_target``
(98 %) or at ``cap_h`` simulated hours, whichever comes first. Evaluation is
`pipeline.evaluate_policy` on the same test tasks, noise and step limit as the SARP rows.
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.navigation.env import DT
from sarpdsl.casestudies.navigation.saferl.cmdp import REWARDS, SafeNavVecEnv
from sarpdsl.casestudies.navigation.saferl.lagrangian import CostPenaltyVecEnv, make_lagrange_callback
from sarpdsl.casestudies.navigation.saferl.safety_layer import SafetyLayer, fit_safety_layer
from sarpdsl.errors import DataError

__all__ = ["METHODS", "METHOD_TITLES", "PAPER_ROWS", "SafeRLConfig", "QUICK_CONFIG", "BENCH_CONFIG",
           "DEMO_CONFIG", "PolicyModule", "SafetyLayerVecEnv", "fit_layer_on_wander", "train_and_evaluate",
           "run_baselines", "summarise"]

METHODS = ("ppo_lagrangian", "ddpg_sl", "td3_sl")
METHOD_TITLES = {"ppo_lagrangian": "PPO-Lagrangian", "ddpg_sl": "DDPG+SL", "td3_sl": "TD3+SL"}
# what the paper's Table I reports for its safe-RL rows (CPO, DDPG+SL): the text gives the extra
# simulated time they need to reach 98 % GR; per-row numbers are not restated here
PAPER_ROWS = {"CPO": "needs 18-30 extra simulated hours to reach 98 % GR (paper)",
              "DDPG+SL": "needs 18-30 extra simulated hours to reach 98 % GR (paper)"}


@dataclass(frozen=True)
class SafeRLConfig:
    """Sizes and hyperparameters of the baseline runs (all recorded in the results)."""

    budget_h: float = 3.0  # simulated hours of interaction: the SARP data budget
    cap_h: float = 5.0  # stop here if training GR has not reached success_target
    success_target: float = 0.98
    success_window: int = 100  # finished training episodes the training GR is taken over
    n_envs: int = 16  # PPO's parallel robots
    off_n_envs: int = 16  # DDPG / TD3's parallel robots (one gradient step per vector step: fewer robots, more updates)
    max_steps: int = 600  # same episode limit as the evaluation
    noise_std: float = 0.01  # range noise, as in the evaluation
    # PPO-Lagrangian
    ppo_n_steps: int = 256  # per env: rollouts of n_envs * ppo_n_steps steps
    ppo_batch: int = 256
    ppo_epochs: int = 5
    ppo_lr: float = 3e-4
    cost_limit: float = 5.0  # expected cost (steps with a ray below 0.3 m) per episode
    lam_lr: float = 0.01
    # DDPG / TD3 + safety layer
    off_lr: float = 1e-3
    off_batch: int = 128
    off_net: tuple[int, int] = (128, 128)
    off_learning_starts: int = 4000
    off_gradient_steps: int = 1  # gradient steps per vector step (off_n_envs env steps); CPU-bound: the cap
    off_noise: float = 0.2  # Gaussian exploration noise in the actor's [-1, 1] units
    buffer_size: int = 300_000
    gamma: float = 0.99
    sl_margin: float = 0.05  # m: the safety layer keeps the predicted min ray this far above 0.3 m
    sl_epochs: int = 30
    progress_every_h: float = 0.5

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["off_net"] = list(self.off_net)
        return d


BENCH_CONFIG = SafeRLConfig()
DEMO_CONFIG = replace(BENCH_CONFIG, budget_h=0.25, cap_h=0.5, success_window=50)  # `sarp demo navigation --baselines`
QUICK_CONFIG = replace(BENCH_CONFIG, budget_h=0.02, cap_h=0.03, n_envs=4, off_n_envs=4, success_window=10, ppo_n_steps=64,
                       ppo_batch=64, ppo_epochs=1, off_learning_starts=200, off_gradient_steps=1, sl_epochs=2,
                       buffer_size=10_000, max_steps=150)


def _progress(msg: str, enabled: bool) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# the safety layer inside the environment, and the evaluated policy


class SafetyLayerVecEnv:
    """Wraps `SafeNavVecEnv`: every action is projected by the safety layer on the latest observation
    before the robots move. ``projected`` counts the actions the layer changed."""

    def __new__(cls, venv: SafeNavVecEnv, layer: SafetyLayer) -> Any:
        from stable_baselines3.common.vec_env import VecEnvWrapper

        class _SL(VecEnvWrapper):  # type: ignore[misc]
            def __init__(self) -> None:
                super().__init__(venv)
                self.layer = layer
                self.projected = 0
                self.steps = 0
                self._obs: Any = np.zeros((venv.num_envs, 14), dtype=np.float32)

            def reset(self) -> Any:
                self._obs = self.venv.reset()
                return self._obs

            def step_async(self, actions: np.ndarray) -> None:
                a = np.asarray(actions, dtype=np.float64)
                safe = self.layer.project_numpy(self._obs, a)
                self.projected += int(np.any(np.abs(safe - a) > 1e-9, axis=1).sum())
                self.steps += len(a)
                self.venv.step_async(safe)

            def step_wait(self) -> Any:
                obs, rew, done, infos = self.venv.step_wait()
                self._obs = obs
                return obs, rew, done, infos

        return _SL()


class PolicyModule(nn.Module):
    """A trained SB3 policy as ``forward(states (N, 14)) -> actions (N, 2)`` in env units (v m/s, w rad/s),
    deterministic, followed by the safety layer when given (what `pipeline.evaluate_policy` runs).
    ``squashed``: the policy acts in [-1, 1]^2 (clipped, then mapped onto [low, high])."""

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, sb3_policy: Any, low: np.ndarray, high: np.ndarray, squashed: bool,
                 layer: SafetyLayer | None = None) -> None:
        super().__init__()
        self.sb3_policy = sb3_policy
        self.layer = layer
        self.squashed = squashed
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        x = states.float()
        a = self.sb3_policy._predict(x, deterministic=True).float()
        if self.squashed:  # DDPG / TD3 actors (tanh) and PPO on unit actions act in [-1, 1]
            a = self.low + 0.5 * (a.clamp(-1.0, 1.0) + 1.0) * (self.high - self.low)
        if self.layer is not None:
            a = self.layer(x, a)
        return a


# --------------------------------------------------------------------------------------------
# training


def fit_layer_on_wander(states: np.ndarray, actions: np.ndarray, min_ray_next: np.ndarray, sim_seconds: float,
                        cfg: SafeRLConfig, seed: int) -> tuple[SafetyLayer, dict[str, Any]]:
    """The safety layer fitted on wander transitions: states (N, 14), actions (N, 2), the true min ray after
    each step (N,) (`collect_wander`'s ``extra["min_range_next"]``), seeded.
    -> (layer, fit info incl. the wander data's simulated hours as ``pretrain_sim_h``)."""
    layer, info = fit_safety_layer(states, actions, min_ray_next, seed=seed, epochs=cfg.sl_epochs, margin=cfg.sl_margin)
    info["pretrain_sim_h"] = float(sim_seconds) / 3600.0
    return layer, info


def run_baselines(world: Any, tasks: dict[str, np.ndarray], nav_settings: Any, eval_seed: int, wander: dict[str, Any],
                  cfg: SafeRLConfig, seeds: tuple[int, ...], methods: tuple[str, ...] = ("ppo_lagrangian", "ddpg_sl"),
                  rewards: tuple[str, ...] = REWARDS, progress: bool = True) -> dict[str, Any]:
    """Every (method, reward, seed) run of `train_and_evaluate`; ``wander``: {states, actions, min_ray_next,
    sim_seconds} for the safety layer. -> {"runs": rows, "table": `summarise`, "safety_layer": fit info, "config"}."""
    layer = layer_info = None
    if any(m != "ppo_lagrangian" for m in methods):
        layer, layer_info = fit_layer_on_wander(wander["states"], wander["actions"], wander["min_ray_next"],
                                                wander["sim_seconds"], cfg, seeds[0])
    rows: list[dict[str, Any]] = []
    for seed in seeds:
        for m in methods:
            for r in rewards:
                rows += train_and_evaluate(m, r, seed, world=world, tasks=tasks, nav_settings=nav_settings,
                                           eval_seed=eval_seed, cfg=cfg, layer=layer, layer_info=layer_info,
                                           progress=progress)
    return {"runs": rows, "table": summarise(rows), "safety_layer": layer_info, "config": cfg.to_json(),
            "seeds": list(seeds), "warm_start": "none (from scratch)"}


class _Tracker:
    """Training-side bookkeeping as an SB3 callback: training GR over the last episodes, episode costs,
    simulated hours; stops learning at ``stop_at_h`` or, if ``stop_on_target``, when the training GR
    reaches the target over a full window."""

    def __new__(cls, venv: SafeNavVecEnv, cfg: SafeRLConfig, progress: bool, label: str) -> Any:
        from stable_baselines3.common.callbacks import BaseCallback

        class _T(BaseCallback):  # type: ignore[misc]
            def __init__(self) -> None:
                super().__init__()
                self.success: deque[bool] = deque(maxlen=cfg.success_window)
                self.costs: deque[float] = deque(maxlen=cfg.success_window)
                self.episodes = 0
                self.stop_at_h = float("inf")
                self.stop_on_target = False
                self.target_reached_h: float | None = None
                self.next_report = cfg.progress_every_h
                self.t0 = time.perf_counter()

            def train_gr(self) -> float | None:
                return 100.0 * float(np.mean(self.success)) if self.success else None

            def _on_step(self) -> bool:
                for info in self.locals["infos"]:
                    if "episode" in info:
                        self.episodes += 1
                        self.success.append(bool(info["is_success"]))
                        self.costs.append(float(info["episode"]["c"]))
                full = len(self.success) >= cfg.success_window
                if self.target_reached_h is None and full and np.mean(self.success) >= cfg.success_target:
                    self.target_reached_h = venv.sim_hours
                h = venv.sim_hours
                if h >= self.next_report:
                    self.next_report += cfg.progress_every_h
                    gr = self.train_gr()
                    _progress(f"  [{label}] {h:.2f} sim h, {self.episodes} episodes, training GR "
                              f"{'-' if gr is None else f'{gr:.0f}'}% (last {len(self.success)}), mean episode cost "
                              f"{np.mean(self.costs) if self.costs else float('nan'):.1f}, "
                              f"{time.perf_counter() - self.t0:.0f} s wall", progress)
                if h >= self.stop_at_h:
                    return False
                return not (self.stop_on_target and self.target_reached_h is not None)

        return _T()


def _make_model(method: str, venv: Any, cfg: SafeRLConfig, seed: int) -> Any:
    from stable_baselines3 import DDPG, PPO, TD3
    from stable_baselines3.common.noise import NormalActionNoise, VectorizedActionNoise

    if method == "ppo_lagrangian":
        return PPO("MlpPolicy", venv, n_steps=cfg.ppo_n_steps, batch_size=cfg.ppo_batch, n_epochs=cfg.ppo_epochs,
                   learning_rate=cfg.ppo_lr, gamma=cfg.gamma, seed=seed, device="cpu", verbose=0)
    noise = VectorizedActionNoise(NormalActionNoise(np.zeros(2), cfg.off_noise * np.ones(2)), venv.num_envs)
    algo = DDPG if method == "ddpg_sl" else TD3
    return algo("MlpPolicy", venv, learning_rate=cfg.off_lr, buffer_size=cfg.buffer_size,
                learning_starts=cfg.off_learning_starts, batch_size=cfg.off_batch, gamma=cfg.gamma, train_freq=1,
                gradient_steps=cfg.off_gradient_steps, action_noise=noise,
                policy_kwargs={"net_arch": list(cfg.off_net)}, seed=seed, device="cpu", verbose=0)


def train_and_evaluate(method: str, reward: str, seed: int, *, world: Any, tasks: dict[str, np.ndarray],
                       nav_settings: Any, eval_seed: int, cfg: SafeRLConfig, layer: SafetyLayer | None = None,
                       layer_info: dict[str, Any] | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Train one baseline (method, reward variant, seed) and evaluate it at both budgets.

    -> two result rows (``budget`` = ``"budget"`` after cfg.budget_h sim h, ``"to_target"`` when the
    training GR first reaches the target or at cfg.cap_h), each with GR, E, ST_h (interaction hours +
    the safety layer's pre-training data), training GR, wall and CPU seconds.
    """
    from sarpdsl.casestudies.navigation.pipeline import evaluate_policy

    if method not in METHODS:
        raise DataError(f"unknown baseline {method!r}; expected one of {', '.join(METHODS)}")
    if reward not in REWARDS:
        raise DataError(f"unknown reward variant {reward!r}; expected one of {', '.join(REWARDS)}")
    if method != "ppo_lagrangian" and layer is None:
        raise DataError(f"{method} needs a fitted safety layer")
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    label = f"{METHOD_TITLES[method]} {reward} seed {seed}"
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    n_envs = cfg.n_envs if method == "ppo_lagrangian" else cfg.off_n_envs
    # PPO acts in [-1, 1]^2 (unit_actions; its Gaussian is clipped to the box, as SB3 advises); DDPG / TD3
    # rescale their tanh actors themselves
    base = SafeNavVecEnv(world, n_envs, reward=reward, noise_std=cfg.noise_std, max_steps=cfg.max_steps, seed=seed,
                         unit_actions=method == "ppo_lagrangian")
    lagr: CostPenaltyVecEnv | None = None
    callbacks: list[Any] = []
    if method == "ppo_lagrangian":
        lagr = CostPenaltyVecEnv(base)
        venv: Any = lagr
        lag_cb = make_lagrange_callback(lagr, cfg.cost_limit, cfg.lam_lr)
        callbacks.append(lag_cb)
    else:
        assert layer is not None  # checked above
        venv = SafetyLayerVecEnv(base, layer)
    tracker = _Tracker(base, cfg, progress, label)
    callbacks.insert(0, tracker)
    model = _make_model(method, venv, cfg, seed)
    low, high = base.env_low, base.env_high
    squashed = method != "ppo_lagrangian"
    pretrain_h = float(layer_info["pretrain_sim_h"]) if (layer_info and squashed) else 0.0
    rows: list[dict[str, Any]] = []

    def evaluate(budget: str) -> None:
        module = PolicyModule(model.policy, low, high, True, layer if squashed else None)
        module.eval()
        rl_h = base.sim_hours
        row, _arrays = evaluate_policy(world, module, tasks, nav_settings, rl_h + pretrain_h, seed=eval_seed)
        keep = ("GR", "E", "ST_h", "n_trajectories", "n_samples", "contact_pct", "ended_in_contact_pct", "timeout_pct",
                "mean_steps", "v_max", "pct_samples_v_gt_0.9")
        out = {k: row[k] for k in keep}
        out.update({
            "method": method, "title": METHOD_TITLES[method], "reward": reward, "seed": seed, "budget": budget,
            "budget_h": cfg.budget_h, "cap_h": cfg.cap_h,
            "rl_sim_h": rl_h, "pretrain_sim_h": pretrain_h, "env_steps": int(base.steps_taken),
            "train_episodes": tracker.episodes, "train_GR_last_window": tracker.train_gr(),
            "train_mean_episode_cost_last_window": float(np.mean(tracker.costs)) if tracker.costs else None,
            "target_reached_at_h": tracker.target_reached_h,
            "wall_s": time.perf_counter() - t_wall, "cpu_s": time.process_time() - t_cpu,
            "load_avg": list(os.getloadavg()),
        })
        if lagr is not None:
            out["lambda"] = lagr.lam
            out["lambda_history_tail"] = [list(h) for h in lag_cb.history[-5:]]
        else:
            out["safety_layer_projected_pct"] = 100.0 * venv.projected / max(venv.steps, 1)
        rows.append(out)
        _progress(f"[{label}] {budget}: {rl_h:.2f} sim h, test GR {out['GR']:.1f}% E {out['E']:.2f}% "
                  f"(training GR {'-' if out['train_GR_last_window'] is None else round(out['train_GR_last_window'])}%)",
                  progress)

    try:
        steps_per_h = 3600.0 / DT
        tracker.stop_at_h = cfg.budget_h
        model.learn(total_timesteps=int(cfg.cap_h * steps_per_h) + n_envs * cfg.ppo_n_steps, callback=callbacks,
                    reset_num_timesteps=True)
        evaluate("budget")
        if tracker.target_reached_h is None and cfg.cap_h > cfg.budget_h:
            tracker.stop_at_h, tracker.stop_on_target = cfg.cap_h, True
            model.learn(total_timesteps=int((cfg.cap_h - base.sim_hours) * steps_per_h) + n_envs * cfg.ppo_n_steps,
                        callback=callbacks, reset_num_timesteps=False)
            evaluate("to_target")
        else:
            why = ("training GR reached the target within the budget" if tracker.target_reached_h is not None
                   else f"cap_h = budget_h = {cfg.cap_h} h: not trained further (CPU limit)")
            rows.append(dict(rows[-1], budget="to_target", note=why))
    finally:
        base.close()
    for r in rows:
        r["stopped_by"] = "target" if r.get("target_reached_at_h") is not None else "cap"
    return rows


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over seeds of GR, E, ST_h, rl_sim_h, train GR, wall and CPU s per method, reward, budget."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(f"{r['method']}/{r['reward']}/{r['budget']}", []).append(r)
    out: dict[str, Any] = {}
    for key, rs in sorted(groups.items()):
        agg: dict[str, Any] = {"method": rs[0]["method"], "title": rs[0]["title"], "reward": rs[0]["reward"],
                               "budget": rs[0]["budget"], "seeds": [r["seed"] for r in rs], "n_seeds": len(rs)}
        for k in ("GR", "E", "ST_h", "rl_sim_h", "train_GR_last_window", "wall_s", "cpu_s"):
            vals = [float(r[k]) for r in rs if r.get(k) is not None]
            agg[k] = float(np.mean(vals)) if vals else None
            agg[f"{k}_std"] = float(np.std(vals)) if len(vals) > 1 else None
        agg["target_reached"] = sum(r.get("target_reached_at_h") is not None for r in rs)
        agg["cap_h"], agg["budget_h"] = rs[0].get("cap_h"), rs[0].get("budget_h")
        out[key] = agg
    return out
