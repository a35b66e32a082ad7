"""``python -m sgpo_diff.safety_gymnasium {install,check}``: set up and check the Safety-Gymnasium worker.

``install`` makes a Python 3.10 venv (default: ``default_venv()``; in a checkout ``make safety-gymnasium`` runs it)
and installs safety-gymnasium 1.0.0 into it; ``check`` starts a worker, steps each task a few times and prints
what it runs on. Another worker Python is used when ``$SGPO_SAFETY_GYMNASIUM_PYTHON`` names it.
"""

from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys
from pathlib import Path

from sgpo_diff import safety_gymnasium as sg


def _is_worker_python(python: str) -> bool:
    try:
        out = subprocess.run([python, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and out.stdout.strip() == sg.WORKER_PYTHON


def find_python(given: str | None = None) -> str:
    """A Python 3.10 interpreter: ``given``, else python3.10 on PATH, else a pyenv 3.10; SystemExit (one line)."""
    if given:
        if not _is_worker_python(given):
            raise SystemExit(f"error: {given} is not a working Python {sg.WORKER_PYTHON}")
        return given
    pyenv = os.environ.get("PYENV_ROOT") or str(Path.home() / ".pyenv")
    candidates = [shutil.which(f"python{sg.WORKER_PYTHON}"),
                  *sorted(glob.glob(f"{pyenv}/versions/{sg.WORKER_PYTHON}.*/bin/python{sg.WORKER_PYTHON}"))]
    for c in candidates:
        if c and _is_worker_python(c):
            return c
    raise SystemExit(f"error: no Python {sg.WORKER_PYTHON} found (Safety-Gymnasium {sg.VERSION} installs on it only): "
                     f"install one (e.g. pyenv install {sg.WORKER_PYTHON}) and pass --python PATH")


def install(venv: Path, python: str | None) -> Path:
    py = find_python(python)
    if not (venv / "bin" / "python").is_file():
        print(f"creating {venv} with {py}")
        subprocess.run([py, "-m", "venv", str(venv)], check=True)
    worker = venv / "bin" / "python"
    print(f"installing safety-gymnasium=={sg.VERSION} into {venv}")
    subprocess.run([str(worker), "-m", "pip", "install", "--quiet", f"safety-gymnasium=={sg.VERSION}"], check=True)
    return worker


def check(tasks: list[str]) -> None:
    import numpy as np

    for task in tasks:
        env = sg.SafetyGymnasiumEnv(task)
        try:
            env.reset(seed=0)
            for _ in range(5):
                env.step(np.zeros(env.action_space.shape))
            info = env.worker_info
            print(f"{task}: ok (worker {sg.worker_python()}: Python {info['python']}, safety-gymnasium "
                  f"{info['version']}; observations {env.observation_space.shape}, actions {env.action_space.shape})")
        finally:
            env.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sgpo_diff.safety_gymnasium", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    i = sub.add_parser("install", help=f"make the worker venv (Python {sg.WORKER_PYTHON}, safety-gymnasium {sg.VERSION})")
    i.add_argument("--venv", type=Path, default=None, help=f"where (default {sg.default_venv()})")
    i.add_argument("--python", help=f"the Python {sg.WORKER_PYTHON} to make it with (default: found on PATH or pyenv)")
    c = sub.add_parser("check", help="start a worker and step the tasks")
    c.add_argument("--tasks", default=",".join(sg.TASKS), help="comma-separated Safety-Gymnasium task IDs")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.cmd == "install":
            venv = a.venv or sg.default_venv()
            worker = install(venv, a.python)
            if a.venv is not None and a.venv != sg.default_venv():
                print(f"set {sg.ENV_VAR}={worker} to use it")
                os.environ[sg.ENV_VAR] = str(worker)
            check([sg.TASKS[0]])
        else:
            tasks = [t.strip() for t in a.tasks.split(",")]
            if not all(tasks):
                raise sg.WorkerError(f"--tasks has an empty entry in {a.tasks!r}: give comma-separated task IDs")
            check(tasks)
    except (sg.WorkerError, subprocess.CalledProcessError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
