"""``bench profile``: where one training epoch's time goes, per task.

A fresh run trains one epoch unprofiled (the warm-up: CasADi's solver build, allocators, caches), then resumes
(exactly) for one more epoch under ``cProfile``. The cumulative time of the functions that implement each part of
the loop is that part's time: env stepping (the vector env's ``step``), the policy's forward pass, the safeguard
(its look-ahead forward pass and the projection inside it), GAE and the batch, the policy update (for SGPO and CPO:
gradients, Fisher-vector products and conjugate gradients, the dual, the line search), the look-ahead fit of
eq. 12, the value fits, logging and the checkpoint. cProfile slows Python-level calls, so the parts' sum is more than
the unprofiled epoch (also given, from the run's progress.csv); the shares are what it is for.
"""

from __future__ import annotations

import cProfile
import csv
import inspect
import pstats
import tempfile
from pathlib import Path

from sgpo_diff import config as cfgmod
from sgpo_diff import nn as nnmod
from sgpo_diff.train import train

TASKS = ("envs_bullet/JackalNav-v0", "envs_bullet/DoggoGoal-v0", "sgpo_diff/SafetyPointGoal1-v0")


def _numpy_mlp_forward() -> tuple[str, int, str]:
    """The pstats key of the rollout's numpy policy forward (the function ``nn.numpy_mlp`` returns)."""
    lines, start = inspect.getsourcelines(nnmod.numpy_mlp)
    offset = next(i for i, line in enumerate(lines) if line.strip().startswith("def forward("))
    return (nnmod.__file__, start + offset, "forward")


# (part, depth, [(file suffix, function name)]): a part's time is the cumulative time of its functions (the first
# match of each), summed, but for a part in NESTED, whose functions call one another (SGPO's update is CPO's plus the
# guide loss), the largest; depth 1 parts lie inside the depth-0 part above them.
PARTS = [
    ("rollout", 0, [("sgpo_diff/rollout.py", "collect")]),
    ("env stepping", 1, [("gymnasium/vector/sync_vector_env.py", "step"),
                         ("gymnasium/vector/async_vector_env.py", "step"),
                         ("sgpo_diff/vector.py", "step")]),  # its envs step on threads cProfile does not see
    ("env resets (episode ends)", 1, [("sgpo_diff/rollout.py", "_reset_envs")]),
    ("policy forward", 1, [("POLICY", "forward")]),
    ("safeguard: look-ahead forward", 1, [("sgpo_diff/lookahead.py", "forward_numpy")]),
    ("safeguard: projection", 1, [("sgpo_diff/safeguard/__init__.py", "project")]),
    ("safeguard: all (rows, projection, clip, record)", 1, [("sgpo_diff/correction.py", "__call__")]),
    ("observation normaliser", 1, [("sgpo_diff/nn.py", "normalize"), ("sgpo_diff/nn.py", "update")]),
    ("GAE and batch", 0, [("sgpo_diff/buffer.py", "make_batch")]),
    ("policy update", 0, [("sgpo_diff/algos/sgpo.py", "update"), ("sgpo_diff/algos/cpo.py", "update"),
                          ("sgpo_diff/algos/ppo.py", "update"), ("sgpo_diff/algos/ppo_lag.py", "update"),
                          ("sgpo_diff/algos/rrl.py", "update")]),
    ("CPO: gradients", 1, [("sgpo_diff/algos/trust_region.py", "flat_grad")]),
    ("CPO: Fisher-vector products and CG", 1, [("sgpo_diff/algos/trust_region.py", "conjugate_gradient")]),
    ("CPO: dual (CasADi)", 1, [("sgpo_diff/algos/cpo_dual.py", "cpo_step")]),
    ("CPO: line search", 1, [("sgpo_diff/algos/trust_region.py", "line_search")]),
    ("SGPO: guide loss and safeguard statistics", 1, [("sgpo_diff/algos/sgpo.py", "guide"),
                                                     ("sgpo_diff/correction.py", "safeguard_stats"),
                                                     ("sgpo_diff/correction.py", "cv_sources")]),
    ("look-ahead fit (eq. 12)", 0, [("sgpo_diff/lookahead.py", "fit_lookahead")]),
    ("value fits", 0, [("sgpo_diff/nn.py", "fit_critic")]),
    ("logging", 0, [("sgpo_diff/train.py", "log")]),
    ("checkpoint", 0, [("sgpo_diff/train.py", "save_checkpoint")]),
]


