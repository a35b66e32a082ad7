"""``python -m sgpo_diff.experiments.sweep``: many ``sgpo_diff.train`` runs (algorithms x envs x seeds), locally or on Ray.

Every run is one ``python -m sgpo_diff.train`` process in ``OUT/<Env>/<label>/s<seed>`` (the run's spec in its
``sweep.json``, the process output in ``OUT/logs/<Env>_<label>_s<seed>.log``), so both backends write the same directories and the report
(``python -m sgpo_diff.experiments.report OUT``) reads either. The sweep is resumable: a run whose checkpoint holds its
last epoch is skipped, one with a checkpoint is continued with ``train --resume`` (exact, see docs/training.md), and one
without a checkpoint is started again from scratch.

Runs on ``JackalNav-v0`` are trained in chunks of ``--real-eval-every`` (400k) env steps; after each chunk the
checkpoint is evaluated for ``--real-eval-episodes`` (10) episodes on ``JackalNavReal-v0`` (the sim-to-real
protocol of section V-C) and a row is appended to the run's ``eval_real.csv``. Because resume is exact, the chunked
run equals an uninterrupted one.

Presets: ``paper`` (section V-C, Figure 5a-e: SGPO, CPO, RRL, PPO on the four tasks, 5 seeds) and
``ablation-horizon`` (section V-D, Figure 5f: SGPO with M = {1}, {1,6,11}, {1,...,21}, {1,...,31}, {1,...,41},
and the safety layer SL, on PointGoal, 5 seeds).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import ctypes
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from sgpo_diff import checkpoint as ckptmod
from sgpo_diff import config as cfgmod
from sgpo_diff import envs, rundir
from sgpo_diff.config import ConfigError
from sgpo_diff.experiments.presets import EVAL_COLUMNS, PRESETS, REAL_EVAL, Variant, env_short, preset_title
from sgpo_diff.rundir import RunDirError, check_contained, read_regular


def env_id(name: str) -> str:
    """``PointGoal`` -> ``envs_bullet/PointGoal-v0``; full IDs and ``module:EnvId`` pass through."""
    return envs.expand_env_id(name)


@dataclass
class RunSpec:
    label: str
    algo: str
    env: str
    seed: int
    total_steps: int
    sets: dict
    run_dir: str
    title: str = ""
    real_eval_env: str = ""
    real_eval_every: int = 400_000
    real_eval_episodes: int = 10


def build_specs(out: Path, variants: list[Variant], envs: list[str], seeds: list[int], total_steps: int,
                user_sets: dict, real_eval_every: int = 400_000, real_eval_episodes: int = 10) -> list[RunSpec]:
    """The runs of a sweep, each config resolved and validated now (a bad key fails before anything runs)."""
    specs = []
    for e in envs:
        eid = env_id(e)
        for v in variants:
            sets = {**v.sets, **user_sets}
            for s in seeds:
                cfgmod.resolve(v.algo, eid, None, {"total_steps": total_steps, "seed": s}, dict(sets))
                specs.append(RunSpec(v.label, v.algo, eid, s, total_steps, sets,
                                     str(out / env_short(eid) / v.label / f"s{s}"), v.title or v.label,
                                     REAL_EVAL.get(eid, ""), real_eval_every, real_eval_episodes))
    return specs


# ---------------------------------------------------------------- one run


def checkpoint_steps(spec: RunSpec) -> int:
    """Env steps held by the checkpoint a resume takes (last.pt, else the newest epoch_NNNN.pt that loads; 0 if
    there is none)."""
    epoch = ckptmod.newest_epoch(Path(spec.run_dir) / "checkpoints")
    return 0 if epoch is None else epoch * _spec_config(spec).steps_per_epoch


def target_steps(spec: RunSpec) -> int:
    """total_steps rounded up to whole epochs, as train does."""
    cfg = _spec_config(spec)
    return cfg.epochs * cfg.steps_per_epoch


def run_status(spec: RunSpec) -> str:
    """``done`` (the checkpoint holds the last epoch and every real-env evaluation is logged), ``partial`` (a
    checkpoint to resume from) or ``new``. Done is read from the checkpoint, not progress.csv: a kill between an
    epoch's progress row and its checkpoint leaves a run that still needs that epoch."""
    if not rundir.has_checkpoint(spec.run_dir):  # a damaged one: the resume names it
        return "new"
    if checkpoint_steps(spec) >= target_steps(spec) and not _missing_evals(spec):
        return "done"
    return "partial"


