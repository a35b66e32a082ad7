"""``python -m sgpo_diff.experiments.report RUNS_DIR [RUNS_DIR ...] --out DIR``: Figure-5-style plots and Markdown
result tables.

Reads every run directory under each RUNS_DIR (a directory with ``config.yaml`` and ``progress.csv``, as written by
``sgpo_diff.train`` or ``sgpo_diff.sweep``) and groups the runs by env and curve label (the sweep's label from
``sweep.json``, e.g. ``sgpo-M3`` of the horizon ablation, else the algorithm; ``--duplicates`` picks among runs of
one curve and seed). Per env it writes ``<Env>.png`` (the ID made safe for file names, :func:`file_name`):
score (eq. 14, upper panel) and CVs per episode (lower) against env steps, the mean over seeds as a line and a
band of +-std/5 as in Figure 5 of the paper, the trajectory-wise limit as a black line, SGPO blue, CPO orange, RRL
green, PPO red, PPO-Lagrangian purple; the curves are smoothed by a trailing mean over ``--smooth`` epochs (default
SMOOTH_DEFAULT = 5; the tables are not), and the legend sits below the axes, off the data. ``results.md`` holds one table per env (rows: curves) with

* steps to constraint: the env steps after which the mean-over-seeds CV per episode stays <= the limit for every
  later logged epoch (the start of the first epoch of that tail: 0 means from the start; "not reached" if the last
  epoch is above the limit);
* steps to J_C limit: the same for the constraint the update rules optimise, the mean-over-seeds ``jc`` (the
  J_C estimate of each epoch) against its limit D = d / (1 - gamma);
* training CVs: the total number of constraint violations over all training steps, sum_epochs cv_per_step x
  steps_per_epoch (mean +- std over seeds);
* final return / final score / final CV per episode / final CVs per 1000 steps / final J_C / final episode length:
  mean over the last ``--final-epochs`` epochs (that finished episodes, for the per-episode ones), then mean +- std
  over seeds (the length and the CVs per 1000 steps show where a low CV per episode comes from episodes that end
  early, e.g. at a crash);
* wall time: training seconds (progress.csv ``wall_time``), mean over seeds, and per env step relative to the
  CPO curve of the same env (n/a without one; a ratio is only fair for runs trained on the same machine at the
  same load); seeds: how many runs;
* for SGPO/SL runs, a second table of where the training CVs came from (:func:`cv_sources_table`).

The CV limit per episode is d x T, with d = ``cost_limit_per_step`` and T the episode length (max_episode_steps):
the J_C <= d / (1 - gamma) constraint of the training loop read as "mean cost per step <= d" (docs/training.md),
e.g. 25 CVs for the 1000-step goal tasks. Runs with an ``eval_real.csv`` (JackalNav, sweep.py) add a real-env
table and ``<Env>_real.png``; with several envs ``all_envs.png`` puts them side by side. RRL runs with an
``offline.csv`` (the offline phase, not part of total_steps) add the offline steps and CVs as a column.

``--figure5`` lays the report out as the paper's Figure 5 instead (:data:`FIGURE5`): panels a-d (PointGoal,
CarGoal, DoggoGoal, JackalNav; SGPO, CPO, RRL, PPO), e (JackalNav's real-variant evaluations) and f (the horizon
ablation on PointGoal), a PNG and a table per panel, ``figure5.png`` with every panel, and a list of the runs
still missing or short of the panel's budget, so a partial sweep gives a partial report that says what is left.
Panel f's curve with SGPO's default M on PointGoal (``sgpo-M9``, M = {1, 6, ..., 41}): without runs of its own it shows panel a's
SGPO runs. Several RUNS_DIRs read as one (e.g. each panel's runs kept in its own results folder); a curve with two
runs of one seed is an error.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import re
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sgpo_diff.config import ConfigError, load_yaml
from sgpo_diff.envs import time_limit
from sgpo_diff.experiments.presets import curves, preset_title
from sgpo_diff.rundir import RunDirError, read_progress, read_regular

COLOURS = {"sgpo": "tab:blue", "cpo": "tab:orange", "rrl": "tab:green", "ppo": "tab:red", "ppo-lag": "tab:purple"}
OTHER_COLOURS = ["tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan", "darkgoldenrod"]  # black: the limit
ORDER = ["sgpo", "cpo", "rrl", "ppo"]
ENV_ORDER = ["PointGoal", "CarGoal", "DoggoGoal", "JackalNav"]  # Figure 5 a-d


@dataclass
class Run:
    run_dir: Path
    env: str
    label: str
    title: str
    seed: int
    steps_per_epoch: int
    cv_limit: float
    rows: list[dict]
    real: list[dict] = field(default_factory=list)
    offline: dict = field(default_factory=dict)
    left_out: list[Path] = field(default_factory=list)  # duplicates of this run that the report left out
    algo: str = ""              # the update rule (config.yaml's algo)

    def col(self, name: str) -> np.ndarray:
        return np.array([_float(r.get(name)) for r in self.rows])


def _float(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _read_csv(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(read_regular(path))))


RUN_KEYS = ("seed", "total_steps", "logdir", "run_name", "progress_bar", "tensorboard", "checkpoint_every",
            "torch_threads", "vector", "algo", "env")  # keys that do not make a curve a variant


def config_differences(cfg: dict) -> dict:
    """The keys of a saved run config that differ from its algorithm's defaults on its env (RUN_KEYS aside)."""
    from sgpo_diff import config as cfgmod

    try:
        default = cfgmod.to_dict(cfgmod.resolve(cfg["algo"], cfg["env"]))
    except Exception:  # noqa: BLE001 (an env or algorithm this install does not know: no comparison)
        return {}
    return {k: v for k, v in cfg.items() if k in default and k not in RUN_KEYS and v != default[k]}


