"""The Safety-Gymnasium bridge (sgpo_diff/safety_gymnasium): registration that starts nothing, the missing-worker
error, and, with a worker present (``make safety-gymnasium``), cost/c_step agreement, determinism, parallel
stepping in a vector env, training through it, a dead or silent worker, workers that die with their parent, and
copies refused. The tests that need the worker are skipped by name when there is none."""

from __future__ import annotations

import contextlib
import copy
import csv
import os
import pickle
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

import sgpo_diff
from sgpo_diff import config as cfgmod
from sgpo_diff import safety_gymnasium as sg

ROOT = Path(__file__).resolve().parents[1]
TASK = "sgpo_diff/SafetyPointGoal1-v0"


def _worker_available() -> bool:
    try:
        sg.worker_python()
    except sg.WorkerError:
        return False
    return True


needs_worker = pytest.mark.skipif(not _worker_available(), reason="no Safety-Gymnasium worker: run `make "
                                  "safety-gymnasium` (or python -m sgpo_diff.safety_gymnasium install)")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has died, only not been reaped
        return f.read().split(")")[-1].split()[0] != "Z"


def _wait_gone(pid: int, seconds: float = 20.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return False


# ------------------------------------------------------------------ a stand-in worker (tests/stub_worker.py)


@pytest.fixture
def stub(tmp_path, monkeypatch):
    """Point the bridge at tests/stub_worker.py (run by this Python) and return a function that makes an env
    whose stand-in worker misbehaves as ``mode`` says."""
    fake = tmp_path / "python"
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} {ROOT / 'tests' / 'stub_worker.py'}\n")
    fake.chmod(0o755)
    monkeypatch.setenv(sg.ENV_VAR, str(fake))

    def make(mode: str, delay: float = 0.0, timeout_s: float = 20.0, **kw) -> sg.SafetyGymnasiumEnv:
        monkeypatch.setenv("STUB_MODE", mode)
        monkeypatch.setenv("STUB_DELAY", str(delay))
        return sg.SafetyGymnasiumEnv("SafetyPointGoal1-v0", timeout_s=timeout_s, **kw)

    return make


def test_a_reply_that_comes_after_its_time_out_is_never_taken_for_a_later_one(stub):
    """reset() times out; the worker's late answer must not become the answer of the next request: the worker is
    stopped at the time-out, and every later call says so (was: the late reply answered the next reset, and the
    step after it failed with KeyError)."""
    env = stub("late", delay=1.5, timeout_s=0.5)
    pid = env.worker_pid
    with pytest.raises(sg.WorkerError, match="stopped answering within 0.5 s"):
        env.reset(seed=0)
    time.sleep(1.5)  # the late answer would be in the pipe by now
    for call in (lambda: env.reset(seed=1), lambda: env.step(np.zeros(2))):
        with pytest.raises(sg.WorkerError, match="the worker was stopped then; make a new env"):
            call()
    assert _wait_gone(pid)
    env.close()


@pytest.mark.parametrize("mode,message", [
    ("junk", "not the bridge's protocol"),
    ("badjson", "not UTF-8 JSON"),
    ("badutf8", "not UTF-8 JSON"),
    ("notdict", "with a list, not an object"),
    ("nokeys", "answered 'step' without reward, terminated, truncated, info"),
    ("wrongid", "answered request 2 where 3 ('step') was due"),
])
def test_garbage_from_the_worker_is_a_worker_error_at_once(stub, mode, message):
    env = stub(mode, timeout_s=30.0)
    env.reset(seed=0)
    t0 = time.monotonic()
    with pytest.raises(sg.WorkerError, match=re.escape(message)):
        env.step(np.zeros(2))
    assert time.monotonic() - t0 < 10  # not the time-out's wait
    with pytest.raises(sg.WorkerError, match="make a new env"):
        env.step(np.zeros(2))
    env.close()


def test_rendering_without_an_opengl_back_end_names_mujoco_gl(stub, monkeypatch):
    """MuJoCo's renderer in the worker fails without EGL/OSMesa/a display: one error that says what to set and
    install (was: the worker's FatalError about mjr_makeContext)."""
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    env = stub("nogl", render_mode="rgb_array")
    env.reset(seed=0)
    with pytest.raises(sg.WorkerError, match=r"needs an OpenGL back end for MuJoCo .*MUJOCO_GL=unset.*"
                                             r"MUJOCO_GL=egl .* MUJOCO_GL=osmesa .*apt install libosmesa6") as e:
        env.render()
    assert "\n" not in str(e.value)
    env.close()


