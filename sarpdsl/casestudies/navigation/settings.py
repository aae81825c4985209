"""The navigation demo's recipe: data sizes, model training, repair options per method, evaluation.

Kept apart from `sarpdsl.casestudies.navigation.pipeline` so that the recipe can be tuned on its
own. Every value here is written into the report's ``config`` block.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from sarpdsl.casestudies.navigation.models import FitConfig

__all__ = ["METHODS", "TRAIN_TASK_SEED", "METHOD_TITLES", "PAPER_TABLE", "MethodSettings", "NavSettings", "DEFAULT", "QUICK",
           "settings_for"]

# Table I rows, in report order; the last two are extras: the paper's recipe (expert states only),
# and the Lagrangian row inside the repair-certify counterexample loop.
METHODS = ("original", "sarp_penalty", "sarp_lagrangian", "sarp_lagrangian_speed", "sarp_lagrangian_expert_only",
           "sarp_lagrangian_loop")
TRAIN_TASK_SEED = 50_000  # training tasks for on-policy repair states use seed TRAIN_TASK_SEED + seed
METHOD_TITLES = {
    "original": "Original (BC)",
    "sarp_penalty": "SARP_penalty (collision)",
    "sarp_lagrangian": "SARP_Lagrangian (collision)",
    "sarp_lagrangian_speed": "SARP_Lagrangian (collision + v <= 0.9 m/s)",
    "sarp_lagrangian_expert_only": "SARP_Lagrangian (collision), expert states only",
    "sarp_lagrangian_loop": "SARP_Lagrangian (collision) in the counterexample loop",
}
# The paper's Table I (GR, E in %); it has no multi-constraint row.
PAPER_TABLE: dict[str, dict[str, float]] = {
    "original": {"GR": 68.7, "E": 74.4},
    "sarp_penalty": {"GR": 89.8, "E": 92.7},
    "sarp_lagrangian": {"GR": 98.1, "E": 97.8},
}


@dataclass(frozen=True)
class MethodSettings:
    """How one repaired row is produced.

    ``spec``: file name in ``specs/``; ``method``: `sarpdsl.repairing.sarp.repair`'s method
    (``penalty`` keeps λ = 0, ``sarp`` is the augmented Lagrangian); ``repair``: further keyword
    options of `repair` (mu0, eta, beta, margin, augment, ...); ``augment_eps``: half-widths of the
    PGD / random augmentation box, (ray m, goal entries) (only used when ``repair["augment"]`` is set);
    ``loop_rounds``: rounds of `repair_until_certified` (1 = plain repair, no counterexamples added);
    ``repair_set``: ``"expert"`` (the expert states only, the paper's recipe), ``"expert+onpolicy"``
    (plus the states the original policy visits on training tasks, see `NavSettings.onpolicy_tasks`)
    or ``"onpolicy"`` (those visited states alone: the DART expert's states include where its
    injected noise drove it, which the policy never visits; see docs/navigation.md);
    ``drop_infeasible``: leave out repair states where no action of an 11 x 21 grid of the action box
    has p_collision <= the spec's threshold (`pipeline.feasible_states`): no repair can satisfy the
    constraint there, and keeping them teaches the policy to stop (see docs/navigation.md, "Why the
    repaired robot stalled").
    """

    spec: str
    method: str
    repair: dict[str, Any]
    augment_eps: tuple[float, float] = (0.0, 0.0)
    loop_rounds: int = 1
    repair_set: str = "onpolicy"  # chosen on eval seed 1000, seeds 0-2, against "expert+onpolicy" (docs)
    drop_infeasible: bool = True

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["augment_eps"] = list(self.augment_eps)
        return d


# The paper's starting point: mu0 = 5, eta = 0.001, beta = 1.5; larger minibatches, fewer epochs per
# outer iteration and fewer outer iterations than the spec defaults (128, 10, 30) keep a repair to
# about 10 CPU seconds (the machine this was built on was shared by ~20 jobs).
_PAPER = {"mu0": 5.0, "eta": 0.001, "beta": 1.5}
# margin 0.02: train on p_collision <= 0.08 (chosen on eval seed 1000, seed 0, among margins 0, 0.02, 0.05;
# docs/navigation.md, "Why the repaired robot stalled")
_REPAIR = {**_PAPER, "batch": 512, "epochs": 2, "outer_iterations": 15, "margin": 0.02}


@dataclass(frozen=True)
class NavSettings:
    """Everything the demo does, with its sizes (defaults: the full demo)."""

    # data (item 2 of issue 11): expert 2 starts x 6 goals x n_traj; wander hours of simulated time
    expert_traj: int = 5
    # the expert's noise (`collect_expert`): Gaussian action noise (m/s, rad/s) on what the robot executes;
    # expert_record "clean" records the expert's noise-free action at the visited state (DART-style),
    # "executed" the noisy one; route_mode "shared" draws one route-noise field (route_sigma) per data set
    # chosen on eval seed 1000, seeds 0-2, BC policy only (benchmarks/nav_tuning_p12.py; docs/navigation.md)
    expert_noise_v: float = 0.35
    expert_noise_w: float = 1.2
    expert_record: str = "clean"
    route_sigma: float = 1.5
    route_mode: str = "shared"
    wander_hours: float = 3.0
    # collision label: a ray below the collision distance within k control steps (k = 1: at t+1)
    label_k: int = 5
    # "within_k": a ray below 0.3 m at any of the next k steps the data's own actions took (depends on the
    # collector's later actions too); "hold_k": would *holding* the commanded action for k steps bring a
    # ray below 0.3 m or contact (a counterfactual kinematic rollout: depends on (s, a) alone)
    label_kind: str = "within_k"
    # models
    # BC: input noise 0.2 (normalised units) and weight decay 1e-4 give fewer stuck (timed-out) runs
    # than plain MSE but more contacts; chosen on eval seed 1000 (seed 0, world 0) among 4 BC variants
    policy_fit: FitConfig = field(default_factory=lambda: FitConfig(hidden=(256, 256), max_epochs=300, patience=25,
                                                                    weight_decay=1e-4, input_noise=0.2))
    predictor_fit: FitConfig = field(default_factory=lambda: FitConfig(hidden=(128,), max_epochs=30, patience=6,
                                                                       batch=1024, lr=3e-3))
    # repair: threshold on p_collision is in the spec (collision <= 0.1)
    methods: dict[str, MethodSettings] = field(default_factory=lambda: {
        "sarp_penalty": MethodSettings("nav_collision.sarp", "penalty", dict(_REPAIR)),
        "sarp_lagrangian": MethodSettings("nav_collision.sarp", "sarp", dict(_REPAIR)),
        "sarp_lagrangian_speed": MethodSettings("nav_collision_speed.sarp", "sarp", dict(_REPAIR)),
        "sarp_lagrangian_expert_only": MethodSettings("nav_collision.sarp", "sarp", dict(_REPAIR), repair_set="expert"),
        "sarp_lagrangian_loop": MethodSettings("nav_collision.sarp", "sarp", dict(_REPAIR), loop_rounds=2),
    })
    # on-policy repair states: the original policy's closed-loop states on this many training tasks,
    # drawn from the start and goal sets with seed TRAIN_TASK_SEED + seed (never an evaluation seed)
    onpolicy_tasks: int = 100
    # evaluation (item 5): test trajectories drawn from the start / goal sets with the eval seed
    n_test: int = 200
    max_steps: int = 600  # 60 s of simulated time at 10 Hz
    eval_noise_std: float = 0.01  # m, Gaussian noise on the ranges the policy sees
    # certification (item 6): ± noise boxes around test states and larger scan boxes
    certify_states: int = 50
    noise_eps_ray: float = 0.03  # 3 x eval_noise_std
    scan_eps_ray: float = 0.15
    goal_eps: float = 0.01
    certify_time: float = 10.0  # wall-clock seconds per certify call (bounds, falsification, splitting)
    # the accuracy sweep lives in benchmarks/bench_nav_accuracy.py
    quick: bool = False

    def expert_options(self) -> dict[str, Any]:
        """`collect_expert` keyword options of this recipe."""
        return {"noise_v": self.expert_noise_v, "noise_w": self.expert_noise_w, "route_sigma": self.route_sigma,
                "route_mode": self.route_mode, "record": self.expert_record}

    def to_json(self) -> dict[str, Any]:
        return {
            "expert_traj": self.expert_traj,
            "expert": self.expert_options(),
            "wander_hours": self.wander_hours,
            "label_k": self.label_k,
            "label_kind": self.label_kind,
            "policy_fit": self.policy_fit.to_json(),
            "predictor_fit": self.predictor_fit.to_json(),
            "methods": {k: v.to_json() for k, v in self.methods.items()},
            "onpolicy_tasks": self.onpolicy_tasks,
            "train_task_seed": f"{TRAIN_TASK_SEED} + seed",
            "n_test": self.n_test,
            "max_steps": self.max_steps,
            "eval_noise_std": self.eval_noise_std,
            "certify_states": self.certify_states,
            "noise_eps_ray": self.noise_eps_ray,
            "scan_eps_ray": self.scan_eps_ray,
            "goal_eps": self.goal_eps,
            "certify_time": self.certify_time,
            "quick": self.quick,
        }


DEFAULT = NavSettings()


def _quick() -> NavSettings:
    base = NavSettings()
    q_methods = {k: replace(v, repair={**v.repair, "outer_iterations": 3, "epochs": 2}, loop_rounds=min(v.loop_rounds, 2))
                 for k, v in base.methods.items()}
    return replace(
        base,
        expert_traj=1,
        wander_hours=0.05,
        policy_fit=replace(base.policy_fit, max_epochs=15, patience=5),
        predictor_fit=replace(base.predictor_fit, max_epochs=8, patience=3),
        methods=q_methods,
        n_test=8,
        onpolicy_tasks=4,
        max_steps=150,
        certify_states=3,
        certify_time=1.0,
        quick=True,
    )


QUICK = _quick()


def settings_for(quick: bool) -> NavSettings:
    """The demo's settings: `QUICK` (CI scale, numbers not representative) or `DEFAULT`."""
    return QUICK if quick else DEFAULT
