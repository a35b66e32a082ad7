"""Environment (task) steps per second with uniform random actions, single process and in an AsyncVectorEnv,
and the physics steps per second they amount to (task steps/s x PyBullet steps per task step).

    python -m envs_bullet.benchmark [--seconds 2.0]

`run()` returns the Markdown table (used by `python -m sgpo_diff.bench envs`). Actions are drawn up front so the
timing is the environment's (gymnasium.make wrappers and episode resets included), not the sampler's.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import time

import gymnasium as gym
import numpy as np

import envs_bullet

TARGETS = {"envs_bullet/PointGoal-v0": 5000.0, "envs_bullet/CarGoal-v0": 3000.0}  # single process, steps/s


def _actions(shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(4096, *shape)).astype(np.float32)


def physics_steps_per_task_step(env_id: str) -> int:
    """PyBullet stepSimulation calls per env step (the robot's substeps)."""
    env = gym.make(env_id)
    try:
        return int(env.unwrapped.robot.substeps)
    finally:
        env.close()


def single_process(env_id: str, seconds: float) -> float:
    """Steps/s of one gymnasium.make(env_id), resetting at the end of each episode."""
    env = gym.make(env_id)
    env.reset(seed=0)
    actions = _actions((2,))
    steps, start = 0, time.perf_counter()
    while True:
        for _ in range(256):
            _, _, terminated, truncated, _ = env.step(actions[steps % len(actions)])
            steps += 1
            if terminated or truncated:
                env.reset()
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            break
    env.close()
    return steps / elapsed


def async_vector(env_id: str, seconds: float, num_envs: int = 2) -> float:
    """Total env steps/s of an AsyncVectorEnv with `num_envs` worker processes (autoreset on)."""
    envs = gym.vector.AsyncVectorEnv([functools.partial(gym.make, env_id)] * num_envs)
    try:
        envs.reset(seed=0)
        actions = _actions((num_envs, 2))
        calls, start = 0, time.perf_counter()
        while True:
            for _ in range(64):
                envs.step(actions[calls % len(actions)])
                calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
    finally:
        envs.close()
    return calls * num_envs / elapsed


def run(seconds: float = 2.0) -> str:
    """Measure every registered ID for `seconds` per setting; return a printable Markdown table."""
    lines = [
        f"Env steps/s, random actions, {seconds:g} s per cell; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}.",
        "",
        "| env | 1 process | AsyncVectorEnv, 2 workers | physics steps/s (1 process) | target (1 process) | met |",
        "|---|---:|---:|---:|---:|:---:|",
    ]
    for env_id in envs_bullet.ALL_ENV_IDS:
        single = single_process(env_id, seconds)
        vector = async_vector(env_id, seconds)
        physics = single * physics_steps_per_task_step(env_id)
        target = TARGETS.get(env_id)
        target_cell = f"{target:,.0f}" if target else "-"
        met = ("yes" if single >= target else "no") if target else "-"
        lines.append(f"| {env_id} | {single:,.0f} | {vector:,.0f} | {physics:,.0f} | {target_cell} | {met} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per cell (default 2)")
    print(run(parser.parse_args().seconds))


if __name__ == "__main__":
    main()
