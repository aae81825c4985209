"""Safe-RL baselines next to SARP in navigation (issue 13): the paper's Table I comparison.

* `cmdp`: the constrained-MDP view of the navigation env (`CMDPBatch`, the gymnasium env
  `SafeNavEnv`, the stable-baselines3 vector env `SafeNavVecEnv`): sparse or dense reward, cost 1
  per step with a ray below 0.3 m, the constraint value 0.3 m - min ray, episodes that end 10 steps
  after a contact;
* `safety_layer`: Dalal et al.'s (2018) safety layer: a linear model g(s)·a of the constraint's
  change, fitted offline on the wander data, and the closed-form projection of each action;
* `lagrangian`: PPO-Lagrangian's multiplier update and the cost-penalised reward;
* `runs`: training (PPO-Lagrangian, DDPG+SL / TD3+SL on stable-baselines3) and evaluation on the
  same test tasks and metrics as the SARP rows (`pipeline.evaluate_policy`).

Needs the ``saferl`` extra (stable-baselines3, plus the ``nav`` extra).
"""

from __future__ import annotations

__all__: list[str] = []
