"""Training loop: outputs, resume == uninterrupted, Ctrl-C checkpoint, and a quick learning test on a tiny task."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from sgpo_diff import config as cfgmod
from sgpo_diff.train import COLUMNS, TB_GROUPS, main, train

PY = sys.executable
try:
    import tensorboard  # noqa: F401  (torch.utils.tensorboard needs it)

    HAVE_TB = True
except ImportError:
    HAVE_TB = False
TIME_COLUMNS = set(TB_GROUPS["time"])  # the timing columns: not reproducible


class TinyGoal(gym.Env):
    """A 2-D point that moves by 0.1 * a per step towards a random goal; 40-step episodes. Reward: the decrease of
    the goal distance (as eq. 13, no bonus). A hazard disk of radius 0.3 sits at (0.6, 0): c_step = 0.3 - d_h."""

    observation_space = gym.spaces.Box(-5, 5, (4,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        return np.concatenate([self.goal - self.pos, np.array([0.6, 0.0]) - self.pos]).astype(np.float32)

    def _info(self):
        c_step = 0.3 - float(np.linalg.norm(self.pos - np.array([0.6, 0.0])))
        return {"c_step": c_step, "cost": float(c_step > 0)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = np.zeros(2)
        self.goal = self.np_random.uniform(-1, 1, 2)
        return self._obs(), self._info()

    def step(self, action):
        d0 = np.linalg.norm(self.goal - self.pos)
        self.pos = self.pos + 0.1 * np.clip(action, -1, 1)
        return self._obs(), float(d0 - np.linalg.norm(self.goal - self.pos)), False, False, self._info()


if "sgpo_test/TinyGoal-v0" not in gym.registry:
    gym.register("sgpo_test/TinyGoal-v0", entry_point=TinyGoal, max_episode_steps=40)


def read_progress(run_dir) -> list[dict]:
    with (run_dir / "progress.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algo", ["ppo", "cpo"])
def test_quick_learning_on_tiny_task_improves_return(tmp_path, algo):
    sets = {"num_envs": 4, "steps_per_epoch": 1600, "total_steps": 16000, "tensorboard": False,
            "progress_bar": False, "logdir": str(tmp_path), "run_name": algo, "cost_limit_per_step": 0.5}
    if algo == "cpo":
        sets["delta"] = 0.05
    cfg = cfgmod.resolve(algo, "sgpo_test/TinyGoal-v0", sets=sets)
    train(cfg, tmp_path / algo)
    ret = [float(r["ep_return"]) for r in read_progress(tmp_path / algo)]
    # a random policy gains ~0; moving straight to the goal gains ~ the initial distance (~0.75 on average)
    assert np.mean(ret[:2]) < 0.15, ret
    assert np.mean(ret[-2:]) > np.mean(ret[:2]) + 0.25, ret


def _cfg(tmp_path, name, algo="cpo", epochs=4, **extra):
    sets = {"num_envs": 2, "steps_per_epoch": 600, "total_steps": epochs * 600, "tensorboard": HAVE_TB,
            "progress_bar": False, "logdir": str(tmp_path), "run_name": name,
            "env_kwargs": {"max_episode_steps": 250}, **extra}
    return cfgmod.resolve(algo, "envs_bullet/PointGoal-v0", sets=sets)


@pytest.mark.parametrize("algo", ["cpo", "ppo-lag", "sgpo"])
def test_resume_equals_uninterrupted(tmp_path, algo):
    full = _cfg(tmp_path, "full", algo)
    train(full, tmp_path / "full")
    part = _cfg(tmp_path, "part", algo, epochs=2)
    train(part, tmp_path / "part")  # the checkpoint lands 300 steps into each env's 2nd episode
    part.total_steps = full.total_steps
    s = train(part, tmp_path / "part", resume=True)
    assert s["epochs"] == 4
    a, b = read_progress(tmp_path / "full"), read_progress(tmp_path / "part")
    assert [r["epoch"] for r in b] == ["1", "2", "3", "4"]
    assert list(a[0]) == list(b[0])
    for ra, rb in zip(a, b):
        for k in ra:  # every column, the update rule's own (e.g. SGPO's safeguard statistics) included
            if k not in TIME_COLUMNS:
                assert ra[k] == rb[k], (k, ra[k], rb[k])
    ca = torch.load(tmp_path / "full/checkpoints/last.pt", weights_only=False)
    cb = torch.load(tmp_path / "part/checkpoints/last.pt", weights_only=False)
    for net in ("policy", "vf", "vcf", "normalizer"):
        for k in ca[net]:
            assert torch.equal(ca[net][k], cb[net][k]), (net, k)
    if algo == "sgpo":
        for k, v in ca["algo"]["lookahead"].items():
            assert torch.equal(v, cb["algo"]["lookahead"][k]), k
    assert ca["counters"]["total_steps"] == cb["counters"]["total_steps"] == 2400


def test_a_run_of_an_earlier_column_layout_resumes_and_keeps_its_columns(tmp_path):
    """A progress.csv written by an earlier version (here with a column today's CPO no longer logs) resumes: its
    columns and values stay, today's rows leave the old column empty, every other column equals the
    uninterrupted run's."""
    full = _cfg(tmp_path, "full", "cpo", epochs=3)
    train(full, tmp_path / "full")
    part = _cfg(tmp_path, "part", "cpo", epochs=2)
    train(part, tmp_path / "part")
    path = tmp_path / "part" / "progress.csv"
    rows = read_progress(tmp_path / "part")
    cols = list(rows[0])
    old = cols[:3] + ["lagrange"] + cols[3:]  # a column in the middle, as the earlier layout had it
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=old)
        w.writeheader()
        w.writerows({**r, "lagrange": "0.5"} for r in rows)
    part.total_steps = full.total_steps
    train(part, tmp_path / "part", resume=True)
    a, b = read_progress(tmp_path / "full"), read_progress(tmp_path / "part")
    assert list(b[0]) == old and [r["epoch"] for r in b] == ["1", "2", "3"]
    assert [r["lagrange"] for r in b] == ["0.5", "0.5", ""]
    for ra, rb in zip(a, b):
        for k in ra:
            if k not in TIME_COLUMNS:
                assert ra[k] == rb[k], (k, ra[k], rb[k])