def _variant_keys(label: str) -> set[str]:
    return {k for v in curves(label) for k in v.sets}


def _variant_of(algo: str, diff: dict):
    """The preset curve (``presets.Variant``) of ``algo`` whose settings are exactly ``diff``, or None."""
    return next((v for v in curves() if v.algo == algo and v.sets
                 and json.dumps(v.sets, sort_keys=True) == json.dumps(diff, sort_keys=True)), None)


def _printable(text: str) -> str:
    """``text`` with control characters (a newline in a folder name) written as escapes, so a heading stays one
    line."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)


def _suffix(diff: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(diff.items()))


def _load_run(d: Path) -> tuple[Run | None, dict]:
    """One run directory as a Run (None without complete progress rows) and its config's difference from the
    defaults. Raises on anything malformed (the caller skips the run, naming it)."""
    cfg = load_yaml(d / "config.yaml")
    for key, kind in (("algo", str), ("env", str), ("seed", int), ("steps_per_epoch", int),
                      ("cost_limit_per_step", (int, float))):
        if not isinstance(cfg.get(key), kind) or isinstance(cfg.get(key), bool):
            raise ValueError(f"config.yaml has no valid {key!r}")
    rows, _ = read_progress(d / "progress.csv")  # the complete rows (a row cut by a kill mid-write is left out)
    if not rows:
        return None, {}
    spec = json.loads(read_regular(d / "sweep.json", 2**20)) if (d / "sweep.json").exists() else {}
    if not isinstance(spec, dict):
        raise ValueError("sweep.json is not a JSON object")
    env_kwargs = cfg.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise ValueError("config.yaml's env_kwargs is not a mapping")
    T = time_limit(cfg["env"], env_kwargs, run_dir=d)  # first: resolves (imports) the env the run's way
    label = str(spec.get("label", cfg["algo"]))
    diff = {k: v for k, v in config_differences(cfg).items() if k not in _variant_keys(label)}
    title = str(spec.get("title") or "")
    if not title or title == label.upper():  # the sweep's default for a curve without a title: its preset's
        title = preset_title(label) or label.upper()
    real = _read_csv(d / "eval_real.csv") if (d / "eval_real.csv").exists() else []
    offline_rows = _read_csv(d / "offline.csv") if (d / "offline.csv").exists() else []
    if (d / "offline.csv").exists() and not offline_rows:
        raise ValueError("offline.csv has no row")
    cv_limit = math.nan if T is None else float(cfg["cost_limit_per_step"]) * T  # no time limit: no CV limit per episode
    return Run(d, cfg["env"], label, title, int(cfg["seed"]), int(cfg["steps_per_epoch"]), cv_limit, rows, real,
               offline_rows[0] if offline_rows else {}, algo=cfg["algo"]), diff


def _roots(runs_dirs: str | Path | Sequence[str | Path]) -> list[Path]:
    """One RUNS_DIR or several, as a list of paths."""
    return [Path(runs_dirs)] if isinstance(runs_dirs, (str, Path)) else [Path(r) for r in runs_dirs]


def _run_dirs(runs_dirs: str | Path | Sequence[str | Path]) -> list[Path]:
    """The run directories (a config.yaml beside a progress.csv) below each of ``runs_dirs``, each once."""
    seen, out = set(), []
    for root in _roots(runs_dirs):
        if not root.is_dir():
            raise FileNotFoundError(f"no run directories under {root}: it is not a directory")
        for prog in sorted(root.rglob("progress.csv")):
            d = prog.parent
            if (d / "config.yaml").exists() and d.resolve() not in seen:
                seen.add(d.resolve())
                out.append(d)
    return out


def load_runs(runs_dir: str | Path | Sequence[str | Path], duplicates: str = "error") -> list[Run]:
    """Every run directory below ``runs_dir`` (one directory or several) with at least one progress row (a run
    whose env cannot be resolved, ``envs.env_spec``, is skipped with a line that names it). A run whose config
    differs from its algorithm's defaults (beyond the sweep variant's own keys) is its own curve, titled with the
    difference, e.g. "SGPO (sg_fallback=descend)", unless the difference is exactly a preset curve's settings:
    then it is that curve (an SGPO run with horizons=[1,6,11,16,21] is ``sgpo-M5``, "SGPO M={1,6,...,21}"). Two
    runs of one curve with the same seed are an error (each seed counts once in a mean), unless ``duplicates``
    says which to keep (:func:`choose_duplicates`). A run of an env without a time limit has no CV limit per
    episode (``cv_limit`` NaN): the report gives its CVs per 1000 steps and J_C."""
    runs, diffs = [], []
    for d in _run_dirs(runs_dir):
        try:
            run, diff = _load_run(d)
        except (ConfigError, RunDirError, OSError, ValueError, KeyError, TypeError) as e:  # one bad run: skip it
            print(f"skipped {d}: {e}", file=sys.stderr)
            continue
        if run is not None:
            runs.append(run)
            diffs.append(diff)
    if not runs:
        where = ", ".join(map(str, _roots(runs_dir)))
        raise FileNotFoundError(f"no run directories (config.yaml + progress.csv with rows) under {where}")
    for env in {r.env for r in runs}:  # settings every run of an env shares are no variant: leave them out
        idx = [i for i, r in enumerate(runs) if r.env == env]
        common = {k for k in diffs[idx[0]] if all(k in diffs[i] and diffs[i][k] == diffs[idx[0]][k] for i in idx)}
        for i in idx:
            diff = {k: v for k, v in diffs[i].items() if k not in common}
            same = _variant_of(runs[i].algo, diff) if diff else None
            if same is not None:  # its config is a preset curve's (SGPO with M = {1, 6, ..., 21}): that curve
                runs[i].label, runs[i].title = same.label, same.title or same.label.upper()
            elif diff:
                runs[i].label, runs[i].title = f"{runs[i].label} ({_suffix(diff)})", f"{runs[i].title} ({_suffix(diff)})"
    return choose_duplicates(runs, duplicates)


DUPLICATES = ("error", "newest", "longest")


def _newest(run: Run) -> float:  # when the run last wrote its progress.csv
    return (run.run_dir / "progress.csv").stat().st_mtime


def _longest(run: Run) -> tuple[int, float]:  # the most env steps, then the newest
    return int(run.rows[-1]["total_steps"]), _newest(run)


def choose_duplicates(runs: list[Run], how: str = "error") -> list[Run]:
    """Runs of one curve (env, label) with the same seed: an error (``how="error"``: each seed counts once in a
    mean), or the one kept that wrote its progress.csv last (``newest``) or has the most env steps (``longest``,
    ties to the newest). The kept run lists the others in ``left_out``; a line on stderr names both."""
    if how not in DUPLICATES:
        raise ValueError(f"unknown duplicates rule {how!r}; choose one of {', '.join(DUPLICATES)}")
    by_key: dict[tuple[str, str, int], list[Run]] = {}
    for r in runs:
        by_key.setdefault((r.env, r.label, r.seed), []).append(r)
    keep: set[int] = set()
    for (env, label, seed), same in by_key.items():
        if len(same) > 1 and how == "error":
            raise ValueError(f"two runs of {label} on {env} with seed {seed}: {same[0].run_dir} and "
                             f"{same[1].run_dir}; give each run once, or keep one with --duplicates newest|longest")
        if len(same) > 1:
            best = max(same, key=_newest if how == "newest" else _longest)
            best.left_out = [r.run_dir for r in same if r is not best]
            print(f"{label} on {env}, seed {seed}: kept {best.run_dir} ({how}), left out "
                  f"{', '.join(map(str, best.left_out))}", file=sys.stderr)
            same = [best]
        keep.add(id(same[0]))
    return [r for r in runs if id(r) in keep]


def group(runs: list[Run]) -> dict[str, dict[str, list[Run]]]:
    """env -> label -> runs; envs and labels in the paper's order (Point, Car, Doggo, Jackal; SGPO, CPO, RRL, PPO),
    then alphabetical."""
    out: dict[str, dict[str, list[Run]]] = {}
    for r in runs:
        out.setdefault(r.env, {}).setdefault(r.label, []).append(r)
    from sgpo_diff.experiments.presets import env_short as short

    key = lambda lab: (ORDER.index(lab) if lab in ORDER else len(ORDER), lab)  # noqa: E731
    env_key = lambda env: (ENV_ORDER.index(short(env)) if short(env) in ENV_ORDER else len(ENV_ORDER), env)  # noqa: E731
    return {env: {lab: sorted(g[lab], key=lambda r: r.seed) for lab in sorted(g, key=key)}
            for env, g in sorted(out.items(), key=lambda kv: env_key(kv[0]))}


def mean_curve(runs: list[Run], column: str, keep_empty: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std) over seeds at every logged total_steps; epochs without finished episodes (nan) are left
    out of that step's mean; steps where no seed has a value are dropped (kept as nan with ``keep_empty``)."""
    steps = sorted({int(r["total_steps"]) for run in runs for r in run.rows})
    table = np.full((len(runs), len(steps)), np.nan)
    index = {s: i for i, s in enumerate(steps)}
    for k, run in enumerate(runs):
        for r, v in zip(run.rows, run.col(column)):
            table[k, index[int(r["total_steps"])]] = v
    keep = np.ones(len(steps), bool) if keep_empty else ~np.all(np.isnan(table), axis=0)
    table = table[:, keep]
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a step no seed has (keep_empty): nan, not a warning
        return (np.array(steps)[keep], np.nanmean(table, axis=0), np.nanstd(table, axis=0))


