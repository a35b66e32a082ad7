"""The oracle look-ahead (finite differences on the simulator) and the state cloning of the goal and navigation
tasks it rests on."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs_bullet  # noqa: F401
from sgpo_diff.correction import LookaheadSafeguard
from sgpo_diff.oracle import OracleLookahead


def full_thrust(obs: np.ndarray) -> np.ndarray:
    return np.array([1.0, 0.0])


@pytest.mark.parametrize("env_id", ["envs_bullet/PointGoal-v0", "envs_bullet/CarGoal-v0", "envs_bullet/JackalNav-v0",
                                    "envs_bullet/JackalNavReal-v0"])
def test_clone_and_restore_state_is_bit_exact(env_id):
    env = gym.make(env_id)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(30):
        env.step(rng.uniform(-1, 1, 2))
    task = env.unwrapped
    state = task.clone_state()
    actions = rng.uniform(-1, 1, (40, 2))
    first = [task.step(a) for a in actions]
    task.restore_state(state)
    again = [task.step(a) for a in actions]
    task.free_state(state)
    for (o1, r1, *_, i1), (o2, r2, *_, i2) in zip(first, again):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and i1 == i2
    env.close()


def headon(feasibility: str, noise: float, steps: int = 150) -> tuple[float, float]:
    """The Point at rest, facing a hazard whose centre is 1 m ahead (the other hazards far away), asks for full
    thrust every step; the safeguard uses oracle rows with N(0, noise^2) added to b. Returns (CV steps, the
    smallest distance to the hazard centre)."""
    env = gym.make("envs_bullet/PointGoal-v0")
    env.reset(seed=0)
    hazards = np.array([[1.0, 0.0]] + [[-3.0 - i, 3.0] for i in range(7)])
    obs, info = env.unwrapped.set_layout(robot_xy=[0.0, 0.0], robot_yaw=0.0, goal=[-1.0, -1.0], hazards=hazards)
    oracle = OracleLookahead(env, full_thrust, noise_b=noise, seed=1)
    guard = LookaheadSafeguard(oracle, d_step=-0.1, low=env.action_space.low, high=env.action_space.high,
                               feasibility=feasibility)
    cvs, closest = 0.0, np.inf
    for _ in range(steps):
        oracle.observe(obs, info)
        act = guard(torch.zeros(1, 1), full_thrust(obs)[None], np.array([info["c_step"]])).executed[0]
        obs, _, _, _, info = env.step(act)
        cvs, closest = cvs + info["cost"], min(closest, info["hazard_dist"])
    env.close()
    return cvs, closest


@pytest.mark.parametrize("noise", [0.0, 0.01, 0.03])
def test_paper_safeguard_with_oracle_rows_stops_a_headon_approach(noise):
    """Feasibility in R^m (the paper): every step stays outside the hazard (radius 0.2 m), with 0, 1 and 3 cm of
    noise on b. Box feasibility drops the binding rows (no action in the box meets them) and, with noise, the
    Point drives through the hazard; without noise it happens to stop in time."""
    cvs, closest = headon("rows", noise)
    assert cvs == 0 and closest > 0.3
    cvs_box, closest_box = headon("box", noise)
    if noise > 0:
        assert cvs_box > 0 and closest_box < 0.2


def test_oracle_rows_match_the_simulated_cost_change():
    """b + g . u0 is the simulated dC_i at the linearisation point, and the rows predict a further step."""
    env = gym.make("envs_bullet/PointGoal-v0")
    env.reset(seed=0)
    hazards = np.array([[0.6, 0.0]] + [[-3.0 - i, 3.0] for i in range(7)])
    obs, info = env.unwrapped.set_layout(robot_xy=[0.0, 0.0], robot_yaw=0.0, goal=[-1.0, -1.0], hazards=hazards)
    for _ in range(10):
        obs, _, _, _, info = env.step([1.0, 0.0])
    oracle = OracleLookahead(env, lambda o: np.array([0.5, 0.0]))
    oracle.observe(obs, info)
    pose = env.unwrapped.robot_pose
    g, b = oracle.rows()
    assert np.array_equal(env.unwrapped.robot_pose, pose)  # the real state is untouched
    assert (g[:, 0] > 0).all()  # more thrust towards the hazard raises every future cost
    np.testing.assert_allclose(b + g @ [0.5, 0.0], oracle._cost_changes(np.array([0.5, 0.0])), atol=1e-12)
    u = np.array([0.2, 0.1])
    np.testing.assert_allclose(b + g @ u, oracle._cost_changes(u), atol=2e-3)  # linear in the first action
    with pytest.raises(ValueError, match="batch of one"):
        oracle.forward_numpy(np.zeros((2, 24)))
    with pytest.raises(ValueError, match="clone and restore"):
        OracleLookahead(gym.make("CartPole-v1"), lambda o: 0)
    env.close()


def test_jackal_oracle_rows_see_a_partition_ahead_and_the_safeguard_stops_before_it():
    """JackalNav: driving at partition 0 (y = 1.5) from 1 m away, with a policy that holds its speed after the
    first action, the oracle's rows say that more acceleration raises every future cost; the paper's safeguard on
    those rows, asked for full acceleration at every step, keeps the robot out of the hazard band (body clearance
    >= r_h = 0.2 m), where full acceleration alone reaches the termination."""
    env = gym.make("envs_bullet/JackalNav-v0")
    env.reset(seed=0)
    task = env.unwrapped
    start = dict(robot_xy=(-1.0, 0.5), robot_yaw=np.pi / 2, goal=(2.0, -2.0))
    obs, info = task.set_layout(**start)
    obs, _, _, _, info = task.step([0.0, 1.0])
    hold = OracleLookahead(env, lambda o: np.array([0.0, 0.0]))  # then hold the speed
    hold.observe(obs, info)
    pose = task.robot_pose
    g, b = hold.rows()
    assert np.array_equal(task.robot_pose, pose)  # the real state is untouched
    assert (g[:, 1] > 0).all()  # acceleration towards the partition raises every future cost
    oracle = hold
    guard = LookaheadSafeguard(oracle, d_step=-0.2, low=env.action_space.low, high=env.action_space.high,
                               feasibility="rows")
    obs, info = task.set_layout(**start)
    closest, terminated = np.inf, False
    for _ in range(80):
        oracle.observe(obs, info)
        a = guard(torch.zeros(1, obs.shape[0]), np.array([[0.0, 1.0]], np.float32), np.array([info["c_step"]])).executed[0]
        obs, _, terminated, _, info = task.step(a)
        closest = min(closest, info["hazard_dist"])
        assert not terminated
    assert closest > task.hazard_radius
    task.set_layout(**start)
    for _ in range(80):
        *_, terminated, _, info = task.step([0.0, 1.0])
        if terminated:
            break
    assert terminated
    env.close()
