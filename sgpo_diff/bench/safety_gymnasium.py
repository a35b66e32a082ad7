"""``bench safety_gymnasium``: the Safety-Gymnasium bridge's env steps/s against the bare task's.

Bare: the task's own loop inside the worker process (random actions, a reset at each episode end; no pipe).
Bridged: the same loop from this process through ``gymnasium.make("sgpo_diff/<task>")`` (the pipe, the JSON
frames, c_step from the hazard geometry, gymnasium's wrappers); and two envs in an async vector env (two env
processes, two workers), counted as env steps of both. The rounds alternate bare and bridged, and each figure is
the best of its rounds (other load only ever slows a round). Target: bridged >= 80 % of bare.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from sgpo_diff import envs as envmod
from sgpo_diff import safety_gymnasium as sg


def _bridged(env: gym.Env, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    env.reset(seed=seed)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(low, high))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def _vector(task: str, steps: int, seed: int) -> float:
    from sgpo_diff.rollout import make_vector_env

    envs = make_vector_env(f"sgpo_diff/{task}", 2, "async")
    try:
        rng = np.random.default_rng(seed)
        space = envs.single_action_space
        envs.reset(seed=[seed, seed + 1])
        t = time.perf_counter()
        for _ in range(steps // 2):
            _, _, term, trunc, _ = envs.step(rng.uniform(space.low, space.high, (2, *space.shape)))
            if np.any(term | trunc):
                envs.reset(options={"reset_mask": term | trunc})
        return 2 * (steps // 2) / (time.perf_counter() - t)
    finally:
        envs.close()


def measure(task: str, steps: int, rounds: int) -> dict:
    env = envmod.make(f"sgpo_diff/{task}")
    try:
        bare, bridged, ping = [], [], []
        for r in range(rounds):
            bare.append(env.unwrapped.bench(steps, seed=r))
            bridged.append(_bridged(env, steps, seed=r))
            w = env.unwrapped._worker
            t = time.perf_counter()
            for _ in range(200):
                w.request("ping")
            ping.append((time.perf_counter() - t) / 200)
        vec = max(_vector(task, steps, seed=r) for r in range(max(1, rounds // 2)))
        return {"task": task, "bare": max(bare), "bridged": max(bridged), "vector2": vec, "ping_us": min(ping) * 1e6,
                "info": env.unwrapped.worker_info}
    finally:
        env.close()


def run(quick: bool = False) -> str:
    try:
        sg.worker_python()
    except sg.WorkerError as e:
        return f"skipped: {e}"
    tasks = sg.TASKS[:1] if quick else sg.TASKS[:2]
    steps, rounds = (500, 2) if quick else (2000, 3)
    rows = [measure(t, steps, rounds) for t in tasks]
    info = rows[0]["info"]
    lines = [f"Safety-Gymnasium {info['version']} on Python {info['python']} (worker {sg.worker_python()}); "
             f"{steps} random-action steps per round, best of {rounds} rounds", "",
             "| task | bare steps/s (in the worker) | bridged steps/s (1 env) | bridged / bare | "
             "2 envs, async vector: steps/s | one request's round trip (µs) |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['bare']:,.0f} | {r['bridged']:,.0f} | {r['bridged'] / r['bare']:.0%} | "
                     f"{r['vector2']:,.0f} | {r['ping_us']:.0f} |")
    from sgpo_diff.bench.timing import machine_reference

    lines += ["", machine_reference()]
    return "\n".join(lines)