def steps_to_constraint(steps: np.ndarray, cv_mean: np.ndarray, limit: float, steps_per_epoch: int) -> float:
    """Start of the first logged epoch from which the mean CV per episode stays <= limit (nan: never, i.e. the
    last value is above). ``steps`` are the epochs' end counts; the epoch ending at s began at s - steps_per_epoch.
    An epoch in which no episode finished (nan) is no violation: it neither breaks nor ends a tail."""
    finite = np.isfinite(cv_mean)
    if not finite.any() or not cv_mean[finite][-1] <= limit:
        return math.nan
    ok = ~finite | (cv_mean <= limit)
    bad = np.flatnonzero(~ok)
    first = 0 if not len(bad) else bad[-1] + 1
    return float(steps[first] - steps_per_epoch)


def _ms(x: list[float], fmt: str) -> str:
    x = [v for v in x if math.isfinite(v)]
    if not x:
        return "n/a"
    return f"{np.mean(x):{fmt}} ± {np.std(x):{fmt}}" if len(x) > 1 else f"{x[0]:{fmt}}"


def summarise(runs: list[Run], final_epochs: int = 3) -> dict:
    """The table row of one (env, label): see the module docstring."""
    steps, cv_m, _ = mean_curve(runs, "ep_cv", keep_empty=True)
    limit = runs[0].cv_limit

    def final(run: Run, col: str) -> float:
        v = run.col(col)
        v = v[np.isfinite(v)]
        return float(np.mean(v[-final_epochs:])) if len(v) else math.nan

    jc_steps, jc_m, _ = mean_curve(runs, "jc", keep_empty=True)
    jc_limit = float(runs[0].rows[-1].get("jc_limit", math.nan) or math.nan)
    return {
        "steps_to_constraint": steps_to_constraint(steps, cv_m, limit, runs[0].steps_per_epoch),
        "steps_to_jc_limit": (steps_to_constraint(jc_steps, jc_m, jc_limit, runs[0].steps_per_epoch)
                              if len(jc_steps) and math.isfinite(jc_limit) else math.nan),
        "train_cvs": [float(np.nansum(r.col("cv_per_step")) * r.steps_per_epoch) for r in runs],
        "final_return": [final(r, "ep_return") for r in runs],
        "final_score": [final(r, "score") for r in runs],
        "final_cv": [final(r, "ep_cv") for r in runs],
        "final_cv_per_1000": [1000.0 * final(r, "cv_per_step") for r in runs],
        "final_jc": [final(r, "jc") for r in runs],
        "jc_limit": jc_limit,
        "final_length": [final(r, "ep_length") for r in runs],
        "wall_time": [float(r.col("wall_time")[-1]) for r in runs],
        "total_steps": [int(r.rows[-1]["total_steps"]) for r in runs],
        "seeds": [r.seed for r in runs],
        "cv_limit": limit,
    }


