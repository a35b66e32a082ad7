"""``bench floor --runs DIR [DIR ...]``: a set of runs' training time against its physics floor.

The floor is the time the runs' env steps take the bare env alone: per task, the env steps of every run (RRL's
offline phase included) over the bare env's steps/s in one process with random actions (``bench.train.bare_rate``:
envs_bullet's loop, or for a Safety-Gymnasium task the worker's own loop), measured now, on this machine. The run
time is the sum of the runs' own training seconds (progress.csv ``wall_time``, plus RRL's ``offline_s``). Over
two lanes both halve, so their ratio is the same: the target is run time at most 1.3x the floor.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

TARGET = 1.3


def totals(runs_dirs: Sequence[str | Path]) -> dict[str, dict]:
    """{env: {"runs", "steps", "seconds"}} summed over the run directories below ``runs_dirs``."""
    from sgpo_diff.experiments import report

    out: dict[str, dict] = {}
    runs = [r for curves in report.group(report.load_runs(runs_dirs)).values() for rs in curves.values() for r in rs]
    for run in runs:  # the tasks in the paper's order
        t = out.setdefault(run.env, {"runs": 0, "steps": 0, "seconds": 0.0})
        offline = run.offline or {}
        t["runs"] += 1
        t["steps"] += int(run.rows[-1]["total_steps"]) + int(float(offline.get("offline_steps", 0) or 0))
        t["seconds"] += float(run.rows[-1]["wall_time"]) + float(offline.get("offline_s", 0) or 0)
    return out


def table(sums: dict[str, dict], bare: dict[str, float]) -> str:
    """The Markdown table: per task and in all, the run time against the floor (hours of one process)."""
    lines = ["| task | runs | env steps | bare env (steps/s) | floor (h) | run time (h) | run time / floor |",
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
    lines.append(f"\nOver two lanes: floor {floor_all / 2:.2f} h, run time {time_all / 2:.2f} h (target: run time at "
                 f"most {TARGET}x the floor). The bare rates were measured now; the run times when the runs ran.")
    return "\n".join(lines)


def run(runs_dirs: Sequence[str | Path], seconds: float = 2.0) -> str:
    from sgpo_diff.bench.train import bare_rate

    sums = totals(runs_dirs)
    return table(sums, {env: bare_rate(env, seconds) for env in sums})
