"""Vectorised rollouts: buffer contents, per-env episode statistics, corrector hook, Sync == Async == threads, replay."""

import numpy as np
import pytest
import torch

from sgpo_diff.buffer import RolloutBuffer
from sgpo_diff.correction import CorrectionRecord
from sgpo_diff.costs import cost_from_c_step
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer
from sgpo_diff.rollout import Collector, make_vector_env

ENV = "envs_bullet/PointGoal-v0"


def _collect(vector="sync", N=3, T=150, corrector=None, seed=0, max_steps=60, dither=0.0):
    envs = make_vector_env(ENV, N, vector, {"max_episode_steps": max_steps})
    torch.manual_seed(0)
    pol, norm = GaussianPolicy(24, 2, log_std_init=0.0), ObsNormalizer(24)
    col = Collector(envs, pol, norm, seed, 0.99, 10.0, torch.Generator().manual_seed(seed), corrector,
                    dither=dither)
    col.start()
    buf = RolloutBuffer(T, N, 24, 2)
    stats = col.collect(buf)
    return envs, col, buf, stats


def test_buffer_contents_and_episode_statistics():
    envs, col, buf, stats = _collect()
    try:
        np.testing.assert_allclose(buf.cost, cost_from_c_step(buf.next_c_step, 10.0))     # c_t = c(s_{t+1}), eq. 3
        np.testing.assert_array_equal(buf.act_exec, np.clip(buf.act, -1, 1))               # identity correction
        assert (np.abs(buf.act) > 1).any()                                                # so clipping was exercised
        cont = ~(buf.terminated | buf.truncated)[:-1]
        np.testing.assert_array_equal(buf.c_step[1:][cont], buf.next_c_step[:-1][cont])    # c_step(s_t) chain
        assert buf.truncated.sum() == 6 and len(stats.returns) == 6                        # 150 steps / 60 per episode
        np.testing.assert_array_equal(np.flatnonzero(buf.truncated[:, 0]), [59, 119])
        # the first finished episode of env 0 is steps 0..59 of column 0
        i0 = stats.env_index.index(0)
        assert stats.returns[i0] == pytest.approx(buf.rew[:60, 0].sum())
        assert stats.cvs[i0] == pytest.approx(buf.cv[:60, 0].sum())
        assert stats.lengths[i0] == 60
        assert stats.disc_costs[i0] == pytest.approx(np.sum(0.99 ** np.arange(60) * buf.cost[:60, 0]))
        assert stats.scores[i0] == pytest.approx(stats.returns[i0] / (1 + stats.cvs[i0]))  # eq. 14
        assert len(buf.final_obs) == 6
        # the envs got different layouts (per-env episode seeds)
        assert len({tuple(np.round(buf.obs[0, i], 5)) for i in range(3)}) == 3
        # obs: normalised as the rollout saw them (the fresh normaliser is the identity up to its clip);
        # obs_renormalized: the same states under the normaliser that has absorbed the epoch (the next rollout's)
        raw = buf.obs.astype(np.float64)
        np.testing.assert_allclose(col.normalizer.normalize(raw).numpy(), buf.obs_renormalized, atol=1e-6)
        assert np.abs(buf.obs_renormalized.reshape(-1, 24).mean(0)).max() < 1e-3  # the epoch's own mean is 0
    finally:
        envs.close()


def test_corrector_output_is_what_the_env_executes():
    calls = []

    def halve(obs, a, c_step):
        calls.append((obs.shape, a.shape, c_step.shape))
        return CorrectionRecord.unguarded(a, 0.5 * np.clip(a, -1, 1))

    envs, col, buf, _ = _collect(corrector=halve, T=20)
    try:
        assert calls[0] == ((3, 24), (3, 2), (3,)) and len(calls) == 20
        np.testing.assert_allclose(buf.act_exec, 0.5 * np.clip(buf.act, -1, 1), rtol=1e-6)
        # the buffer holds each step's record: here a* = a, no rows kept
        np.testing.assert_array_equal(buf.sg.executed.astype(np.float32), buf.act_exec)
        np.testing.assert_array_equal(buf.sg.a_star, buf.act.astype(np.float64))
        assert (buf.sg.kept == 0).all() and not buf.sg.moved.any()
        seed, actions = envs.get_attr("replay_log")[1]
        np.testing.assert_allclose(np.stack(actions), buf.act_exec[:, 1], rtol=0, atol=0)  # recorded by the env
    finally:
        envs.close()


