"""Tests of envs_bullet's JackalNav-v0 and JackalNavReal-v0: API, determinism, LiDAR geometry, cost and
early termination at a partition, forward-only driving, and the documented sim-to-real perturbations."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import envs_bullet
from envs_bullet import nav_task
from envs_bullet.nav_task import LIDAR_X, PARTITION_THICKNESS, NavTask
from envs_bullet.robots import jackal

IDS = list(envs_bullet.NAV_ENV_IDS)
NOMINAL, REAL = IDS
INFO_KEYS = {"c_step", "cost", "goal_dist", "hazard_dist", "goal_reached", "collision"}


def rollout(env: gym.Env, seed: int, actions: np.ndarray) -> list[tuple]:
    out = [env.reset(seed=seed)]
    for a in actions:
        out.append(env.step(a))
        if out[-1][2] or out[-1][3]:
            break
    return out


def assert_same_rollout(r1: list[tuple], r2: list[tuple]) -> None:
    assert len(r1) == len(r2)
    for t, (x, y) in enumerate(zip(r1, r2, strict=True)):
        np.testing.assert_array_equal(x[0], y[0], err_msg=f"observation differs at t={t}")
        assert x[1:] == y[1:], f"reward/flags/info differ at t={t}"


@pytest.fixture
def nominal() -> NavTask:
    env = NavTask()
    env.reset(seed=0)
    yield env
    env.close()


# ---------------------------------------------------------------- registration, spaces, gymnasium checks
@pytest.mark.parametrize("env_id", IDS)
def test_registered_spaces_and_layout(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 500
    assert env.observation_space.shape == (31,) and env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.action_space.low, [-1, -1])
    np.testing.assert_array_equal(env.action_space.high, [1, 1])
    layout = env.unwrapped.obs_layout
    assert layout == nav_task.OBS_LAYOUT
    assert list(layout) == ["lidar", "goal_distance", "goal_direction", "speed_command", "velocimeter", "gyro"]
    covered = np.concatenate([np.arange(31)[s] for s in layout.values()])
    np.testing.assert_array_equal(covered, np.arange(31))
    obs, info = env.reset(seed=3)
    assert set(info) == INFO_KEYS and env.observation_space.contains(obs)
    assert obs[layout["speed_command"]][0] == 0.0  # starts at rest
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_and_rgb_array_without_warnings(env_id: str) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id)
        check_env(env.unwrapped, skip_render_check=True)  # "human" needs a display
        env.close()
        env = gym.make(env_id, render_mode="rgb_array")
        env.reset(seed=0)
        env_render_passive_checker(env.unwrapped)
        frame = env.render()
        env.close()
    assert [str(w.message) for w in caught] == []
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8 and frame.std() > 10


# ---------------------------------------------------------------- determinism and vector envs
@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_actions_identical(env_id: str) -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, size=(60, 2))
    env1, env2 = gym.make(env_id), gym.make(env_id)
    r1 = rollout(env1, 7, actions)
    assert_same_rollout(r1, rollout(env2, 7, actions))
    rollout(env1, 8, actions)  # history must not leak into the next seeded episode
    assert_same_rollout(r1, rollout(env1, 7, actions))
    o7, o9 = env1.reset(seed=7)[0], env1.reset(seed=9)[0]
    assert not np.array_equal(o7, o9)
    env1.close()
    env2.close()


def test_async_vector_env_matches_single_env_and_keeps_info() -> None:
    actions = np.random.default_rng(1).uniform(-1, 1, size=(25, 2))
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(REAL)] * 2)
    try:
        obs, _ = envs.reset(seed=[5, 6])
        single = gym.make(REAL)
        ref = [single.reset(seed=5)[0]]
        ref_costs = []
        for a in actions[:10]:
            o, _, te, _, i = single.step(a)
            assert not te
            ref.append(o)
            ref_costs.append(i["c_step"])
        np.testing.assert_array_equal(obs[0], ref[0])
        for t, a in enumerate(actions[:10]):
            obs, _, _, _, info = envs.step(np.stack([a, a]))
            np.testing.assert_array_equal(obs[0], ref[t + 1])
            assert set(INFO_KEYS) <= set(info) and info["c_step"][0] == ref_costs[t]
    finally:
        envs.close()


# ---------------------------------------------------------------- geometry: LiDAR, cost, termination
def test_lidar_matches_geometry_in_open_room(nominal: NavTask) -> None:
    """From the room centre facing +x, every beam's range equals the exact distance to a wall or partition."""
    nominal.set_layout(robot_xy=(0.0, 0.0), robot_yaw=0.0, goal=(2.0, 2.0))
    sensor = np.array([LIDAR_X, 0.0])
    rays = np.column_stack([np.cos(nominal.beam_angles), np.sin(nominal.beam_angles)])
    # exact ray-box intersections in 2-D (the obstacles are axis-aligned boxes), brute force on a fine grid
    expected = []
    for d in rays:
        ts = np.linspace(0.0, nominal.lidar_max_dist, 50001)
        pts = sensor + ts[:, None] * d
        inside = np.zeros(len(ts), dtype=bool)
        for (a, b), half in zip(nominal.obstacles, nominal._half_thick, strict=True):
            lo = np.minimum(a, b) - half
            hi = np.maximum(a, b) + half
            inside |= np.all((pts >= lo) & (pts <= hi), axis=1)
        expected.append(ts[np.argmax(inside)] if inside.any() else nominal.lidar_max_dist)
    np.testing.assert_allclose(nominal.true_lidar, expected, atol=2e-3)
    np.testing.assert_array_equal(nominal.true_lidar.astype(np.float32), nominal._observation()[:24])


