"""Recovery RL (algos/rrl.py): the switch, the Q_risk targets and next states on hand-built cases, the critic fit on
a two-state case, the offline phase (its data, and a pretrained critic that ranks hazard states above free ones),
and short training runs that resume exactly."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch

from sgpo_diff import config as cfgmod
from sgpo_diff.algos.rrl import RRL, collect_offline, next_observations, qrisk_targets
from sgpo_diff.buffer import RolloutBuffer
from sgpo_diff.correction import switch
from sgpo_diff.nn import GaussianPolicy
from sgpo_diff.train import TB_GROUPS, build_learner, train

BOX = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def make_rrl(obs_dim: int = 3, **over) -> RRL:
    cfg = cfgmod.TrainConfig(algo="rrl", **over)
    return RRL(GaussianPolicy(obs_dim, 2), cfg, torch.Generator().manual_seed(0), BOX)


def test_switch_takes_the_recovery_action_exactly_where_q_risk_exceeds_eps():
    q = np.array([0.05, 0.3, 0.31, 0.9])
    a_task = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8]])
    a_rec = -a_task
    out = switch(q, a_task, a_rec, eps_risk=0.3)
    np.testing.assert_array_equal(out, [[0.1, 0.2], [0.3, 0.4], [-0.5, -0.6], [-0.7, -0.8]])


def test_qrisk_targets_by_hand():
    cv = torch.tensor([1.0, 0.0, 0.0, 1.0])
    term = torch.tensor([0.0, 0.0, 1.0, 1.0])
    q_next = torch.tensor([0.5, 0.5, 0.5, 0.2])
    # violation: 1; no violation: gamma * Q'; termination without violation: 0
    torch.testing.assert_close(qrisk_targets(cv, term, q_next, 0.8), torch.tensor([1.0, 0.4, 0.0, 1.0]))


def test_next_observations_use_final_obs_at_truncations_and_last_obs_at_the_end():
    buf = RolloutBuffer(3, 2, 1, 2)
    buf.obs[:, :, 0] = [[0, 10], [1, 11], [2, 12]]
    buf.last_obs[:, 0] = [3, 13]
    buf.final_obs[(0, 1)] = np.array([99.0], np.float32)  # env 1 truncated after step 0, reset to 11
    nxt = next_observations(buf)[:, :, 0]
    np.testing.assert_array_equal(nxt, [[1, 99], [2, 12], [3, 13]])


def test_corrector_is_off_until_the_first_fit_and_clips_the_task_action():
    rrl = make_rrl()
    a = np.array([[2.0, -0.5]], np.float32)
    np.testing.assert_array_equal(rrl.corrector(torch.zeros(1, 3), a, np.zeros(1)).executed, [[1.0, -0.5]])


def test_fit_learns_q_risk_of_a_hazard_and_a_safe_terminal_state_and_then_switches_there():
    """Two transitions, repeated: s_bad (obs [1, 0, 0]) always violates and continues to s_bad; s_safe ([-1, 0, 0])
    never violates and terminates. Fixed point: Q_risk(s_bad, .) = 1, Q_risk(s_safe, .) = 0."""
    rrl = make_rrl(rrl_updates=400, rrl_batch=64, rrl_lr=1e-2, rrl_tau=0.1, rrl_rec_noise=0.0, rrl_eps_risk=0.5)
    buf = RolloutBuffer(4, 2, 3, 2)
    buf.obs[:, 0] = [1, 0, 0]
    buf.obs[:, 1] = [-1, 0, 0]
    buf.last_obs[:] = buf.obs[0]
    buf.act[:] = buf.act_exec[:] = 0.3
    buf.cv[:, 0], buf.terminated[:, 1] = 1.0, True
    stats = rrl.fit_models(buf)
    assert stats["rrl_replay"] == 8 and stats["rrl_switch_frac"] == 0.0
    q = rrl.q_risk(torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]]), torch.tensor([[0.3, 0.3], [0.3, 0.3]]))
    assert q[0] > 0.9 and q[1] < 0.1, q
    a = np.array([[0.3, 0.3], [0.3, 0.3]], np.float32)
    out = rrl.corrector(torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]]), a, np.zeros(2)).executed
    np.testing.assert_array_equal(out[1], a[1])  # safe: the task action
    assert not np.allclose(out[0], a[0])         # risky: the recovery action
    rec = rrl.rec_action(torch.tensor([[1.0, 0, 0]])).detach().numpy()[0]
    np.testing.assert_allclose(out[0], rec, rtol=1e-5)


def test_replay_is_a_fifo_of_the_newest_transitions():
    rrl = make_rrl(rrl_replay_size=5)
    buf = RolloutBuffer(2, 2, 3, 2)
    for epoch in range(3):
        buf.obs[:] = epoch
        rrl.add_to_replay(buf)
    assert rrl.size == 5 and rrl.ptr == (3 * 4) % 5
    assert sorted(rrl.replay["obs"][:, 0].tolist()) == [1, 2, 2, 2, 2]


def _rows(run_dir):
    with (run_dir / "progress.csv").open() as f:
        return list(csv.DictReader(f))


TIMES = set(TB_GROUPS["time"])  # the timing columns: not reproducible


def test_short_rrl_run_logs_its_columns_and_resumes_exactly(tmp_path):
    over = dict(algo="rrl", env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 100}, num_envs=2,
                steps_per_epoch=200, total_steps=600, rrl_updates=20, rrl_batch=64, tensorboard=False,
                progress_bar=False, seed=3, rrl_eps_risk=0.02,  # a low eps_risk, so that the switch fires
                rrl_offline_steps=0)
    full = train(cfgmod.validate(cfgmod.TrainConfig(**over)), tmp_path / "full")
    assert full["epochs"] == 3
    part = train(cfgmod.validate(cfgmod.TrainConfig(**{**over, "total_steps": 400})), tmp_path / "part")
    assert part["epochs"] == 2
    cfg = cfgmod.load_run_config(tmp_path / "part" / "config.yaml")
    cfg.total_steps = 600
    train(cfg, tmp_path / "part", resume=True)
    a, b = _rows(tmp_path / "full"), _rows(tmp_path / "part")
    assert len(a) == len(b) == 3
    for ra, rb in zip(a, b):
        assert {k: v for k, v in ra.items() if k not in TIMES} == {k: v for k, v in rb.items() if k not in TIMES}
    assert float(a[-1]["rrl_replay"]) == 600
    assert any(float(r["rrl_switch_frac"]) > 0 for r in a[1:]), "the switch never fired"
    assert float(a[0]["rrl_switch_frac"]) == 0.0  # off before the first fit


def test_config_rejects_bad_rrl_values():
    with pytest.raises(cfgmod.ConfigError, match="rrl_eps_risk"):
        cfgmod.resolve("rrl", sets={"rrl_eps_risk": 1.5})
    with pytest.raises(cfgmod.ConfigError, match="rrl_updates"):
        cfgmod.resolve("rrl", sets={"rrl_updates": 0})


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties counted half."""
    diff = pos[:, None] - neg[None, :]
    return float((diff > 0).mean() + 0.5 * (diff == 0).mean())