NESTED = {"policy update"}


def _cumulative(table: dict, suffix: str, name: str) -> float:
    """The cumulative seconds of the functions ``name`` in files ending with ``suffix`` (``POLICY``: the numpy
    policy's forward)."""
    policy = _numpy_mlp_forward() if suffix == "POLICY" else None
    total = 0.0
    for (file, line, fname), (_, _, _, ct, _) in table.items():
        if (file, line, fname) == policy or (policy is None and fname == name
                                             and file.replace("\\", "/").endswith(suffix)):
            total += ct
    return total


def part_times(stats: pstats.Stats) -> dict[str, float]:
    """Seconds per part of :data:`PARTS` from a profile of one epoch."""
    table = stats.stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    out = {}
    for part, _, funcs in PARTS:
        times = [_cumulative(table, suffix, name) for suffix, name in funcs]
        out[part] = max(times) if part in NESTED else sum(times)
    return out


def profile_epoch(env: str, algo: str = "sgpo", steps_per_epoch: int | None = None, num_envs: int | None = None,
                  sets: dict | None = None) -> dict:
    """Train one warm-up epoch of ``algo`` on ``env``, then profile the next one; returns the parts' seconds, the
    profiled sum of the top-level parts, and the unprofiled warm epoch's rollout and update seconds."""
    with tempfile.TemporaryDirectory() as tmp:
        sets = {**(sets or {}), "tensorboard": False, "progress_bar": False, "logdir": tmp, "run_name": "profile"}
        if steps_per_epoch:
            sets["steps_per_epoch"] = steps_per_epoch
        if num_envs:
            sets["num_envs"] = num_envs
        cfg = cfgmod.resolve(algo, env, sets=sets)
        run = Path(tmp) / "profile"
        cfg.total_steps = 2 * cfg.steps_per_epoch  # epoch 1 warms up, epoch 2 is the unprofiled reference
        train(cfg, run)
        cfg = cfgmod.load_run_config(run / "config.yaml")
        cfg.total_steps = 3 * cfg.steps_per_epoch
        prof = cProfile.Profile()
        prof.enable()
        train(cfg, run, True)
        prof.disable()
        with (run / "progress.csv").open() as f:
            rows = list(csv.DictReader(f))
    stats = pstats.Stats(prof)
    parts = part_times(stats)
    top = sum(v for (p, depth, _), v in zip(PARTS, parts.values()) if depth == 0)
    warm = rows[1]
    return {"env": cfg.env, "algo": algo, "steps_per_epoch": cfg.steps_per_epoch, "num_envs": cfg.num_envs,
            "parts": parts, "profiled_s": top, "train_s": _cumulative(stats.stats, "sgpo_diff/train.py", "_train"),
            "rollout_s": float(warm["rollout_s"]), "update_s": float(warm["update_s"])}


def markdown(result: dict) -> str:
    """One task's profile as a Markdown table (ms per epoch and share of the profiled epoch)."""
    top = result["profiled_s"]
    lines = [f"**{result['env']}**, {result['algo'].upper()}, one epoch of {result['steps_per_epoch']:,} steps "
             f"({result['num_envs']} envs). Unprofiled (the epoch before): rollout {result['rollout_s']:.2f} s, "
             f"update {result['update_s']:.2f} s; profiled: {top:.2f} s.", "",
             "| part | ms per epoch (profiled) | share of the epoch |", "|---|---:|---:|"]
    for (part, depth, _), seconds in zip(PARTS, result["parts"].values()):
        if seconds == 0:
            continue
        name = ("&nbsp;&nbsp;&nbsp;&nbsp;" * depth) + part
        lines.append(f"| {name} | {1e3 * seconds:,.0f} | {seconds / top:.1%} |")
    return "\n".join(lines)


def run(quick: bool = False, envs: tuple[str, ...] = TASKS) -> str:
    """The profile of each task (quick: epochs of 2,000 steps instead of the task's own); a Safety-Gymnasium task
    without its worker installed is skipped with a line that says so."""
    from sgpo_diff import safety_gymnasium as sg

    out = []
    for env in envs:
        try:
            out.append(markdown(profile_epoch(env, "sgpo", 2000 if quick else None)))
        except sg.WorkerError as e:
            out.append(f"**{env}**: skipped: {e}")
    return "\n\n".join(out)
