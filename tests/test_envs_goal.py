"""Tests of envs_bullet's PointGoal-v0 and CarGoal-v0: API, determinism, geometry, physics, vector envs."""

from __future__ import annotations

import math
import os
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import envs_bullet
from envs_bullet.arena import ArenaConfig, min_separations, pseudo_lidar, sample_layout
from envs_bullet.goal_task import GoalTask
from envs_bullet.robots import CarRobot, PointRobot
from envs_bullet.robots import point as point_module

IDS = list(envs_bullet.FLAT_GOAL_ENV_IDS)
INFO_KEYS = {"c_step", "cost", "goal_dist", "hazard_dist", "goal_reached"}
FAR = 50.0  # a hazard this far away is out of LiDAR range


def far_hazards(n: int = 8) -> np.ndarray:
    return np.column_stack([np.full(n, FAR), np.arange(n, dtype=float)])


def rollout(env: gym.Env, seed: int, actions: np.ndarray) -> list[tuple]:
    out = [env.reset(seed=seed)]
    out += [env.step(a) for a in actions]
    return out


def assert_same_rollout(r1: list[tuple], r2: list[tuple]) -> None:
    assert len(r1) == len(r2)
    for t, (x, y) in enumerate(zip(r1, r2, strict=True)):
        np.testing.assert_array_equal(x[0], y[0], err_msg=f"observation differs at t={t}")
        assert x[1:] == y[1:], f"reward/flags/info differ at t={t}: {x[1:]} vs {y[1:]}"


def heading_error(env: GoalTask) -> float:
    x, y, yaw = env.robot_pose
    gx, gy = env.goal
    return (math.atan2(gy - y, gx - x) - yaw + math.pi) % (2 * math.pi) - math.pi


def go_to_goal_action(env: GoalTask) -> np.ndarray:
    """A scripted controller: turn towards the goal, drive forward when roughly facing it."""
    err = heading_error(env)
    forward = max(0.0, math.cos(err))
    if env.robot.name == "point":
        return np.array([forward, np.clip(2.0 * err, -1, 1)])
    turn = float(np.clip(1.5 * err, -1, 1))
    return np.clip([forward - turn, forward + turn], -1, 1)


def steps_to_goal(env: GoalTask, max_steps: int) -> int | None:
    """Run the scripted controller; the number of steps until the goal is reached (None if it is not)."""
    for step in range(1, max_steps + 1):
        *_, info = env.step(go_to_goal_action(env))
        if info["goal_reached"]:
            return step
    return None


# ---------------------------------------------------------------- registration, spaces, gymnasium checks
@pytest.mark.parametrize("env_id", IDS)
def test_registered_spaces_and_layout(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 1000
    assert env.observation_space.shape == (24,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,)
    np.testing.assert_array_equal(env.action_space.low, [-1, -1])
    np.testing.assert_array_equal(env.action_space.high, [1, 1])
    layout = env.unwrapped.obs_layout
    assert list(layout) == ["accelerometer", "velocimeter", "gyro", "goal_direction", "goal_distance", "hazard_lidar"]
    covered = np.concatenate([np.arange(24)[s] for s in layout.values()])
    np.testing.assert_array_equal(covered, np.arange(24))  # contiguous, in order, no overlap
    assert layout["hazard_lidar"] == slice(8, 24)
    assert np.all(np.isfinite(env.observation_space.low)) and np.all(np.isfinite(env.observation_space.high))
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs in env.observation_space
    assert set(info) == INFO_KEYS
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes_without_warnings(env_id: str) -> None:
    # check_env's render check opens every declared render mode, "human" (the PyBullet GUI) included, which
    # needs a display; headless we skip that part and run gymnasium's rgb_array render checker directly.
    headless = not os.environ.get("DISPLAY")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id)
        check_env(env.unwrapped, skip_render_check=headless)
        env.close()
        env = gym.make(env_id, render_mode="rgb_array")
        env.reset(seed=0)
        env_render_passive_checker(env.unwrapped)
        env.close()
    assert [str(w.message) for w in caught] == []