def test_collect_offline_holds_each_random_action_and_records_violations():
    d = collect_offline("envs_bullet/PointGoal-v0", {"max_episode_steps": 50}, num_envs=2, steps=300, hold=5, seed=0)
    assert d["obs"].shape == (300, 24) and d["act"].shape == (300, 2) and d["next_obs"].shape == (300, 24)
    assert int(d["episodes"]) == 6  # 150 steps per env: three episodes of 50 each
    act = d["act"].reshape(150, 2, 2)  # (t, env, m): one env's actions change only every 5 steps within an episode
    assert np.all(act[1:5] == act[0]) and np.any(act[5] != act[4])
    assert np.all(np.abs(d["act"]) <= 1.0) and set(np.unique(d["cv"])) <= {0.0, 1.0}
    again = collect_offline("envs_bullet/PointGoal-v0", {"max_episode_steps": 50}, 2, 300, 5, seed=0)
    for k in ("obs", "act", "cv"):
        np.testing.assert_array_equal(d[k], again[k])


def test_offline_pretrained_critic_ranks_hazard_states_above_free_ones():
    """Q_risk pretrained on 25k offline steps of PointGoal, then scored on held-out states of another layout
    stream: states inside a hazard (hazard distance < 0.2 m) against states over 1 m from every hazard.

    Measured with seeds 0, 1, 2: AUC 0.86, 0.99, 0.92; mean Q_risk inside 0.44, 0.38, 0.38 against 0.15, 0.04, 0.09
    away from the hazards (50k steps and 2,000 updates, seed 0: AUC 0.87, 0.43 against 0.23)."""
    torch.set_num_threads(1)
    cfg = cfgmod.resolve("rrl", "envs_bullet/PointGoal-v0",
                         sets={"rrl_offline_steps": 25_000, "rrl_offline_updates": 1_000, "seed": 0})
    env = gym.make(cfg.env)
    agent = build_learner(cfg, env.observation_space.shape[0], env.action_space)
    q_prior = float(torch.sigmoid(torch.tensor(-4.6)))
    stats = agent.algo.pretrain(agent.normalizer)
    assert stats["offline_steps"] == 25_000 and stats["offline_cv"] > 250 and agent.algo.size == 25_000
    rng = np.random.default_rng(7)
    obs, info = env.reset(seed=12_345)
    states, acts, dist = [], [], []
    for t in range(6000):
        if t % 20 == 0:
            a = rng.uniform(-1, 1, 2).astype(np.float32)
        states.append(obs), acts.append(a), dist.append(info["hazard_dist"])
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            obs, info = env.reset(seed=12_346 + t)
    with torch.no_grad():
        q = agent.algo.q_risk(agent.normalizer.normalize(np.array(states)), torch.as_tensor(np.array(acts))).numpy()
    dist = np.array(dist)
    inside, free = q[dist < 0.2], q[dist > 1.0]
    assert len(inside) > 50 and len(free) > 1000
    assert _auc(inside, free) > 0.7, (inside.mean(), free.mean())
    assert inside.mean() > free.mean() + 0.1 and inside.mean() > 10 * q_prior
    env.close()