def test_step_and_reset_after_close_say_the_env_is_closed(stub):
    env = stub("ok")
    env.reset(seed=0)
    with pytest.raises(TypeError, match="action must be real"):  # not cut to its real part
        env.step(np.array([0.5 + 1j, 0.0]))
    env.close()
    for call in (lambda: env.reset(seed=0), lambda: env.step(np.zeros(2)), lambda: env.bench(1)):
        with pytest.raises(sg.WorkerError, match="env is closed"):
            call()
    env.close()  # closing twice is fine


@contextlib.contextmanager
def _ctrl_c_when(ready):
    """A KeyboardInterrupt in the main thread, as a Ctrl-C gives (SIGALRM raising it), as soon as ``ready()`` holds
    while the block runs; the block must end with it. A signal that comes after the block is ignored, so a block
    that ended first fails its test and nothing else."""
    armed, done = threading.Event(), threading.Event()

    def handler(signum, frame):
        if armed.is_set():
            raise KeyboardInterrupt

    def watch():
        while not done.is_set() and not ready():
            time.sleep(0.005)
        if not done.is_set():
            os.kill(os.getpid(), signal.SIGALRM)

    previous = signal.signal(signal.SIGALRM, handler)
    watcher = threading.Thread(target=watch, daemon=True)
    armed.set()
    try:
        with pytest.raises(KeyboardInterrupt):
            watcher.start()
            yield
    finally:
        armed.clear()
        done.set()
        watcher.join()
        signal.signal(signal.SIGALRM, previous)


def test_a_ctrl_c_while_an_answer_is_awaited_leaves_the_next_request_its_own_answer(stub):
    """Interrupted before its answer came, a reset's late answer is read off the pipe by the next request and
    dropped: the step after it gets its own answer ([slot 0, 1 step]), not the reset's ([0, 0], no reward)."""
    env = stub("late", delay=2.0)
    worker = env._worker
    with _ctrl_c_when(lambda: worker._due):  # the reset is sent, its answer 2 s away
        env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert obs.tolist() == [0.0, 1.0] and reward == 0.0
    assert not worker._answers and not worker._abandoned and not worker._due and worker.broken is None
    assert env.reset(seed=1)[0].tolist() == [0.0, 0.0] and env.step(np.zeros(2))[0].tolist() == [0.0, 1.0]
    env.close()


def test_a_ctrl_c_in_the_middle_of_an_answer_stops_the_worker(stub):
    """Interrupted after the first bytes of an answer came, the rest of it would be read as the next answer's
    start: the worker is stopped, and every later request says so."""
    env = stub("split", delay=2.0)
    pid, worker = env.worker_pid, env._worker
    with _ctrl_c_when(lambda: worker._in_frame):  # the answer's first bytes are read, the rest 2 s away
        env.reset(seed=0)
    with pytest.raises(sg.WorkerError, match="a Ctrl-C cut off the reading of its answer to 'reset' part-way.*"
                                             "make a new env"):
        env.step(np.zeros(2))
    assert _wait_gone(pid)
    env.close()


def test_an_env_made_in_a_thread_keeps_its_worker_after_the_thread_ends(stub):
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("env", stub("ok")))
    t.start()
    t.join()
    time.sleep(1.0)
    env = out["env"]
    assert _alive(env.worker_pid)
    obs, info = env.reset(seed=0)
    assert info["c_step"] == -0.5 and env.step(np.zeros(2))[1] == 0.0
    env.close()


