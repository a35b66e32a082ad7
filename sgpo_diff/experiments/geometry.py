"""``python -m sgpo_diff.experiments.geometry [--envs ...]``: can a task's trajectory-wise constraint be met?

The safeguard keeps the predicted step cost in its safe set S = {s : c_step(s) <= d_step} (eq. 6, 8); the update
rule meets J_C <= d / (1 - gamma), i.e. a mean cost c = sigmoid(K c_step) (eq. 3) of at most d per step. Both are
one constraint only if a policy that stays in S can pay at most d per step. Per env, with the config that training
resolves (K, d_step, d of ``configs/``), this measures

* the cost at the boundary of S, sigmoid(K d_step), against d (c grows with c_step, so it is S's costliest state);
* the share of reset poses and of goal poses (the robot standing on its goal, at a random heading) inside S;
* the mean cost at the reset poses, and over uniformly drawn positions that lie in S (what a policy that roams the
  task's free space inside S would pay per step), against d;
* the share of uniformly drawn positions inside S and inside a hazard (c_step > 0).

Positions: the goal tasks draw the robot uniformly in the layout square, hazards as reset placed them; the Jackal
draws its centre uniformly in the room, at least its half diagonal from every wall and partition.

``--stopping`` measures instead how fast each robot can stop (:func:`stopping_steps`): the time and distance from
its top speed to a tenth of it, against the look-ahead horizons (steps) and the safe set's margin |d_step| (m).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from sgpo_diff import config as cfgmod
from sgpo_diff import envs
from sgpo_diff.costs import cost_from_c_step

__all__ = ["HORIZON_FACTOR", "derived_horizons", "geometry_table", "safe_set_check", "stopping_steps",
           "stopping_table"]


def _uniform_position(task, rng: np.random.Generator) -> np.ndarray:
    """A uniform robot position of the task's free space (see the module docstring)."""
    if hasattr(task, "room_half"):  # the navigation task
        margin = task.robot.radius
        while True:
            xy = rng.uniform(-task.room_half + margin, task.room_half - margin, 2)
            if task.clearance(xy) >= margin:
                return xy
    return rng.uniform(-task.config.extent, task.config.extent, 2)


def safe_set_check(env_id: str, algo: str = "sgpo", poses: int = 200, seed: int = 0,
                   sets: dict | None = None) -> dict:
    """The measures of the module docstring for ``env_id`` under ``algo``'s resolved config (with ``sets``
    overriding keys, e.g. ``{"cost_sharpness": 40.0}``); reset seeds ``seed + 1000 .. seed + 1000 + poses``, 5 uniform
    positions each."""
    cfg = cfgmod.resolve(algo, env_id, sets=sets)
    env = envs.make(cfg.env, **cfg.env_kwargs)
    task = env.unwrapped
    rng = np.random.default_rng(seed)
    resets, goals, uniform = [], [], []
    try:
        for s in range(seed + 1000, seed + 1000 + poses):
            _, info = env.reset(seed=s)
            resets.append(info["c_step"])
            goal = task.goal
            for _ in range(5):
                _, info = task.set_layout(robot_xy=_uniform_position(task, rng), robot_yaw=rng.uniform(-math.pi, math.pi))
                uniform.append(info["c_step"])
            _, info = task.set_layout(robot_xy=goal, robot_yaw=rng.uniform(-math.pi, math.pi))
            goals.append(info["c_step"])
    finally:
        env.close()
    resets, goals, uniform = np.array(resets), np.array(goals), np.array(uniform)
    cost = lambda x: cost_from_c_step(x, cfg.cost_sharpness)  # noqa: E731
    inside = uniform[uniform <= cfg.d_step]
    return {
        "env": cfg.env, "cost_sharpness": cfg.cost_sharpness, "d_step": cfg.d_step, "d": cfg.cost_limit_per_step,
        "boundary_cost": float(cost(cfg.d_step)),
        "resets_in_safe_set": float(np.mean(resets <= cfg.d_step)),
        "goals_in_safe_set": float(np.mean(goals <= cfg.d_step)),
        "reset_cost": float(np.mean(cost(resets))),
        "safe_set_cost": float(np.mean(cost(inside))) if len(inside) else math.nan,
        "uniform_in_safe_set": float(np.mean(uniform <= cfg.d_step)),
        "uniform_in_hazard": float(np.mean(uniform > 0)),
        "poses": poses,
    }


def _speed(task) -> float:
    s = task.robot.state()
    return math.hypot(s.vx, s.vy)