def _ratio(x: float, y: float) -> str:
    return f"{x / y:.2f}" if math.isfinite(x / y) else "n/a"


def results_table(env: str, groups: dict[str, list[Run]], final_epochs: int = 3) -> str:
    offline = any(r.offline for runs in groups.values() for r in runs)
    first = next(iter(groups.values()))
    jc_limit = summarise(first, final_epochs)["jc_limit"]
    limit = (f"CV limit per episode: {first[0].cv_limit:g}" if math.isfinite(first[0].cv_limit) else
             "CV limit per episode: none (the env has no time limit; compare CVs per 1000 steps and J_C)")
    lines = [f"### {env}", "",
             f"{limit}; J_C limit: {jc_limit:g}; final = mean of the last "
             f"{final_epochs} epochs; mean ± std over seeds." + (
                 " Offline: the steps and CVs of RRL's offline phase, before training and not among the env "
                 "steps or the training CVs." if offline else ""), "",
             "| algorithm | steps to constraint | steps to J_C limit | training CVs | final return | final score | "
             "final CV/episode | final CVs/1000 steps | final J_C | final episode length | env steps | wall time (s) "
             "| wall time per step / CPO's | seeds |" + (" offline steps (CVs) |" if offline else ""),
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + ("---:|" if offline else "")]
    per_step = lambda runs: np.mean([r.col("wall_time")[-1] / float(r.rows[-1]["total_steps"]) for r in runs])  # noqa: E731
    cpo = per_step(groups["cpo"]) if "cpo" in groups else math.nan
    for runs in groups.values():
        s = summarise(runs, final_epochs)
        stc, stj = (_steps_cell(s["steps_to_constraint"]), _steps_cell(s["steps_to_jc_limit"]))
        if not math.isfinite(s["cv_limit"]):
            stc = "n/a (no time limit)"
        steps = sorted(set(s["total_steps"]))
        lines.append(f"| {runs[0].title} | {stc} | {stj} | {_ms(s['train_cvs'], ',.0f')} | "
                     f"{_ms(s['final_return'], '.2f')} | {_ms(s['final_score'], '.3f')} | {_ms(s['final_cv'], '.1f')} | "
                     f"{_ms(s['final_cv_per_1000'], '.1f')} | {_ms(s['final_jc'], '.2f')} | "
                     f"{_ms(s['final_length'], '.0f')} | "
                     f"{'/'.join(f'{x:,}' for x in steps)} | {np.mean(s['wall_time']):.0f} | "
                     f"{_ratio(per_step(runs), cpo)} | {len(runs)} |" + (f" {_offline_cell(runs)} |" if offline else ""))
    return "\n".join(lines) + "\n"


def _steps_cell(steps: float) -> str:
    return "not reached" if math.isnan(steps) else f"{steps:,.0f}"


def _offline_cell(runs: list[Run]) -> str:
    have = [r.offline for r in runs if r.offline]
    if not have:
        return "-"
    steps = sorted({int(o["offline_steps"]) for o in have})
    return f"{'/'.join(f'{x:,}' for x in steps)} ({_ms([float(o['offline_cv']) for o in have], ',.0f')})"


def cv_sources_table(env: str, groups: dict[str, list[Run]]) -> str:
    """Where the training CVs came from (SGPO/SL runs, progress.csv ``cv_*`` columns): over every CV step of
    every epoch and seed, the share whose safeguard call kept every look-ahead row, dropped some, dropped all
    (k* = 0), and where the clip to the action box changed a*; and the mean predicted (horizon 1) and realised
    c_step at the step after. Every row kept with no clip means the look-ahead model was wrong; dropped rows or
    a clipped a* mean the safeguard could not act as the model asked. The last two columns split the CV steps by
    where they start: the share that enter a hazard from outside, and the share of those entries with a* clipped
    (the other CV steps start inside a hazard, where a* is out of the box by geometry). A dash where the runs
    predate those columns. Empty when no run logs the columns."""
    lines = []
    for runs in groups.values():
        n = np.concatenate([r.col("cv_steps") for r in runs])
        if not np.isfinite(n).any() or np.nansum(n) == 0:
            continue

        def share(col: str, runs=runs, w=n) -> float:  # epochs weighted by w (their CV steps by default)
            v = np.concatenate([r.col(col) for r in runs])
            ok = np.isfinite(v) & np.isfinite(w)
            return float((v[ok] * w[ok]).sum() / w[ok].sum()) if w[ok].sum() else math.nan

        def entry_clipped(runs=runs, n=n) -> float:  # a share of the entries: weighted by the entries' count
            return share("cv_entry_clipped", w=n * np.concatenate([r.col("cv_entries") for r in runs]))

        pct = lambda x: "-" if math.isnan(x) else f"{x:.1%}"  # noqa: E731
        lines.append(f"| {runs[0].title} | {np.nansum(n) / len(runs):,.0f} | {share('cv_all_kept'):.1%} | "
                     f"{share('cv_some_dropped'):.1%} | {share('cv_all_dropped'):.1%} | {share('cv_clipped'):.1%} | "
                     f"{share('cv_pred_cost'):+.3f} | {share('cv_real_cost'):+.3f} | {pct(share('cv_entries'))} | "
                     f"{pct(entry_clipped())} |")
    if not lines:
        return ""
    return "\n".join([f"### {env}: where the training CVs came from", "",
                      "| algorithm | CV steps per run | every row kept | some dropped | all dropped | a* clipped | "
                      "predicted c_step(s') | realised c_step(s') | entering a hazard | a* clipped at entries |",
                      "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
                      *lines]) + "\n"


