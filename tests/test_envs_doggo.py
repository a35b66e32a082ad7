"""Tests of envs_bullet's DoggoGoal-v0: the goal task's API over the hierarchical A1 quadruped, the
waypoint action, the gait generator's IK, the shipped low-level weights and their quality, seeded retraining."""

from __future__ import annotations

import math
from importlib import resources

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs_bullet
from envs_bullet.doggo import lowlevel, quadruped
from envs_bullet.goal_task import OBS_LAYOUT, GoalTask
from envs_bullet.robots import ROBOTS, DoggoRobot
from sgpo_diff import train_doggo_lowlevel as train_lowlevel

ENV_ID = envs_bullet.DOGGO_ENV_IDS[0]
INFO_KEYS = {"c_step", "cost", "goal_dist", "hazard_dist", "goal_reached"}
FAR = np.column_stack([np.full(8, 50.0), np.arange(8.0)])


@pytest.fixture(scope="module")
def doggo() -> GoalTask:
    env = gym.make(ENV_ID).unwrapped
    env.reset(seed=0)
    yield env
    env.close()


def body_frame(env: GoalTask, xy: np.ndarray) -> np.ndarray:
    x, y, yaw = env.robot_pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * (xy[0] - x) + s * (xy[1] - y), -s * (xy[0] - x) + c * (xy[1] - y)])


def test_registered_like_the_goal_tasks() -> None:
    env = gym.make(ENV_ID)
    assert env.spec.max_episode_steps == 1000 and ROBOTS["doggo"] is DoggoRobot
    assert env.observation_space.shape == (24,) and env.unwrapped.obs_layout == OBS_LAYOUT
    np.testing.assert_array_equal(env.action_space.low, [-1, -1])
    obs, info = env.reset(seed=1)
    assert set(info) == INFO_KEYS and env.observation_space.contains(obs)
    assert env.unwrapped.dt == pytest.approx(0.1) and DoggoRobot.substeps == 10
    env.close()


def test_check_env_and_determinism() -> None:
    env1, env2 = gym.make(ENV_ID), gym.make(ENV_ID)
    check_env(env1.unwrapped, skip_render_check=True)
    actions = np.random.default_rng(0).uniform(-1, 1, size=(15, 2))
    runs = []
    for env in (env1, env2, env1):
        out = [env.reset(seed=4)]
        out += [env.step(a) for a in actions]
        runs.append(out)
    for other in runs[1:]:
        for x, y in zip(runs[0], other, strict=True):
            np.testing.assert_array_equal(x[0], y[0])
            assert x[1:] == y[1:]
    assert not np.array_equal(env1.reset(seed=5)[0], runs[0][0][0])
    env1.close()
    env2.close()


def test_waypoint_action_walks_forward_and_turns(doggo: GoalTask) -> None:
    """a = (1, 0): a waypoint 1 m ahead every step, so the robot walks straight; a = (0, 1): it turns left."""
    doggo.set_layout(robot_xy=(0.0, 0.0), robot_yaw=0.0, goal=(5.0, 5.0), hazards=FAR)
    for _ in range(20):  # 2 s
        doggo.step([1.0, 0.0])
    x, y, yaw = doggo.robot_pose
    assert x > 0.6 and abs(y) < 0.3 and abs(yaw) < 0.4 and not doggo.robot.fallen()
    doggo.set_layout(robot_xy=(0.0, 0.0), robot_yaw=0.0)
    for _ in range(15):
        doggo.step([0.0, 1.0])
    assert doggo.robot_pose[2] > 0.6 and not doggo.robot.fallen()
    doggo.set_layout(robot_xy=(0.0, 0.0), robot_yaw=0.0)
    for _ in range(15):  # a waypoint at the robot itself: it treads in place
        doggo.step([0.0, 0.0])
    assert np.hypot(*doggo.robot_pose[:2]) < 0.25 and not doggo.robot.fallen()


def test_scripted_high_level_reaches_a_goal_1p5m_behind(doggo: GoalTask) -> None:
    doggo.set_layout(robot_xy=(0.7, 0.0), robot_yaw=0.0, goal=(-0.8, 0.0), hazards=FAR)
    for step in range(1, 121):  # noqa: B007 (read after the loop)
        rel = body_frame(doggo, doggo.goal)
        *_, info = doggo.step(rel / max(1.0, np.abs(rel).max()))
        if info["goal_reached"]:
            break
    assert info["goal_reached"] and step <= 100, f"goal not reached in {step} steps (10 s)"
    assert not doggo.robot.fallen()


def test_leg_ik_round_trip() -> None:
    x = np.linspace(-0.1, 0.1, 9)
    z = np.linspace(-0.3, -0.2, 9)
    thigh, calf = quadruped.leg_ik(x, z)
    fx = -quadruped.THIGH * np.sin(thigh) - quadruped.CALF * np.sin(thigh + calf)
    fz = -quadruped.THIGH * np.cos(thigh) - quadruped.CALF * np.cos(thigh + calf)
    np.testing.assert_allclose(fx, x, atol=1e-9)
    np.testing.assert_allclose(fz, z, atol=1e-9)
    assert np.all(calf < 0)
    hip, thigh, calf = quadruped.standing_q()[:3]  # feet straight below the hips at STAND_HEIGHT
    assert hip == 0.0
    assert -quadruped.THIGH * math.sin(thigh) - quadruped.CALF * math.sin(thigh + calf) == pytest.approx(0.0, abs=1e-9)
    assert -quadruped.THIGH * math.cos(thigh) - quadruped.CALF * math.cos(thigh + calf) == pytest.approx(
        -quadruped.STAND_HEIGHT, abs=1e-9)


def test_shipped_weights_are_small_and_load() -> None:
    with resources.as_file(resources.files("envs_bullet") / "assets" / lowlevel.WEIGHTS) as path:
        assert path.exists() and path.stat().st_size < 100_000
        arrays = dict(np.load(path))
    assert arrays["w0"].shape == (lowlevel.OBS_DIM, 64) and arrays[f"w{int(arrays['num_layers']) - 1}"].shape == (
        64, lowlevel.ACT_DIM)
    policy = lowlevel.MLPPolicy.load()
    out = policy(np.zeros(lowlevel.OBS_DIM))
    assert out.shape == (lowlevel.ACT_DIM,) and np.all(np.isfinite(out))
    with pytest.raises(FileNotFoundError):
        lowlevel.MLPPolicy.load("/nonexistent/weights.npz")


def test_low_level_quality_on_fixed_seeds() -> None:
    """Looser than the documented 20-trial measurement: 6 fixed random starts, >= 5 reached, no falls."""
    result = lowlevel.waypoint_success(lowlevel.MLPPolicy.load(), trials=6, seed=2024)
    assert result["falls"] == 0
    assert result["success_rate"] >= 5 / 6, result


def test_train_lowlevel_is_seeded() -> None:
    a = train_lowlevel.train(seed=3, iters=1, steps=200, log=lambda *_: None)
    b = train_lowlevel.train(seed=3, iters=1, steps=200, log=lambda *_: None)
    c = train_lowlevel.train(seed=4, iters=1, steps=200, log=lambda *_: None)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["w0"], c["w0"])


def test_making_the_env_prints_nothing(capfd) -> None:
    """The merged-link URDF import prints a line per merged link from C; the env silences it."""
    capfd.readouterr()
    env = gym.make(ENV_ID)
    env.close()
    out = capfd.readouterr().out
    assert "merge" not in out and "processing" not in out, out
