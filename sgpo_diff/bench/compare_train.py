"""``bench compare-train --other PATH --env ENV``: this code's trainings against another checkout's, alternated.

Per round, for each code tree in turn (this one, then the checkout at PATH, the order alternating between
rounds): the bare env's loop (random actions, whole episodes with their resets: 2,000 steps), then SGPO and CPO
trained for ``epochs`` epochs of 8,000 steps with 8 envs and the tree's own defaults (``python -m
sgpo_diff.train`` with that tree first on ``PYTHONPATH``), each rate over its epochs' wall time with the first
left out (``bench.train.rate``). The table gives each tree's figures per round and the ratio of their sums, so a
slow spell of a shared machine falls on both trees.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from sgpo_diff.bench.train import rate

BARE = """
import sys
env = sys.argv[1]
if env.startswith("sgpo_diff/"):
    from sgpo_diff import envs
    e = envs.make(env)
    try:
        print(e.unwrapped.bench(2000))
    finally:
        e.close()
else:
    from envs_bullet.benchmark import single_process
    print(single_process(env, 2.0))
"""


def _run(tree: Path, args: list[str]) -> subprocess.CompletedProcess:
    path = os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env = {**os.environ, "PYTHONPATH": path}
    res = subprocess.run([sys.executable, *args], env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True)
    if res.returncode != 0:
        tail = (res.stderr or "").strip().splitlines()[-1:]
        raise RuntimeError(f"{' '.join(args[:3])} in {tree} failed: {tail}")
    return res


def bare(tree: Path, env: str) -> float:
    return float(_run(tree, ["-c", BARE, env]).stdout.split()[-1])


def train_rate(tree: Path, env: str, algo: str, epochs: int, steps_per_epoch: int = 8000) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        _run(tree, ["-m", "sgpo_diff.train", "--algo", algo, "--env", env, "--seed", "0", "--total-steps",
                    str(epochs * steps_per_epoch), "--logdir", tmp, "--set", f"steps_per_epoch={steps_per_epoch}",
                    "--set", "tensorboard=false", "--set", "progress_bar=false", "--set", "run_name=r"])
        with (Path(tmp) / "r" / "progress.csv").open() as f:
            return rate(list(csv.DictReader(f))[1:], steps_per_epoch)


def compare_train(other: Path, env: str, rounds: int = 2, epochs: int = 3, algos: tuple[str, ...] = ("sgpo", "cpo"),
                  steps_per_epoch: int = 8000) -> str:
    """The Markdown table: per measure (the bare loop, then each algorithm), this tree's and the other's figures
    per round and this / other of their sums (higher is faster here)."""
    here = Path(__file__).resolve().parents[2]
    other = Path(other).resolve()
    if not (other / "sgpo_diff" / "train.py").is_file():
        raise ValueError(f"{other} is not a sgpo-diff checkout (no sgpo_diff/train.py); give the root of one, "
                         f"e.g. a `git worktree add ../before <commit>`")
    if epochs < 2:
        raise ValueError(f"epochs must be at least 2 (the first is left out), got {epochs}")
    names = ["bare env loop (resets included)", *(f"{a.upper()} end to end" for a in algos)]
    got: dict[str, dict[str, list[float]]] = {"this": {n: [] for n in names}, "other": {n: [] for n in names}}
    for r in range(rounds):
        order = [("this", here), ("other", other)]
        for label, tree in order if r % 2 == 0 else order[::-1]:
            got[label][names[0]].append(bare(tree, env))
            for algo, name in zip(algos, names[1:]):
                got[label][name].append(train_rate(tree, env, algo, epochs, steps_per_epoch))
    lines = [f"| {env.split('/')[-1]} (steps/s) | this code | {other} | this / other |", "|---|---:|---:|---:|"]
    for n in names:
        a, b = got["this"][n], got["other"][n]
        lines.append(f"| {n} | {', '.join(f'{x:,.0f}' for x in a)} | {', '.join(f'{x:,.0f}' for x in b)} | "
                     f"{sum(a) / sum(b):.2f}x |")
    lines.append(f"\n{rounds} rounds, the trees alternating; trainings of {epochs} epochs of {steps_per_epoch} steps "
                 "(8 envs, each tree's defaults), the first left out; the bare loop: 2,000 steps with their resets.")
    return "\n".join(lines)