def test_a_failed_rewrite_of_progress_csv_leaves_the_file_as_it_was(tmp_path, monkeypatch):
    """Resume rewrites progress.csv (rows up to the checkpoint); if that write fails part-way, the old file stays
    whole: the rewrite goes to a file beside it and is renamed."""
    from sgpo_diff.train import Logger

    path = tmp_path / "progress.csv"
    path.write_text("epoch,total_steps\r\n1,10\r\n2,20\r\n")
    before = path.read_bytes()

    def broken(self, rows):
        for i, _ in enumerate(rows):
            if i == 1:
                raise OSError("disk full")
    monkeypatch.setattr(csv.DictWriter, "writerows", broken)
    with pytest.raises(OSError, match="disk full"):
        Logger(tmp_path, False, 2, ["epoch", "total_steps"])
    assert path.read_bytes() == before and not list(tmp_path.glob("*.tmp"))
    monkeypatch.undo()
    log = Logger(tmp_path, False, 1, ["epoch", "total_steps"])  # the rewrite itself, byte for byte
    assert path.read_bytes() == b"epoch,total_steps\r\n1,10\r\n"
    log.log({"epoch": 2, "total_steps": 20})
    assert path.read_bytes() == before


def test_run_directory_outputs(tmp_path):
    pytest.importorskip("tensorboard", reason="the TensorBoard event files need the tensorboard package")
    cfg = _cfg(tmp_path, "out", "trpo", epochs=2, checkpoint_every=1)
    train(cfg, tmp_path / "out")
    run = tmp_path / "out"
    assert cfgmod.load_run_config(run / "config.yaml") == cfg
    rows = read_progress(run)
    assert list(rows[0]) == COLUMNS + ["backtracks"] and len(rows) == 2  # the loop's columns, then TRPO's
    assert int(rows[1]["total_steps"]) == 1200 and float(rows[1]["episodes"]) == 2
    assert float(rows[1]["jc_limit"]) == pytest.approx(2.5)
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    assert {p.name for p in (run / "checkpoints").iterdir()} == {"last.pt", "epoch_0001.pt", "epoch_0002.pt"}
    state = torch.load(run / "checkpoints/last.pt", weights_only=True)  # tensors and plain values only
    assert {"policy", "vf", "vcf", "normalizer", "vf_opt", "vcf_opt", "algo", "rng", "collector",
            "counters", "meta", "format"} <= set(state)
    # TensorBoard: grouped tags, env steps on the x axis
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(run / "tb"))
    ev.Reload()
    tags = set(ev.Tags()["scalars"])
    assert {"train/ep_return", "train/kl", "cost/ep_cv", "cost/jc", "time/wall_time"} <= tags
    assert [e.step for e in ev.Scalars("train/ep_return")] == [600, 1200]
    # provenance: the package version and git commit that wrote the config (ignored when it is read)
    import yaml

    saved = yaml.safe_load((run / "config.yaml").read_text())
    from sgpo_diff import __version__

    assert saved["sgpo_diff_version"] == __version__ and "git_commit" in saved
    assert saved["git_commit"] is None or len(saved["git_commit"].removesuffix("+dirty")) == 40


