"""Runs that cannot be corrupted or turned against you: one writer per run directory, sweeps that leave no orphans
and never delete a live run, done read from the checkpoint, progress.csv repaired, errors before anything is
written, damaged checkpoints that fall back, checkpoints that never execute code, and envs that release their
simulation."""

from __future__ import annotations

import csv
import gc
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
import torch

import envs_bullet  # noqa: F401
from sgpo_diff import checkpoint as ckptmod
from sgpo_diff import config as cfgmod
from sgpo_diff import evaluate
from sgpo_diff import train as trainmod
from sgpo_diff.experiments import sweep
from sgpo_diff.rundir import RunDirBusy, RunDirLock, holder

TINY = dict(env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 100}, num_envs=2, steps_per_epoch=200,
            tensorboard=False, progress_bar=False, seed=1)
TIMES = set(trainmod.TB_GROUPS["time"])  # the timing columns: not reproducible
SWEEP_TINY = ["--set", "steps_per_epoch=200", "--set", "num_envs=2", "--set", "tensorboard=false",
              "--set", "env_kwargs={max_episode_steps: 50}", "--seeds", "1"]


def tiny(run_dir: Path, algo: str = "ppo", total: int = 400, **over) -> dict:
    cfg = cfgmod.validate(cfgmod.TrainConfig(algo=algo, total_steps=total, **{**TINY, **over}))
    return trainmod.train(cfg, run_dir)


def resume(run_dir: Path, total: int | None = None) -> int:
    return trainmod.main(["--resume", str(run_dir)] + (["--total-steps", str(total)] if total else []))


def rows(run_dir: Path) -> list[dict]:
    with (run_dir / "progress.csv").open() as f:
        return [{k: v for k, v in r.items() if k not in TIMES} for r in csv.DictReader(f)]


