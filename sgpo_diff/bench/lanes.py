"""``bench lanes``: do two trainings side by side each keep their one-process rate?

Per task, SGPO trains alone (one ``python -m sgpo_diff.train`` process), then two trainings start at once (seeds 0
and 1: two lanes, as a sweep with ``--jobs 2`` or two sweeps side by side run them). A run's rate is its env
steps over its epochs' wall time, the first epoch (warm-up) left out, as in ``bench train``. The target on the
2-core machine: each lane keeps at least 0.8 of the rate alone. Safety-Gymnasium's task runs with each vector env
kind: ``async`` (8 env processes, each with its worker), ``sync`` (8 workers, stepped one after the other) and
``threads`` (8 workers, stepped at once from threads of the training's process).

Two different tasks side by side (:data:`MIXED`: the Jackal, one process, beside Safety-Gymnasium's task, a training
with 8 worker processes) are measured twice: as plain processes of one autogroup, and as the sweep starts its jobs,
each in an autogroup of its own (``sweep.start_job``; where the kernel schedules by autogroup it then shares the CPU
between the autogroups, not between the processes).
"""

from __future__ import annotations

import csv
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from sgpo_diff.bench.train import rate, select_tasks, task_matches

TASKS: tuple[tuple[str, dict], ...] = (
    ("envs_bullet/PointGoal-v0", {}), ("envs_bullet/CarGoal-v0", {}), ("envs_bullet/JackalNav-v0", {}),
    ("envs_bullet/DoggoGoal-v0", {}),
    *(("sgpo_diff/SafetyPointGoal1-v0", {"vector": v}) for v in ("async", "sync", "threads")))
TARGET = 0.8
MIXED: tuple[tuple[str, dict], ...] = (("envs_bullet/JackalNav-v0", {}), ("sgpo_diff/SafetyPointGoal1-v0", {}))


def command(algo: str, env: str, seed: int, epochs: int, steps_per_epoch: int, logdir: Path, sets: dict) -> list[str]:
    keys = {"steps_per_epoch": steps_per_epoch, "tensorboard": "false", "progress_bar": "false",
            "run_name": f"s{seed}", **sets}
    return [sys.executable, "-m", "sgpo_diff.train", "--algo", algo, "--env", env, "--seed", str(seed),
            "--total-steps", str(epochs * steps_per_epoch), "--logdir", str(logdir),
            *(x for k, v in keys.items() for x in ("--set", f"{k}={v}"))]


def run_together(commands: list[list[str]], run_dirs: list[Path], steps_per_epoch: int,
                 own_autogroups: bool = False) -> list[float]:
    """Start every command at once (``own_autogroups``: each in an autogroup of its own, as the sweep starts its
    jobs), wait for all; the rate of each run (RuntimeError naming a failed one)."""
    from sgpo_diff.experiments import sweep

    start = sweep.start_job if own_autogroups else subprocess.Popen
    procs = [start(c, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for c in commands]
    errors = [p.communicate()[1] for p in procs]
    if own_autogroups:
        for p in procs:
            sweep.wait_job(p)
    for p, err, c in zip(procs, errors, commands):
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(c[2:])} failed: {(err or '').strip().splitlines()[-1:]}")
    out = []
    for d in run_dirs:
        with (d / "progress.csv").open() as f:
            out.append(rate(list(csv.DictReader(f))[1:], steps_per_epoch))
    return out


def lanes(env: str, sets: dict, algo: str = "sgpo", epochs: int = 3, steps_per_epoch: int = 8000) -> dict:
    """SGPO on ``env`` alone, then two at once: {"alone": steps/s, "lanes": [steps/s, steps/s], "kept": min
    lane / alone}."""
    with tempfile.TemporaryDirectory() as tmp:
        alone_dir, two_dir = Path(tmp) / "alone", Path(tmp) / "two"
        (alone,) = run_together([command(algo, env, 0, epochs, steps_per_epoch, alone_dir, sets)],
                                [alone_dir / "s0"], steps_per_epoch)
        both = run_together([command(algo, env, s, epochs, steps_per_epoch, two_dir, sets) for s in (0, 1)],
                            [two_dir / "s0", two_dir / "s1"], steps_per_epoch)
    return {"alone": alone, "lanes": both, "kept": min(both) / alone}


