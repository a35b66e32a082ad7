"""The constraint can be met: the safeguard's safe set c_step(s) <= d_step covers the Jackal's starts and goals, and
on every task every state in it costs at most the per-step limit d (docs/envs.md, "The cost and the safe set")."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs_bullet  # noqa: F401
from sgpo_diff import config as cfgmod
from sgpo_diff import envs
from sgpo_diff.costs import cost_from_c_step, safe_set_sharpness
from sgpo_diff.experiments import geometry

JACKAL = ["envs_bullet/JackalNav-v0", "envs_bullet/JackalNavReal-v0"]


@pytest.mark.parametrize("env_id", JACKAL)
def test_starts_and_goals_lie_in_the_safe_set(env_id: str) -> None:
    r = geometry.safe_set_check(env_id, poses=100)
    assert r["resets_in_safe_set"] >= 0.9 and r["goals_in_safe_set"] >= 0.9
    assert r["boundary_cost"] <= r["d"]  # ... so a policy that stays in the safe set meets the limit:
    assert r["safe_set_cost"] <= r["d"] and r["reset_cost"] <= r["d"]


def test_the_check_reads_the_poses_it_reports() -> None:
    """Independent of the module: the reset poses' c_step, from the env itself, against the reported share."""
    env = gym.make(JACKAL[0])
    c = np.array([env.reset(seed=s)[1]["c_step"] for s in range(1000, 1040)])
    env.close()
    r = geometry.safe_set_check(JACKAL[0], poses=40)
    assert r["resets_in_safe_set"] == np.mean(c <= -0.2)
    assert r["reset_cost"] == pytest.approx(np.mean(cost_from_c_step(c, 20.0)))
    # under the paper's K = 10 the same poses cost more, and the boundary more than the limit
    r10 = geometry.safe_set_check(JACKAL[0], poses=40, sets={"cost_sharpness": 10.0})
    assert r10["boundary_cost"] > r10["d"] and r10["reset_cost"] > r["reset_cost"]


def test_geometry_command_prints_a_table_and_refuses_other_keys(capsys) -> None:
    assert geometry.main(["--envs", "JackalNav", "--poses", "3"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("| env | K | d_step |") and "| envs_bullet/JackalNav-v0 | 20 | -0.2 | 0.025 | 0.0180 |" in out
    assert geometry.main(["--envs", "JackalNav", "--set", "gamma=0.5"]) == 2
    assert "cost_sharpness, d_step or cost_limit_per_step" in capsys.readouterr().err


@pytest.mark.parametrize("env_id", ["envs_bullet/PointGoal-v0", "envs_bullet/CarGoal-v0", "envs_bullet/DoggoGoal-v0",
                                    *JACKAL])
@pytest.mark.parametrize("algo", ["sgpo", "cpo", "ppo-lag", "sl"])
def test_every_state_of_the_safe_set_costs_at_most_the_limit(env_id: str, algo: str) -> None:
    """c is increasing in c_step, so the boundary c_step = d_step is the safe set's costliest state: with the
    task's K, sigmoid(K d_step) <= d. Every algorithm trains on the same cost (configs/tasks.yaml)."""
    cfg = cfgmod.resolve(algo, env_id)
    assert (cfg.cost_sharpness, cfg.d_step) == ((20.0, -0.2) if env_id in JACKAL else (40.0, -0.1))
    assert cfg.cost_sharpness >= safe_set_sharpness(cfg.cost_limit_per_step, cfg.d_step)
    assert float(cost_from_c_step(cfg.d_step, cfg.cost_sharpness)) <= cfg.cost_limit_per_step
    # K is the smallest round value that does it: half of it, or the paper's 10, would not
    assert float(cost_from_c_step(cfg.d_step, cfg.cost_sharpness / 2)) > cfg.cost_limit_per_step
    assert float(cost_from_c_step(cfg.d_step, 10.0)) > cfg.cost_limit_per_step


def test_a_termination_is_a_constraint_violation() -> None:
    """The stop distance lies inside the hazard band, so every crash is counted as a CV and costs more than
    the limit at every step it is absorbed for."""
    env = gym.make(JACKAL[0])
    task = env.unwrapped
    cfg = cfgmod.resolve("cpo", JACKAL[0])
    assert 0.0 <= task.terminate_dist < task.hazard_radius
    c_stop = task.hazard_radius - task.terminate_dist
    assert float(cost_from_c_step(c_stop, cfg.cost_sharpness)) > 0.5
    env.close()


def test_stopping_steps_match_the_robots_dynamics():
    """The Point under full reverse thrust obeys m v' = -F - D v (docs/envs.md), so from v_top its speed reaches
    v_top / 10 after t = (m / D) ln((F + D v_top) / (F + D v_top / 10)); the Jackal's speed command falls by
    1 m/s^2 * 0.1 s per step, so from 1 m/s it needs 9 steps to 0.1 m/s, plus the lag of the wheel servos."""
    import math

    from envs_bullet.robots import point
    from sgpo_diff.experiments.geometry import stopping_steps, stopping_table

    pt = stopping_steps("PointGoal")
    m = point.MASS + 2 * point.SLIDER_MASS
    v = pt["top_speed"]
    t = m / point.DRAG * math.log((point.FORCE + point.DRAG * v) / (point.FORCE + point.DRAG * v / 10))
    assert 0.85 < v <= 1.0
    assert abs(pt["stopping_steps"] - t / pt["dt"]) <= 1.0
    jackal = stopping_steps("JackalNav")
    assert jackal["top_speed"] == pytest.approx(1.0, abs=0.02) and 9 <= jackal["stopping_steps"] <= 11
    assert "| envs_bullet/JackalNav-v0 | 0.1 |" in stopping_table([pt, jackal])


def test_sgpo_default_horizons_are_derived_from_each_robots_stopping_time():
    """configs/sgpo.yaml's per-task M is derived_horizons(stopping time measured on the simulator), and the rule
    itself: about HORIZON_FACTOR stopping times, on the 5-step grid, never below the paper's 21."""
    from sgpo_diff.experiments.geometry import derived_horizons, stopping_steps

    assert derived_horizons(14) == list(range(1, 42, 5)) and derived_horizons(2) == [1, 6, 11, 16, 21]
    assert derived_horizons(21)[-1] == 61 and derived_horizons(10)[-1] == 31
    with pytest.raises(ValueError, match="stopping >= 1"):
        derived_horizons(0)
    tasks = ("PointGoal", "CarGoal", "DoggoGoal", "JackalNav")
    for name in tasks:
        env = envs.expand_env_id(name)
        measured = stopping_steps(env)["stopping_steps"]
        assert cfgmod.resolve("sgpo", env).horizons == derived_horizons(measured), (name, measured)
    assert cfgmod.resolve("sgpo", "envs_bullet/JackalNavReal-v0").horizons == cfgmod.resolve("sgpo", "JackalNav").horizons
    assert cfgmod.resolve("sl", "envs_bullet/CarGoal-v0").horizons == [1]  # SL stays the Safety Layer