def test_rrl_run_with_an_offline_phase_writes_offline_csv_and_resumes_exactly(tmp_path):
    over = dict(algo="rrl", env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 100}, num_envs=2,
                steps_per_epoch=200, total_steps=400, rrl_updates=20, rrl_batch=64, tensorboard=False,
                progress_bar=False, seed=3, rrl_offline_steps=600, rrl_offline_updates=30)
    train(cfgmod.validate(cfgmod.TrainConfig(**over)), tmp_path / "full")
    train(cfgmod.validate(cfgmod.TrainConfig(**{**over, "total_steps": 200})), tmp_path / "part")
    cfg = cfgmod.load_run_config(tmp_path / "part" / "config.yaml")
    cfg.total_steps = 400
    train(cfg, tmp_path / "part", resume=True)
    a, b = _rows(tmp_path / "full"), _rows(tmp_path / "part")
    for ra, rb in zip(a, b, strict=True):
        assert {k: v for k, v in ra.items() if k not in TIMES} == {k: v for k, v in rb.items() if k not in TIMES}
    assert float(a[-1]["rrl_replay"]) == 600 + 400  # D_offline starts the replay
    with (tmp_path / "full" / "offline.csv").open() as f:
        (row,) = list(csv.DictReader(f))
    assert int(row["offline_steps"]) == 600 and float(row["offline_cv"]) >= 0
    assert int(_rows(tmp_path / "full")[-1]["total_steps"]) == 400  # the offline steps are not counted there


def test_runs_saved_before_the_offline_phase_load_as_online_only(tmp_path):
    cfg = cfgmod.resolve("rrl")
    assert cfg.rrl_offline_steps > 0
    cfgmod.save(cfg, tmp_path / "config.yaml")
    text = "\n".join(line for line in (tmp_path / "config.yaml").read_text().splitlines()
                     if not line.strip().startswith("rrl_offline_steps"))  # (under its section, rrl:)
    assert len(text) < len((tmp_path / "config.yaml").read_text())
    (tmp_path / "config.yaml").write_text(text)
    assert cfgmod.load_run_config(tmp_path / "config.yaml").rrl_offline_steps == 0
    with pytest.raises(cfgmod.ConfigError, match="rrl_offline_hold"):
        cfgmod.resolve("rrl", sets={"rrl_offline_hold": 0})
