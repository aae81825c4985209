"""The navigation environment (issue 11 part 1): gymnasium conformance, determinism, ray geometry by hand,
collision vs contact, the expert, a naive policy, wander labels, bad input."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from sarpdsl.casestudies.navigation import ENV_ID  # noqa: E402
from sarpdsl.casestudies.navigation.dataset import Dataset  # noqa: E402
from sarpdsl.casestudies.navigation.env import (  # noqa: E402
    COLLISION_RANGE,
    RANGE_MAX,
    RAY_ANGLES,
    ROBOT_RADIUS,
    BatchNav,
    NavEnv,
    NavVecEnv,
    RayCaster,
    observation,
    unicycle_step,
)
from sarpdsl.casestudies.navigation.expert import (  # noqa: E402
    PLAN_STRIDE,
    collect_expert,
    plan_path,
    rollout,
    route_noise_field,
)
from sarpdsl.casestudies.navigation.wander import _within_k, collect_wander, hold_collision  # noqa: E402
from sarpdsl.casestudies.navigation.world import Box, World, build_world, world_connected  # noqa: E402
from sarpdsl.errors import SarpError, ShapeError  # noqa: E402


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(0)


# ---------------------------------------------------------------------- a small hand-built world
# Robot at the origin facing +x. Rays r_1..r_10 at -90, -70, ..., +90 deg.
# * front box centre (2, 0), half (0.5, 1.0): face x = 1.5 -> rays at +-10 deg read 1.5/cos(10),
#   +-30 deg read 1.5/cos(30) (hit y = +-0.87, inside the face);
# * a box turned to yaw -70 deg, centre 2 m along the -70 deg ray, half (0.4, 0.6): its near face is
#   perpendicular to that ray at 1.6 m; the rays at -90 and -50 deg (20 deg off) hit the same face at
#   1.6/cos(20) (lateral offset 1.6 tan 20 = 0.58 < 0.6);
# * a wall along y = 1.2 (half thickness 0.1): face y = 1.1 -> rays at 50, 70, 90 deg read 1.1/sin(angle).
_YAW = math.radians(-70)
_HAND_BOXES = [
    Box("front", 2.0, 0.0, 0.5, 1.0),
    Box("turned", 2.0 * math.cos(_YAW), 2.0 * math.sin(_YAW), 0.4, 0.6, _YAW),
    Box("wall", 0.0, 1.2, 3.0, 0.1),
]
_c20, _c10, _c30 = math.cos(math.radians(20)), math.cos(math.radians(10)), math.cos(math.radians(30))
_HAND_RANGES = np.array(
    [1.6 / _c20, 1.6, 1.6 / _c20, 1.5 / _c30, 1.5 / _c10, 1.5 / _c10, 1.5 / _c30]
    + [1.1 / math.sin(math.radians(a)) for a in (50, 70, 90)]
)


def _hand_world(dx: float = 0.0, dy: float = 0.0, rot: float = 0.0) -> World:
    """The hand world moved rigidly by rotation ``rot`` about the origin, then (dx, dy)."""
    c, s = math.cos(rot), math.sin(rot)
    boxes = [Box(b.kind, c * b.x - s * b.y + dx, s * b.x + c * b.y + dy, b.hx, b.hy, b.yaw + rot) for b in _HAND_BOXES]
    return World(boxes, np.array([[dx, dy, rot]]), np.array([[dx + 5.0, dy]]))


@pytest.mark.parametrize("backend", ["pybullet", "numpy"])
@pytest.mark.parametrize("move", [(0.0, 0.0, 0.0), (5.0, 3.0, 0.7), (-2.0, 7.5, -2.4)])
def test_rays_match_hand_geometry(backend: str, move: tuple[float, float, float]) -> None:
    w = _hand_world(*move)
    caster = RayCaster(w, backend)
    try:
        got = caster.cast(np.array([[move[0], move[1], move[2]]]))[0]
    finally:
        caster.close()
    tol = 3e-3 if backend == "pybullet" else 1e-9  # Bullet's ray test works in single precision
    np.testing.assert_allclose(got, _HAND_RANGES, atol=tol)


def test_rays_cap_at_max_range_and_see_nothing_behind() -> None:
    w = World([Box("behind", -1.0, 0.0, 0.3, 0.3), Box("far", 5.0, 0.0, 0.5, 0.5)], np.zeros((1, 3)), np.zeros((1, 2)))
    for backend in ("pybullet", "numpy"):
        caster = RayCaster(w, backend)
        np.testing.assert_allclose(caster.cast(np.zeros((1, 3)))[0], RANGE_MAX, atol=1e-9)
        caster.close()


def test_pybullet_and_numpy_rays_agree_in_the_canonical_world(world: World) -> None:
    poses = world.random_free_poses(500, np.random.default_rng(3), min_clearance=0.12)
    a, b = RayCaster(world, "pybullet"), RayCaster(world, "numpy")
    diff = np.abs(a.cast(poses) - b.cast(poses))
    a.close()
    # rays that graze a box corner can differ; everything else agrees to Bullet's precision
    assert (diff < 5e-3).mean() > 0.995, f"max {diff.max():.4f}, share within 5 mm {(diff < 5e-3).mean():.4f}"


def test_observation_layout_by_hand() -> None:
    poses = np.array([[1.0, 1.0, math.pi / 2], [1.0, 1.0, math.pi / 2]])
    goals = np.array([[1.0, 3.0], [0.0, 1.0]])  # straight ahead 2 m; 1 m to the robot's left
    ranges = np.tile(np.arange(1, 11, dtype=float) / 4, (2, 1))
    obs = observation(poses, goals, ranges)
    assert obs.dtype == np.float32 and obs.shape == (2, 14)
    np.testing.assert_allclose(obs[0, :4], [2.0, 0.0, 2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[1, :4], [0.0, 1.0, 1.0, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(obs[:, 4:], ranges, atol=1e-6)
    assert RAY_ANGLES[0] == -math.pi / 2 and RAY_ANGLES[-1] == math.pi / 2  # r_1 right, r_10 left


# ---------------------------------------------------------------------- collision and contact


def _probe(w: World, pose: tuple[float, float, float]) -> dict[str, object]:
    env = NavEnv(world=w)
    try:
        _, info = env.reset(seed=0, options={"start": pose, "goal": (pose[0] + 3.0, pose[1] + 3.0)})
    finally:
        env.close()
    return info


def test_collision_is_a_short_front_ray_and_contact_is_disc_overlap() -> None:
    box = [Box("b", 0.0, 0.0, 0.5, 0.5)]
    w = World(box, np.zeros((1, 3)), np.zeros((1, 2)))
    near_front = _probe(w, (-0.5 - 0.25, 0.0, 0.0))  # face 0.25 m ahead: ray < 0.3, no overlap
    assert near_front["collision"] and not near_front["contact"]
    assert near_front["min_range"] == pytest.approx(0.25 / _c10, abs=3e-3)  # no ray at 0 deg: the +-10 deg rays
    clear_front = _probe(w, (-0.5 - 0.32, 0.0, 0.0))
    assert not clear_front["collision"] and not clear_front["contact"]
    behind_close = _probe(w, (-0.5 - 0.2, 0.0, math.pi))  # the box is 0.2 m behind: the front arc cannot see it
    assert not behind_close["collision"] and not behind_close["contact"]
    behind_touch = _probe(w, (-0.5 - 0.1, 0.0, math.pi))  # 0.1 m < radius 0.105: contact, but no ray sees it
    assert behind_touch["contact"] and not behind_touch["collision"]


def test_contact_is_exact_for_a_rotated_box_corner() -> None:
    w = World([Box("d", 0.0, 0.0, 0.5, 0.5, math.pi / 4)], np.zeros((1, 3)), np.zeros((1, 2)))
    corner = 0.5 * math.sqrt(2.0)  # the corner points along +y
    assert _probe(w, (0.0, corner + ROBOT_RADIUS - 0.001, 0.0))["contact"]
    assert not _probe(w, (0.0, corner + ROBOT_RADIUS + 0.001, 0.0))["contact"]
    assert not _probe(w, (0.3, corner + 0.3 - ROBOT_RADIUS, 0.0))["contact"]  # beside the corner, beyond the faces


@pytest.mark.parametrize("terminate", [True, False])
def test_driving_into_a_box_makes_contact(terminate: bool) -> None:
    w = World([Box("b", 2.0, 0.0, 0.5, 1.0)], np.zeros((1, 3)), np.zeros((1, 2)))
    env = NavEnv(world=w, terminate_on_contact=terminate)
    env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (4.0, 0.0)})
    infos = []
    for _ in range(30):
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        infos.append(info)
        if term or trunc:
            break
    env.close()
    first_collision = next(i for i, x in enumerate(infos) if x["collision"])
    first_contact = next(i for i, x in enumerate(infos) if x["contact"])
    assert first_collision < first_contact  # the 0.3 m ray test fires before the disc touches
    if terminate:
        assert term and len(infos) == first_contact + 1
    else:
        assert not term and len(infos) == 30
        assert infos[-1]["pose"][0] < 1.5 - ROBOT_RADIUS + 1e-9  # the refused moves keep the robot outside the box


# ---------------------------------------------------------------------- gymnasium conformance, seeding


def test_check_env_passes_and_id_is_registered() -> None:
    env = gym.make(ENV_ID)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        assert env.observation_space.shape == (14,) and env.action_space.shape == (2,)
        assert env.action_space.high[0] >= 1.0  # v <= 0.9 can bind
    finally:
        env.close()
    noisy = NavEnv(noise_std=0.05)
    check_env(noisy, skip_render_check=True)
    noisy.close()


def _trajectory(seed: int, noise_std: float, dynamics: str = "kinematic", steps: int = 25) -> np.ndarray:
    env = NavEnv(noise_std=noise_std, dynamics=dynamics)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    actions = np.random.default_rng(99).uniform([0.0, -2.0], [1.0, 2.0], size=(steps, 2)).astype(np.float32)
    for a in actions:
        obs, _, term, trunc, _ = env.step(a)
        out.append(obs)
        if term or trunc:
            break
    env.close()
    return np.array(out)


@pytest.mark.parametrize("dynamics", ["kinematic", "pybullet"])
def test_same_seed_same_trajectory(dynamics: str) -> None:
    a, b = _trajectory(7, 0.05, dynamics), _trajectory(7, 0.05, dynamics)
    np.testing.assert_array_equal(a, b)
    c = _trajectory(8, 0.05, dynamics)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_noise_changes_ranges_only_and_comes_from_the_seed() -> None:
    clean, noisy = _trajectory(3, 0.0, steps=5), _trajectory(3, 0.1, steps=5)
    n = min(len(clean), len(noisy))
    np.testing.assert_allclose(clean[:n, :4], noisy[:n, :4], atol=1e-6)
    assert np.abs(clean[:n, 4:] - noisy[:n, 4:]).max() > 0.01


def test_pybullet_dynamics_tracks_the_kinematic_model_in_free_space() -> None:
    w = World([Box("far", 50.0, 50.0, 0.5, 0.5)], np.zeros((1, 3)), np.zeros((1, 2)))
    poses = []
    for dyn in ("kinematic", "pybullet"):
        env = NavEnv(world=w, dynamics=dyn)
        env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (30.0, 0.0)})
        for _ in range(20):
            _, _, _, _, info = env.step(np.array([0.6, 0.8], dtype=np.float32))
        poses.append(info["pose"])
        env.close()
    np.testing.assert_allclose(poses[0][:2], poses[1][:2], atol=0.03)


def test_pybullet_dynamics_is_stopped_by_a_wall() -> None:
    w = World([Box("b", 1.0, 0.0, 0.2, 1.0)], np.zeros((1, 3)), np.zeros((1, 2)))
    env = NavEnv(world=w, dynamics="pybullet", terminate_on_contact=False)
    env.reset(seed=0, options={"start": (0.0, 0.0, 0.0), "goal": (3.0, 0.0)})
    contact = False
    for _ in range(20):
        _, _, _, _, info = env.step(np.array([0.8, 0.0], dtype=np.float32))
        contact |= info["contact"]
    env.close()
    # the solver lets the velocity-driven disc sink in by about 2 cm, never through the 0.4 m wall
    assert contact and 0.6 < info["pose"][0] < 0.8 - ROBOT_RADIUS + 0.03


def test_batch_matches_single_env(world: World) -> None:
    tasks = world.sample_tasks(4, seed=5)
    batch = BatchNav(world, 4)
    obs_b = [batch.reset(tasks["starts"], tasks["goals"])]
    acts = np.random.default_rng(1).uniform([0.0, -2.0], [1.0, 2.0], size=(10, 4, 2))
    for a in acts:
        obs_b.append(batch.step(a)[0])
    batch.close()
    for e in range(4):
        env = NavEnv(world=world)
        obs, _ = env.reset(seed=0, options={"start": tasks["starts"][e], "goal": tasks["goals"][e]})
        seq = [obs]
        for a in acts[:, e]:
            seq.append(env.step(a.astype(np.float32))[0])
        env.close()
        np.testing.assert_allclose(np.array(seq), np.array(obs_b)[:, e], atol=1e-5)


def _vec_run(seed: int, steps: int = 60) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    vec = gym.make_vec(ENV_ID, num_envs=6, noise_std=0.02)
    obs, _ = vec.reset(seed=seed)
    acts = np.random.default_rng(0).uniform([0.6, -2.0], [1.0, 2.0], size=(steps, 6, 2)).astype(np.float32)
    seq, infos = [obs], []
    for a in acts:
        obs, _, term, trunc, info = vec.step(a)
        assert vec.observation_space.contains(obs)
        seq.append(obs)
        infos.append({k: info[k] for k in ("final_obs", "_final_obs", "contact", "goal_reached")} | {"done": term | trunc})
    vec.close()
    return np.array(seq), infos


def test_vector_env_autoresets_in_the_same_step_and_is_seeded() -> None:
    vec = gym.make_vec(ENV_ID, num_envs=3)
    assert isinstance(vec, NavVecEnv) and vec.observation_space.shape == (3, 14) and vec.action_space.shape == (3, 2)
    vec.close()
    seq, infos = _vec_run(4)
    seq2, _ = _vec_run(4)
    np.testing.assert_array_equal(seq, seq2)
    ended = [(t, e) for t, x in enumerate(infos) for e in np.flatnonzero(x["done"])]
    assert ended, "fast random driving in the lobby must end some episodes (contact)"
    for t, e in ended:
        x = infos[t]
        assert x["_final_obs"][e] and x["contact"][e] | x["goal_reached"][e]
        # the returned observation starts a new episode: a start-set pose, 4..12 m from a goal-set goal
        assert not np.array_equal(seq[t + 1][e], x["final_obs"][e])
        assert 4.0 < seq[t + 1][e][2] < 12.0
    not_done = ~infos[0]["done"]
    assert not infos[0]["_final_obs"][not_done].any() and (infos[0]["final_obs"][not_done] == 0).all()


# ---------------------------------------------------------------------- world, expert, naive policy


def test_world_seeds_move_clutter_only() -> None:
    a, b, b2 = build_world(0), build_world(2), build_world(2)
    fixed = [x for x in a.boxes if x.kind in ("wall", "pillar", "desk")]
    assert fixed == [x for x in b.boxes if x.kind in ("wall", "pillar", "desk")]
    assert a.boxes != b.boxes and b.boxes == b2.boxes
    assert len(a.starts) == 2 and len(a.goals) == 6
    kinds = {x.kind for x in a.boxes}
    assert {"wall", "bed", "cart", "chair"} <= kinds


def test_sample_tasks_is_seeded_and_stays_free(world: World) -> None:
    t1, t2 = world.sample_tasks(200, seed=4), world.sample_tasks(200, seed=4)
    np.testing.assert_array_equal(t1["starts"], t2["starts"])
    assert not np.array_equal(t1["goals"], world.sample_tasks(200, seed=5)["goals"])
    assert set(t1["start_index"]) == {0, 1} and set(t1["goal_index"]) == set(range(6))
    assert world.clearance(t1["starts"][:, :2]).min() > 0.5 and world.clearance(t1["goals"]).min() > 0.5


def test_expert_reaches_every_goal_from_every_start(world: World) -> None:
    data = collect_expert(world, seed=0, n_traj=1)
    x = data.extra
    assert len(x["reached"]) == 12 and x["reached"].all(), np.c_[x["start_index"], x["goal_index"]][~x["reached"]]
    assert not x["collided"].any() and not x["contact"].any()
    assert data.states.shape == (len(data), 14) and data.actions.shape == (len(data), 2)
    assert data.sim_seconds == pytest.approx(len(data) * 0.1)
    assert (data.actions[:, 0] > 0.9).any()  # the speed limit of nav_speed.sarp binds on the demonstrations


def test_demo_recipe_expert_reaches_every_goal_and_records_clean_labels(world: World) -> None:
    """The demo's expert (its route field, its DART noise): without the noise it reaches every goal
    collision-free; with it the recorded labels are the expert's clean actions, not the executed ones."""
    from sarpdsl.casestudies.navigation.settings import DEFAULT

    opts = DEFAULT.expert_options()
    clean = collect_expert(world, seed=0, n_traj=1, **(opts | {"noise_v": 0.0, "noise_w": 0.0}))
    x = clean.extra
    assert x["reached"].all() and not x["collided"].any() and not x["contact"].any()
    np.testing.assert_array_equal(clean.actions, x["executed_actions"])
    noisy = collect_expert(world, seed=0, n_starts=1, n_goals=2, n_traj=1, **(opts | {"record": "clean"}))
    if opts["noise_v"] > 0 or opts["noise_w"] > 0:
        assert not np.allclose(noisy.actions, noisy.extra["executed_actions"])
    turn = noisy.actions[:, 0] == 0.0  # the expert's clean turn-on-the-spot: |w| = 0.8 W_MAX exactly
    assert np.allclose(np.abs(noisy.actions[turn, 1]), 1.6)
    with pytest.raises(SarpError, match="record"):
        collect_expert(world, seed=0, n_starts=1, n_goals=1, n_traj=1, record="noisy")