def test_dither_moves_only_the_corrected_actions_inside_the_box():
    """sg_dither: where the corrector's rows moved a, the env executes clip(a_exec + xi); elsewhere a_exec as is."""
    def halve_odd(obs, a, c_step):  # a corrector that "moves" the actions of env 1 only, to 0.9 * clip(a)
        out = np.clip(a, -1, 1)
        out[1] *= 0.9
        rec = CorrectionRecord.unguarded(a, out)
        return CorrectionRecord(rec.executed, rec.a_star, np.ones(3, np.int64), np.array([False, True, False]),
                               np.full(3, np.nan))

    plain = _collect(corrector=halve_odd, T=30)
    dithered = _collect(corrector=halve_odd, T=30, dither=0.2)
    again = _collect(corrector=halve_odd, T=30, dither=0.2)
    for envs, *_ in (plain, dithered, again):
        envs.close()
    b0, b1, b2 = plain[2], dithered[2], again[2]
    np.testing.assert_array_equal(b1.act_exec, b2.act_exec)  # same seed, same noise
    np.testing.assert_array_equal(b0.act[0], b1.act[0])  # the policy's first draws are not shifted by the noise
    first = 0.9 * np.clip(b1.act[0, 1], -1, 1)  # the first step of env 1, before its noise
    assert 0 < np.abs(b1.act_exec[0, 1] - first).max() < 1.0
    np.testing.assert_array_equal(b1.act_exec[0, [0, 2]], np.clip(b1.act[0, [0, 2]], -1, 1))  # not moved: as is
    assert (np.abs(b1.act_exec) <= 1).all()
    np.testing.assert_array_equal(b1.sg.executed.astype(np.float32), b1.act_exec)  # the record holds what ran
    steps = np.abs(b1.act_exec[:, 1] - 0.9 * np.clip(b1.act[:, 1], -1, 1))
    assert 0.1 < steps[steps > 0].mean() < 0.3  # about E|xi| = 0.2 * sqrt(2 / pi) = 0.16, less at the clip


@pytest.mark.parametrize("vector", ["async", "threads"])
def test_sync_async_and_threads_give_identical_rollouts(vector):
    e1, _, b1, _ = _collect("sync", T=80)  # 80 steps of 60-step episodes: every env is reset by its mask once
    e2, _, b2, _ = _collect(vector, T=80)
    e1.close()
    e2.close()
    for name in ("obs", "act", "rew", "cost", "c_step", "truncated"):
        np.testing.assert_array_equal(getattr(b1, name), getattr(b2, name), err_msg=name)


def _check_resume(make_envs, make_collector, T: int, N: int, obs_dim: int, act_dim: int, load=None) -> None:
    """Collect T steps, checkpoint, collect 40 more; then from the checkpoint in new envs (``load``: how the
    collector loads it), the same 40 steps."""
    envs = make_envs()
    col = make_collector(envs, torch.Generator().manual_seed(0))
    col.start()
    col.collect(RolloutBuffer(T, N, obs_dim, act_dim))
    state, gen_state = col.state_dict(), col.gen.get_state()
    norm_state = {k: v.clone() for k, v in col.normalizer.state_dict().items()}
    cont = RolloutBuffer(40, N, obs_dim, act_dim)
    col.collect(cont)
    envs.close()

    envs2 = make_envs()
    col2 = make_collector(envs2, torch.Generator().set_state(gen_state))
    col2.normalizer.load_state_dict(norm_state)
    (load or (lambda c, s: c.load_state_dict(s)))(col2, state)
    again = RolloutBuffer(40, N, obs_dim, act_dim)
    col2.collect(again)
    envs2.close()
    for name in ("obs", "act", "rew", "cost", "truncated"):
        np.testing.assert_array_equal(getattr(cont, name), getattr(again, name), err_msg=name)


def _collector(obs_dim: int, act_dim: int):
    def make(envs, gen):
        torch.manual_seed(0)  # the same policy weights in both
        return Collector(envs, GaussianPolicy(obs_dim, act_dim, log_std_init=0.0), ObsNormalizer(obs_dim), 0, 0.99,
                         10.0, gen)
    return make


@pytest.mark.parametrize("vector", ["sync", "threads"])
def test_state_dict_replay_continues_identically(vector):
    # T = 90: env 0 is 30 steps into its second episode; the replays on threads too
    _check_resume(lambda: make_vector_env(ENV, 3, vector, {"max_episode_steps": 60}), _collector(24, 2), 90, 3, 24, 2)