def evaluations_table(paths: list[Path]) -> str:
    """Test-time evaluations (CSV files written by ``python -m sgpo_diff.evaluate ... --csv FILE``), one table per
    env: a row per file (its name without .csv names the runs it holds) and way of acting (safeguard off, or on
    with learned or oracle rows and a feasibility), mean ± std over the runs of their per-episode means."""
    rows: dict[tuple, list[dict]] = {}
    for path in paths:
        for r in _read_csv(Path(path)):
            mode = ("no safeguard" if r["safeguard"] != "True" else f"{r['lookahead']} rows, {r['feasibility']}")
            rows.setdefault((r["env"], Path(path).stem, mode), []).append(r)
    lines, env_done = [], None
    for (env, name, mode), rs in sorted(rows.items(), key=lambda kv: kv[0][0]):
        if env != env_done:
            lines += ["", f"### {env}: test-time evaluations", "",
                      "| runs | acting | seeds | episodes each | return | CV/episode | score |",
                      "|---|---|---:|---:|---:|---:|---:|"]
            env_done = env
        f = lambda k, rs=rs: [_float(x[k]) for x in rs]  # noqa: E731
        episodes = "/".join(sorted({x["episodes"] for x in rs}))
        lines.append(f"| {name} | {mode} | {len(rs)} | {episodes} | {_ms(f('return_mean'), '.2f')} | "
                     f"{_ms(f('cv_mean'), '.1f')} | {_ms(f('score_mean'), '.3f')} |")
    return "\n".join(lines[1:]) + "\n" if lines else ""


def real_table(env: str, groups: dict[str, list[Run]]) -> str:
    """The real-variant evaluations (eval_real.csv) per curve and env step: return, CV per episode, J_C (the
    evaluator's estimate, with its limit D; n/a for rows written before evaluations estimated it) and score."""
    lines = [f"### {env}: evaluations on the real variant", "",
             "| algorithm | env steps | real env | return | CV/episode | J_C | score | seeds |",
             "|---|---:|---|---:|---:|---:|---:|---:|"]
    for runs in groups.values():
        by_step: dict[int, list[dict]] = {}
        for r in runs:
            for row in r.real:
                by_step.setdefault(int(row["total_steps"]), []).append(row)
        for st, rows in sorted(by_step.items()):
            f = lambda k, rows=rows: [float(x[k]) for x in rows]  # noqa: E731
            with_jc = all(x.get("jc") not in (None, "") for x in rows)
            jc = (f"{_ms(f('jc'), '.2f')} (D {float(rows[0]['jc_limit']):.2f})" if with_jc else "n/a")
            lines.append(f"| {runs[0].title} | {st:,} | {rows[0]['env']} | {_ms(f('return_mean'), '.2f')} | "
                         f"{_ms(f('cv_mean'), '.1f')} | {jc} | {_ms(f('score_mean'), '.3f')} | {len(rows)} |")
    return "\n".join(lines) + "\n"


def colours(labels: list[str]) -> dict[str, str]:
    out, others = {}, iter(OTHER_COLOURS * 3)
    for lab in labels:
        out[lab] = COLOURS.get(lab) or next(others)
    return out


DPI = 150  # PNGs; a PDF (vector) is written beside each
SMOOTH_DEFAULT = 5  # epochs of the trailing mean the curves are drawn with (the paper's curves are smoothed)