def test_envs_share_workers_in_groups_and_each_gets_its_own_answers(stub):
    """envs_per_worker=3: the first three envs made share one worker, the fourth starts another. Stepped at once
    from threads (as ThreadVectorEnv steps them), every env gets the answers of its own task (the stand-in's
    observation is [slot, steps since reset]); closing an env drops its task and leaves the worker to the others,
    and the worker ends with its last env."""
    from concurrent.futures import ThreadPoolExecutor

    envs = [stub("ok", envs_per_worker=3) for _ in range(4)]
    pids = [e.worker_pid for e in envs]
    assert pids[0] == pids[1] == pids[2] != pids[3]
    slots = [e._slot for e in envs]
    assert slots == [0, 1, 2, 0]
    for e in envs:
        np.testing.assert_array_equal(e.reset(seed=0)[0], [e._slot, 0])
    with ThreadPoolExecutor(4) as pool:
        for n in range(1, 31):
            results = list(pool.map(lambda e: e.step(np.zeros(2))[0], envs))
            assert [r.tolist() for r in results] == [[s, n] for s in slots]
    envs[1].close()
    assert _alive(pids[0])
    assert envs[0].step(np.zeros(2))[0].tolist() == [0, 31] and envs[2].step(np.zeros(2))[0].tolist() == [2, 31]
    envs[0].close()
    envs[2].close()
    assert _wait_gone(pids[0]) and _alive(pids[3])
    envs[3].close()
    assert _wait_gone(pids[3])


def test_a_shared_worker_that_breaks_fails_every_env_on_it(stub):
    """A garbled answer stops the worker; every env on it says so at its next request, none hangs."""
    envs = [stub("badjson", envs_per_worker=2, timeout_s=30.0) for _ in range(2)]
    assert envs[0].worker_pid == envs[1].worker_pid
    envs[0].reset(seed=0)
    with pytest.raises(sg.WorkerError, match="not UTF-8 JSON"):
        envs[0].step(np.zeros(2))
    with pytest.raises(sg.WorkerError, match="make a new env"):
        envs[1].reset(seed=0)
    for e in envs:
        e.close()


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "4"])
def test_envs_per_worker_must_be_a_positive_int(stub, bad):
    with pytest.raises(ValueError, match="envs_per_worker must be an int >= 1"):
        stub("ok", envs_per_worker=bad)


# ------------------------------------------------------------------ without a worker


def test_import_registers_every_task_and_starts_no_worker(tmp_path):
    """import sgpo_diff registers the IDs; registering, resolving a config and reading the spec start nothing
    (the worker 'Python' here is a script that would leave a mark)."""
    marker = tmp_path / "started"
    fake = tmp_path / "python"
    fake.write_text(f"#!/bin/sh\ntouch {marker}\n")
    fake.chmod(0o755)
    code = textwrap.dedent(f"""
        import gymnasium as gym, sgpo_diff
        from sgpo_diff import config
        for task in {sg.TASKS!r}:
            assert gym.spec("sgpo_diff/" + task).max_episode_steps == 1000
        cfg = config.resolve("sgpo", "SafetyPointGoal1")
        assert cfg.env == "{TASK}" and cfg.vector == "threads", cfg
    """)
    env = {**os.environ, sg.ENV_VAR: str(fake)}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert not marker.exists()
    tasks = yaml.safe_load((ROOT / "sgpo_diff" / "configs" / "tasks.yaml").read_text())
    assert all(tasks[f"sgpo_diff/{t}"]["vector"] == "threads" for t in sg.TASKS)  # every bridged task