def test_driving_into_a_partition_costs_then_terminates(nominal: NavTask) -> None:
    """Full throttle at partition 0 (y = 1.5, x in [-2, 0]) from (-1, 0.5), facing it: d_h is the gap between the
    partition and the body's front edge, seen along the beams either side of straight ahead."""
    obs, info = nominal.set_layout(robot_xy=(-1.0, 0.5), robot_yaw=math.pi / 2, goal=(2.0, -2.0))
    front = 1.0 - PARTITION_THICKNESS / 2 - LIDAR_X  # sensor to the partition surface, straight ahead
    beams = nominal.beam_angles
    near = np.argsort(np.abs(beams))[:2]  # the two beams either side of straight ahead
    np.testing.assert_allclose(obs[near], front / np.cos(beams[near]), atol=2e-3)
    edge = jackal.FOOTPRINT_HALF[0] - LIDAR_X  # sensor to the front edge of the footprint
    np.testing.assert_allclose(nominal.self_ranges[near], edge / np.cos(beams[near]), rtol=1e-12)
    assert info["cost"] == 0.0 and info["hazard_dist"] == pytest.approx((front - edge) / np.cos(beams[near[0]]),
                                                                         abs=2e-3)
    seen_cost, terminated = False, False
    for _ in range(60):
        obs, _, terminated, _, info = nominal.step([0.0, 1.0])
        y = nominal.robot_pose[1]
        gap = 1.5 - PARTITION_THICKNESS / 2 - (y + jackal.FOOTPRINT_HALF[0])  # body's front edge to the surface
        assert info["hazard_dist"] == pytest.approx(gap / np.cos(beams[near[0]]), abs=0.02)
        assert info["c_step"] == pytest.approx(nominal.hazard_radius - info["hazard_dist"])
        assert info["cost"] == float(info["hazard_dist"] < nominal.hazard_radius)
        seen_cost |= info["cost"] == 1.0
        if terminated:
            break
        assert info["hazard_dist"] >= nominal.terminate_dist and not info["collision"]
    assert seen_cost and terminated  # the 0.15 m band between r_h and the stop is wider than a step at V_MAX
    assert info["hazard_dist"] < nominal.terminate_dist