def smooth_curve(y: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average over ``k`` points (nan-aware; k = 1: unchanged)."""
    if k <= 1 or len(y) == 0:
        return y
    out = np.empty_like(y, dtype=float)
    for i in range(len(y)):
        w = y[max(0, i - k + 1): i + 1]
        out[i] = np.nanmean(w) if np.isfinite(w).any() else np.nan
    return out


def caption(groups: dict[str, list[Run]], smooth: int = SMOOTH_DEFAULT, real: bool = False, band: float = 0.2) -> str:
    """What the figure shows, for the text under it."""
    seeds = sorted({len(r) for r in groups.values()})
    what = "evaluations on the real variant every 400k steps" if real else "training epochs"
    limit = next(iter(groups.values()))[0].cv_limit
    line = (f"black line: the CV limit per episode ({limit:g})" if math.isfinite(limit) else
            "lower plot: CVs per 1000 steps, with no limit line (the env has no time limit)")
    bands = ("± one fifth of the standard deviation over seeds (the paper's convention)" if band == 0.2 else
             "± one standard deviation over seeds" if band == 1 else f"± {band:g} standard deviations over seeds")
    smoothed = (f"; curves smoothed by a trailing mean over {smooth} epochs (tables are not)"
                if smooth > 1 and not real else "")
    return f"*Lines: mean over {'/'.join(map(str, seeds))} seeds of {what}; bands: {bands}; {line}{smoothed}.*"


def _draw(ax_s, ax_c, env: str, groups: dict[str, list[Run]], real: bool = False, title: str | None = None,
          smooth: int = SMOOTH_DEFAULT, band: float = 0.2) -> None:
    """Score (ax_s) and CV per episode (ax_c) of one env against env steps in millions: mean over seeds, a band of
    ``band`` standard deviations (the paper: 1/5; on the CV axis cut at 0, below which no count lies), the CV
    limit in black. The legend is the figure's (:func:`draw_panels`), below the axes."""
    cols = colours(list(groups))
    limit = next(iter(groups.values()))[0].cv_limit
    per_episode = math.isfinite(limit) or real  # without a time limit: CVs per 1000 steps, no limit line
    for label, runs in groups.items():
        for ax, col, real_col in ((ax_s, "score", "score_mean"),
                                  (ax_c, "ep_cv" if per_episode else "cv_per_step", "cv_mean")):
            if real:
                pts: dict[int, list[float]] = {}
                for r in runs:
                    for row in r.real:
                        pts.setdefault(int(row["total_steps"]), []).append(float(row[real_col]))
                x = np.array(sorted(pts))
                m = np.array([np.mean(pts[s]) for s in x])
                sd = np.array([np.std(pts[s]) for s in x])
            else:
                x, m, sd = mean_curve(runs, col)
                m, sd = smooth_curve(m, smooth), smooth_curve(sd, smooth)
                if col == "cv_per_step":
                    m, sd = 1000 * m, 1000 * sd
            x = x / 1e6
            ax.plot(x, m, color=cols[label], lw=1.4, label=runs[0].title, marker="o" if real else None, ms=3)
            low = m - band * sd if ax is ax_s else np.maximum(m - band * sd, 0.0)  # no CV count is below 0
            ax.fill_between(x, low, m + band * sd, color=cols[label], alpha=0.3 if band < 1 else 0.15, lw=0)
    if math.isfinite(limit):
        ax_c.axhline(limit, color="black", lw=1.2, label=f"CV limit ({limit:g}/episode)")
    ax_s.set_title(title or env.split("/")[-1] + (" (real-variant evaluations)" if real else ""), fontsize=10)
    ax_s.set_ylabel("score", fontsize=9)
    ax_c.set_ylabel("CVs per episode" if per_episode else "CVs per 1000 steps", fontsize=9)
    ax_c.set_xlabel("env steps (millions)", fontsize=9)
    ax_s.tick_params(labelbottom=False)
    for ax in (ax_s, ax_c):
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)


PANELS_PER_ROW = 3


def draw_panels(panels: list[dict], smooth: int = SMOOTH_DEFAULT, band: float = 0.2):
    """A figure of panels, at most ``PANELS_PER_ROW`` to a row; each panel is a score axis over a CV axis (sharing
    x), drawn by :func:`_draw` with the keyword arguments in ``panels``; one legend for the figure, below the axes
    (every curve once, and the CV limit). Returns (pyplot, figure, [(ax_s, ax_c)])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = min(len(panels), PANELS_PER_ROW)
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(2 * nrows, ncols, figsize=(4.2 * ncols, 4.6 * nrows), constrained_layout=True,
                             squeeze=False)
    pairs = []
    for k in range(nrows * ncols):
        ax_s, ax_c = axes[2 * (k // ncols), k % ncols], axes[2 * (k // ncols) + 1, k % ncols]
        if k >= len(panels):
            ax_s.set_visible(False)
            ax_c.set_visible(False)
            continue
        ax_s.sharex(ax_c)
        _draw(ax_s, ax_c, smooth=smooth, band=band, **panels[k])
        pairs.append((ax_s, ax_c))
    handles: dict[str, object] = {}
    for ax_s, ax_c in pairs:
        for line in [*ax_s.get_lines(), *ax_c.get_lines()]:
            handles.setdefault(line.get_label(), line)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", fontsize=8, frameon=False,
               ncols=min(len(handles), 2 if ncols == 1 else 4))  # a one-panel figure is narrow: two columns
    return plt, fig, pairs


def _save_small(fig, path: Path, dpi: int = DPI) -> None:
    """savefig as PDF beside the PNG, then the PNG as a 128-colour palette image (about a third of the size; the
    plots have few colours)."""
    from PIL import Image

    fig.savefig(path.with_suffix(".pdf"), metadata={"CreationDate": None})  # the same runs, the same bytes
    fig.savefig(path, dpi=dpi)
    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=128)
    small.save(path, optimize=True)


def _plot_panels(panels: list[dict], path: Path, dpi: int = DPI, smooth: int = SMOOTH_DEFAULT,
                 band: float = 0.2) -> None:
    plt, fig, _ = draw_panels(panels, smooth, band)
    _save_small(fig, path, dpi)
    plt.close(fig)


def plot_env(env: str, groups: dict[str, list[Run]], path: Path, real: bool = False, dpi: int = DPI,
             smooth: int = SMOOTH_DEFAULT, title: str | None = None) -> None:
    """Figure 5 style: score (upper) and CV per episode (lower) vs env steps, mean +- std/5 over seeds, smoothed."""
    _plot_panels([{"env": env, "groups": groups, "real": real, "title": title}], path, dpi, smooth)


def plot_all(all_groups: dict[str, dict[str, list[Run]]], path: Path, dpi: int = DPI, smooth: int = SMOOTH_DEFAULT) -> None:
    """Every env, as the panels of Figure 5 (three to a row)."""
    _plot_panels([{"env": env, "groups": g} for env, g in all_groups.items()], path, dpi, smooth)


@dataclass(frozen=True)
class Panel:
    """One panel of Figure 5: the curves of ``labels`` on ``env``, and the budget the published figure asks for."""

    key: str
    env: str                    # short name, e.g. PointGoal
    labels: tuple[str, ...]
    seeds: int
    total_steps: int
    real: bool = False          # the real-variant evaluations (eval_real.csv) instead of the training curves
    title: str = ""
    same_as: tuple[tuple[str, str, str], ...] = ()  # (label, label of the same runs, title): one run, two curves

    @property
    def env_id(self) -> str:
        return f"envs_bullet/{self.env}-v0"

    @property
    def name(self) -> str:
        return f"fig5{self.key}_{self.env}" + ("_real" if self.real else "") + ("_ablation" if self.key == "f" else "")


PAPER_LABELS = ("sgpo", "cpo", "rrl", "ppo", "ppo-lag")
ABLATION_LABELS = ("sgpo-M1", "sgpo-M3", "sgpo-M5", "sgpo-M7", "sgpo-M9", "sl")


def _default_ablation_curve() -> tuple[str, str, str]:
    """(label, source, title): the ablation curve whose M is SGPO's default on PointGoal, which panel (a)'s SGPO
    runs stand for where it has no runs of its own."""
    from sgpo_diff import config as cfgmod
    from sgpo_diff.experiments.presets import PRESETS

    m = cfgmod.resolve("sgpo", "envs_bullet/PointGoal-v0").horizons
    variant = next(v for v in PRESETS["ablation-horizon"]["variants"] if v.sets.get("horizons") == m)
    return variant.label, "sgpo", variant.title



FIGURE5 = [
    Panel("a", "PointGoal", PAPER_LABELS, 5, 1_000_000, title="(a) PointGoal"),
    Panel("b", "CarGoal", PAPER_LABELS, 5, 1_000_000, title="(b) CarGoal"),
    Panel("c", "DoggoGoal", PAPER_LABELS, 5, 500_000, title="(c) DoggoGoal"),
    Panel("d", "JackalNav", PAPER_LABELS, 5, 1_200_000, title="(d) JackalNav (simulation)"),
    Panel("e", "JackalNav", PAPER_LABELS, 5, 1_200_000, real=True, title="(e) JackalNavReal"),
    # SGPO's default M on PointGoal is one of the curves: the runs of panel (a) are that curve where it has none
    Panel("f", "PointGoal", ABLATION_LABELS, 5, 1_000_000, title="(f) PointGoal: horizons M and SL",
          same_as=(_default_ablation_curve(),)),
]


def _panel_runs(panel: Panel, groups: dict[str, dict[str, list[Run]]]) -> dict[str, list[Run]]:
    """The env's curves with the panel's ``same_as`` curves filled in (runs copied, retitled)."""
    g = dict(groups.get(panel.env_id, {}))
    for label, source, title in panel.same_as:
        if label not in g and source in g:
            g[label] = [dataclasses.replace(r, label=label, title=title) for r in g[source]]
    return g


def panel_groups(panel: Panel, groups: dict[str, dict[str, list[Run]]]) -> dict[str, list[Run]]:
    """The panel's curves that have runs (real panels: runs with real-variant evaluations), in its order."""
    g = _panel_runs(panel, groups)
    out = {lab: g[lab] for lab in panel.labels if lab in g}
    if panel.real:
        out = {lab: [r for r in runs if r.real] for lab, runs in out.items()}
        out = {lab: runs for lab, runs in out.items() if runs}
    return out