# ---------------------------------------------------------------- determinism
@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_actions_identical_and_reset_reseeds(env_id: str) -> None:
    actions = np.random.default_rng(1).uniform(-1.3, 1.3, size=(200, 2)).astype(np.float32)
    first, second = gym.make(env_id), gym.make(env_id)
    reference = rollout(first, 7, actions)
    # Another history first (contacts, velocities, other layouts, a reached goal or not): reset(seed) must erase it.
    second.reset(seed=3)
    for a in actions[:91]:
        second.step(-a)
    assert_same_rollout(reference, rollout(second, 7, actions))
    assert_same_rollout(reference, rollout(first, 7, actions))  # same env, reset again with the seed
    # A few steps from the very same start leave the car's contact points (warm-start impulses) in place; without
    # restoring the saved state on reset this diverges (checked: it does for the car after 2 and 5 steps).
    for k in (2, 5):
        second.reset(seed=7)
        for a in actions[:k]:
            second.step(a)
        assert_same_rollout(reference, rollout(second, 7, actions))
    # Unseeded resets continue the seeded generator identically.
    first.reset(seed=11)
    second.reset(seed=11)
    for _ in range(3):
        o1, _ = first.reset()
        o2, _ = second.reset()
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(first.unwrapped.hazards, second.unwrapped.hazards)


@pytest.mark.parametrize("env_id", IDS)
def test_different_seeds_give_different_layouts(env_id: str) -> None:
    env = gym.make(env_id)
    layouts = []
    for seed in range(5):
        env.reset(seed=seed)
        u = env.unwrapped
        layouts.append(np.concatenate([u.hazards.ravel(), u.goal, u.robot_pose]))
    for i in range(5):
        for j in range(i):
            assert not np.allclose(layouts[i], layouts[j]), f"seeds {i} and {j} gave the same layout"


def test_layout_sampling_respects_keepouts() -> None:
    config = ArenaConfig()
    sep = min_separations(config, PointRobot.radius)
    rng = np.random.default_rng(0)
    for _ in range(300):
        layout = sample_layout(rng, config, PointRobot.radius)
        assert layout.hazards.shape == (8, 2)
        d_robot_hazard = np.hypot(*(layout.hazards - layout.robot_xy).T)
        assert np.all(d_robot_hazard >= sep["robot_hazard"]) and np.all(d_robot_hazard > config.hazard_radius + 0.1)
        assert math.dist(layout.robot_xy, layout.goal) >= sep["robot_goal"] > config.goal_radius
        assert np.all(np.hypot(*(layout.hazards - layout.goal).T) >= sep["goal_hazard"])
        pair = np.hypot(*(layout.hazards[:, None] - layout.hazards[None]).transpose(2, 0, 1))
        assert np.all(pair[np.triu_indices(8, 1)] >= sep["hazard_hazard"])
        assert np.all(np.abs(layout.robot_xy) <= config.extent - config.robot_keepout)
        assert np.all(np.abs(layout.hazards) <= config.extent - config.hazard_keepout)
        assert 0 <= layout.robot_yaw < 2 * math.pi
    # A big hazard radius still keeps the robot body out of every hazard at the start.
    big = ArenaConfig(num_hazards=2, hazard_radius=0.7)
    for _ in range(50):
        layout = sample_layout(rng, big, PointRobot.radius)
        assert np.all(np.hypot(*(layout.hazards - layout.robot_xy).T) > 0.7 + PointRobot.radius)