def test_reused_buffer_forgets_last_epochs_truncations():
    envs, col, buf, _ = _collect(T=45)    # steps 0..44 of each 60-step episode: no truncation
    try:
        assert buf.final_obs == {}
        col.collect(buf)                  # steps 45..89: truncation at t = 14
        assert set(buf.final_obs) == {(14, 0), (14, 1), (14, 2)}
        col.collect(buf)                  # steps 90..134: truncation at t = 29 only
        assert set(buf.final_obs) == {(29, 0), (29, 1), (29, 2)}
    finally:
        envs.close()


def test_dither_needs_a_bounded_action_box():
    import gymnasium as gym

    from sgpo_diff import config as cfgmod
    from sgpo_diff.config import ConfigError
    from sgpo_diff.train import check_env

    class Unbounded(gym.Env):
        observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(1, np.float32), {"cost": 0.0, "c_step": -1.0}

        def step(self, action):
            return np.zeros(1, np.float32), 0.0, False, False, {"cost": 0.0, "c_step": -1.0}

    if "UnboundedBox-v0" not in gym.registry:
        gym.register(id="UnboundedBox-v0", entry_point=Unbounded, max_episode_steps=10)
    with pytest.raises(ConfigError, match="sg_dither .* needs a bounded box"):
        check_env(cfgmod.resolve("sgpo", "UnboundedBox-v0", sets={"sg_dither": 0.1}))
    check_env(cfgmod.resolve("sgpo", "UnboundedBox-v0"))  # without the dither: fine
    envs = make_vector_env("UnboundedBox-v0", 1)
    with pytest.raises(ValueError, match="needs a bounded box"):
        Collector(envs, GaussianPolicy(1, 1), ObsNormalizer(1), 0, 0.99, 10.0, torch.Generator(), dither=0.1)
    envs.close()


def test_a_replay_off_in_the_last_bits_goes_on_with_a_warning_and_one_further_off_stops():
    """load_state_dict: replayed observations within REPLAY_RTOL of the checkpoint's (a simulator's rounding, as
    Safety-Gymnasium's MuJoCo resets have shown) resume from the replayed state with a warning naming the envs;
    further off, the env is not the checkpoint's and resuming raises."""
    from sgpo_diff.rollout import replay_tolerance

    envs, col, buf, _ = _collect(T=90)
    state = col.state_dict()
    envs.close()
    tol = replay_tolerance(state["obs"].dtype)
    assert 0 < tol < 1e-4 and replay_tolerance(np.int64) == 0.0
    for shift, ok in ((lambda o: np.nextafter(o, np.inf)), True), ((lambda o: o + 1e3 * tol * (1 + abs(o))), False):
        bad = {**state, "obs": state["obs"].copy()}
        bad["obs"][1, 3] = shift(bad["obs"][1, 3])
        envs2 = make_vector_env(ENV, 3, "sync", {"max_episode_steps": 60})
        col2 = _collector(24, 2)(envs2, torch.Generator())
        try:
            if ok:
                with pytest.warns(RuntimeWarning, match=r"envs \[1\] differ from the checkpoint's"):
                    col2.load_state_dict(bad)
                np.testing.assert_array_equal(col2.obs, state["obs"])  # the replayed state, not the saved one
            else:
                with pytest.raises(RuntimeError, match="did not reproduce the saved observations"):
                    col2.load_state_dict(bad)
        finally:
            envs2.close()


@pytest.mark.parametrize("vector", ["sync", "async", "threads"])
@pytest.mark.parametrize("T", [30, 90])  # in the first episode of every env, and 30 steps into the second
def test_an_env_whose_first_reset_differs_from_its_later_ones_resumes_exactly(vector, T):
    """A checkpoint taken in a later episode of an env whose first reset differs (line_env.FirstResetLineEnv) is
    replayed once more, as a later reset: no warning, and the same next epoch as without the interruption."""
    import warnings

    import line_env  # noqa: F401  (registers FirstResetLineWorld-v0)

    def load(col, state):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # an exact resume: no warning
            col.load_state_dict(state)

    _check_resume(lambda: make_vector_env("FirstResetLineWorld-v0", 2, vector), _collector(2, 1), T, 2, 2, 1, load)