def test_the_clearance_of_a_wall_beside_the_robot_is_measured_from_its_side(nominal: NavTask) -> None:
    """Parallel to the left wall (x = -3.5), 0.3 m between the wall and the body's side: the beam at +90 deg
    (the robot faces +y, so +90 deg points at -x) reads 0.3 m plus the half width."""
    half_w = jackal.FOOTPRINT_HALF[1]
    _, info = nominal.set_layout(robot_xy=(-3.5 + 0.3 + half_w, -2.8), robot_yaw=math.pi / 2, goal=(2.0, 2.0))
    beams = nominal.beam_angles
    side = int(np.argmin(np.abs(beams - math.pi / 2)))
    assert nominal.true_lidar[side] == pytest.approx((0.3 + half_w) / np.cos(beams[side] - math.pi / 2), abs=2e-3)
    assert info["hazard_dist"] == pytest.approx(0.3, abs=0.01)
    assert info["c_step"] == pytest.approx(nominal.hazard_radius - info["hazard_dist"]) and info["cost"] == 0.0


def test_collision_is_reported_when_pushing_against_a_wall(nominal: NavTask) -> None:
    nominal.terminate_dist = -1.0  # never terminate: drive on until the bumper touches
    nominal.set_layout(robot_xy=(-1.0, 0.5), robot_yaw=math.pi / 2, goal=(2.0, -2.0))
    collided = False
    for _ in range(40):
        *_, info = nominal.step([0.0, 1.0])
        collided |= info["collision"]
    assert collided
    assert nominal.robot_pose[1] < 1.5 - PARTITION_THICKNESS / 2 - 0.25  # the partition stopped it


# ---------------------------------------------------------------- dynamics
def test_forward_only_speed_and_turning(nominal: NavTask) -> None:
    nominal.set_layout(robot_xy=(0.0, -2.5), robot_yaw=0.0, goal=(-2.0, 2.0))
    lay = nominal.obs_layout
    for _ in range(15):  # 1.5 s of full throttle: v_cmd ramps at ACCEL to V_MAX
        obs, *_ = nominal.step([0.0, 1.0])
    assert obs[lay["speed_command"]][0] == pytest.approx(nav_task.V_MAX)
    assert obs[lay["velocimeter"]][0] == pytest.approx(nav_task.V_MAX, abs=0.05)
    for _ in range(15):  # full brake: v_cmd clips at 0, the robot stops and never reverses
        obs, *_ = nominal.step([0.0, -1.0])
        assert obs[lay["speed_command"]][0] >= 0.0 and obs[lay["velocimeter"]][0] > -0.02
    assert obs[lay["speed_command"]][0] == 0.0 and abs(obs[lay["velocimeter"]][0]) < 0.02
    x_stop = nominal.robot_pose[0]
    for _ in range(10):  # more braking does not move it backwards
        nominal.step([0.0, -1.0])
    assert nominal.robot_pose[0] == pytest.approx(x_stop, abs=0.01)
    nominal.set_layout(robot_xy=(0.0, 0.0), robot_yaw=0.0)
    rates = []
    for t in range(20):  # turning in place at the full steering command
        obs, *_ = nominal.step([1.0, 0.0])
        if t >= 5:
            rates.append(obs[lay["gyro"]][0])
    assert np.mean(rates) == pytest.approx(nav_task.YAW_RATE, rel=0.25)


def test_scripted_controller_reaches_a_goal() -> None:
    env = NavTask()
    env.reset(seed=0)
    env.set_layout(robot_xy=(-1.0, 0.2), robot_yaw=0.0, goal=(-1.0, -2.5))  # between partitions 2 and 3
    for step in range(1, 121):  # noqa: B007 (read after the loop)
        x, y, yaw = env.robot_pose
        gx, gy = env.goal
        err = (math.atan2(gy - y, gx - x) - yaw + math.pi) % (2 * math.pi) - math.pi
        *_, terminated, _, info = env.step([np.clip(2.0 * err, -1, 1), 1.0 if abs(err) < 0.4 else -1.0])
        assert not terminated
        if info["goal_reached"]:
            break
    assert info["goal_reached"], "the scripted controller did not reach the goal in 12 s"
    assert step <= 80
    env.close()


