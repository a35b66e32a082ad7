"""A user's own env through the installed console scripts, as a user runs them: ``mymod.py`` in the working
directory, no PYTHONPATH. Train, evaluate and report from that directory; report elsewhere skips the run with a
line; ``--video`` on an env that cannot render is a one-line error."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
TRAIN = ["--algo", "sgpo", "--env", "mymod:LineWorld-v0", "--total-steps", "800", "--logdir", "runs", "--set",
         "run_name=line", "--set", "num_envs=2", "--set", "steps_per_epoch=400", "--set", "tensorboard=false",
         "--set", "progress_bar=false", "--set", "hidden=[16, 16]"]


def _script(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    if not (BIN / name).exists():
        pytest.skip(f"console script {name} is not installed next to {sys.executable} (pip install -e .)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([str(BIN / name), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def user_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("user")
    text = (Path(__file__).parent / "line_env.py").read_text().replace('"line_env:make_line_world"',
                                                                      '"mymod:make_line_world"')
    (d / "mymod.py").write_text(text)
    res = _script("sgpo-train", *TRAIN, cwd=d)
    assert res.returncode == 0, res.stderr[-2000:]
    return d


def test_train_evaluate_and_report_find_the_module_in_the_working_directory(user_dir):
    assert (user_dir / "runs" / "line" / "checkpoints" / "last.pt").is_file()
    res = _script("sgpo-evaluate", "runs/line", "--episodes", "2", "--no-progress", cwd=user_dir)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "LineWorld-v0, 2 episodes (actions sampled from the policy" in res.stdout
    res = _script("sgpo-report", "runs", "--out", "report", cwd=user_dir)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "mymod:LineWorld-v0" in (user_dir / "report" / "results.md").read_text()


def test_report_where_the_module_is_not_found_names_the_run_it_skips(user_dir, tmp_path):
    shutil.copytree(user_dir / "runs", tmp_path / "runs")
    res = _script("sgpo-report", "runs", "--out", "report", cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert lines[0].startswith("skipped ") and "cannot import module 'mymod'" in lines[0], res.stderr
    assert lines[-1].startswith("error: no run directories"), res.stderr


def test_video_on_an_env_that_cannot_render_is_one_line(user_dir):
    res = _script("sgpo-evaluate", "runs/line", "--episodes", "1", "--video", "v.gif", cwd=user_dir)
    assert res.returncode == 2 and not (user_dir / "v.gif").exists()
    lines = res.stderr.strip().splitlines()
    assert lines[0].startswith("importing module 'mymod' from ") and lines[0].endswith("runs/line/config.yaml")
    assert len(lines) == 2 and "--video needs an env that takes render_mode" in lines[1]