def _subprocess(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


# ---------------------------------------------------------------- one writer per run directory


def test_a_second_writer_gets_a_clear_error_and_the_first_run_is_untouched(tmp_path, capsys):
    run = tmp_path / "run"
    tiny(run)
    before = rows(run)
    with RunDirLock(run):  # a live writer
        assert resume(run, 600) == 2
        assert "being written by another process" in capsys.readouterr().err
        with pytest.raises(RunDirBusy, match=f"pid {os.getpid()}"):
            RunDirLock(run).acquire()
    assert rows(run) == before
    assert resume(run, 600) == 0 and len(rows(run)) == 3  # the lock is free again


def test_a_lock_left_by_a_killed_process_does_not_block(tmp_path):
    run = tmp_path / "run"
    child = _subprocess(f"from sgpo_diff.rundir import RunDirLock; import time; RunDirLock({str(run)!r}).acquire(); "
                        "print('locked', flush=True); time.sleep(60)")
    assert child.stdout.readline().strip() == "locked"
    assert holder(run) == child.pid
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert (run / ".lock").exists() and holder(run) is None
    with RunDirLock(run):
        assert holder(run) == os.getpid()
    assert holder(run) is None


# ---------------------------------------------------------------- sweeps


def _sweep_args(out: Path, total: int) -> list[str]:
    return ["--algos", "ppo", "--envs", "PointGoal", "--out", str(out), "--jobs", "1", "--total-steps", str(total),
            *SWEEP_TINY]


def test_killing_the_sweep_kills_its_trainings(tmp_path):
    out = tmp_path / "sw"
    run = out / "PointGoal" / "ppo" / "s0"
    proc = subprocess.Popen([sys.executable, "-m", "sgpo_diff.experiments.sweep", *_sweep_args(out, 10_000_000)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while holder(run) is None and time.time() - t0 < 60:
            time.sleep(0.2)
        child = holder(run)
        assert child, "the training never started"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        t0 = time.time()
        while holder(run) is not None and time.time() - t0 < 20:
            time.sleep(0.2)
        assert holder(run) is None, "the training outlived its sweep"
        status = Path(f"/proc/{child}/status")
        assert not status.exists() or "zombie" in status.read_text()  # gone (or exited, not yet reaped)
    finally:
        if proc.poll() is None:
            proc.kill()


def _start_sweep_and_wait_for_training(out: Path, *extra: str):
    run = out / "PointGoal" / "ppo" / "s0"
    proc = subprocess.Popen([sys.executable, "-m", "sgpo_diff.experiments.sweep", *_sweep_args(out, 10_000_000),
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.time()
    while (holder(run) is None or not (run / "progress.csv").exists()) and time.time() - t0 < 60:
        time.sleep(0.2)
    assert holder(run), "the training never started"
    return proc, run, holder(run)


def test_a_sweep_training_runs_in_an_autogroup_of_its_own_at_the_sweeps_nice_and_a_ctrl_c_reaches_it(tmp_path):
    """So the kernel shares the CPU between lanes, not processes: the training runs in a new process group and autogroup
    (setsid) at the sweep's --nice, and the process itself under that nice too. A SIGINT to the sweep alone (after
    setsid the terminal's Ctrl-C no longer reaches the trainings) is passed on: the training ends its epoch, writes
    its checkpoint and exits; the sweep says how to resume. (One sweep for both: each start costs seconds.)"""
    proc, run, child = _start_sweep_and_wait_for_training(tmp_path / "sw", "--nice", "7")
    try:
        assert os.getsid(child) != os.getsid(proc.pid)
        if Path("/proc/self/autogroup").exists():  # Linux's autogroup scheduling
            leader = os.getsid(child)  # the nice command the training replaced (setsid made it the leader)
            assert Path(f"/proc/{leader}/autogroup").read_text().split()[-1] == "7"
            assert Path(f"/proc/{child}/autogroup").read_text() == Path(f"/proc/{leader}/autogroup").read_text()
        assert os.getpriority(os.PRIO_PROCESS, child) == 7
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        assert "Ctrl-C: running trainings finish their epoch and checkpoint" in out
        t0 = time.time()
        while holder(run) is not None and time.time() - t0 < 20:
            time.sleep(0.2)
        assert holder(run) is None, "the training did not stop"
        assert (run / "checkpoints" / "last.pt").exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_sweep_never_deletes_or_trains_into_a_directory_a_live_process_writes(tmp_path):
    out = tmp_path / "sw"
    spec = sweep.specs_from_args(sweep.parse_args(_sweep_args(out, 400)))[0]
    d = Path(spec.run_dir)
    d.mkdir(parents=True)
    (d / "progress.csv").write_text("total_steps,epoch\n")  # no checkpoint yet: status "new"
    with RunDirLock(d):
        with pytest.raises(RuntimeError, match="another live process"):
            sweep.run_one(spec)
        assert (d / "progress.csv").exists()


def test_a_rerun_with_another_config_is_refused_against_config_yaml_without_sweep_json(tmp_path, capsys):
    out = tmp_path / "sw"
    assert sweep.main(_sweep_args(out, 400)) == 0
    run = out / "PointGoal" / "ppo" / "s0"
    (run / "sweep.json").unlink()
    capsys.readouterr()
    assert sweep.main(_sweep_args(out, 600) + ["--set", "pi_lr=0.001"]) == 2
    err = capsys.readouterr().err
    assert "pi_lr=0.0003 in its config.yaml" in err and "0.001" in err
    assert not (run / "sweep.json").exists() and len(rows(run)) == 2
    assert sweep.main(_sweep_args(out, 600)) == 0 and len(rows(run)) == 3  # the same config resumes


def test_done_means_the_checkpoint_of_the_last_epoch_exists(tmp_path):
    """A kill after the last progress row but before its checkpoint: progress.csv says done, last.pt is one epoch
    behind. The sweep resumes it, and the run equals an uninterrupted one."""
    out = tmp_path / "sw"
    args = _sweep_args(out, 400) + ["--set", "checkpoint_every=1"]
    assert sweep.main(args) == 0
    run = out / "PointGoal" / "ppo" / "s0"
    full = rows(run)
    shutil.copy(run / "checkpoints" / "epoch_0001.pt", run / "checkpoints" / "last.pt")
    spec = sweep.specs_from_args(sweep.parse_args(args))[0]
    assert sweep.run_status(spec) == "partial"
    assert sweep.main(args) == 0
    assert rows(run) == full and sweep.run_status(spec) == "done"


def test_a_progress_row_cut_mid_write_is_repaired_to_the_checkpoint(tmp_path):
    run = tmp_path / "run"
    tiny(run, total=400, checkpoint_every=1)
    full = rows(run)
    text = (run / "progress.csv").read_text()
    (run / "progress.csv").write_text(text[: text.rindex("\n", 0, len(text) - 1) + 12])  # row 2 cut after 11 chars
    shutil.copy(run / "checkpoints" / "epoch_0001.pt", run / "checkpoints" / "last.pt")
    assert resume(run, 400) == 0
    assert rows(run) == full


def test_a_progress_csv_saved_with_a_byte_order_mark_resumes_and_reports(tmp_path):
    """A progress.csv saved by a spreadsheet (UTF-8 with a BOM, CRLF line ends) resumes with one total_steps
    column and its rows, and the report reads it."""
    from sgpo_diff.experiments import report

    run = tmp_path / "runs" / "run"
    tiny(run, total=400)
    text = (run / "progress.csv").read_text()
    (run / "progress.csv").write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode())
    assert resume(run, 600) == 0
    header = (run / "progress.csv").read_text().splitlines()[0].split(",")
    assert header.count("total_steps") == 1 and header[0] == "total_steps"
    assert [r["epoch"] for r in rows(run)] == ["1", "2", "3"]
    (run / "progress.csv").write_bytes(b"\xef\xbb\xbf" + (run / "progress.csv").read_bytes())
    assert [r.env for r in report.load_runs(tmp_path / "runs")] == ["envs_bullet/PointGoal-v0"]


# ---------------------------------------------------------------- errors before anything is written


@pytest.mark.parametrize("args, message", [
    (["--set", "env_kwargs={foo: 1}"], "unexpected keyword argument 'foo'"),
    (["--set", "env_kwargs={num_hazards: -1}"], "num_hazards must be an integer >= 0"),
    (["--set", "env_kwargs={max_episode_steps: 0}"], "max_episode_steps"),
    (["--set", "env_kwargs={hazard_radius: 5.0}"], "could not place"),
    (["--seed", "-1"], "seed must be an integer in [0, 2**63)"),
    (["--seed", "18446744073709551621"], "seed must be an integer in [0, 2**63)"),
    (["--env", "CartPole-v1"], "1-D Box action space"),
    (["--env", "MountainCarContinuous-v0"], "no 'c_step'"),
    (["--set", "checkpoint_every=-1"], "checkpoint_every"),
    (["--set", "lambda_lr=-1"], "lambda_lr"),
    (["--set", "damping=-1"], "damping"),
    (["--set", "log_std_init=1000"], "log_std_init"),
    (["--set", "torch_threads=1000"], "torch_threads=1000 exceeds"),
    (["--set", "run_name=../x"], "run_name must be a plain directory name"),
])
def test_bad_input_is_one_line_and_exit_2_with_nothing_written(tmp_path, capsys, args, message):
    logdir = tmp_path / "logs"
    assert trainmod.main(args + ["--logdir", str(logdir), "--total-steps", "400"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1, err
    assert not logdir.exists() and not (tmp_path / "x").exists()


def test_evaluate_errors_are_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    tiny(run, total=200)
    for args, message in ((["--seed", "-5"], "--seed must be in"), (["--env", "NoSuch-v0"], "unknown env ID"),
                          (["--env", "envs_bullet/JackalNav-v0"], "the run's policy takes (24,)")):
        assert evaluate.main([str(run), "--episodes", "1", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err


# ---------------------------------------------------------------- damaged checkpoints


def flip_a_weight_byte(path: Path) -> None:
    """Flip one bit in the middle of the largest tensor of a torch zip archive (its CRC no longer matches)."""
    import struct
    import zipfile

    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26: info.header_offset + 30])
    data[info.header_offset + 30 + name_len + extra_len + info.compress_size // 2] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage", "flipped"])
def test_a_damaged_last_pt_falls_back_to_the_newest_intact_epoch_file(tmp_path, capsys, damage):
    run = tmp_path / "run"
    tiny(run, total=600, checkpoint_every=1)
    full = rows(run)
    last = run / "checkpoints" / "last.pt"
    data = last.read_bytes()
    if damage == "flipped":  # loads with changed weights unless the CRCs are checked
        flip_a_weight_byte(last)
        assert ckptmod.main(["check", str(last)]) == 2
        assert "fails its CRC check" in capsys.readouterr().err
    else:
        last.write_bytes({"truncated": data[: len(data) // 2], "empty": b"", "garbage": os.urandom(4096)}[damage])
    (run / "checkpoints" / "epoch_0003.pt").write_bytes(b"")  # the newest epoch file is damaged too
    capsys.readouterr()
    assert resume(run, 600) == 0
    err = capsys.readouterr().err
    assert f"checkpoint {last} is damaged" in err and "epoch_0002.pt (epoch 2) instead" in err
    assert "1 row(s) after epoch 2" in err
    assert rows(run) == full  # epoch 3 trained again, exactly
    last.write_bytes(b"junk")
    (run / "actor" / "last.pt").write_bytes(b"junk")  # evaluate reads the actor file, with the same fallback
    capsys.readouterr()
    res = evaluate.evaluate(run, episodes=1)
    assert np.isfinite(res["return_mean"]) and "epoch_0003.pt (epoch 3) instead" in capsys.readouterr().err


def test_a_damaged_checkpoint_without_fallback_names_the_file(tmp_path, capsys):
    run = tmp_path / "run"
    tiny(run, total=200)
    (run / "checkpoints" / "last.pt").write_bytes(b"not a checkpoint")
    assert resume(run, 400) == 2
    err = capsys.readouterr().err
    assert "checkpoints/last.pt is damaged" in err and "no intact epoch_NNNN.pt" in err
    (run / "actor" / "last.pt").write_bytes(b"not an actor file")
    assert evaluate.main([str(run), "--episodes", "1"]) == 2
    assert "actor/last.pt is damaged" in capsys.readouterr().err


def test_a_checkpoint_of_another_algorithm_or_activation_gets_an_error_that_says_what_to_do(tmp_path, capsys):
    sg, cp = tmp_path / "sgpo", tmp_path / "cpo"
    tiny(sg, algo="sgpo", total=200)
    tiny(cp, algo="cpo", total=200)
    shutil.copy(cp / "checkpoints" / "last.pt", sg / "checkpoints" / "last.pt")
    assert resume(sg, 400) == 2
    err = capsys.readouterr().err
    assert "written by a algo='cpo' run" in err and "--set" not in err
    tiny(tmp_path / "tanh", algo="sgpo", total=200, lookahead_activation="tanh")
    shutil.copy(tmp_path / "tanh" / "checkpoints" / "last.pt", sg / "checkpoints" / "last.pt")
    assert resume(sg, 400) == 2
    err = capsys.readouterr().err
    assert "set lookahead_activation: tanh in that config.yaml" in err and "--set" not in err


# ---------------------------------------------------------------- a run directory is data, not code


class _Planted:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_holding_code_is_refused_and_the_code_never_runs(tmp_path, capsys):
    run = tmp_path / "run"
    tiny(run, total=200)
    marker = tmp_path / "pwned"
    for f in (run / "checkpoints" / "last.pt", run / "actor" / "last.pt"):  # the learner's and the actor's
        state = torch.load(f, weights_only=True)
        state["counters"] = {"epoch": 1, "total_steps": 200, "wall_time": 0.0, "x": _Planted(marker)}
        torch.save(state, f)
    assert evaluate.main([str(run), "--episodes", "1"]) == 2
    assert "refused and nothing in it was run" in capsys.readouterr().err
    assert resume(run, 400) == 2
    assert "refused" in capsys.readouterr().err
    with pytest.raises(cfgmod.ConfigError, match="refused"):
        sweep.evaluate_on(run, "envs_bullet/PointGoal-v0", episodes=1)
    assert not marker.exists()


def test_an_old_pickled_checkpoint_is_refused_with_the_command_that_converts_it(tmp_path, capsys):
    run = tmp_path / "run"
    tiny(run, total=200)
    last = run / "checkpoints" / "last.pt"
    old = ckptmod.decode(torch.load(last, weights_only=True))
    old.pop("format")
    torch.save(old, last)  # the earlier format: numpy arrays pickled as such
    assert resume(run, 400) == 2
    err = capsys.readouterr().err
    assert "older sgpo-diff" in err and "python -m sgpo_diff.checkpoint convert" in err
    assert ckptmod.main(["convert", str(last)]) == 0
    assert resume(run, 400) == 0 and len(rows(run)) == 2


def test_checkpoints_round_trip_numpy_state_exactly(tmp_path):
    state = {"rng": np.random.RandomState(3).get_state(), "a": [(1, [np.arange(3, dtype=np.float32)])],
             "b": np.float64(2.5), "policy": {}, "normalizer": {}, "algo": {}, "counters": {"epoch": 0, "total_steps": 0}}
    ckptmod.save(tmp_path / "c.pt", state)
    back = ckptmod.load(tmp_path / "c.pt")
    assert back["rng"][0] == "MT19937" and back["rng"][1].dtype == np.uint32
    np.testing.assert_array_equal(back["rng"][1], state["rng"][1])
    np.testing.assert_array_equal(back["a"][0][1][0], state["a"][0][1][0])
    assert back["b"] == 2.5 and isinstance(back["b"], float)
    assert not list(tmp_path.glob("*.tmp"))


# ---------------------------------------------------------------- envs


def test_an_env_dropped_without_close_releases_its_client():
    env = gym.make("envs_bullet/PointGoal-v0")
    env.reset(seed=0)
    client = env.unwrapped.client
    assert p.isConnected(physicsClientId=client)
    del env
    gc.collect()
    assert not p.isConnected(physicsClientId=client)


@pytest.mark.parametrize("env_id", ["envs_bullet/PointGoal-v0", "envs_bullet/JackalNav-v0"])
def test_step_and_reset_after_close_and_complex_actions_are_clear_errors(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="real-valued"):
        env.step(np.array([0.5 + 1j, 0.0]))
    env.close()
    with pytest.raises(RuntimeError, match="this env is closed"):
        env.step(np.zeros(2))
    with pytest.raises(RuntimeError, match="this env is closed"):
        env.reset(seed=1)


def test_printed_commands_are_shell_quoted(tmp_path, capsys):
    logdir = tmp_path / "with space"
    assert trainmod.main(["--algo", "ppo", "--total-steps", "200", "--logdir", str(logdir), "--set", "run_name=r",
                          "--set", "num_envs=2", "--set", "steps_per_epoch=200", "--set", "tensorboard=false",
                          "--set", "progress_bar=false", "--set", "env_kwargs={max_episode_steps: 50}"]) == 0
    out = capsys.readouterr().out
    assert f"python -m sgpo_diff.evaluate '{logdir / 'r'}' --episodes 10" in out


@pytest.mark.parametrize("edit,message", [
    ("no_total_steps", "counters have no valid 'total_steps'"),
    ("normalizer_list", "its 'normalizer' entry is a list, not a mapping"),
    ("num_envs", "holds the state of 2 envs, but the run's config.yaml says num_envs: 4"),
])
def test_checkpoint_and_config_mismatches_are_one_line_on_resume_and_evaluate(tmp_path, capsys, edit, message):
    """A checkpoint whose counters lack total_steps or whose normaliser is a list is damaged (named, with the
    epoch files' fallback); num_envs edited in config.yaml after the start is refused with what to restore."""
    import yaml

    run = tmp_path / "run"
    tiny(run, total=200)
    last = run / "checkpoints" / "last.pt"
    if edit == "num_envs":
        data = yaml.safe_load((run / "config.yaml").read_text())
        data["run"]["num_envs"] = 4
        (run / "config.yaml").write_text(yaml.safe_dump(data))
    else:
        for f, required in ((last, ckptmod.FULL_KEYS), (run / "actor" / "last.pt", ())):  # learner's, actor's
            state = ckptmod.load(f, required=required)
            if edit == "no_total_steps":
                del state["counters"]["total_steps"]
            else:
                state["normalizer"] = [1.0, 2.0]
            ckptmod.save(f, state)
    capsys.readouterr()
    assert resume(run, 400) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    if edit != "num_envs":
        assert evaluate.main([str(run), "--episodes", "1"]) == 2
        assert message in capsys.readouterr().err


def test_a_csv_with_an_older_header_is_widened_and_keeps_its_rows(tmp_path):
    """Appending a row with a column the file lacks rewrites the file under the new header (old rows keep their
    values, the new cells empty): every row stays readable; a file with a column we do not write is refused."""
    import csv

    from sgpo_diff.rundir import append_csv_row

    p = tmp_path / "eval.csv"
    append_csv_row(p, ["a", "b"], {"a": 1, "b": 2})
    append_csv_row(p, ["a", "b"], {"a": 3, "b": 4})
    append_csv_row(p, ["a", "b", "jc"], {"a": 5, "b": 6, "jc": 0.5})
    with p.open() as f:
        assert list(csv.DictReader(f)) == [{"a": "1", "b": "2", "jc": ""}, {"a": "3", "b": "4", "jc": ""},
                                           {"a": "5", "b": "6", "jc": "0.5"}]
    before = p.read_text()
    with pytest.raises(ValueError, match="jc"):
        append_csv_row(p, ["a", "b"], {"a": 7, "b": 8})
    assert p.read_text() == before