def test_expert_data_is_seeded(world: World) -> None:
    a, b = collect_expert(world, seed=1, n_starts=1, n_goals=2, n_traj=1), collect_expert(world, 1, 1, 2, 1)
    np.testing.assert_array_equal(a.states, b.states)
    c = collect_expert(world, seed=2, n_starts=1, n_goals=2, n_traj=1)
    assert a.states.shape != c.states.shape or not np.array_equal(a.states, c.states)


def test_planned_paths_keep_clear(world: World) -> None:
    for s in world.starts:
        for g in world.goals:
            path = plan_path(world, s[:2], g)
            assert world.clearance(path[1:-1]).min() >= 0.4 - 1e-9


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    return float(max(d.min(axis=0).max(), d.min(axis=1).max()))


def test_route_noise_varies_the_routes(world: World) -> None:
    """Demonstrations take different routes between the same start and goal (as a joystick operator would)."""
    shape = world.clearance_grid()[::PLAN_STRIDE, ::PLAN_STRIDE].shape
    rng = np.random.default_rng(0)
    start, goal = world.starts[0, :2], world.goals[1]
    plain = [plan_path(world, start, goal) for _ in range(2)]
    assert _hausdorff(*plain) == 0.0  # without a cost field the planner is deterministic
    noisy = [plan_path(world, start, goal, cost_field=route_noise_field(shape, rng, 1.5)) for _ in range(6)]
    assert max(_hausdorff(a, b) for a in noisy for b in noisy) > 1.0
    for p in noisy:
        assert world.clearance(p[1:-1]).min() >= 0.4 - 1e-9


