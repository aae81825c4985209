"""Closed-loop replay of a recorded walk with a policy commanding a PD-tracked ankle."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from sarpdsl.casestudies.prosthesis.data import H, Observation, Q, Walk, check_observation, state_channels

__all__ = ["PDGains", "closed_loop_replay"]

@dataclass(frozen=True)
class PDGains:
    """Discrete PD ankle tracking, one update per data row (time step):

    ``omega <- omega + kp * (target - theta) - kd * omega``; ``theta <- theta + omega``.

    The defaults (kp = 0.4, kd = 0.9) put both closed-loop poles on the real axis at 0.5 and
    0.2: a step in the target is tracked without overshoot, halving the error every step.
    """

    kp: float = 0.4
    kd: float = 0.9


def _pd_track(theta: float, omega: float, targets: np.ndarray, gains: PDGains) -> np.ndarray:
    """Track ``targets`` (Q,) from (theta, omega); -> the angles reached after each step (Q,)."""
    out = np.empty(targets.shape[0], dtype=np.float64)
    for k, a in enumerate(targets):
        omega = omega + gains.kp * (float(a) - theta) - gains.kd * omega
        theta = theta + omega
        out[k] = theta
    return out


@torch.no_grad()
def closed_loop_replay(
    policy: nn.Module,
    predictor: nn.Module,
    walk: Walk,
    observation: Observation = "full",
    *,
    gains: PDGains | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    """Replay a recorded walk in closed loop with the policy commanding the ankle.

    At each step t (starting once 10 rows of history exist):
      1. the policy sees the current state (10 x C history) and plans 30 ankle angles;
      2. the ankle is a PD-tracked joint (`PDGains`) driven by the plan's *first* angle;
      3. the predictor gets (state, executed ankle over the next 30 steps if the PD loop kept
         tracking the plan) and predicts the next 30 steps of limbs and forces;
      4. the next state row takes the *recorded* limb channels (the human's thigh and shank move
         as recorded) and the *predicted* forces of the first predicted step (in full
         observation the forces are fed back into the policy's state).
    Returns arrays over the replayed steps (``states`` (n_steps, 10*C): what the policy saw;
    ankle command, executed ankle, one-step predicted forces, horizon-maximum predicted force,
    plan rate) and a summary with
    ``max_predicted_force`` (over every 30-step prediction), ``max_rolled_force`` (one-step
    predictions fed back), ``max_action_rate`` (|Δ executed ankle| per step),
    ``max_plan_rate`` (largest |Δ| inside any 30-step plan), and the share of steps whose
    prediction reaches 50 or whose plan exceeds 5 deg/step.
    """
    g = gains if gains is not None else PDGains()
    observation = check_observation(observation)
    c = state_channels(observation)
    rows = walk.channels.astype(np.float64).copy()  # forces get overwritten by predictions
    n_steps = walk.rows - H if steps is None else min(steps, walk.rows - H)
    theta = float(walk.ankle[H - 1])
    omega = float(walk.ankle[H - 1] - walk.ankle[H - 2])
    states = np.empty((n_steps, H * c), dtype=np.float32)
    cmd = np.empty(n_steps)
    executed = np.empty(n_steps)
    rolled_force = np.empty((n_steps, 4))
    horizon_max_force = np.empty(n_steps)
    plan_rate = np.empty(n_steps)
    for k in range(n_steps):
        t = H + k  # the row about to happen
        state = rows[t - H : t, :c].reshape(1, H * c).astype(np.float32)
        states[k] = state[0]
        plan = policy(torch.from_numpy(state)).numpy()[0].astype(np.float64)
        plan_rate[k] = float(np.abs(np.diff(plan)).max())
        ankle_future = _pd_track(theta, omega, plan, g)
        x = np.concatenate([state[0], ankle_future.astype(np.float32)])[None, :]
        z = predictor(torch.from_numpy(x)).numpy()[0].reshape(Q, 8)
        horizon_max_force[k] = float(z[:, 4:].max())
        rolled_force[k] = z[0, 4:]
        # advance one step: only the first PD update is executed
        omega = omega + g.kp * (plan[0] - theta) - g.kd * omega
        theta = theta + omega  # == ankle_future[0]
        cmd[k] = plan[0]
        executed[k] = theta
        if t < walk.rows:
            rows[t, 4:] = rolled_force[k]
    prev = np.concatenate([[float(walk.ankle[H - 1])], executed[:-1]])
    rate = np.abs(executed - prev)
    summary = {
        "steps": int(n_steps),
        "gains": asdict(g),
        "max_predicted_force": float(horizon_max_force.max()),
        "max_rolled_force": float(rolled_force.max()),
        "max_action_rate": float(rate.max()),
        "max_plan_rate": float(plan_rate.max()),
        "pct_steps_force_ge_50": 100.0 * float(np.mean(horizon_max_force >= 50.0)),
        "pct_steps_plan_rate_gt_5": 100.0 * float(np.mean(plan_rate > 5.0)),
        "pct_steps_rate_gt_5": 100.0 * float(np.mean(rate > 5.0)),
        "ankle_tracking_rmse_vs_recorded": float(np.sqrt(np.mean((executed - walk.ankle[H : H + n_steps]) ** 2))),
    }
    return {
        "summary": summary,
        "states": states,
        "ankle_command": cmd,
        "ankle_executed": executed,
        "rolled_force": rolled_force,
        "horizon_max_force": horizon_max_force,
        "plan_rate": plan_rate,
        "action_rate": rate,
    }


