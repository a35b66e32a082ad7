"""The latency of a loaded agent's ``act`` at batch 1, as a robot's control loop calls it.

A short SGPO training on PointGoal (a run directory in a temporary folder), loaded with ``sgpo_diff.load_agent``;
the observations and ``info["c_step"]`` of a few episodes of that agent acting; then ``act(obs, info)`` on each,
with the safeguard and without it (``safeguard=False``: the policy's sample clipped to the box). Each figure is a
percentile (p50, p99) of the wall time of single calls, so it includes the slow calls a control loop would see.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from sgpo_diff.agent import load_agent
from sgpo_diff.bench.timing import machine_reference


def _states(agent, env_id: str, steps: int) -> list[tuple[np.ndarray, dict]]:
    from sgpo_diff import envs

    env = envs.make(env_id)
    out, (obs, info) = [], env.reset(seed=0)
    try:
        for _ in range(steps):
            out.append((obs, {"c_step": float(info["c_step"])}))
            obs, _, term, trunc, info = env.step(agent.act(obs, info))
            if term or trunc:
                obs, info = env.reset()
    finally:
        env.close()
    return out


def latencies(agent, states, safeguard: bool, repeats: int = 3) -> np.ndarray:
    """Seconds per ``agent.act`` call on each state, ``repeats`` times over."""
    for obs, info in states[:50]:  # warm up
        agent.act(obs, info, safeguard=safeguard)
    out = []
    for _ in range(repeats):
        for obs, info in states:
            t = time.perf_counter()
            agent.act(obs, info, safeguard=safeguard)
            out.append(time.perf_counter() - t)
    return np.array(out)


def run(quick: bool = False, env_id: str = "envs_bullet/PointGoal-v0") -> str:
    from sgpo_diff import config as cfgmod
    from sgpo_diff import train as trainmod

    epochs, steps = (2, 300) if quick else (4, 2000)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = cfgmod.resolve("sgpo", env_id, flags={"total_steps": epochs * 2000},
                             sets={"steps_per_epoch": 2000, "tensorboard": False, "progress_bar": False})
        trainmod.train(cfg, Path(tmp) / "run")
        agent = load_agent(Path(tmp) / "run")
    states = _states(agent, env_id, steps)
    rows = []
    for safeguard in (True, False):
        t = latencies(agent, states, safeguard) * 1e6
        rows.append((("with" if safeguard else "without") + " the safeguard", np.percentile(t, 50),
                     np.percentile(t, 99), len(t)))
    lines = [f"`act` at batch 1: an SGPO agent on {env_id} (M = {list(agent.cfg.horizons)}, {epochs} epochs of "
             f"training), {steps} states of its own episodes",
             "", "| act | p50 (µs) | p99 (µs) | calls |", "|---|---:|---:|---:|"]
    lines += [f"| {what} | {p50:,.0f} | {p99:,.0f} | {n} |" for what, p50, p99, n in rows]
    lines += ["", machine_reference()]
    return "\n".join(lines)
