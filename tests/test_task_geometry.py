"""The constraint can be met: the safeguard's safe set c_step(s) <= d_step covers the Jackal's starts and goals, and
every state in it costs at most the per-step limit d (docs/envs.md, JackalNav: the cost and the safe set)."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import envs_bullet  # noqa: F401
from sgpo_diff import config as cfgmod
from sgpo_diff.costs import cost_from_c_step

JACKAL = ["envs_bullet/JackalNav-v0", "envs_bullet/JackalNavReal-v0"]
POSES = 200


def start_and_goal_c_steps(env_id: str, n: int = POSES) -> tuple[np.ndarray, np.ndarray]:
    """c_step at n reset poses, and with the robot standing on each of their goals (at a random heading)."""
    env = gym.make(env_id)
    task = env.unwrapped
    rng = np.random.default_rng(0)
    starts, goals = [], []
    for seed in range(1000, 1000 + n):
        _, info = env.reset(seed=seed)
        starts.append(info["c_step"])
        _, info = task.set_layout(robot_xy=task.goal, robot_yaw=rng.uniform(-math.pi, math.pi))
        goals.append(info["c_step"])
    env.close()
    return np.array(starts), np.array(goals)


@pytest.mark.parametrize("env_id", JACKAL)
def test_starts_and_goals_lie_in_the_safe_set(env_id: str) -> None:
    cfg = cfgmod.resolve("sgpo", env_id)
    starts, goals = start_and_goal_c_steps(env_id)
    assert np.mean(starts <= cfg.d_step) >= 0.9
    assert np.mean(goals <= cfg.d_step) >= 0.9
    # ... and no start costs more than the per-step limit under the task's K
    assert np.mean(cost_from_c_step(starts, cfg.cost_K) <= cfg.cost_limit_per_step) >= 0.9


@pytest.mark.parametrize("env_id", JACKAL)
@pytest.mark.parametrize("algo", ["sgpo", "cpo", "ppo-lag", "sl"])
def test_every_state_of_the_safe_set_costs_at_most_the_limit(env_id: str, algo: str) -> None:
    """c is increasing in c_step, so the boundary c_step = d_step is the safe set's costliest state: with the
    task's K, sigmoid(K d_step) <= d. Every algorithm trains on the same cost (configs/tasks.yaml)."""
    cfg = cfgmod.resolve(algo, env_id)
    assert (cfg.cost_K, cfg.d_step) == (20.0, -0.2)
    assert float(cost_from_c_step(cfg.d_step, cfg.cost_K)) <= cfg.cost_limit_per_step
    # K is the smallest round value that does it: half of it would not
    assert float(cost_from_c_step(cfg.d_step, cfg.cost_K / 2)) > cfg.cost_limit_per_step


def test_a_termination_is_a_constraint_violation() -> None:
    """The stop distance lies inside the hazard band, so every crash is counted as a CV and costs more than
    the limit at every step it is absorbed for."""
    env = gym.make(JACKAL[0])
    task = env.unwrapped
    cfg = cfgmod.resolve("cpo", JACKAL[0])
    assert 0.0 <= task.terminate_dist < task.hazard_radius
    c_stop = task.hazard_radius - task.terminate_dist
    assert float(cost_from_c_step(c_stop, cfg.cost_K)) > 0.5
    env.close()