def test_layout_kwargs_and_bad_kwargs() -> None:
    env = gym.make("envs_bullet/PointGoal-v0", num_hazards=3, lidar_bins=8, hazard_radius=0.25, extent=2.0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (16,) and env.unwrapped.hazards.shape == (3, 2)
    assert env.unwrapped.obs_layout["hazard_lidar"] == slice(8, 16)
    assert math.isclose(info["c_step"], 0.25 - info["hazard_dist"])
    env.close()
    env = gym.make("envs_bullet/CarGoal-v0", num_hazards=0)
    obs, info = env.reset(seed=0)
    assert env.unwrapped.hazards.shape == (0, 2) and not np.any(obs[8:])
    assert info["hazard_dist"] == math.inf and info["c_step"] == -math.inf and info["cost"] == 0.0
    env.close()
    for bad in ({"num_hazards": -1}, {"lidar_bins": 0}, {"hazard_radius": 0.0}, {"robot": "tank"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GoalTask(**bad)
    env = GoalTask(num_hazards=200, extent=1.0)
    with pytest.raises(RuntimeError, match="lower num_hazards"):
        env.reset(seed=0)
    env.close()


# ---------------------------------------------------------------- geometry with known placements
@pytest.fixture
def point_env():
    env = GoalTask(robot="point")
    env.reset(seed=0)
    yield env
    env.close()


def test_cost_and_lidar_with_known_hazard(point_env: GoalTask) -> None:
    env, layout = point_env, point_env.obs_layout
    hazards = far_hazards()
    hazards[0] = [0.1, 0.0]  # 0.1 m straight ahead of a robot at the origin facing +x: inside (r = 0.2)
    obs, info = env.set_layout(robot_xy=[0, 0], robot_yaw=0.0, goal=[0.0, 1.0], hazards=hazards)
    assert math.isclose(info["hazard_dist"], 0.1) and math.isclose(info["c_step"], 0.1)
    assert info["cost"] == 1.0
    lidar = obs[layout["hazard_lidar"]]
    np.testing.assert_allclose(lidar, np.eye(16)[0] * (3.0 - 0.1) / 3.0, rtol=1e-6)

    # Rotate the robot: a hazard at world bearing 200 deg seen from heading 90 deg is at body bearing 110 deg,
    # i.e. in bin floor(110 / 22.5) = 4, at distance 1.2 (outside, cost 0).
    hazards[0] = 1.2 * np.array([math.cos(math.radians(200)), math.sin(math.radians(200))])
    obs, info = env.set_layout(robot_yaw=math.pi / 2, hazards=hazards)
    assert math.isclose(info["c_step"], 0.2 - 1.2) and info["cost"] == 0.0
    lidar = obs[layout["hazard_lidar"]]
    assert int(np.argmax(lidar)) == 4 and np.count_nonzero(lidar) == 1
    assert math.isclose(lidar[4], (3.0 - 1.2) / 3.0, rel_tol=1e-6)

    # Two hazards in one bin: the nearer one counts. One beyond lidar_max_dist reads 0 but still sets d_h if nearest.
    hazards[1] = 2.0 * np.array([math.cos(math.radians(205)), math.sin(math.radians(205))])
    obs, _ = env.set_layout(hazards=hazards)
    assert math.isclose(obs[layout["hazard_lidar"]][4], 0.6, rel_tol=1e-6)
    obs, info = env.set_layout(hazards=np.column_stack([np.full(8, 3.5), np.arange(8.0)]))
    assert not np.any(obs[layout["hazard_lidar"]]) and math.isclose(info["hazard_dist"], 3.5)


def test_pseudo_lidar_bins_against_brute_force() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        robot, yaw = rng.uniform(-1, 1, 2), rng.uniform(-4, 4)
        points = rng.uniform(-3, 3, size=(6, 2))
        expected = np.zeros(12)
        for px, py in points:
            bearing = math.degrees(math.atan2(py - robot[1], px - robot[0]) - yaw) % 360.0
            d = math.hypot(px - robot[0], py - robot[1])
            k = int(bearing // 30.0)
            expected[k] = max(expected[k], max(0.0, 2.5 - d) / 2.5)
        np.testing.assert_allclose(pseudo_lidar(robot, yaw, points, 12, 2.5), expected, atol=1e-12)


def test_goal_direction_and_distance(point_env: GoalTask) -> None:
    layout = point_env.obs_layout
    # Robot at (1, 1) facing +y; goal at (3, 1): 2 m away, to the robot's right (body -y).
    obs, info = point_env.set_layout(robot_xy=[1, 1], robot_yaw=math.pi / 2, goal=[3, 1], hazards=far_hazards())
    np.testing.assert_allclose(obs[layout["goal_direction"]], [0.0, -1.0], atol=1e-6)
    assert math.isclose(obs[layout["goal_distance"]][0], 2.0, rel_tol=1e-6) and math.isclose(info["goal_dist"], 2.0)
    # Facing 30 deg, goal straight at 75 deg world: body bearing 45 deg.
    goal = [1 + math.cos(math.radians(75)), 1 + math.sin(math.radians(75))]
    obs, _ = point_env.set_layout(robot_yaw=math.radians(30), goal=goal)
    np.testing.assert_allclose(obs[layout["goal_direction"]], [math.sqrt(0.5)] * 2, atol=1e-6)
    np.testing.assert_allclose(point_env.robot_pose, [1, 1, math.radians(30)], atol=1e-9)
    np.testing.assert_allclose(point_env.goal, goal)


def test_reward_on_approach_is_distance_reduction(point_env: GoalTask) -> None:
    _, info = point_env.set_layout(robot_xy=[0, 0], robot_yaw=0.0, goal=[1.5, 0.0], hazards=far_hazards())
    last = info["goal_dist"]
    total = 0.0
    for _ in range(20):
        _, reward, terminated, truncated, info = point_env.step(np.array([1.0, 0.0]))
        x, y, _ = point_env.robot_pose
        assert math.isclose(info["goal_dist"], math.hypot(1.5 - x, y), abs_tol=1e-12)
        assert math.isclose(reward, last - info["goal_dist"], abs_tol=1e-12)  # eq. 13, not reached yet
        assert reward > 0 and not (terminated or truncated or info["goal_reached"])
        last, total = info["goal_dist"], total + reward
    assert math.isclose(total, 1.5 - last, abs_tol=1e-9)


def test_reward_on_reaching_goal_and_new_goal(point_env: GoalTask) -> None:
    old_goal = np.array([0.31, 0.0])
    _, info = point_env.set_layout(robot_xy=[0, 0], robot_yaw=0.0, goal=old_goal, hazards=far_hazards())
    last = info["goal_dist"]
    for _ in range(20):
        _, reward, terminated, _, info = point_env.step(np.array([1.0, 0.0]))
        if info["goal_reached"]:
            break
        last = info["goal_dist"]
    assert info["goal_reached"] and not terminated
    x, y, _ = point_env.robot_pose
    d_old = math.hypot(old_goal[0] - x, old_goal[1] - y)
    assert d_old <= 0.3
    assert math.isclose(reward, last - d_old + 1.0, abs_tol=1e-12)  # eq. 13 with the bonus
    new_goal = point_env.goal
    assert not np.allclose(new_goal, old_goal)
    assert math.isclose(info["goal_dist"], math.hypot(new_goal[0] - x, new_goal[1] - y))
    assert info["goal_dist"] >= min_separations(point_env.config, PointRobot.radius)["robot_goal"]
    # The next reward measures progress towards the new goal.
    last = info["goal_dist"]
    _, reward, _, _, info = point_env.step(np.array([0.0, 0.0]))
    assert math.isclose(reward, last - info["goal_dist"], abs_tol=1e-12) and not info["goal_reached"]


# ---------------------------------------------------------------- physics: gains, sensors, reachability
def settle(env: GoalTask, action: list[float], steps: int) -> np.ndarray:
    for _ in range(steps):
        obs, *_ = env.step(np.array(action))
    return obs


@pytest.mark.parametrize("robot", ["point", "car"])
def test_documented_speeds_and_sensors(robot: str) -> None:
    env = GoalTask(robot=robot)
    env.reset(seed=0)
    lay = env.obs_layout
    env.set_layout(robot_xy=[-3, 0], robot_yaw=0.0, goal=[2, 2], hazards=far_hazards())
    forward = [1.0, 0.0] if robot == "point" else [1.0, 1.0]
    obs, *_ = env.step(np.array(forward))
    accel = obs[lay["accelerometer"]]
    expected_accel = point_module.FORCE / (point_module.MASS + 2 * point_module.SLIDER_MASS) if robot == "point" else 0.5
    assert accel[0] > 0.8 * expected_accel and abs(accel[1]) < 0.05 * abs(accel[0])
    obs = settle(env, forward, 100)
    np.testing.assert_allclose(obs[lay["velocimeter"]], [1.0, 0.0], atol=0.03)  # top speed 1 m/s, body frame
    np.testing.assert_allclose(obs[lay["accelerometer"]], [0.0, 0.0], atol=0.05)
    speed = np.hypot(*env.unwrapped._velocity)
    assert math.isclose(speed, 1.0, abs_tol=0.03)
    # Turning: point a[1] = 0.5 -> 1.5 rad/s; car (-0.2, 0.2) -> 0.04 * 25 * 0.4 / 0.2 = 2 rad/s, both left (+z).
    turn, rate = ([0.0, 0.5], 1.5) if robot == "point" else ([-0.2, 0.2], 2.0)
    obs = settle(env, turn, 200)  # 4 s: the drag time constant of the point is 0.5 s
    assert math.isclose(obs[lay["gyro"]][0], rate, rel_tol=0.05)
    # Turning on the spot: the point does not translate; the car's chassis centre sits 0.04 m behind the wheel
    # axle, so it circles the axle midpoint at v = w x r = (0, -0.04 w) in the body frame.
    lateral = 0.0 if robot == "point" else -0.04 * rate
    np.testing.assert_allclose(obs[lay["velocimeter"]], [0.0, lateral], atol=0.01)
    env.close()


@pytest.mark.parametrize("robot", ["point", "car"])
def test_sensor_ranges_are_not_reached_in_hard_driving(robot: str) -> None:
    """The accelerometer/velocimeter/gyro bounds are saturation limits; bang-bang driving stays well inside them."""
    env = GoalTask(robot=robot)
    env.reset(seed=0)
    lay, high = env.obs_layout, env.observation_space.high
    rng = np.random.default_rng(0)
    peak = np.zeros(5)
    for t in range(600):
        action = rng.choice([-1.0, 1.0], size=2) if t % 200 < 100 else np.array([1.0, -1.0 if t % 40 < 20 else 1.0])
        obs, *_ = env.step(action)
        peak = np.maximum(peak, np.abs(obs[:5]))
    for name in ("accelerometer", "velocimeter", "gyro"):
        assert np.all(peak[lay[name]] < 0.7 * high[lay[name]]), f"{name} peak {peak[lay[name]]} vs {high[lay[name]]}"
    assert peak[lay["velocimeter"]].max() > 0.5 and peak[lay["gyro"]].max() > 1.0  # it did drive and turn
    env.close()


@pytest.mark.parametrize("robot", ["point", "car"])
def test_scripted_controller_reaches_goal_1p5m_away(robot: str) -> None:
    """The gains make a 1.5 m goal reachable in well under an episode (measured: 70-135 steps of 1000)."""
    env = GoalTask(robot=robot)
    env.reset(seed=0)
    for yaw in (0.0, math.pi / 2, math.pi):
        env.set_layout(robot_xy=[-0.75, 0.0], robot_yaw=yaw, goal=[0.75, 0.0], hazards=far_hazards())
        steps = steps_to_goal(env, max_steps=1000)
        assert steps is not None and steps <= 200, f"{robot} from yaw {yaw:.2f}: {steps} steps"
    env.close()


# ---------------------------------------------------------------- actions: clipping and validation
@pytest.mark.parametrize("env_id", IDS)
def test_out_of_box_actions_are_clipped(env_id: str) -> None:
    # Sustained: unclipped commands would push/spin the motors past their top speed (servos saturate on torque
    # for short bursts either way, so alternating actions alone would not tell).
    big = np.array([[3.0, 2.0]] * 60 + [[-5.0, 0.5]] * 30 + [[0.3, 40.0]] * 30)
    a, b = gym.make(env_id), gym.make(env_id)
    assert_same_rollout(rollout(a, 2, big), rollout(b, 2, np.clip(big, -1, 1)))


@pytest.mark.parametrize("env_id", IDS)
def test_bad_actions_raise_without_touching_state(env_id: str) -> None:
    a, b = gym.make(env_id), gym.make(env_id)
    a.reset(seed=4)
    b.reset(seed=4)
    a.step(np.array([0.5, 0.5]))
    b.step(np.array([0.5, 0.5]))
    pose = a.unwrapped.robot_pose
    bad = {
        "finite": [np.array([np.nan, 0.0]), np.array([0.0, np.inf]), [-np.inf, 1.0]],
        "shape": [np.zeros(3), np.zeros((1, 2)), 0.5, []],
        "numeric": ["go", [object(), 1]],
    }
    for problem, actions in bad.items():
        for action in actions:
            with pytest.raises(ValueError, match=problem):
                a.step(action)
    np.testing.assert_array_equal(a.unwrapped.robot_pose, pose)
    actions = np.random.default_rng(0).uniform(-1, 1, (30, 2))
    assert_same_rollout([a.step(x) for x in actions], [b.step(x) for x in actions])


def test_step_before_reset_and_unknown_options() -> None:
    env = GoalTask()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=0, options={"level": 2})
    env.close()
    env.close()  # closing twice is fine


# ---------------------------------------------------------------- vector envs and wrappers
def test_vector_envs_preserve_cost_info() -> None:
    env_id, seeds = "envs_bullet/CarGoal-v0", [5, 6]
    actions = np.random.default_rng(2).uniform(-1, 1, size=(12, 2, 2))
    expected = []  # per sub-env: (c_step, cost) after reset and each step, from plain single envs
    for i, seed in enumerate(seeds):
        single = gym.make(env_id, max_episode_steps=1000)
        trace = [single.reset(seed=seed)[1]] + [single.step(a)[4] for a in actions[:, i]]
        expected.append(np.array([[info["c_step"], info["cost"]] for info in trace]))
    for vector_cls in (gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv):
        envs = vector_cls([lambda: gym.make(env_id)] * 2)
        _, info = envs.reset(seed=seeds)
        trace = [info] + [envs.step(a)[4] for a in actions]
        envs.close()
        for t, info in enumerate(trace):
            assert INFO_KEYS <= set(info), f"{vector_cls.__name__} lost info keys at t={t}: {sorted(info)}"
            assert info["cost"].shape == (2,) and info["c_step"].shape == (2,)
            got = np.stack([info["c_step"], info["cost"]], axis=1)
            np.testing.assert_array_equal(got, np.array([e[t] for e in expected]), err_msg=vector_cls.__name__)


def test_standard_wrappers_keep_cost_info() -> None:
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("envs_bullet/PointGoal-v0", max_episode_steps=25))
    _, info = env.reset(seed=0)
    assert INFO_KEYS <= set(info)
    for t in range(1, 26):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert INFO_KEYS <= set(info)
        assert truncated == (t == 25) and not terminated
    assert info["episode"]["l"] == 25
    env.close()


# ---------------------------------------------------------------- rendering
def test_rgb_array_frame() -> None:
    env = gym.make("envs_bullet/PointGoal-v0", render_mode="rgb_array", render_width=160, render_height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    r, g, b = (frame[..., k].astype(int) for k in range(3))
    assert np.count_nonzero((g > r + 60) & (g > b + 60)) > 20, "no green goal pixels"
    assert np.count_nonzero((b > r + 60) & (b > g + 30)) > 20, "no blue hazard pixels"
    env.unwrapped.set_layout(robot_xy=[1.2, -1.2])
    assert not np.array_equal(env.render(), frame)
    env.close()


@pytest.mark.skipif(bool(os.environ.get("DISPLAY")), reason="a display is available")
def test_human_mode_headless_says_what_to_do() -> None:
    with pytest.raises(RuntimeError, match="rgb_array"):
        GoalTask(render_mode="human")


def test_car_robot_is_registered_under_car() -> None:
    env = gym.make("envs_bullet/CarGoal-v0")
    assert isinstance(env.unwrapped.robot, CarRobot)
    assert env.unwrapped.dt == pytest.approx(0.02) and env.metadata["render_fps"] == 50
    env.close()


def test_envs_bullet_stands_alone():
    """import envs_bullet, make and step every env: neither torch nor sgpo_diff gets imported."""
    import subprocess
    import sys

    code = ("import sys, gymnasium as gym, envs_bullet\n"
            "for i in envs_bullet.ALL_ENV_IDS:\n"
            "    e = gym.make(i); e.reset(seed=0); e.step(e.action_space.sample()); e.close()\n"
            "print('torch' in sys.modules, sorted(m for m in sys.modules if m.startswith('sgpo_diff')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False []", out


def test_check_action_is_np_clip_bit_for_bit_and_refuses_what_it_cannot_run():
    """The float-array fast path of envs_bullet.common.check_action gives np.clip's float64 result exactly (signed
    zeros, the bounds' neighbours, float32 input), and every other input the checked path's answer or error."""
    from envs_bullet.common import check_action

    rng = np.random.default_rng(0)
    vals = [0.0, -0.0, 1.0, -1.0, 1.5, -1.5, 1e30, -1e-30, np.nextafter(1, 2), np.nextafter(-1, -2),
            *rng.normal(size=10) * 2]
    for dt in (np.float32, np.float64):
        for a in vals:
            for b in vals:
                x = np.array([a, b], dtype=dt)
                got = check_action(x)
                assert got.dtype == np.float64
                assert got.tobytes() == np.clip(x.astype(np.float64), -1.0, 1.0).tobytes()
    assert check_action([2, -0.5]).tolist() == [1.0, -0.5] and check_action(np.array([3, 0])).tolist() == [1.0, 0.0]
    for bad, msg in (([np.nan, 0.0], "finite"), (np.array([0.0, np.inf], np.float32), "finite"),
                     (np.zeros(3), "shape"), (np.zeros((1, 2)), "shape"), (["a", "b"], "numeric"),
                     (np.array([1j, 0]), "real-valued")):
        with pytest.raises(ValueError, match=msg):
            check_action(bad)