def mixed(pair: tuple[tuple[str, dict], ...] = MIXED, algo: str = "sgpo", epochs: int = 3,
          steps_per_epoch: int = 8000) -> dict:
    """The two tasks of ``pair`` each alone, then side by side as plain processes and in autogroups of their own:
    {"alone": [steps/s, steps/s], "one autogroup": [...], "autogroups": [...]}."""
    with tempfile.TemporaryDirectory() as tmp:
        cmds = [command(algo, env, 0, epochs, steps_per_epoch, Path(tmp) / f"t{i}", sets)
                for i, (env, sets) in enumerate(pair)]
        dirs = [Path(tmp) / f"t{i}" / "s0" for i in range(len(pair))]
        alone = [run_together([c], [d], steps_per_epoch)[0] for c, d in zip(cmds, dirs)]
        out = {"alone": alone}
        for name, own in (("one autogroup", False), ("autogroups", True)):
            for d in dirs:
                shutil.rmtree(d.parent)
            out[name] = run_together(cmds, dirs, steps_per_epoch, own_autogroups=own)
    return out


def run(quick: bool = False, tasks: tuple[tuple[str, dict], ...] = TASKS, only: list[str] | None = None) -> str:
    """The Markdown table of :func:`lanes` per task (quick: the first task only, 2 epochs of 2000 steps); ``only``:
    the tasks one of these names picks (``train.task_matches``). A Safety-Gymnasium task without its worker is
    skipped with a line."""
    from sgpo_diff import safety_gymnasium as sg

    tasks = select_tasks(tasks, only, "lanes", key=lambda t: t[0])
    epochs, spe = (2, 2000) if quick else (3, 8000)
    lines = ["| task | vector | alone (steps/s) | lane 1 | lane 2 | each lane / alone (the lower) |",
             "|---|---|---:|---:|---:|---:|"]
    for env, sets in tasks[:1] if quick else tasks:
        if env.startswith("sgpo_diff/"):
            try:
                sg.worker_python()
            except sg.WorkerError as e:
                lines.append(f"| {env.split('/')[-1]} | {sets.get('vector', 'default')} | skipped: {e} | | | |")
                continue
        r = lanes(env, sets, epochs=epochs, steps_per_epoch=spe)
        lines.append(f"| {env.split('/')[-1]} | {sets.get('vector', 'default')} | {r['alone']:,.0f} | "
                     f"{r['lanes'][0]:,.0f} | {r['lanes'][1]:,.0f} | {r['kept']:.2f} |")
    lines.append(f"\nSGPO, {epochs} epochs of {spe} steps per run, the first left out; two lanes: seeds 0 and 1 "
                 f"started at once; target: each lane >= {TARGET} of the rate alone.")
    if not quick and (only is None or any(task_matches(env, name) for env, _ in MIXED for name in only)):
        try:
            sg.worker_python()
        except sg.WorkerError as e:
            lines += ["", f"Two tasks side by side: skipped ({e})."]
        else:
            lines += ["", _mixed_table(mixed(epochs=epochs, steps_per_epoch=spe))]
    return "\n".join(lines)


def _mixed_table(r: dict) -> str:
    names = [env.split("/")[-1] for env, _ in MIXED]
    lines = [f"| two tasks side by side | {names[0]} (steps/s) | {names[1]} | each / alone (the lower) |",
             "|---|---:|---:|---:|",
             f"| alone, one after the other | {r['alone'][0]:,.0f} | {r['alone'][1]:,.0f} | |"]
    for name in ("one autogroup", "autogroups"):
        kept = min(x / y for x, y in zip(r[name], r["alone"]))
        label = {"one autogroup": "plain processes, one autogroup",
                 "autogroups": "an autogroup each (as the sweep starts them)"}[name]
        lines.append(f"| {label} | {r[name][0]:,.0f} | {r[name][1]:,.0f} | {kept:.2f} |")
    return "\n".join(lines)
