"""``bench floor --runs DIR [DIR ...]``: a set of runs' training time against its physics floor.

The floor is the time the runs' env steps take the bare env alone: per task, the env steps of every run (RRL's
offline phase included) over the bare env's steps/s in one process with random actions (``bench.train.bare_rate``:
envs_bullet's loop, or for a Safety-Gymnasium task the worker's own loop), measured now, on this machine. The run
time is the sum of the runs' own training seconds (progress.csv ``wall_time``, plus RRL's ``offline_s``). Over
two lanes both halve, so their ratio is the same: the target is run time at most 1.3x the floor.

``--project DIR``: the runs of ``--runs`` are a sample (short runs of today's code, trained today); their seconds
per env step, per task and algorithm (RRL's offline phase apart), give the time the runs under DIR (e.g. the
committed Figure 5) would take at those rates, against those runs' floor, both measured the same day:

    projected run time = sum over DIR's runs of  steps x (sample's seconds / sample's steps) of its task and algorithm
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

TARGET = 1.3


def _runs(runs_dirs: Sequence[str | Path]) -> list:
    from sgpo_diff.experiments import report

    return [r for curves in report.group(report.load_runs(runs_dirs)).values() for rs in curves.values() for r in rs]


def _phases(run) -> tuple[tuple[int, float], tuple[int, float]]:
    """(env steps, seconds) of the run's training and of its offline phase (RRL's; zeros without one)."""
    offline = run.offline or {}
    return ((int(run.rows[-1]["total_steps"]), float(run.rows[-1]["wall_time"])),
            (int(float(offline.get("offline_steps", 0) or 0)), float(offline.get("offline_s", 0) or 0)))


def totals(runs_dirs: Sequence[str | Path]) -> dict[str, dict]:
    """{env: {"runs", "steps", "seconds"}} summed over the run directories below ``runs_dirs``."""
    out: dict[str, dict] = {}
    for run in _runs(runs_dirs):  # the tasks in the paper's order
        t = out.setdefault(run.env, {"runs": 0, "steps": 0, "seconds": 0.0})
        t["runs"] += 1
        for steps, seconds in _phases(run):
            t["steps"] += steps
            t["seconds"] += seconds
    return out


def projected(sample_dirs: Sequence[str | Path], target_dirs: Sequence[str | Path]) -> dict[str, dict]:
    """{env: {"runs", "steps", "seconds", "fallback"}}: the target runs' env steps, and the seconds they would take
    at the sample's seconds per step of the same task and algorithm (training and offline phase each at its own
    rate). A target run whose algorithm the sample lacks takes the rate of all the sample's runs of its task
    (counted in ``fallback``); a task the sample lacks is left out (ValueError if that leaves none)."""
    rate: dict[tuple, list[float]] = {}
    for run in _runs(sample_dirs):
        for phase, (steps, seconds) in enumerate(_phases(run)):
            for key in ((run.env, run.algo, phase), (run.env, None, phase)):
                r = rate.setdefault(key, [0.0, 0.0])
                r[0], r[1] = r[0] + steps, r[1] + seconds
    out: dict[str, dict] = {}
    for run in _runs(target_dirs):
        if (run.env, None, 0) not in rate:
            continue
        t = out.setdefault(run.env, {"runs": 0, "steps": 0, "seconds": 0.0, "fallback": 0})
        t["runs"] += 1
        own = (run.env, run.algo, 0) in rate
        t["fallback"] += not own
        for phase, (steps, _) in enumerate(_phases(run)):
            if steps:
                r = rate.get((run.env, run.algo if own else None, phase)) or rate[(run.env, None, 0)]
                t["steps"] += steps
                t["seconds"] += steps * r[1] / r[0]
    if not out:
        raise ValueError("the sample has no run of any task of the runs to project onto")
    return out


def table(sums: dict[str, dict], bare: dict[str, float], what: str = "run time") -> str:
    """The Markdown table: per task and in all, the run time (or ``what``) against the floor (hours of one
    process)."""
    lines = [f"| task | runs | env steps | bare env (steps/s) | floor (h) | {what} (h) | {what} / floor |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    floor_all = time_all = 0.0
    for env, t in sums.items():
        floor = t["steps"] / bare[env] / 3600
        hours = t["seconds"] / 3600
        floor_all, time_all = floor_all + floor, time_all + hours
        lines.append(f"| {env.split('/')[-1]} | {t['runs']} | {t['steps']:,} | {bare[env]:,.0f} | {floor:.2f} | "
                     f"{hours:.2f} | {hours / floor:.2f}x |")
    lines.append(f"| all | {sum(t['runs'] for t in sums.values())} | {sum(t['steps'] for t in sums.values()):,} | | "
                 f"{floor_all:.2f} | {time_all:.2f} | {time_all / floor_all:.2f}x |")
    lines.append(f"\nOver two lanes: floor {floor_all / 2:.2f} h, {what} {time_all / 2:.2f} h (target: run time at "
                 f"most {TARGET}x the floor). The bare rates were measured now; the run times when the runs ran.")
    return "\n".join(lines)


def run(runs_dirs: Sequence[str | Path], seconds: float = 2.0, project: Sequence[str | Path] = ()) -> str:
    """The table of ``runs_dirs``; with ``project``, also the projection of their rates onto those runs."""
    from sgpo_diff.bench.train import bare_rate

    sums = totals(runs_dirs)
    onto = projected(runs_dirs, project) if project else {}
    bare = {env: bare_rate(env, seconds) for env in {**sums, **onto}}
    out = table(sums, bare)
    if onto:
        names = ", ".join(str(p) for p in project)
        fallback = sum(t["fallback"] for t in onto.values())
        out += (f"\n\nThe runs under {names} at these runs' seconds per env step (per task and algorithm; "
                f"{fallback} of them, of an algorithm not among these, at their task's rate):\n\n"
                + table(onto, bare, "projected run time"))
    return out
