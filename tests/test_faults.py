"""Faults that used to give a silent wrong result or a dead end: NaN observations, env copies that share a
simulation, a full disk during a checkpoint, a run killed before its first checkpoint, bad command lines that
gave tracebacks (or left a directory behind), outputs checked only after the episodes, and the small ones
(render after close, a wrapper on the wrong env, ``from envs_bullet import *``, checkpoint names)."""

from __future__ import annotations

import copy
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs_bullet  # noqa: F401
import sgpo_diff
from sgpo_diff import checkpoint as ckptmod
from sgpo_diff import config as cfgmod
from sgpo_diff import evaluate as evalmod
from sgpo_diff import train as trainmod
from sgpo_diff.wrappers import SafeguardWrapper

TINY = ["--total-steps", "200", "--set", "num_envs=2", "--set", "steps_per_epoch=100", "--set", "tensorboard=false",
        "--set", "progress_bar=false", "--set", "env_kwargs={max_episode_steps: 50}", "--set", "hidden=[16, 16]",
        "--set", "checkpoint_every=1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("faults")
    for algo in ("ppo", "sgpo"):
        assert trainmod.main(["--algo", algo, "--logdir", str(root), "--set", f"run_name={algo}", *TINY]) == 0
    return {"ppo": root / "ppo", "sgpo": root / "sgpo", "root": root}


@pytest.mark.parametrize("algo", ["ppo", "sgpo"])
def test_a_non_finite_observation_is_an_error_naming_its_row(runs, algo):
    agent = sgpo_diff.load_agent(runs[algo])
    obs, info = gym.make("envs_bullet/PointGoal-v0").reset(seed=0)
    batch = np.stack([obs] * 4)
    batch[2, 5] = np.nan
    with pytest.raises(ValueError, match=r"obs must be finite: row 2 of the batch \(1 rows\)"):
        agent.act(batch, {"c_step": np.zeros(4)})
    for bad in (np.nan, np.inf, -np.inf):
        one = obs.copy()
        one[0] = bad
        with pytest.raises(ValueError, match="obs must be finite: the observation holds NaN or inf"):
            agent.act(one, info)


@pytest.mark.parametrize("env_id", ["envs_bullet/PointGoal-v0", "envs_bullet/JackalNav-v0"])
def test_an_env_is_not_copied_into_a_shared_simulation(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(TypeError, match="cannot be copied"):
        copy.deepcopy(env)
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(env)
    env.step(env.action_space.sample())  # the original is untouched and works
    env.close()
    with pytest.raises(RuntimeError, match="this env is closed"):
        env.unwrapped.render()


def test_star_import_of_envs_bullet_works():
    ns: dict = {}
    exec("from envs_bullet import *", ns)  # noqa: S102
    assert "ALL_ENV_IDS" in ns and "GoalTask" in ns


def test_the_safeguard_wrapper_refuses_an_env_of_other_spaces_at_construction(runs):
    agent = sgpo_diff.load_agent(runs["sgpo"])
    with pytest.raises(ValueError, match=r"normaliser takes observations \(24,\), the env gives \(31,\)"):
        SafeguardWrapper(gym.make("envs_bullet/JackalNav-v0"), agent.safeguard, agent.normalizer)


@pytest.mark.parametrize("args, match", [
    (["--set", "hidden=[64,"], "--set hidden=[64,: the value is not a YAML"),
    (["--set", "run_name=a\tb"], "run_name=a\tb: the value is not a YAML"),
    (["--set", "run_name='a\tb'"], "run_name must be a plain directory name (no '/', '..', control characters"),
    (["--algo", "sgpo", "--set", "horizons=[1, 150]"], "farthest look-ahead horizon (150) is longer than a rollout"),
    (["--algo", "sgpo", "--set", "sg_fallback=descend", "--set", "guide_grad=through"], "use them with guide_grad=detach"),
    (["--set", "env_kwargs={max_episode_steps: -1}"], "max_episode_steps must be an int >= 1"),
    (["--set", "env_kwargs={envs_per_worker: 4}"], "envs_per_worker is an option of the Safety-Gymnasium tasks"),
    (["--env", "SafetyPointGoal1", "--set", "env_kwargs={envs_per_worker: 0}"],
     "env_kwargs envs_per_worker must be an int >= 1, got 0"),
])
def test_bad_command_lines_are_one_line_before_any_directory_exists(tmp_path, capsys, args, match):
    out = tmp_path / "runs"
    assert trainmod.main(["--logdir", str(out), *TINY, *args]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_a_config_file_that_is_not_utf8_is_one_line(tmp_path, capsys):
    bad = tmp_path / "c.yaml"
    bad.write_bytes(b"seed: 1\nrun_name: \xff\xfe\n")
    assert trainmod.main(["--config", str(bad), "--logdir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err.strip()
    assert "is not UTF-8 text" in err and len(err.splitlines()) == 1


def test_a_full_disk_during_a_checkpoint_says_so_and_keeps_the_previous_one(runs, tmp_path):
    run = tmp_path / "r"
    assert trainmod.main(["--logdir", str(tmp_path), "--set", "run_name=r", *TINY[:1], "100", *TINY[2:]]) == 0
    before = (run / "checkpoints" / "last.pt").read_bytes()
    code = textwrap.dedent(f"""
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        from sgpo_diff import train
        resource.setrlimit(resource.RLIMIT_FSIZE, (len({len(before)!r} * b"x") // 2, resource.RLIM_INFINITY))
        sys.exit(train.main(["--resume", {str(run)!r}, "--total-steps", "200"]))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "no space left on the device, or a file-size limit" in res.stderr and "Traceback" not in res.stderr
    assert "the previous last.pt is kept" in res.stderr
    assert not list((run / "checkpoints").glob("*.tmp"))
    assert (run / "checkpoints" / "last.pt").read_bytes() == before
    ckptmod.load(run / "checkpoints" / "last.pt")


def test_a_run_killed_before_its_first_checkpoint_restarts(tmp_path, capsys):
    """What a SIGKILL in the first seconds leaves (the run marker, the lock file and config.yaml): --resume says to
    start it again, and the same command does."""
    from sgpo_diff.rundir import mark_run

    args = ["--logdir", str(tmp_path), "--set", "run_name=r", *TINY]
    run = tmp_path / "r"
    mark_run(run)
    (run / ".lock").write_text("12345")
    (run / "config.yaml").write_text("algo: ppo\n")
    assert trainmod.main(["--resume", str(run)]) == 2
    assert "no checkpoint yet" in capsys.readouterr().err
    assert trainmod.main(args) == 0
    assert "starting it again" in capsys.readouterr().err
    assert (run / "checkpoints" / "last.pt").is_file()
    assert trainmod.main(args) == 2  # with a checkpoint it is a run to resume, not to overwrite
    assert "continue it with --resume" in capsys.readouterr().err


def test_evaluate_checks_its_outputs_before_any_episode(tmp_path, capsys):
    for flag in ("--video", "--csv"):
        with pytest.raises(SystemExit) as e:
            evalmod.main([str(tmp_path / "no-such-run"), flag, str(tmp_path)])  # the run is never opened
        assert e.value.code == 2 and f"{flag} {tmp_path} is a directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evalmod.main([str(tmp_path / "no-such-run"), "--video", str(tmp_path / "v.avi")])
    assert "must end in .mp4 or .gif" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    cases = [("--csv", tmp_path / "afile" / "out.csv", "is not a directory"),
             ("--video", tmp_path / "afile" / "v.gif", "is not a directory"),
             ("--csv", tmp_path / "missing" / "out.csv", "does not exist"),
             ("--csv", Path("/sys/kernel/out.csv"), "cannot be written")]
    if os.geteuid() != 0:  # root writes into a read-only directory anyway
        cases.append(("--csv", ro / "out.csv", "cannot be written"))
    for flag, out, message in cases:
        with pytest.raises(SystemExit) as e:
            evalmod.main([str(tmp_path / "no-such-run"), flag, str(out)])
        assert e.value.code == 2 and message in capsys.readouterr().err, (flag, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "ro"]  # the probes left nothing behind


def test_evaluate_json_is_strict_json(runs, capsys):
    """A result with no finished episode statistic (NaN) prints as null, never as the non-JSON NaN."""
    import json

    assert evalmod._finite_or_none({"a": float("nan"), "b": [1.0, float("inf")], "c": "x"}) == \
        {"a": None, "b": [1.0, None], "c": "x"}
    assert evalmod.main([str(runs["sgpo"]), "--episodes", "1", "--json"]) == 0
    out = capsys.readouterr().out
    json.loads(out, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))


def test_checkpoint_names_resolve_in_the_run_and_bad_ones_are_refused(runs, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # not the run's directory
    for name in ("epoch_0001.pt", "epoch_0001", 1):
        assert sgpo_diff.load_agent(runs["ppo"], checkpoint=name).checkpoint.name == "epoch_0001.pt"
    for bad in (True, 1.5, None):
        with pytest.raises(cfgmod.ConfigError, match="checkpoint must be 'last', an epoch number"):
            sgpo_diff.load_agent(runs["ppo"], checkpoint=bad)


@pytest.mark.parametrize("field,message", [("reward", "non-finite reward (nan)"),
                                           ("cost", 'non-finite info["cost"] (nan)'),
                                           ("c_step", 'non-finite info["c_step"] (nan)')])
@pytest.mark.parametrize("algo", ["ppo", "sgpo"])
def test_a_non_finite_env_output_stops_the_run_in_one_line_and_keeps_the_last_checkpoint(tmp_path, capsys, field,
                                                                                        message, algo):
    """A NaN from step() in the second epoch (env step 250 of each env, 200 per env and epoch) is named in one
    line, and last.pt still holds the first epoch with finite weights."""
    import line_env  # noqa: F401  (registers FaultyLineWorld-v0)

    args = ["--algo", algo, "--env", "line_env:FaultyLineWorld-v0", "--logdir", str(tmp_path), "--set", "run_name=f",
            "--set", f"env_kwargs={{field: {field}}}", "--set", "num_envs=2", "--set", "steps_per_epoch=400",
            "--set", "tensorboard=false", "--set", "progress_bar=false", "--total-steps", "1200"]
    assert trainmod.main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "env 0 returned" in err and err.count("\n") == 1
    state = ckptmod.load(tmp_path / "f" / "checkpoints" / "last.pt")
    assert state["counters"]["epoch"] == 1
    assert all(torch.isfinite(v).all() for v in state["policy"].values())


def test_a_disk_that_refuses_writes_is_one_line_for_train_resume_and_report(runs, tmp_path, capsys, monkeypatch):
    """An OSError from the file system (a read-only or full disk, simulated by making every file write fail with
    EROFS/ENOSPC) is one line naming the place, for a new run, a resume and the report's --out."""
    import builtins
    import errno

    from sgpo_diff.experiments import report

    real_open, real_write_text = builtins.open, Path.write_text

    def refuse(code):
        def fake_open(file, mode="r", *args, **kwargs):
            if any(c in mode for c in "wax+") and str(tmp_path) in str(file):
                raise OSError(code, os.strerror(code), str(file))
            return real_open(file, mode, *args, **kwargs)
        return fake_open

    for code in (errno.EROFS, errno.ENOSPC):
        monkeypatch.setattr(builtins, "open", refuse(code))
        def fake_write_text(self, *a, _code=code, **k):
            if str(tmp_path) in str(self):
                raise OSError(_code, os.strerror(_code), str(self))
            return real_write_text(self, *a, **k)

        monkeypatch.setattr(Path, "write_text", fake_write_text)
        assert trainmod.main(["--algo", "ppo", "--logdir", str(tmp_path), "--set", f"run_name=n{code}", *TINY]) == 2
        err = capsys.readouterr().err
        assert f"cannot write the run directory {tmp_path}" in err and os.strerror(code) in err
        assert err.count("\n") == 1
        assert report.main([str(runs["root"]), "--out", str(tmp_path / "rep")]) == 2
        err = capsys.readouterr().err
        assert "cannot write the report" in err and err.count("\n") == 1
        monkeypatch.setattr(builtins, "open", real_open)
        monkeypatch.setattr(Path, "write_text", real_write_text)


def test_the_oracle_look_ahead_on_an_env_without_clone_is_one_line(tmp_path, capsys):
    """--lookahead oracle on a user's env that cannot clone and restore its state: one line, exit 2."""
    import line_env  # noqa: F401  (registers LineWorld-v0)

    args = ["--algo", "sgpo", "--env", "line_env:LineWorld-v0", "--logdir", str(tmp_path), "--set", "run_name=l",
            "--set", "num_envs=2", "--set", "steps_per_epoch=200", "--set", "horizons=[1,6]", "--set",
            "tensorboard=false", "--set", "progress_bar=false", "--total-steps", "200"]
    assert trainmod.main(args) == 0
    capsys.readouterr()
    assert evalmod.main([str(tmp_path / "l"), "--episodes", "1", "--lookahead", "oracle"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--lookahead oracle: the oracle look-ahead needs an env that can clone" in err


def test_low_severity_inputs_are_refused_or_kept_readable(runs, tmp_path, capsys):
    """Complex observations for act, a SafeguardWrapper without a normaliser on an env of another observation
    size, a newline in a runs folder's name (the report's heading stays one line), and `check --tasks ,`."""
    import shutil

    from sgpo_diff.experiments import report
    from sgpo_diff.safety_gymnasium.__main__ import main as sg_main

    agent = sgpo_diff.load_agent(runs["sgpo"])
    obs, info = gym.make("envs_bullet/PointGoal-v0").reset(seed=0)
    with pytest.raises(TypeError, match="obs must be real"):
        agent.act(obs.astype(np.complex128), info)
    with pytest.raises(ValueError, match=r"the safeguard takes observations \(24,\)"):
        SafeguardWrapper(gym.make("line_env:LineWorld-v0"), agent.safeguard)
    odd = tmp_path / "my\nruns"
    shutil.copytree(runs["sgpo"], odd / "sgpo")
    assert report.main([str(odd), "--out", str(tmp_path / "rep")]) == 0
    heading = (tmp_path / "rep" / "results.md").read_text().splitlines()[0]
    assert heading.startswith("# Results: ") and heading.endswith("my\\nruns")
    capsys.readouterr()
    assert report.main([str(odd), "--out", str(tmp_path / "rep2"), "--evaluations", "/dev/zero"]) == 2
    assert "evaluation CSV /dev/zero is not a regular file" in capsys.readouterr().err
    assert sg_main(["check", "--tasks", ","]) == 2
    assert "--tasks has an empty entry" in capsys.readouterr().err
