"""A run directory may come from a stranger: it is data, never code to import, never a path that leads out.

A module named by a run's config.yaml is imported only from outside the run directory (and the command says which
it imports); nothing is written through a symlink out of a run directory (the lock, checkpoints/, sweep.json,
logs, eval_real.csv); a YAML alias bomb, a huge network and a FIFO in place of a file are refused at once; the
checkpoint converter's advice says it runs code; the report skips a malformed run with a line that names it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from sgpo_diff import checkpoint as ckptmod
from sgpo_diff import config as cfgmod
from sgpo_diff import evaluate as evalmod
from sgpo_diff import train as trainmod
from sgpo_diff.experiments import report, sweep
from sgpo_diff.rundir import RunDirError, check_contained, read_regular

TINY = dict(env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 50}, num_envs=2, steps_per_epoch=100,
            total_steps=200, tensorboard=False, progress_bar=False, seed=1, hidden=[16, 16])


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("stranger") / "runs" / "x"
    trainmod.train(cfgmod.validate(cfgmod.TrainConfig(algo="ppo", **TINY)), d)
    return d


def _copy(run: Path, where: Path) -> Path:
    shutil.copytree(run, where)
    return where


def _plant_module(run_dir: Path, module: str, marker: Path) -> None:
    """A module inside the run directory that leaves a mark when imported, named by its config.yaml."""
    (run_dir / "p.py").write_text(f"open({str(marker)!r}, 'w').close()\nimport line_env  # registers LineWorld-v0\n")
    cfg = (run_dir / "config.yaml").read_text().replace("env: envs_bullet/PointGoal-v0", f"env: {module}:LineWorld-v0")
    (run_dir / "config.yaml").write_text(cfg)


@pytest.mark.parametrize("command", ["evaluate", "resume", "report", "sweep --dry-run", "load_agent"])
def test_a_module_inside_the_run_directory_is_never_imported(run, tmp_path, command):
    """python -m ... from the parent of runs/, whose config.yaml names runs.PointGoal.ppo.s0.p (a namespace
    package path into the run directory): refused with a line that says so, and the module's code did not run."""
    d = _copy(run, tmp_path / "runs" / "PointGoal" / "ppo" / "s0")
    marker = tmp_path / "ran"
    _plant_module(d, "runs.PointGoal.ppo.s0.p", marker)
    rd = "runs/PointGoal/ppo/s0"
    code = {
        "evaluate": f"from sgpo_diff.evaluate import main; sys.exit(main(['{rd}', '--episodes', '1']))",
        "resume": f"from sgpo_diff.train import main; sys.exit(main(['--resume', '{rd}', '--total-steps', '400']))",
        "report": "from sgpo_diff.experiments.report import main; sys.exit(main(['runs', '--out', 'rep']))",
        "sweep --dry-run": ("from sgpo_diff.experiments.sweep import main; sys.exit(main(['--algos', 'ppo', "
                            "'--envs', 'PointGoal', '--seeds', '1', '--out', 'runs', '--dry-run']))"),
        "load_agent": (f"import sgpo_diff\ntry:\n    sgpo_diff.load_agent('{rd}')\nexcept ValueError as e:\n"
                       "    print('error:', e, file=sys.stderr); sys.exit(2)"),
    }[command]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path[1:]])}
    res = subprocess.run([sys.executable, "-c", "import sys\nsys.path.insert(0, '')\n" + code], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert not marker.exists(), f"{command} ran code from the run directory: {res.stderr[-1500:]}"
    assert "would be imported from inside the run directory" in res.stderr, res.stderr[-1500:]
    assert "Traceback" not in res.stderr


def test_a_module_outside_the_run_directory_is_imported_and_named(run, tmp_path, capsys, monkeypatch):
    d = _copy(run, tmp_path / "r")
    cfg = (d / "config.yaml").read_text().replace("env: envs_bullet/PointGoal-v0", "env: mymod_outside:LineWorld-v0")
    (d / "config.yaml").write_text(cfg)
    pkg = tmp_path / "lib"
    pkg.mkdir()
    (pkg / "mymod_outside.py").write_text("import line_env\n")
    monkeypatch.syspath_prepend(str(pkg))
    assert cfgmod.load_run_config(d / "config.yaml").env == "mymod_outside:LineWorld-v0"
    assert f"importing module 'mymod_outside' from {pkg / 'mymod_outside.py'}" in capsys.readouterr().err


@pytest.mark.parametrize("link", [".lock", "checkpoints", "progress.csv", "config.yaml"])
def test_resume_refuses_a_symlink_out_of_the_run_directory(run, tmp_path, capsys, link):
    d = _copy(run, tmp_path / "r")
    outside = tmp_path / "outside"
    if link == "checkpoints":
        shutil.copytree(d / "checkpoints", outside)
        shutil.rmtree(d / "checkpoints")
    else:
        shutil.copy(d / link, outside) if (d / link).exists() else outside.write_text("precious")
        (d / link).unlink(missing_ok=True)
    before = {p: p.stat().st_mtime_ns for p in ([outside] if outside.is_file() else outside.iterdir())}
    (d / link).symlink_to(outside)
    assert trainmod.main(["--resume", str(d), "--total-steps", "400"]) == 2
    err = capsys.readouterr().err
    assert "is a symlink out of the run directory" in err and len(err.strip().splitlines()) == 1
    assert {p: p.stat().st_mtime_ns for p in before} == before  # nothing written there


def test_the_sweep_refuses_a_dangling_sweep_json_and_a_log_symlink(run, tmp_path, capsys):
    root = tmp_path / "sw"
    d = root / "PointGoal" / "ppo" / "s0"
    d.mkdir(parents=True)
    (d / "sweep.json").symlink_to(tmp_path / "created-elsewhere.json")  # dangling
    args = ["--algos", "ppo", "--envs", "PointGoal", "--seeds", "1", "--total-steps", "200", "--out", str(root),
            "--set", "tensorboard=false", "--jobs", "1"]
    assert sweep.main(args) == 2
    assert "sweep.json is a symlink out of the run directory" in capsys.readouterr().err
    assert not (tmp_path / "created-elsewhere.json").exists()
    (d / "sweep.json").unlink()
    (root / "logs").mkdir()
    (root / "logs" / "PointGoal_ppo_s0.log").symlink_to(tmp_path / "log-elsewhere")
    assert sweep.main(args) == 2
    assert "is a symlink out of the run directory" in capsys.readouterr().err
    assert not (tmp_path / "log-elsewhere").exists()


def test_symlinks_inside_and_the_run_directory_itself_as_a_link_are_fine(run, tmp_path):
    d = _copy(run, tmp_path / "real")
    (d / "alias.csv").symlink_to(d / "progress.csv")
    (tmp_path / "link").symlink_to(d)
    check_contained(tmp_path / "link")
    assert trainmod.main(["--resume", str(tmp_path / "link"), "--total-steps", "300"]) == 0


def test_a_fifo_in_place_of_a_file_is_refused_not_waited_on(run, tmp_path, capsys):
    d = _copy(run, tmp_path / "r")
    (d / "progress.csv").unlink()
    os.mkfifo(d / "progress.csv")
    with pytest.raises(RunDirError, match="not a regular file"):
        read_regular(d / "progress.csv")
    assert trainmod.main(["--resume", str(d), "--total-steps", "400"]) == 2
    assert "not a regular file or a directory" in capsys.readouterr().err
    assert report.main([str(tmp_path), "--out", str(tmp_path / "rep")]) == 2
    assert "skipped" in capsys.readouterr().err
    e = _copy(run, tmp_path / "r2")
    (e / "config.yaml").unlink()
    os.mkfifo(e / "config.yaml")
    assert evalmod.main([str(e), "--episodes", "1"]) == 2
    assert "is not a regular file" in capsys.readouterr().err


def test_a_yaml_alias_bomb_and_a_huge_network_are_refused_at_once(run, tmp_path, capsys):
    d = _copy(run, tmp_path / "r")
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi"))
    (d / "config.yaml").write_text(bomb)
    with pytest.raises(cfgmod.ConfigError, match=r"uses a YAML alias \(\*a"):
        cfgmod.load_run_config(d / "config.yaml")
    huge = (run / "config.yaml").read_text().replace("  - 16\n  - 16\n", "  - 100000000\n  - 100000000\n")
    assert huge != (run / "config.yaml").read_text()
    (d / "config.yaml").write_text(huge)
    assert evalmod.main([str(d), "--episodes", "1"]) == 2
    assert "'hidden'" in capsys.readouterr().err
    (d / "config.yaml").write_text("x" * (cfgmod.MAX_CONFIG_BYTES + 1))
    with pytest.raises(cfgmod.ConfigError, match="more than the"):
        cfgmod.load_run_config(d / "config.yaml")


def test_the_converter_says_it_runs_code_in_the_refusal(run, tmp_path, capsys):
    d = _copy(run, tmp_path / "r")
    last = d / "checkpoints" / "last.pt"
    old = ckptmod.decode(torch.load(last, weights_only=True))
    old.pop("format")
    torch.save(old, last)
    assert trainmod.main(["--resume", str(d), "--total-steps", "400"]) == 2
    err = capsys.readouterr().err
    assert "runs any code it holds" in err and "trust" in err and "sgpo_diff.checkpoint convert" in err


def test_the_report_skips_malformed_runs_naming_each(run, tmp_path, capsys):
    root = tmp_path / "runs"
    _copy(run, root / "good")
    for name, edit in (("no_algo", lambda d: (d / "config.yaml").write_text(
                           (d / "config.yaml").read_text().replace("algo: ppo", "algo_: ppo"))),
                       ("unknown_env", lambda d: (d / "config.yaml").write_text(
                           (d / "config.yaml").read_text().replace("envs_bullet/PointGoal-v0", "NoSuchEnv-v9"))),
                       ("list_config", lambda d: (d / "config.yaml").write_text("- 1\n- 2\n")),
                       ("empty_offline", lambda d: (d / "offline.csv").write_text("")),
                       ("bad_sweep_json", lambda d: (d / "sweep.json").write_text("{not json"))):
        edit(_copy(run, root / name))
    assert report.main([str(root), "--out", str(tmp_path / "rep")]) == 0
    err = capsys.readouterr().err
    for name in ("no_algo", "unknown_env", "list_config", "empty_offline", "bad_sweep_json"):
        assert f"skipped {root / name}:" in err, err
    assert "Traceback" not in err and "| PPO |" in (tmp_path / "rep" / "results.md").read_text()


def test_a_damaged_sweep_json_is_named_by_the_sweep(run, tmp_path, capsys):
    root = tmp_path / "sw"
    d = root / "PointGoal" / "ppo" / "s0"
    d.mkdir(parents=True)
    (d / "sweep.json").write_text("[1, 2")
    assert sweep.main(["--algos", "ppo", "--envs", "PointGoal", "--seeds", "1", "--out", str(root), "--dry-run"]) == 2
    assert f"{d / 'sweep.json'} cannot be read" in capsys.readouterr().err
    (d / "sweep.json").write_text(json.dumps([1, 2]))
    assert sweep.main(["--algos", "ppo", "--envs", "PointGoal", "--seeds", "1", "--out", str(root), "--dry-run"]) == 2
    assert "is not a JSON object" in capsys.readouterr().err


def test_no_traceback_in_these_refusals_from_the_command_line(run, tmp_path):
    d = _copy(run, tmp_path / "r")
    (d / "checkpoints").rename(tmp_path / "ck")
    (d / "checkpoints").symlink_to(tmp_path / "ck")
    res = subprocess.run([sys.executable, "-m", "sgpo_diff.train", "--resume", str(d)], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 2 and res.stderr.strip().startswith("error:") and "Traceback" not in res.stderr
    assert textwrap.dedent(res.stderr).count("\n") == 1