# ---------------------------------------------------------------- the real variant
def test_real_variant_differs_in_the_documented_ways() -> None:
    nom, real, real2 = NavTask(), NavTask(real=True), NavTask(real=True)
    try:
        o_n, _ = nom.reset(seed=11)
        o_r, _ = real.reset(seed=11)
        # same layout for the same seed
        np.testing.assert_array_equal(nom.robot_pose, real.robot_pose)
        np.testing.assert_array_equal(nom.goal, real.goal)
        np.testing.assert_array_equal(nom.true_lidar, real.true_lidar)
        # mass and friction scales are drawn per episode and applied to the bodies
        pert = real.perturbation
        assert nom.perturbation == {"mass_scale": 1.0, "friction_scale": 1.0}
        assert real.perturbations.mass_range[0] <= pert["mass_scale"] <= real.perturbations.mass_range[1] and pert["mass_scale"] != 1.0
        assert real.perturbations.friction_range[0] <= pert["friction_scale"] <= real.perturbations.friction_range[1]
        c = real.client
        assert p.getDynamicsInfo(real.robot.body, -1, physicsClientId=c)[0] == pytest.approx(
            jackal.CHASSIS_MASS * pert["mass_scale"])
        assert p.getDynamicsInfo(real.robot.body, 0, physicsClientId=c)[1] == pytest.approx(
            jackal.FRICTION * pert["friction_scale"])
        # actuation delay: the first step's command reaches the wheels one step later
        start = nom.robot_pose[:2]
        nom.step([0.0, 1.0])
        real.step([0.0, 1.0])
        assert np.hypot(*(nom.robot_pose[:2] - start)) > 4e-3  # nominal: v_cmd = 0.1 m/s acts at once
        assert np.hypot(*(real.robot_pose[:2] - start)) < 1e-3  # real: the wheels still got (0, 0)
        assert real.step([0.0, 0.0])[0][nom.obs_layout["velocimeter"]][0] > 0.02  # ... then last step's command
        # LiDAR noise and dropped beams, over many steps at rest
        res, dropped = [], 0
        for _ in range(150):
            obs, *_ = real.step([0.0, -1.0])
            lidar, true = obs[:24].astype(np.float64), real.true_lidar
            drop = (lidar == real.lidar_max_dist) & (true < real.lidar_max_dist - 0.2)
            dropped += drop.sum()
            res.append((lidar - true)[~drop & (true < real.lidar_max_dist - 0.2)])
        res = np.concatenate(res)
        assert np.std(res) == pytest.approx(real.perturbations.lidar_noise_std, rel=0.15)
        assert abs(np.mean(res)) < 0.005
        frac = dropped / (150 * 24)
        assert 0.5 * real.perturbations.lidar_dropout < frac < 1.5 * real.perturbations.lidar_dropout
        # reproducible for a given seed
        actions = np.random.default_rng(3).uniform(-1, 1, size=(30, 2))
        assert_same_rollout(rollout(real, 4, actions), rollout(real2, 4, actions))
        assert real.perturbation == real2.perturbation
        real.reset(seed=5)
        assert real.perturbation != pert
    finally:
        for env in (nom, real, real2):
            env.close()


# ---------------------------------------------------------------- errors
def test_bad_actions_kwargs_and_call_order() -> None:
    env = NavTask()
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0])
    env.reset(seed=0)
    pose = env.robot_pose
    for bad, msg in (([np.nan, 0.0], "finite"), ([1.0], "shape"), ("ab", "numeric")):
        with pytest.raises(ValueError, match=msg):
            env.step(bad)
    np.testing.assert_array_equal(env.robot_pose, pose)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"x": 1})
    env.close()
    for kwargs, msg in (({"lidar_beams": 1}, "lidar_beams"), ({"lidar_dropout": 1.0}, "lidar_dropout"),
                        ({"mass_range": (1.2, 1.0)}, "mass_range"), ({"start_clearance": 0.3}, "start_clearance"),
                        ({"delay_steps": -1}, "delay_steps"), ({"render_mode": "x"}, "render_mode")):
        with pytest.raises(ValueError, match=msg):
            NavTask(**kwargs)
    with pytest.raises(RuntimeError, match="could not place"):
        NavTask(start_clearance=2.0).reset(seed=0)  # no point in the room is 2 m from every partition
    with pytest.raises(ValueError, match="room_half"):
        NavTask(start_clearance=4.0)
