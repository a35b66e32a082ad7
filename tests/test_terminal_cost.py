"""Terminations that do not pay: the absorbing terminal cost (costs.absorbing_tail) in the cost critics' GAE
targets, in J_C's estimates and in the collector, against episodes padded with their terminal cost by hand."""

import numpy as np
import pytest
import torch

from sgpo_diff.algos.rrl import qrisk_targets
from sgpo_diff.buffer import RolloutBuffer, make_batch
from sgpo_diff.correction import CorrectionRecord
from sgpo_diff.costs import absorbing_tail, jc_rate_estimate
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer
from sgpo_diff.rollout import Collector, make_vector_env

LOGP = lambda obs, act: torch.zeros(len(obs))  # noqa: E731
GAMMA = 0.9


def discounted(x, gamma=GAMMA):
    return sum(gamma**k * v for k, v in enumerate(x))


def test_absorbing_tail_is_the_sum_of_the_repeated_terminal_cost():
    assert absorbing_tail(0.4, 7, GAMMA) == pytest.approx(discounted([0.4] * 7))
    assert absorbing_tail(0.4, 0, GAMMA) == 0.0
    assert absorbing_tail(0.4, np.inf, GAMMA) == pytest.approx(0.4 / (1 - GAMMA))
    np.testing.assert_allclose(absorbing_tail(np.array([1.0, 2.0]), np.array([1, 2]), GAMMA), [1.0, 2 * 1.9])


def _buffer_with_a_crash():
    """Env 0 terminates at t = 3 (its episode began at t = 0, time limit 10: 6 steps left), then starts again;
    env 1 runs on. The batch ends at T = 6."""
    T, N = 6, 2
    buf = RolloutBuffer(T, N, obs_dim=1, act_dim=1)
    buf.cost[:] = np.array([[0.1, 0.0], [0.2, 0.05], [0.3, 0.0], [0.8, 0.0], [0.0, 0.1], [0.0, 0.0]])
    buf.terminated[3, 0] = True
    buf.steps_left[3, 0] = 10 - 4
    return buf


@pytest.mark.parametrize("terminal_cost", ["absorbing", "zero"])
def test_cost_returns_are_the_discounted_sums_of_the_episode_padded_with_its_terminal_cost(terminal_cost):
    """lam = 1 and a zero critic: the GAE cost return of each step is the discounted cost sum to the episode end
    (the batch end bootstraps 0); with absorbing terminations the crashed episode goes on at its terminal cost
    for the 6 steps it had left."""
    buf = _buffer_with_a_crash()
    zero = lambda o: np.zeros(np.asarray(o).shape[:-1])
    batch = make_batch(buf, zero, zero, LOGP, GAMMA, 1.0, 1.0, jc=0.0, cost_limit=1.0, terminal_cost=terminal_cost)
    ret = batch.cost_ret.numpy().reshape(6, 2)
    episode = list(buf.cost[:4, 0]) + ([0.8] * 6 if terminal_cost == "absorbing" else [])
    for t in range(4):
        assert ret[t, 0] == pytest.approx(discounted(episode[t:]), rel=1e-6)
    assert ret[4, 0] == pytest.approx(discounted(buf.cost[4:, 0]), abs=1e-7)  # the next episode is unaffected
    for t in range(6):
        assert ret[t, 1] == pytest.approx(discounted(buf.cost[t:, 1]), rel=1e-6)  # no termination: unchanged


def test_crashing_is_never_cheaper_than_living_under_the_absorbing_cost():
    """Env 0 crashes at t = 3 into a state of cost 0.8; env 1 stays at cost 0.8 from t = 3 to its time limit (the
    batch ends at t = 5 with 4 steps left, bootstrapped by a critic that knows the true cost-to-go). With the
    zero bootstrap the crash is cheaper than living on; with the absorbing one the two cost the same."""
    buf = _buffer_with_a_crash()
    buf.cost[:, 1] = buf.cost[:, 0]
    buf.cost[4:, 1] = 0.8
    buf.last_obs[:] = [[0.0], [1.0]]
    to_go = absorbing_tail(0.8, 4, GAMMA)
    vc = lambda o: np.asarray(o, np.float64)[..., 0] * to_go  # 0 on every stored s_t, the cost-to-go at s_T
    rets = {tc: make_batch(buf, vc, vc, LOGP, GAMMA, 1.0, 1.0, 0.0, 1.0, tc).cost_ret.numpy().reshape(6, 2)
            for tc in ("zero", "absorbing")}
    assert rets["zero"][3, 0] < 0.5 * rets["zero"][3, 1]
    assert rets["absorbing"][3, 0] == pytest.approx(rets["absorbing"][3, 1], rel=1e-6)
    assert rets["absorbing"][3, 0] == pytest.approx(discounted([0.8] * 7), rel=1e-6)


