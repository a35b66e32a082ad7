"""Environment (task) steps per second with uniform random actions, single process and in an AsyncVectorEnv,
and the physics steps per second they amount to (task steps/s x PyBullet steps per task step).

    python -m envs_bullet.benchmark [--seconds 2.0]
    python -m envs_bullet.benchmark --split envs_bullet/DoggoGoal-v0   # a task step against its physics alone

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


def split(env_id: str, blocks: int = 8, steps: int = 200) -> dict[str, float]:
    """Seconds per task step of ``env_id`` in one process (random actions) and of its PyBullet stepSimulation
    calls alone (the robot's substeps, run on the same client right after): the fastest of ``blocks`` blocks of
    ``steps`` steps each, so a busy machine disturbs the numbers less."""
    import pybullet as p

    env = gym.make(env_id)
    env.reset(seed=0)
    u = env.unwrapped
    actions = _actions((2,))
    full, physics = [], []
    try:
        for _ in range(blocks):
            t = time.perf_counter()
            for i in range(steps):
                _, _, terminated, truncated, _ = env.step(actions[i % len(actions)])
                if terminated or truncated:
                    env.reset()
            full.append((time.perf_counter() - t) / steps)
            t = time.perf_counter()
            for _ in range(steps):
                for _ in range(u.robot.substeps):
                    p.stepSimulation(physicsClientId=u.client)
            physics.append((time.perf_counter() - t) / steps)
    finally:
        env.close()
    return {"step_s": min(full), "physics_s": min(physics)}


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m envs_bullet.benchmark",
                                     description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("--seconds", type=float, default=2.0, help="measuring time per cell (default 2)")
    parser.add_argument("--split", metavar="ENV_ID", help="instead: one env's task step against its physics alone")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    if args.split:
        r = split(args.split)
        print(f"{args.split}: task step {r['step_s'] * 1e3:.3f} ms, of which stepSimulation {r['physics_s'] * 1e3:.3f} "
              f"ms ({r['physics_s'] / r['step_s']:.0%}); {1 / r['step_s']:,.0f} steps/s, physics-only bound "
              f"{1 / r['physics_s']:,.0f} steps/s")
        return
    print(run(args.seconds))


if __name__ == "__main__":
    main()
