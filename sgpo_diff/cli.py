"""The console scripts (``sgpo-train``, ``sgpo-evaluate``, ...): each runs its module's ``main`` as
``python -m MODULE`` would, with the working directory first on ``sys.path``, so that ``--env mymod:MyEnv-v0``
finds ``mymod.py`` in the directory the command is run from (an installed script's own ``sys.path[0]`` is the
directory of the script, not the working directory)."""

from __future__ import annotations

import importlib
import os
import sys

COMMANDS = [
    ("sgpo-train", "sgpo_diff.train", "train one run (SGPO, SL, CPO, TRPO, PPO, PPO-Lag, RRL) into a run directory"),
    ("sgpo-evaluate", "sgpo_diff.evaluate", "run a trained policy (with its safeguard) for N episodes"),
    ("sgpo-sweep", "sgpo_diff.experiments.sweep", "many runs (algorithms x envs x seeds), locally or on Ray, resumable"),
    ("sgpo-report", "sgpo_diff.experiments.report", "Figure-5-style plots and Markdown tables of run directories"),
    ("sgpo-bench", "sgpo_diff.bench", "benchmarks: the safeguard, the envs, training"),
]


def _run(module: str) -> int:
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)
    return importlib.import_module(module).main() or 0


def train() -> int:
    return _run("sgpo_diff.train")


def evaluate() -> int:
    return _run("sgpo_diff.evaluate")


def sweep() -> int:
    return _run("sgpo_diff.experiments.sweep")


def report() -> int:
    return _run("sgpo_diff.experiments.report")


def bench() -> int:
    return _run("sgpo_diff.bench")