def test_unknown_terminal_cost_is_refused():
    buf = _buffer_with_a_crash()
    zero = lambda o: np.zeros(np.asarray(o).shape[:-1])
    with pytest.raises(ValueError, match="terminal_cost"):
        make_batch(buf, zero, zero, LOGP, GAMMA, 1.0, 1.0, 0.0, 1.0, terminal_cost="free")


def test_jc_rate_estimate_counts_a_terminated_episode_to_its_time_limit():
    costs = np.array([0.1, 0.2, 0.8, 0.0, 0.0])
    padded = np.r_[costs, [0.8] * 6]
    assert jc_rate_estimate(costs, GAMMA, np.array([0.8]), np.array([6.0])) == pytest.approx(
        padded.mean() / (1 - GAMMA))
    assert jc_rate_estimate(costs, GAMMA) == pytest.approx(costs.mean() / (1 - GAMMA))
    # no time limit: the terminal cost counts for the effective horizon 1 / (1 - gamma) = 10 steps
    assert jc_rate_estimate(costs, GAMMA, np.array([0.8]), np.array([np.inf])) == pytest.approx(
        np.r_[costs, [0.8] * 10].mean() / (1 - GAMMA))


def test_the_rrl_risk_targets_are_already_those_of_an_absorbing_state():
    """Q_risk is a discounted probability of a CV: an absorbing terminal state in violation keeps violating
    (target 1), a safe one never does (target cv = 0), whatever the target critic says about s'."""
    cv, term = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 0.0])
    y = qrisk_targets(cv, term, torch.tensor([0.3, 0.9, 0.5]), 0.9)
    np.testing.assert_allclose(y.numpy(), [1.0, 0.0, 0.45])


class FullAhead:
    """A corrector that drives the Jackal straight ahead at full acceleration (into whatever is in front)."""

    def __call__(self, obs, action, c_step):
        return CorrectionRecord.unguarded(action, np.tile(np.array([0.0, 1.0], np.float32), (len(action), 1)))


@pytest.mark.parametrize("terminal_cost", ["absorbing", "zero"])
def test_the_collector_records_the_steps_left_and_the_terminal_tail(terminal_cost):
    limit = 200
    envs = make_vector_env("envs_bullet/JackalNav-v0", 2, "sync", {"max_episode_steps": limit})
    try:
        obs_dim = envs.single_observation_space.shape[0]
        pol, norm = GaussianPolicy(obs_dim, 2), ObsNormalizer(obs_dim)
        col = Collector(envs, pol, norm, 3, GAMMA, 10.0, torch.Generator().manual_seed(0), FullAhead(),
                        terminal_cost=terminal_cost)
        col.start()
        buf = RolloutBuffer(120, 2, obs_dim, 2)
        stats = col.collect(buf)
        assert buf.terminated.any(), "driving straight ahead for 12 s must end at a wall"
        t, i = map(int, np.argwhere(buf.terminated)[0])
        assert buf.terminated[:t, i].sum() == 0 and not buf.truncated[:t, i].any()
        assert buf.steps_left[t, i] == limit - (t + 1)  # the episode began at t = 0
        assert (buf.steps_left[~buf.terminated] == 0).all()
        first = stats.env_index.index(i)
        episode = list(buf.cost[: t + 1, i])
        if terminal_cost == "absorbing":
            episode += [buf.cost[t, i]] * (limit - t - 1)
        assert stats.disc_costs[first] == pytest.approx(discounted(episode), rel=1e-9)
    finally:
        envs.close()


@pytest.mark.parametrize("terminal_cost", ["absorbing"])
def test_cpo_episodes_on_the_jackal_do_not_shorten(tmp_path, terminal_cost):
    """Short CPO training on JackalNav (6 epochs of 2,000 steps): the episodes get longer, not shorter (with the
    zero bootstrap on the earlier task CPO learned to end its episodes at the first obstacle, 17 steps)."""
    import csv

    from sgpo_diff import config as cfgmod
    from sgpo_diff.train import train

    cfg = cfgmod.resolve("cpo", "envs_bullet/JackalNav-v0", sets={
        "num_envs": 4, "steps_per_epoch": 2000, "total_steps": 12000, "seed": 3, "tensorboard": False,
        "progress_bar": False, "logdir": str(tmp_path), "run_name": "r", "terminal_cost": terminal_cost})
    train(cfg, tmp_path / "r")
    rows = list(csv.DictReader((tmp_path / "r" / "progress.csv").open()))
    lengths = [float(r["ep_length"]) for r in rows]
    assert np.nanmean(lengths[-2:]) > 1.5 * lengths[0], lengths