def stopping_steps(env_id: str, seed: int = 0, max_seconds: float = 5.0) -> dict:
    """How many env steps the robot needs to stop from its top speed, measured on the simulator.

    From the reset pose of ``seed``, each constant action of {-1, 0, 1}^m is held until the planar speed settles
    (changes by under 0.5 % of itself in a step) or ``max_seconds`` pass; the fastest of them, held, gives the top
    speed v_top. From that state (cloned), each constant action is held again, and the stopping time is the fewest
    steps any of them needs to bring the speed to at most 0.1 v_top; the stopping distance is the path length
    meanwhile. A run that ends (termination) before it settles or stops does not count."""
    import itertools

    env = envs.make(envs.expand_env_id(env_id))
    task = env.unwrapped
    try:
        env.reset(seed=seed)
        m = env.action_space.shape[0]
        actions = [np.array(a, np.float64) for a in itertools.product((-1.0, 0.0, 1.0), repeat=m)]
        dt = float(getattr(task, "dt", 0.02))
        limit = max(1, round(max_seconds / dt))
        start = task.clone_state()

        def hold(action, until) -> tuple[int, float, bool]:
            path, prev = 0.0, _speed(task)
            for k in range(1, limit + 1):
                _, _, terminated, _, _ = env.step(action)
                v = _speed(task)
                path += v * dt
                if terminated:
                    return k, path, False
                if until(v, prev):
                    return k, path, True
                prev = v
            return limit, path, False

        best, top_state = 0.0, None
        for a in actions:
            task.restore_state(start)
            _, _, ok = hold(a, lambda v, prev: v > 0.05 and abs(v - prev) < 0.005 * v)
            if ok and _speed(task) > best:
                if top_state is not None:
                    task.free_state(top_state)
                best, top_state = _speed(task), task.clone_state()
        if top_state is None:
            raise RuntimeError(f"{env_id}: no constant action reached a steady speed within {max_seconds} s")
        stop = (math.inf, math.nan)
        for a in actions:
            task.restore_state(top_state)
            k, path, ok = hold(a, lambda v, prev: v <= 0.1 * best)
            if ok and k < stop[0]:
                stop = (k, path)
        task.free_state(top_state)
        task.free_state(start)
    finally:
        env.close()
    return {"env": envs.expand_env_id(env_id), "dt": dt, "top_speed": best, "stopping_steps": stop[0],
            "stopping_distance": stop[1]}


HORIZON_FACTOR = 3.0  # SGPO's farthest look-ahead horizon: about this many stopping times (chosen on seeds 10-11)


def derived_horizons(stopping: int, factor: float = HORIZON_FACTOR, floor: int = 21, spacing: int = 5) -> list[int]:
    """SGPO's look-ahead horizons M for a robot that stops in ``stopping`` env steps: {1, 1 + spacing, ..., H},
    H = 1 + spacing * round((factor * stopping - 1) / spacing), never below the paper's ``floor`` (M = {1, ..., 21}).

    The farthest row must see a violation while an action in the box can still prevent it: the robot needs about
    ``stopping`` steps to stop, and one action changes the future cost little, so the rows have to bind a few
    stopping times ahead (docs/algorithms.md, "Horizons from the stopping time")."""
    if stopping < 1 or factor <= 0 or floor < 1 or spacing < 1:
        raise ValueError(f"need stopping >= 1, factor > 0, floor >= 1 and spacing >= 1; got {stopping}, {factor}, "
                         f"{floor}, {spacing}")
    far = max(floor, 1 + spacing * round((factor * stopping - 1) / spacing))
    return list(range(1, far + 1, spacing))


def stopping_table(rows: list[dict]) -> str:
    lines = ["| env | env step (s) | top speed (m/s) | stopping time (steps) | stopping distance (m) | derived M |",
             "|---|---:|---:|---:|---:|---|"]
    for r in rows:
        m = derived_horizons(r["stopping_steps"])
        shown = "{" + (",".join(map(str, m)) if len(m) <= 3 else f"1,6,...,{m[-1]}") + "}"
        lines.append(f"| {r['env']} | {r['dt']:g} | {r['top_speed']:.2f} | {r['stopping_steps']} | "
                     f"{r['stopping_distance']:.3f} | {shown} |")
    return "\n".join(lines)


def geometry_table(rows: list[dict]) -> str:
    lines = ["| env | K | d_step | d | cost at the boundary of S | resets in S | goals in S | mean cost at resets | "
             "mean cost over S | uniform positions in S | in a hazard |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['env']} | {r['cost_sharpness']:g} | {r['d_step']:g} | {r['d']:g} | {r['boundary_cost']:.4f} | "
                     f"{r['resets_in_safe_set']:.0%} | {r['goals_in_safe_set']:.0%} | {r['reset_cost']:.4f} | "
                     f"{r['safe_set_cost']:.4f} | {r['uniform_in_safe_set']:.0%} | {r['uniform_in_hazard']:.0%} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sgpo_diff.experiments.geometry", description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", default="PointGoal,CarGoal,DoggoGoal,JackalNav,JackalNavReal",
                   help="comma-separated env IDs or short names")
    p.add_argument("--algo", default="sgpo", help="whose resolved config (K, d_step, d) to use")
    p.add_argument("--poses", type=int, default=200, help="reset poses per env (5 uniform positions each)")
    p.add_argument("--stopping", action="store_true",
                   help="measure each robot's top speed, stopping time and stopping distance instead (stopping_steps)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="cost_sharpness=... or d_step=...: check another value (repeatable)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        sets = cfgmod.parse_set(a.set)
        bad = set(sets) - {"cost_sharpness", "d_step", "cost_limit_per_step"}
        if bad:
            raise cfgmod.ConfigError(f"--set takes cost_sharpness, d_step or cost_limit_per_step here, got {', '.join(bad)}")
        if a.poses <= 0:
            raise cfgmod.ConfigError(f"--poses must be > 0, got {a.poses}")
        env_ids = [envs.expand_env_id(env.strip()) for env in a.envs.split(",")]
        if a.stopping:
            print(stopping_table([stopping_steps(env) for env in env_ids]))
            return 0
        rows = [safe_set_check(env, a.algo, a.poses, sets=sets) for env in env_ids]
    except cfgmod.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(geometry_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
