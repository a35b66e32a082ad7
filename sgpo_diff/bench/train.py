"""``bench train``: end-to-end env steps/s (rollout + GAE + update + critics + logging + checkpoint) of CPO on
PointGoal with 1, 4 and 8 Sync envs, and of SGPO with 8 envs (its wall time per env step against CPO's, and its steps/s
against the bare env's); then, per task (PointGoal, CarGoal, DoggoGoal, JackalNav, SafetyPointGoal1), SGPO's and
CPO's end-to-end rates against the bare env's (:func:`per_task`). Each row trains a fresh run in a temporary directory; the first epoch (warm up: CasADi
solver build, allocator) is left out of the figures. Targets on the 2-core machine: CPO >= 2500 steps/s, SGPO <=
1.2x CPO's time per step, SGPO end to end >= 0.4 of the bare env's steps/s.
"""

from __future__ import annotations

import csv
import statistics
import tempfile
import time
from pathlib import Path

from envs_bullet.benchmark import single_process
from sgpo_diff import config as cfgmod
from sgpo_diff.train import train

BARE_ENV = "envs_bullet/PointGoal-v0"


def epoch_walls(rows: list[dict]) -> list[float]:
    """Each epoch's end-to-end seconds from ``rows`` (progress.csv rows, the warm-up epoch already left out): the
    first's rollout and update, then the steps of the wall-time column (everything an epoch does, its progress
    row and checkpoint included)."""
    first = rows[0]
    walls = [float(first["rollout_s"]) + float(first["update_s"])]
    return walls + [float(b["wall_time"]) - float(a["wall_time"]) for a, b in zip(rows, rows[1:])]


def rate(rows: list[dict], steps_per_epoch: int) -> float:
    """Env steps per second over ``rows`` (progress.csv rows, the warm-up epoch already left out): their steps
    over the wall time from the start of the first to the end of the last."""
    return len(rows) * steps_per_epoch / sum(epoch_walls(rows))


def task_matches(task_id: str, name: str) -> bool:
    """Whether ``--tasks`` entry ``name`` picks ``task_id``: the task's name (the ID after its ``/``) or its whole ID
    begins with it, so ``Jackal`` picks ``envs_bullet/JackalNav-v0`` and ``PointGoal`` picks
    ``envs_bullet/PointGoal-v0`` but not ``sgpo_diff/SafetyPointGoal1-v0``."""
    return task_id.split("/")[-1].startswith(name) or task_id.startswith(name)


def select_tasks(items: tuple, only: list[str] | None, bench: str, key=lambda item: item) -> tuple:
    """The ``items`` whose task ID (``key(item)``) one of the names of ``only`` picks (:func:`task_matches`; every
    item for none); ValueError naming ``bench``'s tasks where none does (``--tasks``)."""
    if not only:
        return tuple(items)
    chosen = tuple(t for t in items if any(task_matches(key(t), name) for name in only))
    if not chosen:
        raise ValueError(f"no task of bench {bench} matches {', '.join(only)}; its tasks: "
                         f"{', '.join(dict.fromkeys(key(t) for t in items))}")
    return chosen


