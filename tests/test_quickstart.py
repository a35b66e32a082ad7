"""The README's quickstart runs as written, line after line, in a copy of this checkout.

The copy holds the files git tracks, with ``.venv`` a link to the environment running the tests (which ``make``
installed: its stamp file must be there, so ``make train`` does not install again). The block's lines run in one
bash, in order, so ``source .venv/bin/activate`` is what puts the console scripts on the PATH. Only the budgets are
cut: ``make train`` gets a tiny job through ``TRAIN_ARGS`` (50-step episodes, 400 env steps) and the resume goes
to 800 steps instead of 1M; every other line is the README's.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ("--total-steps 400 --set num_envs=2 --set steps_per_epoch=200 --set tensorboard=false "
        "--set progress_bar=false --set 'env_kwargs={max_episode_steps: 50}'")


def quickstart_lines() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Quickstart\n", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [re.sub(r"\s+#.*$", "", line).strip() for line in block.splitlines() if line.strip()]


def test_the_quickstart_starts_from_make_train_and_reaches_the_scripts():
    lines = quickstart_lines()
    assert lines[0] == "make train" and lines[1] == "source .venv/bin/activate"
    assert all("runs/demo" in line for line in lines[2:4])  # the run make train names
    makefile = (ROOT / "Makefile").read_text()
    assert "--set run_name=demo" in makefile and "--resume $(DEMO)" in makefile


def _copy_of_checkout(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in filter(None, files.decode().split("\0")):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def test_the_quickstart_runs_in_order(tmp_path):
    venv = Path(sys.prefix)
    stamp = venv / ".sgpo-installed"
    if sys.prefix == sys.base_prefix or not stamp.exists() or shutil.which("make") is None:
        pytest.skip("needs the .venv that make installed (its stamp file) and make")
    if subprocess.run(["git", "rev-parse"], cwd=ROOT, capture_output=True).returncode != 0:
        pytest.skip("needs a git checkout to copy")
    clone = tmp_path / "clone"
    clone.mkdir()
    _copy_of_checkout(clone)
    (clone / ".venv").symlink_to(venv, target_is_directory=True)
    old = stamp.stat().st_mtime - 60  # older than the install, so make does not install again
    os.utime(clone / "pyproject.toml", (old, old))

    script = []
    for line in quickstart_lines():
        if line == "make train":
            line = f'make train TRAIN_ARGS="{TINY}"'
        script.append(line.replace("--total-steps 1000000", "--total-steps 800"))
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if Path(p).resolve() != (venv / "bin").resolve())  # only activate gives sgpo-*
    env["MPLBACKEND"] = "Agg"
    res = subprocess.run(["bash", "-e", "-c", "\n".join(script)], cwd=clone, env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, f"{script}\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}"
    assert re.search(r"final \(the mean of the last 2 epochs\): return .*: (within both limits|over the limit of)",
                     res.stdout)
    assert (clone / "demo.mp4").stat().st_size > 0
    progress = (clone / "runs" / "demo" / "progress.csv").read_text().splitlines()
    assert progress[-1].startswith("800,")  # made by make train, continued by the resume
    assert "usage: " in res.stdout  # sgpo-train --help
    again = subprocess.run(["make", "-n", "train"], cwd=clone, env=env, capture_output=True, text=True, timeout=60)
    assert "-m sgpo_diff.train --resume runs/demo" in again.stdout  # a second make train resumes the job