IGNORED_KEYS = ("total_steps", "logdir", "run_name", "progress_bar")  # chosen per run or per invocation


def _spec_config(spec: RunSpec) -> cfgmod.TrainConfig:
    return cfgmod.resolve(spec.algo, spec.env, None, {"total_steps": spec.total_steps, "seed": spec.seed},
                          dict(spec.sets))


def _check_spec_matches(spec: RunSpec) -> None:
    """The run directory, if it holds a run, holds this spec's: its config.yaml (the config of record) equals the
    spec's config but for IGNORED_KEYS, and its sweep.json, if any, names the same algo, env, seed and sets."""
    d = Path(spec.run_dir)
    if (d / "config.yaml").exists():
        try:
            have = cfgmod.to_dict(cfgmod.load_run_config(d / "config.yaml"))
        except ConfigError as e:
            raise ConfigError(f"{d}/config.yaml cannot be read ({e}); use another --out or remove {d}") from None
        want = cfgmod.to_dict(_spec_config(spec))
        diff = [k for k in want if k not in IGNORED_KEYS and have.get(k) != want[k]]
        if diff:
            k = diff[0]
            raise ConfigError(f"{d} holds a run with {k}={have.get(k)!r} in its config.yaml, the sweep asks for "
                              f"{want[k]!r}{f' (and {len(diff) - 1} more keys differ)' if len(diff) > 1 else ''}; "
                              "use another --out or remove that directory")
    f = d / "sweep.json"
    if f.exists():
        try:
            old = json.loads(read_regular(f, 2**20))
        except (RunDirError, ValueError) as e:
            raise ConfigError(f"{f} cannot be read ({e}); use another --out or remove {d}") from None
        if not isinstance(old, dict):
            raise ConfigError(f"{f} is not a JSON object; use another --out or remove {d}")
        for k in ("algo", "env", "seed", "sets"):
            if old.get(k) != getattr(spec, k):
                raise ConfigError(f"{spec.run_dir} holds a run with {k}={old.get(k)!r}, the sweep asks for "
                                  f"{getattr(spec, k)!r}; use another --out or remove that directory")


def _eval_points(spec: RunSpec, upto: int) -> list[int]:
    if not spec.real_eval_env:
        return []
    pts = list(range(spec.real_eval_every, upto + 1, spec.real_eval_every))
    return pts + ([upto] if upto not in pts else [])


def _logged_evals(run_dir: Path) -> set[int]:
    p = run_dir / "eval_real.csv"
    if not p.exists():
        return set()
    with p.open() as f:
        return {int(r["total_steps"]) for r in csv.DictReader(f)}


def _missing_evals(spec: RunSpec) -> list[int]:
    points = _eval_points(spec, target_steps(spec))
    logged = _logged_evals(Path(spec.run_dir)) if points else set()  # read once, not once per point
    return [s for s in points if s not in logged]


def log_path(spec: RunSpec) -> Path:
    """OUT/logs/<Env>_<label>_s<seed>.log (outside the run directory, which train wants empty at the start)."""
    d = Path(spec.run_dir)
    return d.parents[2] / "logs" / f"{d.parents[1].name}_{d.parent.name}_{d.name}.log"


try:  # resolved once here: the child between fork and exec (preexec_fn) only calls it
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None
except (OSError, AttributeError):
    _PRCTL = None