def measure(num_envs: int, epochs: int, steps_per_epoch: int, algo: str = "cpo",
            env: str = "envs_bullet/PointGoal-v0", sets: dict | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = cfgmod.resolve(algo, env, sets={
            "num_envs": num_envs, "steps_per_epoch": steps_per_epoch, "total_steps": epochs * steps_per_epoch,
            "tensorboard": False, "progress_bar": False, "logdir": tmp, "run_name": "bench", **(sets or {})})
        t0 = time.perf_counter()
        train(cfg, Path(tmp) / "bench")
        total = time.perf_counter() - t0
        with (Path(tmp) / "bench" / "progress.csv").open() as f:
            rows = list(csv.DictReader(f))[1:]
    roll = sum(float(r["rollout_s"]) for r in rows)
    upd = sum(float(r["update_s"]) for r in rows)
    steps = len(rows) * steps_per_epoch
    return {"num_envs": num_envs, "steps": steps, "end_to_end": rate(rows, steps_per_epoch), "rollout": steps / roll,
            "update_s_per_epoch": upd / len(rows), "total_s": total, "epoch_wall": epoch_walls(rows),
            "epoch_s": [float(r["rollout_s"]) + float(r["update_s"]) for r in rows]}


def sgpo_cpo_ratio(epochs: int, steps_per_epoch: int, rounds: int = 2) -> tuple[float, float, float]:
    """SGPO's wall time per env step over CPO's, 8 envs: the runs alternate (cpo, sgpo, cpo, sgpo, ...) and the
    ratio is of the median epoch times, so a slow spell of a shared machine hits both and moves no median far.
    Returns (ratio, median CPO epoch s, median SGPO epoch s)."""
    times: dict[str, list[float]] = {"cpo": [], "sgpo": []}
    for _ in range(rounds):
        for algo in times:
            times[algo] += measure(8, epochs, steps_per_epoch, algo)["epoch_s"]
    cpo, sgpo = (statistics.median(times[a]) for a in ("cpo", "sgpo"))
    return sgpo / cpo, cpo, sgpo


PER_TASK = ("envs_bullet/PointGoal-v0", "envs_bullet/CarGoal-v0", "envs_bullet/DoggoGoal-v0",
            "envs_bullet/JackalNav-v0", "sgpo_diff/SafetyPointGoal1-v0")


def bare_rate(env: str, seconds: float) -> float:
    """The bare env's steps/s in one process with random actions: envs_bullet's loop, or for a Safety-Gymnasium
    task the worker's own loop (``SafetyGymnasiumEnv.bench``: the bridge's cost left out) over ``seconds`` (at
    least 1) whole episodes, their resets included as in a training."""
    if env.startswith("sgpo_diff/"):
        from sgpo_diff import envs
        from sgpo_diff import safety_gymnasium as sg

        e = envs.make(env)
        try:
            return float(e.unwrapped.bench(sg.EPISODE_STEPS * max(1, round(seconds))))
        finally:
            e.close()
    return single_process(env, seconds)


def per_task(epochs: int = 3, steps_per_epoch: int = 8000, tasks: tuple[str, ...] = PER_TASK,
             rounds: int = 2) -> str:
    """SGPO's and CPO's end-to-end steps/s (8 envs, the task's default vector env, first epoch left out) against
    the bare env's, per task, in one process; a Safety-Gymnasium task without its worker is skipped with a line.

    Each of ``rounds`` rounds times the bare env, then trains CPO and SGPO afresh, in alternating order (CPO first
    in the first round, SGPO first in the second, ...). A rate is the steps of one epoch over the median of the
    epochs' end-to-end seconds pooled over the rounds (the bare env's: the median of its rounds), so a slow spell
    of the machine during one run moves no figure far; with one round it is the runs' own rate."""
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    from sgpo_diff import safety_gymnasium as sg

    lines = ["| task | bare env (steps/s) | CPO end to end | SGPO end to end | SGPO / bare env | SGPO / CPO time per "
             "step |", "|---|---:|---:|---:|---:|---:|"]
    for env in tasks:
        bare: list[float] = []
        walls: dict[str, list[float]] = {"cpo": [], "sgpo": []}
        try:
            for r in range(rounds):
                bare.append(bare_rate(env, 2.0))
                for algo in ("cpo", "sgpo") if r % 2 == 0 else ("sgpo", "cpo"):
                    walls[algo] += measure(8, epochs, steps_per_epoch, algo, env=env)["epoch_wall"]
        except sg.WorkerError as e:
            lines.append(f"| {env} | skipped: {e} | | | | |")
            continue
        b = statistics.median(bare)
        cpo, sgpo = (steps_per_epoch / statistics.median(walls[a]) for a in ("cpo", "sgpo"))
        lines.append(f"| {env.split('/')[-1]} | {b:,.0f} | {cpo:,.0f} | {sgpo:,.0f} | {sgpo / b:.2f} | "
                     f"{cpo / sgpo:.2f}x |")
    runs = "one run of each" if rounds == 1 else f"{rounds} alternating rounds of a run of each, median epoch"
    lines.append(f"\n{epochs} epochs of {steps_per_epoch} steps per run, the first left out; {runs}; targets: SGPO "
                 ">= 0.5 of the bare env's rate, SGPO <= 1.2x CPO's time per step.")
    return "\n".join(lines)


def run(quick: bool = False, rounds: int = 2) -> str:
    """The Markdown table of ``measure`` for 1, 4 and 8 envs (quick: 3 epochs of 4000 steps, else 5 of 8000), the
    SGPO / CPO ratio, the conic safeguard in the loop, and :func:`per_task` over ``rounds`` rounds."""
    epochs, spe = (3, 4000) if quick else (5, 8000)
    lines = ["| algo | env | num_envs | measured steps | end to end (steps/s) | rollout only (steps/s) | "
             "update per epoch (s) | target |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    bare: list[float] = []
    for algo, n in (("cpo", 1), ("cpo", 4), ("cpo", 8), ("sgpo", 8)):
        if algo == "sgpo":
            bare.append(single_process(BARE_ENV, 1.0 if quick else 2.0))
        m = measure(n, epochs, spe, algo)
        if algo == "sgpo":
            bare.append(single_process(BARE_ENV, 1.0 if quick else 2.0))
            sgpo_rate = m["end_to_end"]
        lines.append(f"| {algo} | PointGoal-v0 | {n} | {m['steps']} | {m['end_to_end']:,.0f} | {m['rollout']:,.0f} | "
                     f"{m['update_s_per_epoch']:.2f} | {'2,500' if algo == 'cpo' else '-'} |")
    lines.append(f"\n{epochs} epochs of {spe} steps per row, Sync vector env, torch_threads=1; first epoch excluded.")
    bare_rate = statistics.mean(bare)
    lines.append(f"SGPO end to end / bare PointGoal-v0 (1 process, random actions, timed just before and after the SGPO "
                 f"row, mean): {sgpo_rate:,.0f} / {bare_rate:,.0f} steps/s = {sgpo_rate / bare_rate:.2f} "
                 f"(target >= 0.4, goal 0.5)")
    ratio, cpo, sgpo = sgpo_cpo_ratio(epochs, spe)
    lines.append(f"SGPO / CPO wall time per env step (8 envs, median epoch of two alternating runs each): {ratio:.2f}x "
                 f"({sgpo:.2f} s vs {cpo:.2f} s per epoch of {spe}; target <= 1.2x)")
    # the conic reference in the loop: safeguard_method=cvxpylayers (2 epochs of 2000 steps: it is slow)
    exact = measure(8, 2, 2000, "sgpo")
    conic = measure(8, 2, 2000, "sgpo", sets={"safeguard_method": "cvxpylayers"})
    per = lambda m: 1e3 / m["rollout"]  # noqa: E731  (ms of rollout per env step)
    lines.append(f"SGPO with safeguard_method=cvxpylayers (8 envs, 2 epochs of 2000 steps, second epoch): rollout "
                 f"{per(conic):.2f} ms per env step against {per(exact):.3f} ms with the exact solver "
                 f"({per(conic) / per(exact):.0f}x)")
    lines.append("\nPer task (SGPO and CPO against the bare env, one process each):\n")
    lines.append(per_task(*((2, 2000) if quick else (3, 8000)), rounds=rounds))
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