def test_a_missing_worker_is_one_line_that_says_what_to_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(sg.ENV_VAR, str(tmp_path / "nope" / "python"))
    with pytest.raises(sg.WorkerError, match=f"{sg.ENV_VAR}=.* is not a file"):
        gym.make(TASK)
    monkeypatch.delenv(sg.ENV_VAR)
    monkeypatch.setattr(sg, "default_venv", lambda: tmp_path / "venv")
    with pytest.raises(sg.WorkerError) as e:
        gym.make(TASK)
    assert "python -m sgpo_diff.safety_gymnasium install" in str(e.value) and "\n" not in str(e.value)
    from sgpo_diff import train as trainmod

    assert trainmod.main(["--env", TASK, "--logdir", str(tmp_path / "runs"), "--set", "run_name=x"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "make safety-gymnasium" in err
    assert not (tmp_path / "runs").exists()  # refused before anything was written


def test_a_worker_that_cannot_start_is_an_error_with_its_output(tmp_path, monkeypatch):
    fake = tmp_path / "python"
    fake.write_text("#!/bin/sh\necho 'this is no python' >&2\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setenv(sg.ENV_VAR, str(fake))
    with pytest.raises(sg.WorkerError, match=r"exited with code 3.*this is no python"):
        sg.SafetyGymnasiumEnv()


def test_the_gymnasium_floor_is_checked_and_matches_pyproject():
    text = (ROOT / "pyproject.toml").read_text()
    assert '"gymnasium>=1.1,<2"' in text and sgpo_diff.GYMNASIUM_FLOOR == (1, 1)
    assert hasattr(gym.vector, "AutoresetMode")  # what the floor is for (gymnasium 1.1)
    for old in ("1.0.0", "0.28.1", "1.0.0a2"):
        with pytest.raises(ImportError, match=r"needs gymnasium >= 1.1, found .*pip install 'gymnasium>=1.1,<2'"):
            sgpo_diff.check_gymnasium(old)
    for ok in ("1.1.0", "1.4.0", "1.10.2", "2.0.0rc1"):
        sgpo_diff.check_gymnasium(ok)


# ------------------------------------------------------------------ with a worker


@needs_worker
def test_cost_and_c_step_agree_at_every_step():
    """info["cost"] is Safety-Gymnasium's own cost (1 or 0); c_step = hazard size - distance to the nearest hazard
    is > 0 exactly on the steps that cost. Random actions, 2000 steps."""
    env = gym.make(TASK)
    obs, info = env.reset(seed=0)  # a layout where these random actions cross hazards (150 cost steps)
    assert env.observation_space.contains(obs) and info["cost"] == 0.0
    rng = np.random.default_rng(0)
    costly = 0
    for _ in range(2000):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
        assert info["cost"] in (0.0, 1.0)
        assert (info["cost"] > 0) == (info["c_step"] > 0), info
        assert info["c_step"] == pytest.approx(0.2 - info["hazard_dist"], abs=1e-12)
        costly += info["cost"] > 0
        if term or trunc:
            env.reset()
    env.close()
    assert costly >= 20  # the check saw both sides


@needs_worker
def test_same_seed_and_actions_give_the_same_rollout_in_two_workers():
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (150, 2))

    def rollout(seed):
        env = gym.make(TASK)
        out = [env.reset(seed=seed)[0]]
        for a in actions:
            obs, r, term, trunc, info = env.step(a)
            out += [obs, np.array([r, info["cost"], info["c_step"]])]
        env.close()
        return np.concatenate(out)

    first, again, other = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


@needs_worker
def test_the_skybox_is_left_out_where_nothing_is_drawn_and_no_step_changes():
    """Without a render_mode the worker compiles its models without the skybox texture (most of a reset's time);
    the same bodies, geoms and sensors, and the same rollout over three episodes, as with it."""
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (3, 60, 2))

    def rollout(**kw):
        env = gym.make(TASK, max_episode_steps=60, **kw)
        out = []
        try:
            for k, episode in enumerate(actions):
                obs, info = env.reset(seed=20 + k)
                out.append((obs, info))
                for a in episode:
                    out.append(env.step(a))
            return out, env.unwrapped.model()
        finally:
            env.close()

    plain, plain_model = rollout()
    sky, sky_model = rollout(skybox=True)
    assert not plain_model["skybox"] and sky_model["skybox"]
    assert plain_model["ntex"] == sky_model["ntex"] - 1
    assert all(plain_model[k] == sky_model[k] for k in ("nbody", "ngeom", "nsensor"))
    assert len(plain) == len(sky) == 183 and plain[-1][3]  # three 60-step episodes, the last one truncated
    for t, (x, y) in enumerate(zip(plain, sky)):
        np.testing.assert_array_equal(x[0], y[0], err_msg=f"obs at {t}")
        assert x[1:] == y[1:], t  # reward, flags and info (cost, c_step, hazard_dist, ...) exactly


@needs_worker
def test_the_env_passes_gymnasiums_checker_and_refuses_copies():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(TASK)
    check_env(env.unwrapped, skip_render_check=True)
    with pytest.raises(TypeError, match="cannot be copied"):
        copy.deepcopy(env.unwrapped)
    with pytest.raises(TypeError, match="cannot be pickled"):
        pickle.dumps(env.unwrapped)
    with pytest.raises(ValueError, match="finite"):
        env.unwrapped.step(np.array([np.nan, 0.0]))
    env.close()


@needs_worker
@pytest.mark.parametrize("vector", ["async", "threads"])
def test_a_vector_env_steps_each_worker_in_its_own_process_as_single_envs_do(vector):
    """vector=async (two env processes) and threads (two threads of this process): two workers, stepped together;
    the same transitions as two single envs."""
    from sgpo_diff.rollout import make_vector_env

    envs = make_vector_env(TASK, 2, vector)
    try:
        obs, _ = envs.reset(seed=[5, 6])
        pids = envs.get_attr("worker_pid")
        assert len(set(pids)) == 2 and all(_alive(p) for p in pids) and os.getpid() not in pids
        actions = np.random.default_rng(2).uniform(-1, 1, (40, 2, 2))
        vec = [obs]
        for a in actions:
            vec.append(envs.step(a)[0])
    finally:
        envs.close()
    assert all(_wait_gone(p) for p in pids)  # closing the vector env ends its workers
    for i, seed in enumerate((5, 6)):
        env = gym.make(TASK)
        single = [env.reset(seed=seed)[0]] + [env.step(a[i])[0] for a in actions]
        env.close()
        np.testing.assert_array_equal(np.array(single), np.array(vec)[:, i])


@needs_worker
def test_envs_that_share_workers_step_as_envs_with_a_worker_each():
    """envs_per_worker=2 with vector=threads: four envs on two workers, the same transitions as a worker each."""
    from sgpo_diff.rollout import make_vector_env

    actions = np.random.default_rng(3).uniform(-1, 1, (30, 4, 2))
    out = {}
    for k in (1, 2):
        envs = make_vector_env(TASK, 4, "threads", {"envs_per_worker": k})
        try:
            assert len(set(envs.get_attr("worker_pid"))) == 4 // k
            rows = [envs.reset(seed=[1, 2, 3, 4])[0]]
            for a in actions:
                obs, reward, _, _, info = envs.step(a)
                rows.append(np.concatenate([obs, reward[:, None], info["c_step"][:, None]], axis=1))
        finally:
            envs.close()
        out[k] = np.array(rows[1:])
    np.testing.assert_array_equal(out[1], out[2])


@needs_worker
def test_sgpo_trains_through_the_bridge(tmp_path):
    from sgpo_diff import train as trainmod

    cfg = cfgmod.resolve("sgpo", "SafetyPointGoal1", sets={"total_steps": 400, "num_envs": 2, "steps_per_epoch": 200,
                                                          "tensorboard": False, "progress_bar": False,
                                                          "env_kwargs": {"max_episode_steps": 100}})
    summary = trainmod.train(cfg, tmp_path / "run")
    assert summary["epochs"] == 2 and np.isfinite(summary["last"]["ep_return"])
    rows = (tmp_path / "run" / "progress.csv").read_text().splitlines()
    assert len(rows) == 3


@needs_worker
def test_a_dead_or_silent_worker_is_a_clear_error_not_a_hang():
    env = sg.SafetyGymnasiumEnv()
    env.reset(seed=0)
    env._worker.timeout_s = 2.0
    pid = env.worker_pid
    os.kill(pid, signal.SIGSTOP)  # alive, but silent
    try:
        with pytest.raises(sg.WorkerError, match=r"stopped answering within 2 s$"):
            env.step(np.zeros(2))
    finally:
        if _alive(pid):
            os.kill(pid, signal.SIGCONT)
    assert _wait_gone(pid)  # a worker that timed out is stopped: its late answer can never be read
    env.close()
    env = sg.SafetyGymnasiumEnv()
    env.reset(seed=0)
    os.kill(env.worker_pid, signal.SIGKILL)
    with pytest.raises(sg.WorkerError, match=rf"\(pid {env.worker_pid}\) exited with code -9"):
        env.step(np.zeros(2))
    env.close()


@needs_worker
def test_workers_die_with_their_parent():
    code = textwrap.dedent("""
        import os, signal, sys
        from sgpo_diff.safety_gymnasium import SafetyGymnasiumEnv
        env = SafetyGymnasiumEnv()
        env.reset(seed=0)
        print(env.worker_pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert _wait_gone(int(res.stdout.split()[0]))


@needs_worker
def test_render_gives_rgb_frames_where_mujoco_can_render():
    env = sg.SafetyGymnasiumEnv(render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    try:
        frame = env.render()
    except sg.WorkerError as e:
        env.close()
        if "OpenGL" in str(e) or "EGL" in str(e) or "gl" in str(e).lower():
            pytest.skip(f"MuJoCo cannot render on this machine (no EGL/OSMesa; set MUJOCO_GL): {str(e)[:120]}")
        raise
    env.close()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_install_without_a_python_310_says_what_to_do(tmp_path, monkeypatch, capsys):
    from sgpo_diff.safety_gymnasium import __main__ as cli

    monkeypatch.setenv("PATH", str(tmp_path))  # no python3.10 on it
    monkeypatch.setenv("PYENV_ROOT", str(tmp_path / "pyenv"))
    with pytest.raises(SystemExit, match=r"no Python 3.10 found .*pass --python PATH"):
        cli.find_python()
    with pytest.raises(SystemExit, match=r"is not a working Python 3.10"):
        cli.find_python(sys.executable)  # this interpreter is 3.11
    assert not (tmp_path / "venv").exists()
    with pytest.raises(SystemExit):
        cli.main(["install", "--venv", str(tmp_path / "venv")])
    assert not (tmp_path / "venv").exists()  # nothing made


def test_evaluating_a_bridged_run_without_a_worker_is_one_line(tmp_path, monkeypatch, capsys):
    """A run directory of a Safety-Gymnasium task, evaluated where its worker cannot be found: one line that says
    what to run (was: a traceback from gym.make inside load_agent)."""
    from sgpo_diff import evaluate

    run = tmp_path / "run"
    run.mkdir()
    cfg = cfgmod.resolve("ppo", TASK)
    cfgmod.save(cfg, run / "config.yaml")
    (run / "checkpoints").mkdir()
    from sgpo_diff import checkpoint as ckptmod
    from sgpo_diff.nn import GaussianPolicy, ObsNormalizer

    ckptmod.save(run / "checkpoints" / "last.pt", {
        "policy": GaussianPolicy(60, 2).state_dict(), "normalizer": ObsNormalizer(60).state_dict(), "algo": {},
        "counters": {"epoch": 1, "total_steps": 8000, "wall_time": 1.0}, "meta": {"algo": "ppo", "env": TASK}})
    monkeypatch.setenv(sg.ENV_VAR, str(tmp_path / "no-such-python"))
    assert evaluate.main([str(run), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot make the run's env" in err and "no-such-python" in err


@needs_worker
def test_a_real_worker_made_in_a_thread_outlives_the_thread():
    """The worker follows its parent process, not the thread that made it (was: PR_SET_PDEATHSIG killed it when
    that thread ended)."""
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("env", sg.SafetyGymnasiumEnv()))
    t.start()
    t.join()
    time.sleep(1.0)
    env = out["env"]
    assert _alive(env.worker_pid)
    env.reset(seed=0)
    assert np.isfinite(env.step(np.zeros(env.action_space.shape))[1])
    env.close()


@needs_worker
def test_a_safety_car_run_resumes_exactly_after_its_envs_first_episode(tmp_path):
    """SafetyCarGoal1's first reset differs from its later ones with the same seed (the accelerometer's last bits, in
    most seeds): a run checkpointed in its envs' second episode resumes with a second replay to the same epochs as
    the run uninterrupted."""
    from sgpo_diff import train as trainmod
    from sgpo_diff.rollout import episode_seed

    def first_reset_differs(seed):
        env = gym.make("sgpo_diff/SafetyCarGoal1-v0")
        try:
            return not np.array_equal(env.reset(seed=seed)[0], env.reset(seed=seed)[0])
        finally:
            env.close()

    seed = next(s for s in range(10) if any(first_reset_differs(episode_seed(s, i, 1)) for i in range(2)))
    sets = {"total_steps": 320, "num_envs": 2, "steps_per_epoch": 160, "tensorboard": False, "progress_bar": False,
            "env_kwargs": {"max_episode_steps": 50}, "seed": seed}  # epoch 1 ends 30 steps into episode 2
    trainmod.train(cfgmod.resolve("sgpo", "SafetyCarGoal1", sets=sets), tmp_path / "whole")
    cfg = cfgmod.resolve("sgpo", "SafetyCarGoal1", sets={**sets, "total_steps": 160})
    trainmod.train(cfg, tmp_path / "resumed")
    cfg = cfgmod.load_run_config(tmp_path / "resumed" / "config.yaml")
    cfg.total_steps = 320
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # exact: no replay warning
        trainmod.train(cfg, tmp_path / "resumed", True)
    timing = trainmod.TB_GROUPS["time"]
    rows = [[{k: v for k, v in r.items() if k not in timing}
             for r in csv.DictReader(open(tmp_path / d / "progress.csv"))] for d in ("whole", "resumed")]
    assert len(rows[0]) == 2 and rows[0] == rows[1]