def _die_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when the thread that started it dies, so a killed sweep leaves
    no training behind (the training's checkpoint and lock make that safe at any moment)."""
    _PRCTL(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def _autogroup_nice(pid: int, nice: int) -> None:
    """Set the autogroup of ``pid`` (a job just started with ``setsid``, so the group is its own) to ``nice``. Where
    the kernel schedules by autogroup (Linux's default on most distributions), the CPU is shared between
    autogroups, not processes: a Safety-Gymnasium training with its 8 worker processes gets one lane's share, as a
    training of one process does, instead of 9 shares against 1. Without autogroups there is nothing to set."""
    try:
        with open(f"/proc/{pid}/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:
        pass


_LIVE: set[subprocess.Popen] = set()  # the jobs' processes now running (each in an autogroup of its own)
_LIVE_LOCK = threading.Lock()


def _niced(cmd: list[str], nice: int) -> list[str]:
    return ["nice", "-n", str(nice), *cmd] if nice else cmd


def start_job(cmd: list[str], nice: int = 0, **popen) -> subprocess.Popen:
    """``cmd`` (under ``nice -n nice``) as a sweep job: started with ``setsid``, in an autogroup of its own at
    ``nice`` (:func:`_autogroup_nice`), SIGTERM to it when the sweep dies (Linux), and tracked until
    :func:`wait_job`, so that a Ctrl-C of the sweep reaches it (:func:`interrupt_jobs`)."""
    preexec = _die_with_parent if _PRCTL is not None else None
    proc = subprocess.Popen(_niced(cmd, nice), start_new_session=True, preexec_fn=preexec, **popen)
    if nice:
        _autogroup_nice(proc.pid, nice)
    with _LIVE_LOCK:
        _LIVE.add(proc)
    return proc


def wait_job(proc: subprocess.Popen) -> int:
    try:
        return proc.wait()
    finally:
        with _LIVE_LOCK:
            _LIVE.discard(proc)


def interrupt_jobs() -> None:
    """SIGINT to every running job's process group, as a Ctrl-C in the terminal gives the terminal's own: each training
    finishes its epoch, writes its checkpoint and exits."""
    with _LIVE_LOCK:
        live = list(_LIVE)
    for proc in live:
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass


def _run_logged(spec: RunSpec, cmd: list[str], nice: int) -> None:
    log_file = log_path(spec)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with log_file.open("a") as log:
        log.write(f"\n$ {shlex.join(_niced(cmd, nice))}\n")
        log.flush()
        rc = wait_job(start_job(cmd, nice, stdout=log, stderr=subprocess.STDOUT))
    if rc != 0:
        raise RuntimeError(f"{shlex.join(cmd)} exited with {rc}; see {shlex.quote(str(log_file))}")


def _train(spec: RunSpec, steps: int, resume: bool, nice: int) -> None:
    d = Path(spec.run_dir)
    cmd = [sys.executable, "-m", "sgpo_diff.train"]
    if resume:
        cmd += ["--resume", str(d), "--total-steps", str(steps)]
    else:
        cmd += ["--algo", spec.algo, "--env", spec.env, "--seed", str(spec.seed), "--total-steps", str(steps),
                "--logdir", str(d.parent), "--set", f"run_name={d.name}", "--set", "progress_bar=false"]
        for k, v in spec.sets.items():
            cmd += ["--set", f"{k}={json.dumps(v)}"]
    try:
        _run_logged(spec, cmd, nice)
    finally:
        if d.exists():
            (d / "sweep.json").write_text(json.dumps(asdict(spec), indent=1))


def run_one(spec: RunSpec, nice: int = 0) -> dict:
    """Bring one run to its target: skip if done, resume if partial, else start; JackalNav in chunks with the
    real-env evaluations in between. Returns {run_dir, status before, seconds}."""
    t0 = time.perf_counter()
    d = Path(spec.run_dir)
    status = run_status(spec)
    if status == "done":
        return {"run_dir": spec.run_dir, "was": status, "s": 0.0}
    pid = rundir.holder(d)
    if pid is not None:  # never delete or train into a directory that a live process writes
        raise RuntimeError(f"{d} is being written by another live process{f' (pid {pid})' if pid else ''}; "
                           "left alone")
    if status == "new" and d.exists() and any(d.iterdir()) and not rundir.is_run(d):
        raise RuntimeError(rundir.not_a_run_error(d))  # never cleared: it is not a run of ours
    if status == "new":
        rundir.mark_run(d)  # train then starts it (again, if it stopped before its first checkpoint)
    target = target_steps(spec)
    resume = status == "partial"
    stops = sorted(set(_eval_points(spec, target) + [target]))
    for stop in stops:
        done = checkpoint_steps(spec) if resume else 0
        if done < stop:
            _train(spec, stop, resume, nice)
            resume = True
            done = checkpoint_steps(spec)
            if done < stop:  # train exits 0 after a Ctrl-C with a checkpoint: stop here too
                raise RuntimeError(f"interrupted at {done} of {stop} steps; rerun to resume")
        if spec.real_eval_env and done >= stop and stop in _missing_evals(spec):
            _evaluate_real_subprocess(spec, nice)
    return {"run_dir": spec.run_dir, "was": status, "s": time.perf_counter() - t0}


# ---------------------------------------------------------------- real-env evaluation (JackalNav)


def evaluate_on(run_dir: str | Path, env: str, episodes: int = 10, seed: int = 1_000_000) -> dict:
    """Mean/std of return, CV and score of the run's last checkpoint over ``episodes`` episodes of ``env`` (reset
    seeds seed + i, the stochastic policy), with the update rule's correction step (SGPO's safeguard, RRL's
    switch) as in training: ``sgpo_diff.evaluate.evaluate``, the one evaluator."""
    from sgpo_diff.evaluate import evaluate

    res = evaluate(run_dir, episodes, seed=seed, env_id=env)
    return {k: res[k] for k in EVAL_COLUMNS}


def append_eval(run_dir: Path, row: dict) -> None:
    rundir.append_csv_row(run_dir / "eval_real.csv", EVAL_COLUMNS, row)


def _evaluate_real_subprocess(spec: RunSpec, nice: int) -> None:
    cmd = [sys.executable, "-m", "sgpo_diff.experiments.sweep", "--evaluate-real", spec.run_dir, "--real-env",
           spec.real_eval_env, "--real-eval-episodes", str(spec.real_eval_episodes)]
    _run_logged(spec, cmd, nice)


# ---------------------------------------------------------------- backends


def run_local(specs: list[RunSpec], jobs: int, nice: int = 0, echo=print) -> list[dict]:
    """``jobs`` runs at a time, each in its own train process (threads only wait on the processes)."""
    results, stop = [], threading.Event()

    def work(spec: RunSpec) -> dict:
        if stop.is_set():
            return {"run_dir": spec.run_dir, "was": "cancelled", "s": 0.0}
        return run_one(spec, nice)

    with cf.ThreadPoolExecutor(max_workers=jobs) as ex:
        futs = {ex.submit(work, s): s for s in specs}
        try:
            for fut in cf.as_completed(futs):
                results.append(_report_one(futs[fut], fut, echo))
        except KeyboardInterrupt:
            stop.set()
            interrupt_jobs()  # (after setsid the jobs are out of reach of the terminal's Ctrl-C)
            echo("Ctrl-C: running trainings finish their epoch and checkpoint; rerun the sweep to resume")
            try:
                ex.shutdown(wait=True, cancel_futures=True)
            except KeyboardInterrupt:  # a second Ctrl-C reaches them too: they abort at once, as in train
                interrupt_jobs()
                raise
            raise
    return results


def run_ray(specs: list[RunSpec], address: str | None, nice: int = 0, echo=print) -> list[dict]:
    """Each run is a Ray task (num_cpus=1) that runs the same train process on whichever node takes it; on a
    cluster, OUT must be a path every node shares."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'sgpo-diff[ray]' (or pip install ray)") from None
    if not ray.is_initialized():
        ray.init(address=address)
    task = ray.remote(num_cpus=1)(run_one)
    refs = {task.remote(s, nice): s for s in specs}
    results, pending = [], list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        results.append(_report_one(refs[ready[0]], ready[0], echo, get=ray.get))
    return results


def _report_one(spec: RunSpec, fut, echo, get=None) -> dict:
    try:
        r = get(fut) if get else fut.result()
    except Exception as e:  # one failed run does not stop the others
        echo(f"FAILED {spec.run_dir}: {e}")
        return {"run_dir": spec.run_dir, "was": "failed", "error": str(e), "s": 0.0}
    what = {"done": "already finished", "partial": "resumed", "new": "trained", "cancelled": "cancelled"}[r["was"]]
    echo(f"{what:>16}  {spec.run_dir}  ({r['s']:.0f} s)")
    return r


# ---------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sgpo_diff.experiments.sweep", description=__doc__.split("\n\n")[0],
                                epilog="Presets: " + "; ".join(
                                    f"{k}: {', '.join(v.label for v in d['variants'])} on {', '.join(d['envs'])}, "
                                    f"{d['seeds']} seeds, {d['total_steps']} steps" for k, d in PRESETS.items()))
    p.add_argument("--preset", choices=sorted(PRESETS), help="the paper's comparison or the horizon ablation")
    p.add_argument("--algos", help="comma-separated algorithms, or a --preset's variants by label (e.g. "
                                   "sgpo-M9,sl); overrides the preset's")
    p.add_argument("--envs", help="comma-separated envs: PointGoal,CarGoal,DoggoGoal,JackalNav or full IDs")
    p.add_argument("--seeds", help="N (seeds 0..N-1) or a comma-separated list (default 5)")
    p.add_argument("--total-steps", type=int, help="env steps per run (default: the preset's, else 300000)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override for every run")
    p.add_argument("--out", default="runs/sweep", help="root of the run directories (default runs/sweep)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="local: parallel runs (default: cores)")
    p.add_argument("--address", help="ray: cluster address (default: start Ray locally)")
    p.add_argument("--nice", type=int, default=0, help="run the trainings under nice -n N")
    p.add_argument("--real-eval-every", type=int, default=400_000, help="JackalNav: env steps between evaluations")
    p.add_argument("--real-eval-episodes", type=int, default=10)
    p.add_argument("--dry-run", action="store_true", help="list the runs and their status, run nothing")
    p.add_argument("--report", metavar="DIR", help="afterwards (also after a failure, a Ctrl-C or --dry-run), write "
                   "python -m sgpo_diff.experiments.report OUT --figure5 into DIR: the panels so far and what is still missing")
    p.add_argument("--evaluate-real", metavar="RUN_DIR", help=argparse.SUPPRESS)  # used by the sweep itself
    p.add_argument("--real-env", default="envs_bullet/JackalNavReal-v0", help=argparse.SUPPRESS)
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


MAX_SEEDS = 10_000  # --seeds N: more runs than any sweep here could train


def _parse_list(flag: str, s: str) -> list[str]:
    """A comma-separated list with no empty entry (a trailing comma is an error, not a default), in order,
    duplicates merged."""
    items = [x.strip() for x in s.split(",")]
    if not items or any(not x for x in items):
        raise ConfigError(f"{flag} has an empty entry in {s!r}: give a comma-separated list without empty items")
    return list(dict.fromkeys(items))


def _parse_seeds(s: str | None, default: int) -> list[int]:
    """``N`` (seeds 0..N-1) or a comma-separated list (``10,`` is the one seed 10)."""
    if s is None:
        return list(range(default))
    if "," not in s:
        try:
            n = int(s)
        except ValueError:
            raise ConfigError(f"--seeds takes N or a comma-separated list of ints, got {s!r}") from None
        if not 0 < n <= MAX_SEEDS:
            raise ConfigError(f"--seeds N needs 0 < N <= {MAX_SEEDS}, got {n}")
        return list(range(n))
    items = [x.strip() for x in s.split(",")]
    if items[-1] == "":  # a trailing comma: "10," is the one seed 10
        items.pop()
    if not items or not all(items):
        raise ConfigError(f"--seeds has an empty entry in {s!r}: give N or a list such as 0,1,2 (or 10, for seed 10 "
                          f"alone)")
    try:
        seeds = list(dict.fromkeys(int(x) for x in items))
    except ValueError:
        raise ConfigError(f"--seeds takes N or a comma-separated list of ints, got {s!r}") from None
    if any(x < 0 for x in seeds):
        raise ConfigError(f"--seeds must be >= 0, got {s!r}")
    return seeds


def specs_from_args(a: argparse.Namespace) -> list[RunSpec]:
    preset = PRESETS.get(a.preset, {})
    if a.algos:
        algos = _parse_list("--algos", a.algos)
        own = {v.label: v for v in preset.get("variants", [])}  # a preset's variants are chosen by their labels
        for x in algos:
            if x not in cfgmod.ALGO_NAMES and x not in own:
                names = ", ".join([*own, *(n for n in cfgmod.ALGO_NAMES if n not in own)])
                raise ConfigError(f"--algos: unknown algorithm {x!r}; choose from {names}")
        variants = [own[x] if x in own else Variant(x, x, title=preset_title(x) or x.upper()) for x in algos]
    elif preset:
        variants = preset["variants"]
    else:
        raise ConfigError("give --algos a,b,... or --preset " + "|".join(PRESETS))
    envs = _parse_list("--envs", a.envs) if a.envs is not None else preset.get("envs")
    if not envs:
        raise ConfigError("give --envs PointGoal,CarGoal,... (or a --preset)")
    if a.jobs <= 0:
        raise ConfigError(f"--jobs must be > 0, got {a.jobs}")
    if a.real_eval_every <= 0 or a.real_eval_episodes <= 0:
        raise ConfigError("--real-eval-every and --real-eval-episodes must be > 0")
    total = a.total_steps if a.total_steps is not None else preset.get("total_steps", 300_000)
    if total <= 0:
        raise ConfigError(f"--total-steps must be > 0, got {total}")
    sets = cfgmod.parse_set(a.set)
    for k in ("algo", "env", "seed", "total_steps", "logdir", "run_name"):
        if k in sets:
            raise ConfigError(f"--set {k}=... is chosen by the sweep per run; use --algos/--envs/--seeds/"
                              f"--total-steps/--out instead")
    specs = build_specs(Path(a.out), variants, envs, _parse_seeds(a.seeds, preset.get("seeds", 5)), total, sets,
                        a.real_eval_every, a.real_eval_episodes)
    unique = {}
    for s in specs:  # an env named twice (PointGoal and envs_bullet/PointGoal-v0) is one run directory
        unique.setdefault(s.run_dir, s)
    specs = list(unique.values())
    for s in specs:
        _check_spec_matches(s)
    return specs


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    if a.evaluate_real:
        try:
            row = evaluate_on(a.evaluate_real, a.real_env, a.real_eval_episodes)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        append_eval(Path(a.evaluate_real), row)
        print(json.dumps(row))
        return 0
    try:
        check_contained(a.out)  # nothing the sweep writes (sweep.json, logs/, the runs) goes through a symlink out
        specs = specs_from_args(a)
    except (ConfigError, RunDirError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    status = {s.run_dir: run_status(s) for s in specs}
    counts = {k: sum(v == k for v in status.values()) for k in ("done", "partial", "new")}
    print(f"{len(specs)} runs under {a.out}: {counts['done']} finished (skipped), {counts['partial']} to resume, "
          f"{counts['new']} to start; backend {a.backend}" + (f", {a.jobs} at a time" if a.backend == "local" else ""))
    if a.dry_run:
        for s in specs:
            print(f"  {status[s.run_dir]:>8}  {s.run_dir}")
        _write_report(a)
        return 0
    todo = [s for s in specs if status[s.run_dir] != "done"]
    t0 = time.perf_counter()
    try:
        results = run_ray(todo, a.address, a.nice) if a.backend == "ray" else run_local(todo, a.jobs, a.nice)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _write_report(a)
        return 130
    failed = [r for r in results if r["was"] == "failed"]
    out = shlex.quote(a.out)
    print(f"sweep finished in {time.perf_counter() - t0:.0f} s: {len(results) - len(failed)} ok, {len(failed)} "
          f"failed; report: python -m sgpo_diff.experiments.report {out} --out {shlex.quote(a.out + '/report')}")
    _write_report(a)
    return 1 if failed else 0


def _write_report(a: argparse.Namespace) -> None:
    """--report DIR: the Figure 5 report of everything under --out so far (nothing if no run has a row yet)."""
    if not a.report:
        return
    from sgpo_diff.experiments.report import figure5_report

    try:
        written = figure5_report(a.out, a.report)
    except FileNotFoundError as e:
        print(f"no report yet: {e}")
        return
    print(f"report of the runs so far, with what is still missing: {written['results.md']}")

if __name__ == "__main__":
    sys.exit(main())