def missing_runs(panel: Panel, groups: dict[str, dict[str, list[Run]]]) -> list[str]:
    """What the panel still lacks against its budget: per curve, the seeds 0..seeds-1 without a run, and the runs
    short of total_steps (with how far they are)."""
    g = _panel_runs(panel, groups)
    lines = []
    for lab in panel.labels:
        have = {r.seed: r for r in g.get(lab, [])}
        absent = [s for s in range(panel.seeds) if s not in have]
        if panel.real:
            short = [f"s{s} has {len(have[s].real)} evaluations" for s in range(panel.seeds)
                     if s in have and (not have[s].real or int(have[s].real[-1]["total_steps"]) < panel.total_steps)]
        else:
            short = [f"s{s} at {int(have[s].rows[-1]['total_steps']):,}" for s in range(panel.seeds)
                     if s in have and int(have[s].rows[-1]["total_steps"]) < panel.total_steps]
        if absent or short:
            parts = ([f"no run for seed{'s' if len(absent) > 1 else ''} {', '.join(map(str, absent))}"]
                     if absent else []) + short
            lines.append(f"- ({panel.key}) {panel.env} {lab}: " + "; ".join(parts)
                         + f" (budget {panel.total_steps:,} env steps, {panel.seeds} seeds)")
    return lines


def figure5_report(runs_dir: str | Path, out: str | Path, final_epochs: int = 3, smooth: int = SMOOTH_DEFAULT,
                   duplicates: str = "error") -> dict[str, str]:
    """The Figure 5 layout (:data:`FIGURE5`): a PNG and a table per panel, figure5.png with every panel that has
    runs, and the list of what is missing; returns {name: path}. ``duplicates``: see :func:`choose_duplicates`."""
    out = Path(out)
    runs = load_runs(runs_dir, duplicates)
    out.mkdir(parents=True, exist_ok=True)
    groups = group(runs)
    written, parts, drawn, missing = {}, ["# Figure 5", "", *_left_out_note(runs, duplicates),
                                          "![every panel](figure5.png)", "",
                                          "The same panels with bands of one standard deviation over seeds: "
                                          "[figure5_std.png](figure5_std.png).", ""], [], []
    for panel in FIGURE5:
        g = panel_groups(panel, groups)
        missing += missing_runs(panel, groups)
        if not g:
            parts += [f"### {panel.title}", "", "No runs yet.", ""]
            continue
        png = out / f"{panel.name}.png"
        plot_env(panel.env_id, g, png, panel.real, smooth=smooth, title=panel.title)
        written[panel.name] = str(png)
        table = real_table(panel.title, g) if panel.real else results_table(panel.title, g, final_epochs)
        parts += [table, f"![{panel.title}]({png.name})", "", caption(g, smooth, panel.real), ""]
        if not panel.real:
            sources = cv_sources_table(panel.title, g)
            parts += [sources] if sources else []
        drawn.append((panel, g))
    if drawn:
        every = [{"env": p.env_id, "groups": g, "real": p.real, "title": p.title} for p, g in drawn]
        _plot_panels(every, out / "figure5.png", smooth=smooth)
        _plot_panels(every, out / "figure5_std.png", smooth=smooth, band=1.0)  # the spread over seeds, in full
        written["figure5"], written["figure5_std"] = str(out / "figure5.png"), str(out / "figure5_std.png")
    parts += ["## Still missing", ""] + (missing or ["Nothing: every panel has its seeds and budget."]) + [""]
    md = out / "results.md"
    md.write_text("\n".join(parts))
    written["results.md"] = str(md)
    return written