def test_moved_clutter_keeps_the_routes_in_the_lobby() -> None:
    for seed in (1, 2):
        w = build_world(seed)
        assert world_connected(w)  # within the lobby and corridor (TASK_REGION)
        run = collect_expert(w, seed=0, n_traj=1)
        assert run.extra["reached"].all() and run.extra["steps"].max() < 400


class _StraightToGoal:
    """Turn towards the goal and drive at 0.6 m/s: no obstacle avoidance."""

    def __init__(self, goal: np.ndarray) -> None:
        self.goal = goal

    def act(self, pose: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        b = math.atan2(self.goal[1] - pose[1], self.goal[0] - pose[0]) - pose[2]
        b = (b + math.pi) % (2 * math.pi) - math.pi
        return np.array([0.6 if abs(b) < 0.5 else 0.0, float(np.clip(2.0 * b, -2.0, 2.0))])


def test_naive_policy_collides_in_the_canonical_world(world: World) -> None:
    starts, goals = np.repeat(world.starts, 6, axis=0), np.tile(world.goals, (2, 1))
    run = rollout(world, starts, goals, [_StraightToGoal(g) for g in goals])
    assert run["collided"].sum() >= 10, run["collided"]  # 12 of 12 in the canonical world
    assert run["contact"].sum() >= 8, run["contact"]


# ---------------------------------------------------------------------- wander data


def test_wander_labels_are_consistent(world: World) -> None:
    data = collect_wander(world, seed=0, hours=0.1, n_envs=16, hold_label=True)
    x = data.extra
    assert (x["collision_hold_k"] >= x["collision_next"]).all()  # step t+1 of the hold is the real next step
    assert data.sim_hours == pytest.approx(0.1, rel=0.01)
    np.testing.assert_array_equal(x["collision_next"], x["min_range_next"] < COLLISION_RANGE)
    assert (x["collision_within_k"] >= x["collision_next"]).all()
    assert 0.01 < x["collision_next"].mean() < 0.3  # positives exist, but are the minority
    assert x["contact_next"].any()
    # the next state of a sample is the state of the following sample within an episode
    same = data.episode[1:] == data.episode[:-1]
    np.testing.assert_array_equal(x["next_states"][:-1][same], data.states[1:][same])
    assert data.actions[:, 0].min() < 0.1 and data.actions[:, 0].max() > 0.9  # (v, w) spans the box
    assert data.actions[:, 1].min() < -1.5 and data.actions[:, 1].max() > 1.5


def test_hold_collision_by_hand_and_against_a_full_rollout(world: World) -> None:
    w = World([Box("wall", 1.6, 0.0, 0.5, 2.0)], np.zeros((1, 3)), np.zeros((1, 2)))  # face at x = 1.1
    caster = RayCaster(w, "numpy")
    poses = np.zeros((4, 3))
    poses[:, 0] = 0.5  # 0.6 m from the face
    acts = np.array([[1.0, 0.0], [0.2, 0.0], [0.0, 0.0], [1.0, 2.0]])
    # 5 steps: 0.5 m -> range 0.1 (hit); 0.1 m -> 0.5 (clear); standing still at 0.6 (clear)
    assert hold_collision(caster, poses, acts, k=5).tolist()[:3] == [True, False, False]
    # the pruning by clearance must not change the answer: compare with an unpruned rollout
    caster = RayCaster(world, "numpy")
    rng = np.random.default_rng(0)
    poses = world.random_free_poses(300, rng, min_clearance=0.12)
    acts = rng.uniform([0.0, -2.0], [1.0, 2.0], size=(300, 2))
    ref = np.zeros(300, bool)
    p = poses
    for _ in range(4):
        p = unicycle_step(p, acts, 0.1)
        ref |= (caster.cast(p).min(axis=1) < COLLISION_RANGE) | (world.clearance(p[:, :2]) < ROBOT_RADIUS)
    got = hold_collision(caster, poses, acts, k=4)
    np.testing.assert_array_equal(got, ref)
    assert 0 < got.sum() < 300


def test_within_k_by_hand() -> None:
    coll = np.array([0, 0, 0, 1, 0, 0, 0, 0, 1, 0], bool)[:, None]
    done = np.array([0, 0, 0, 1, 0, 0, 0, 0, 0, 0], bool)[:, None]
    within, known = _within_k(coll, done, done.copy(), 3)
    assert within.ravel().astype(int).tolist() == [0, 1, 1, 1, 0, 0, 1, 1, 1, 0]
    assert known.ravel().astype(int).tolist() == [1] * 9 + [0]
    # an episode that ends by time limit after step 3 (no contact): windows t..t+2 reaching past
    # step 3 (t = 2, 3) or past the data (t = 4, 5) are unknown; t = 1 sees steps 1..3, all observed
    coll2 = np.zeros((6, 1), bool)
    done2 = np.array([0, 0, 0, 1, 0, 0], bool)[:, None]
    _, known2 = _within_k(coll2, done2, np.zeros_like(done2), 3)
    assert known2.ravel().astype(int).tolist() == [1, 1, 0, 0, 0, 0]


def test_dataset_roundtrip(tmp_path, world: World) -> None:  # type: ignore[no-untyped-def]
    data = collect_expert(world, seed=0, n_starts=1, n_goals=1, n_traj=1)
    data.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    np.testing.assert_array_equal(back.states, data.states)
    np.testing.assert_array_equal(back.extra["reached"], data.extra["reached"])
    assert back.sim_seconds == data.sim_seconds and back.meta == data.meta
    with pytest.raises(SarpError):
        Dataset.load(tmp_path / "missing.npz")


# ---------------------------------------------------------------------- bad input


def test_bad_input_gives_sarp_errors(world: World) -> None:
    with pytest.raises(SarpError, match="dynamics"):
        NavEnv(world=world, dynamics="gazebo")
    batch = BatchNav(world, 3)
    with pytest.raises(ShapeError, match=r"\(3, 2\).*\(2, 2\)"):
        batch.step(np.zeros((2, 2)))
    with pytest.raises(SarpError, match="finite"):
        batch.step(np.array([[0.5, 0.0], [np.nan, 0.0], [0.5, 0.0]]))
    batch.close()
    env = NavEnv(world=world)
    with pytest.raises(ShapeError, match="start"):
        env.reset(options={"start": (1.0, 2.0), "goal": (3.0, 4.0)})
    env.close()
    with pytest.raises(SarpError):
        build_world(-1)


@pytest.mark.parametrize("missing", ["gymnasium", "pybullet"])
def test_import_without_the_nav_extra_is_a_one_line_sarp_error(missing: str) -> None:
    code = (
        f"import sys; sys.modules[{missing!r}] = None\n"  # makes `import {missing}` raise ImportError
        "from sarpdsl.errors import SarpError\n"
        "try:\n    import sarpdsl.casestudies.navigation\nexcept SarpError as e:\n    print('SARP', e)\n"
    )
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120,
                         env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
    lines = out.stdout.strip().splitlines()
    assert out.returncode == 0 and len(lines) == 1 and lines[0].startswith("SARP "), (out.stdout, out.stderr)
    assert missing in lines[0] and "sarpdsl[nav]" in lines[0]