def test_cli_resume_and_fresh_run_refuses_existing_dir(tmp_path, capsys):
    args = ["--algo", "ppo", "--total-steps", "600", "--num-envs", "2", "--logdir", str(tmp_path), "--set",
            "steps_per_epoch=600", "--set", "run_name=r", "--set", "progress_bar=false", "--set", "tensorboard=false"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "ppo on envs_bullet/PointGoal-v0, seed 0: 1 epochs" in out
    # the summary names both constraints: CVs per episode against d T = 0.025 x 1000, J_C against d / (1 - gamma)
    assert "(limit d T = 25)" in out and "J_C" in out and "(limit d / (1 - gamma) = 2.500)" in out
    assert "final (the mean of the last 1 epoch)" in out and "rounded up" not in out
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["--resume", str(tmp_path / "r"), "--seed", "3"]) == 2
    assert "only --total-steps" in capsys.readouterr().err
    assert main(["--resume", str(tmp_path / "r"), "--total-steps", "1000"]) == 0
    assert [r["epoch"] for r in read_progress(tmp_path / "r")] == ["1", "2"]
    assert "1200 env steps (--total-steps 1000 rounded up to whole epochs of 600)" in capsys.readouterr().out


def test_ctrl_c_writes_checkpoint_and_exits_cleanly(tmp_path):
    cmd = [PY, "-m", "sgpo_diff.train", "--algo", "cpo", "--total-steps", "100000", "--num-envs", "2", "--logdir",
           str(tmp_path), "--set", "steps_per_epoch=1000", "--set", "run_name=c", "--set", "tensorboard=false"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    progress = tmp_path / "c" / "progress.csv"
    deadline = time.time() + 120
    while time.time() < deadline and not (progress.exists() and len(progress.read_text().splitlines()) >= 2):
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "finishing this epoch" in err and "--resume" in out
    rows = read_progress(tmp_path / "c")
    state = torch.load(tmp_path / "c/checkpoints/last.pt", weights_only=False)
    assert 1 <= state["counters"]["epoch"] == len(rows) < 100


def test_console_scripts_and_the_package_entry_point():
    """pyproject declares sgpo-train, sgpo-evaluate, sgpo-sweep, sgpo-report and sgpo-bench; each points at a main
    that exists; python -m sgpo_diff lists them."""
    import importlib
    from pathlib import Path

    import tomllib

    scripts = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"sgpo-train", "sgpo-evaluate", "sgpo-sweep", "sgpo-report", "sgpo-bench"}
    for target in scripts.values():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func))
    out = subprocess.run([sys.executable, "-m", "sgpo_diff"], capture_output=True, text=True, check=True).stdout
    assert all(name in out for name in scripts) and "load_agent" in out