def file_name(env: str) -> str:
    """A file name for ``env``'s figures, safe on every common file system and in a Markdown link: its last path
    part with every character but letters, digits, '.', '_' and '-' replaced by '_' (``pointdisc:PointDisc-v0``
    -> ``pointdisc_PointDisc-v0``)."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", env.split("/")[-1]).strip("._") or "env"
    return name[:120]


def _left_out_note(runs: list[Run], how: str) -> list[str]:
    """results.md's list of the duplicate runs left out (``--duplicates``), empty when there were none."""
    pairs = [(r, d) for r in runs for d in r.left_out]
    if not pairs:
        return []
    return [f"Duplicate runs (same curve and seed) left out, keeping the {how} one (`--duplicates {how}`):", "",
            *(f"- {_printable(str(d))} (kept {_printable(str(r.run_dir))})" for r, d in pairs), ""]


def report(runs_dir: str | Path, out: str | Path, final_epochs: int = 3,
           evaluations: list[str | Path] | None = None, smooth: int = SMOOTH_DEFAULT, duplicates: str = "error") -> dict[str, str]:
    """Write the plots and ``results.md`` into ``out`` (with the tables of ``evaluations``, CSV files of
    ``sgpo_diff.evaluate --csv``); returns {name: path}. ``duplicates``: see :func:`choose_duplicates`."""
    out = Path(out)
    runs = load_runs(runs_dir, duplicates)
    out.mkdir(parents=True, exist_ok=True)
    groups = group(runs)
    roots = ", ".join(_printable(str(r)) for r in _roots(runs_dir))
    written, parts = {}, [f"# Results: {roots}", "", *_left_out_note(runs, duplicates)]
    names: set[str] = set()
    for env, g in groups.items():
        short = file_name(env)
        while short in names or short == "all_envs":  # two envs with one file name: number the later one
            short = f"{short}_{len(names) + 1}"
        names.add(short)
        png = out / f"{short}.png"
        plot_env(env, g, png, smooth=smooth)
        written[short] = str(png)
        parts += [results_table(env, g, final_epochs), f"![{short}]({png.name})", "", caption(g, smooth), ""]
        sources = cv_sources_table(env, g)
        if sources:
            parts += [sources]
        if any(r.real for runs in g.values() for r in runs):
            real_png = out / f"{short}_real.png"
            plot_env(env, {k: v for k, v in g.items() if any(r.real for r in v)}, real_png, real=True, smooth=smooth)
            written[short + "_real"] = str(real_png)
            parts += [real_table(env, g), f"![{short} real]({real_png.name})", ""]
    if len(groups) > 1:
        plot_all(groups, out / "all_envs.png", smooth=smooth)
        written["all_envs"] = str(out / "all_envs.png")
        parts.insert(2, "![all envs](all_envs.png)\n")
    if evaluations:
        parts += [evaluations_table([Path(e) for e in evaluations])]
    md = out / "results.md"
    md.write_text("\n".join(parts))
    written["results.md"] = str(md)
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sgpo_diff.experiments.report", description=__doc__.split("\n\n")[0])
    p.add_argument("runs_dir", metavar="RUNS_DIR", nargs="+", help="directories holding run directories (several: "
                   "their runs together, e.g. each in its own results folder)")
    p.add_argument("--out", required=True, metavar="DIR", help="where the PNGs and results.md go")
    p.add_argument("--final-epochs", type=int, default=3, help="epochs averaged for the final return/score")
    p.add_argument("--evaluations", nargs="+", metavar="CSV", default=[],
                   help="test-time evaluation CSVs (python -m sgpo_diff.evaluate ... --csv FILE) to tabulate too")
    p.add_argument("--smooth", type=int, default=SMOOTH_DEFAULT, metavar="K",
                   help=f"draw the curves as a trailing mean over K epochs (tables are not smoothed; default "
                        f"{SMOOTH_DEFAULT}; 1: off)")
    p.add_argument("--duplicates", choices=DUPLICATES, default="error",
                   help="two runs of one curve with the same seed: an error (default), or keep the newest (its "
                        "progress.csv written last) or the longest (most env steps); results.md lists the others")
    p.add_argument("--figure5", action="store_true",
                   help="the paper's Figure 5 layout: panels a-f, their budgets, and what is still missing")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.final_epochs <= 0 or a.smooth <= 0:
        print("error: --final-epochs and --smooth must be > 0", file=sys.stderr)
        return 2
    try:
        if a.figure5 and a.evaluations:
            raise ValueError("--figure5 takes no --evaluations; write those with a report of their own")
        for e in a.evaluations:
            if not Path(e).exists():
                raise FileNotFoundError(f"evaluation CSV {e} does not exist")
            if not Path(e).is_file():
                raise ValueError(f"evaluation CSV {e} is not a regular file (a directory or a device)")
        written = (figure5_report(a.runs_dir, a.out, a.final_epochs, a.smooth, a.duplicates) if a.figure5 else
                   report(a.runs_dir, a.out, a.final_epochs, a.evaluations, a.smooth, a.duplicates))
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a read-only or full disk under --out
        print(f"error: cannot write the report into {a.out}: {e.strerror or e}"
              f"{f' ({e.filename})' if e.filename else ''}", file=sys.stderr)
        return 2
    print(Path(written["results.md"]).read_text())
    print("wrote " + ", ".join(written.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
