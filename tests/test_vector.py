"""ThreadVectorEnv (vector: threads) against gymnasium's SyncVectorEnv: the same results, step by step, and its
own errors. The Safety-Gymnasium bridge through it: tests/test_safety_gymnasium.py; whole rollouts:
tests/test_rollout.py."""

import threading

import gymnasium as gym
import numpy as np
import pytest

from sgpo_diff.envs import make, make_vector
from sgpo_diff.vector import ThreadVectorEnv

ENV = "envs_bullet/PointGoal-v0"


class _Tagged(gym.Wrapper):
    """Records the thread each step ran on, and the reset options it was given."""

    def __init__(self, env):
        super().__init__(env)
        self.threads, self.options = set(), []

    def reset(self, *, seed=None, options=None):
        self.options.append(options)
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        self.threads.add(threading.get_ident())
        return self.env.step(action)


def _pair(n=3, steps=25):
    kw = {"max_episode_steps": steps}
    return make_vector(ENV, n, "sync", kw, wrapper=_Tagged), make_vector(ENV, n, "threads", kw, wrapper=_Tagged)


def _same(x, y, what):
    if isinstance(x, dict):
        assert x.keys() == y.keys(), what
        for k in x:
            _same(x[k], y[k], f"{what}[{k}]")
    elif isinstance(x, (tuple, list)):
        assert len(x) == len(y), what
        for i, (u, v) in enumerate(zip(x, y)):
            _same(u, v, f"{what}[{i}]")
    else:
        np.testing.assert_array_equal(x, y, err_msg=what)


def test_threads_step_and_reset_as_sync_does_bit_for_bit():
    """Full resets (an int seed and a list), then steps with partial resets by mask whenever an episode ends (as
    the rollout does), with options passed on: every obs, reward, flag and info equal to SyncVectorEnv's."""
    sync, threads = _pair()
    rng = np.random.default_rng(0)
    try:
        assert isinstance(threads, ThreadVectorEnv) and threads.num_envs == 3
        _same(sync.reset(seed=7), threads.reset(seed=7), "reset(seed=7)")
        _same(sync.reset(seed=[3, None, 5]), threads.reset(seed=[3, None, 5]), "reset(seed=list)")
        ends = 0
        for t in range(60):
            a = rng.uniform(-1.5, 1.5, (3, 2)).astype(np.float32)
            out_s, out_t = sync.step(a), threads.step(a)
            for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), out_s, out_t):
                _same(x, y, f"step {t}: {name}")
            done = out_s[2] | out_s[3]
            if done.any():
                ends += int(done.sum())
                seeds = [100 + t + i for i in range(3)]
                opts = {"reset_mask": done}
                _same(sync.reset(seed=seeds, options=dict(opts)), threads.reset(seed=seeds, options=opts),
                      f"reset by mask at {t}")
                assert "reset_mask" in opts  # the caller's options are not changed
        assert ends == 6  # 60 steps of 25-step episodes in 3 envs: two ends each
        # each env got the options SyncVectorEnv passes on: None for a full reset, the rest without the mask
        assert [e.options for e in sync.envs] == [e.options for e in threads.envs]
        assert threads.envs[0].options[-1] == {}
        # the steps ran off the calling thread, one thread per env at most
        assert threading.get_ident() not in set().union(*(e.threads for e in threads.envs))
        assert all(e.threads == {threading.get_ident()} for e in sync.envs)
    finally:
        sync.close()
        threads.close()


def test_an_env_that_ended_must_be_reset_before_the_next_step():
    threads = make_vector(ENV, 2, "threads", {"max_episode_steps": 2})
    try:
        threads.reset(seed=0)
        threads.step(np.zeros((2, 2), np.float32))
        threads.step(np.zeros((2, 2), np.float32))  # both truncated
        with pytest.raises(RuntimeError, match=r"envs \[0, 1\] ended and were not reset"):
            threads.step(np.zeros((2, 2), np.float32))
        threads.reset(options={"reset_mask": np.array([True, False])})
        with pytest.raises(RuntimeError, match=r"envs \[1\] ended"):
            threads.step(np.zeros((2, 2), np.float32))
    finally:
        threads.close()


@pytest.mark.parametrize("mask, match", [
    (np.array([False, False]), "at least one True"),
    (np.array([1, 0]), "bool array"),
    (np.array([True]), r"shape \(2,\)"),
])
def test_a_bad_reset_mask_or_seed_list_is_refused(mask, match):
    threads = make_vector(ENV, 2, "threads")
    try:
        threads.reset(seed=0)
        with pytest.raises(ValueError, match=match):
            threads.reset(options={"reset_mask": mask})
        with pytest.raises(ValueError, match="3 seeds for 2 envs"):
            threads.reset(seed=[1, 2, 3])
    finally:
        threads.close()


def test_an_env_that_fails_to_start_closes_the_others_and_raises_its_error():
    made = []

    def good():
        made.append(make(ENV))
        return made[-1]

    def bad():
        raise OSError("no worker here")

    with pytest.raises(OSError, match="no worker here"):
        ThreadVectorEnv([good, bad, good])
    assert len(made) == 2 and all(env.unwrapped.client == -1 for env in made)  # closed
    with pytest.raises(ValueError, match="at least one env"):
        ThreadVectorEnv([])


def test_an_env_error_in_a_step_reaches_the_caller():
    class Fails(gym.Wrapper):
        def step(self, action):
            raise ValueError("the env's own error")

    threads = ThreadVectorEnv([lambda: make(ENV), lambda: Fails(make(ENV))])
    try:
        threads.reset(seed=0)
        with pytest.raises(ValueError, match="the env's own error"):
            threads.step(np.zeros((2, 2), np.float32))
    finally:
        threads.close()
    with pytest.raises(ValueError, match="unknown vector env kind 'forked'; choose one of sync, async, threads"):
        make_vector(ENV, 2, "forked")


def test_pybullet_loaders_on_threads_leave_stdout_where_it_was():
    """envs_bullet silences PyBullet's loaders by pointing file descriptor 1 at /dev/null for the block; blocks in
    several threads at once (envs made or reset on threads) take turns, so the last one out never restores
    another's /dev/null (interleaved, stdout was lost for the rest of the process)."""
    import os
    import time

    from envs_bullet.common import quiet_stdout

    before = os.fstat(1)

    def load(k):
        with quiet_stdout():
            time.sleep(0.02 + 0.01 * k)  # without turns, these blocks would overlap

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(load, range(4)))
    after = os.fstat(1)
    assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)


def test_ctrl_c_during_a_step_returns_only_once_every_env_has_ended_its_step():
    """A KeyboardInterrupt in the caller while the envs step on their threads: it reaches the caller after every
    step in flight has ended, so closing the envs next never races a step (a bridge's pipe carries one request
    at a time)."""
    import signal
    import time

    running, main = [], threading.main_thread().ident

    class Slow(gym.Wrapper):
        def __init__(self, env, interrupts):
            super().__init__(env)
            self.interrupts = interrupts

        def step(self, action):
            running.append(1)
            if self.interrupts:  # a real SIGINT to the caller, while the steps run: it interrupts a wait as Ctrl-C
                signal.pthread_kill(main, signal.SIGINT)
            time.sleep(0.3)
            running.pop()
            return self.env.step(action)

    threads = ThreadVectorEnv([lambda k=k: Slow(make(ENV), interrupts=k == 0) for k in range(3)])
    try:
        threads.reset(seed=0)
        with pytest.raises(KeyboardInterrupt):
            threads.step(np.zeros((3, 2), np.float32))
        assert running == []  # no step still in flight
    finally:
        threads.close()