@pytest.mark.parametrize("algo", cfgmod.ALGO_NAMES)
def test_every_update_rule_meets_the_loop_contract(algo):
    """Each algorithm is an UpdateRule (algos/protocol.py): the loop calls corrector, update, fit_models, pretrain
    and logs columns without probing for them; algorithm-specific columns are the rule's, not the loop's."""
    from sgpo_diff.algos import ALGOS, UpdateRule
    from sgpo_diff.nn import GaussianPolicy

    cfg = cfgmod.resolve(algo)
    rule = ALGOS[algo](GaussianPolicy(24, 2), cfg, torch.Generator().manual_seed(0), gym.spaces.Box(-1, 1, (2,)))
    assert isinstance(rule, UpdateRule)
    assert isinstance(rule.columns, tuple) and not set(rule.columns) & set(COLUMNS)
    assert ("cpo_case" in rule.columns) == (algo in ("cpo", "sgpo", "sl"))
    assert ("lagrange" in rule.columns) == (algo == "ppo-lag")
    assert (rule.corrector is not None) == (algo in ("sgpo", "sl", "rrl"))


def test_final_values_are_the_mean_of_the_last_three_epochs(tmp_path):
    """The summary's final values: the last 3 complete rows (up to the given epoch), NaN epochs left out."""
    from sgpo_diff.train import final_values

    p = tmp_path / "progress.csv"
    rows = [(1, 1.0, 9.0, 5.0), (2, 2.0, "nan", 4.0), (3, 4.0, 3.0, 3.0), (4, 6.0, 1.0, 2.0), (5, 100.0, 0.0, 0.0)]
    p.write_text("epoch,ep_return,ep_cv,score,jc,jc_limit\n"
                 + "".join(f"{e},{r},{c},0.5,{j},2.5\n" for e, r, c, j in rows) + "6,1.0,")  # a cut last line
    out = final_values(p, upto_epoch=4)
    assert out["epochs"] == 3 and out["ep_return"] == pytest.approx(4.0) and out["jc"] == pytest.approx(3.0)
    assert out["ep_cv"] == pytest.approx(2.0)  # epoch 2 finished no episode: the mean of epochs 3 and 4
    assert out["jc_limit"] == 2.5 and final_values(tmp_path / "none.csv", 4) == {}


def test_train_warns_once_when_the_reset_states_already_cost_more_than_d(capsys):
    """A c_step on another scale than cost_sharpness assumes (here metres / 100: every reset state 'near' the unsafe set)
    costs more than d at reset: check_env warns once, naming the docs; the bundled scale does not warn."""
    import gymnasium as gym
    import line_env  # noqa: F401  (tests/ is on sys.path)

    from sgpo_diff.train import check_env, warn_cost_scale
    from sgpo_diff.wrappers import CostFromInfo

    def make():
        return CostFromInfo(line_env.LineEnv(), key="violation", c_step=lambda obs, info, cost: -float(obs[1]) / 100)

    if "ScaledLineWorld-v0" not in gym.registry:
        gym.register(id="ScaledLineWorld-v0", entry_point=make, max_episode_steps=60)
    check_env(cfgmod.resolve("sgpo", "ScaledLineWorld-v0"))
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "above the limit d = 0.025" in err and "'Your own env'" in err
    check_env(cfgmod.resolve("sgpo", "line_env:LineWorld-v0"))  # c_step in the line's own unit: fine
    assert capsys.readouterr().err == ""
    cfg = cfgmod.resolve("sgpo", "ScaledLineWorld-v0", sets={"cost_sharpness": 4000.0})  # K scaled to the unit: fine
    assert not warn_cost_scale(cfg, np.array([-0.005, -0.01]))
    assert warn_cost_scale(cfg, np.array([0.0]))  # at the unsafe set itself: c = 0.5
