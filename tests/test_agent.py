"""Using sgpo-diff from your own code: load_agent(...).act reproduces what evaluate executes (one evaluator, RRL
with its switch), batches, the safeguard on any env (SafeguardWrapper), CostFromInfo on a Gymnasium and a
Safety-Gymnasium-style env, and a custom env trained through the CLI with --env module:EnvId."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import line_env  # noqa: F401  (registers LineWorld-v0; tests/ is on sys.path)
import numpy as np
import pytest
import torch

import sgpo_diff
from sgpo_diff import config as cfgmod
from sgpo_diff import evaluate
from sgpo_diff import train as trainmod
from sgpo_diff.wrappers import CostFromInfo, SafeguardWrapper

TINY = dict(env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 40}, num_envs=2, steps_per_epoch=200,
            tensorboard=False, progress_bar=False, seed=2)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for algo, over in (("sgpo", {}), ("rrl", {"rrl_offline_steps": 400, "rrl_offline_updates": 50,
                                             "rrl_eps_risk": 0.02}), ("ppo", {})):
        cfg = cfgmod.validate(cfgmod.TrainConfig(algo=algo, total_steps=400, **{**TINY, **over}))
        trainmod.train(cfg, root / algo)
        out[algo] = root / algo
    return out


def _rollout(agent, env_id: str, episodes: int, seed: int, safeguard: bool = True) -> tuple[list, list]:
    """The loop evaluate runs, written with act: stochastic actions from a generator seeded like evaluate's."""
    env = gym.make(env_id, **agent.cfg.env_kwargs)
    gen = torch.Generator().manual_seed(seed)
    rets, cvs = [], []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        ret = cv = 0.0
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(agent.act(obs, info, deterministic=False, safeguard=safeguard,
                                                           generator=gen))
            ret, cv, done = ret + r, cv + info["cost"], term or trunc
        rets.append(ret)
        cvs.append(cv)
    env.close()
    return rets, cvs


@pytest.mark.parametrize("algo", ["sgpo", "rrl", "ppo"])
def test_act_reproduces_what_evaluate_executes(runs, algo):
    agent = sgpo_diff.load_agent(str(runs[algo]))  # a str works
    rets, cvs = _rollout(agent, agent.cfg.env, 2, 77)
    res = evaluate.evaluate(runs[algo], episodes=2, seed=77)
    assert res["return_mean"] == pytest.approx(np.mean(rets), abs=0) and res["cv_mean"] == np.mean(cvs)
    assert res["corrected"] == (algo != "ppo")
    assert (agent.safeguard is not None) == (algo == "sgpo")


def test_rrl_is_evaluated_with_its_switch(runs):
    """The switch fires somewhere (eps_risk 0.02), so evaluating with and without it differs."""
    on = evaluate.evaluate(runs["rrl"], episodes=2, seed=5)
    off = evaluate.evaluate(runs["rrl"], episodes=2, seed=5, safeguard=False)
    assert on["corrected"] and not off["corrected"]
    assert (on["return_mean"], on["cv_mean"]) != (off["return_mean"], off["cv_mean"])


def test_act_on_one_observation_and_on_a_batch(runs):
    agent = sgpo_diff.load_agent(Path(runs["sgpo"]))
    env = gym.make("envs_bullet/PointGoal-v0")
    obs, info = env.reset(seed=0)
    one = agent.act(obs, info, deterministic=True)
    assert one.shape == (2,) and np.all(np.abs(one) <= 1)
    batch = agent.act(np.stack([obs, obs, obs]), {"c_step": np.full(3, info["c_step"])}, deterministic=True)
    assert batch.shape == (3, 2)
    np.testing.assert_allclose(batch, np.tile(one, (3, 1)), atol=1e-6)
    with pytest.raises(ValueError, match=r"needs info\['c_step'\]"):
        agent.act(obs)
    mean = agent.act(obs, deterministic=True, safeguard=False)
    np.testing.assert_array_equal(mean, np.clip(mean, -1, 1))
    assert np.all(np.abs(agent.act(obs, safeguard=False)) <= 1)  # a sample, clipped to the box
    with pytest.raises(ValueError, match="obs must have shape"):
        agent.act(np.zeros(5))
    # act_record: the proposed action and the safeguard's record of the same call; act gives its executed action
    # shaped as act's result: one observation, one call's record; a batch of one, a batch of records
    proposed, record = agent.act_record(obs, info, deterministic=True)
    assert proposed.shape == (2,) and record.executed.shape == (2,) and record.kept.shape == ()
    assert 0 <= record.kept <= len(agent.cfg.horizons)
    np.testing.assert_array_equal(record.executed, one)
    proposed1, record1 = agent.act_record(obs[None], info, deterministic=True)
    assert proposed1.shape == (1, 2) and record1.kept.shape == (1,)
    np.testing.assert_array_equal(record1.executed[0], one)
    np.testing.assert_array_equal(proposed1[0], proposed)
    # another safeguard in place of the run's (here: box feasibility), without changing the agent's own
    boxed = agent.safeguard.replace(feasibility="box")
    assert boxed.feasibility == "box" and agent.safeguard.feasibility == "rows" and boxed.model is agent.safeguard.model
    _, rec_box = agent.act_record(obs, info, deterministic=True, corrector=boxed)
    assert np.all(np.abs(rec_box.a_star) <= 1 + 1e-9)  # box feasibility projects inside the box
    env.close()


def test_load_agent_errors_and_checkpoint_choice(runs, tmp_path):
    with pytest.raises(cfgmod.ConfigError, match="no config.yaml"):
        sgpo_diff.load_agent(tmp_path)
    with pytest.raises(cfgmod.ConfigError, match="does not exist"):
        sgpo_diff.load_agent(runs["ppo"], checkpoint=7)
    agent = sgpo_diff.load_agent(runs["ppo"], checkpoint=runs["ppo"] / "checkpoints" / "last.pt")
    assert agent.total_steps == 400


def test_safeguard_wrapper_executes_what_act_would_and_reports_it(runs):
    agent = sgpo_diff.load_agent(runs["sgpo"])
    raw = gym.make("envs_bullet/PointGoal-v0")
    env = SafeguardWrapper(gym.make("envs_bullet/PointGoal-v0"), agent.safeguard, agent.normalizer)
    obs, info = env.reset(seed=3)
    raw.reset(seed=3)
    for _ in range(30):
        proposal = agent.act(obs, deterministic=True, safeguard=False)
        expected = agent.act(obs, info, deterministic=True)
        obs, _, _, _, info = env.step(proposal)
        raw_obs, *_ = raw.step(expected)
        np.testing.assert_array_equal(info["sg_action"], expected)
        np.testing.assert_array_equal(obs, raw_obs)
        assert {"sg_proposed", "sg_projection", "sg_kept_rows", "sg_corrected"} <= set(info)
        assert 0 <= info["sg_kept_rows"] <= len(agent.cfg.horizons)
    with pytest.raises(TypeError, match="LookaheadSafeguard"):
        SafeguardWrapper(raw, object())
    env.close()
    raw.close()


def test_cost_from_info_on_gymnasium_and_safety_gymnasium_style_envs():
    env = CostFromInfo(line_env.LineEnv(), key="violation")
    obs, info = env.reset(seed=0)
    assert info["cost"] == 0.0 and info["c_step"] == -0.5
    env.unwrapped.x = 0.5  # inside the forbidden interval
    _, _, _, _, info = env.step(np.array([0.0]))
    assert info["cost"] == 1.0 and info["c_step"] == 0.5 and info["violation"] == 1.0
    six = CostFromInfo(line_env.LineEnv(safety_gym_api=True), c_step=lambda o, i, c: 2 * c - 1)
    six.reset(seed=0)
    six.unwrapped.x = 0.5
    out = six.step(np.array([0.0]))
    assert len(out) == 5 and out[4]["cost"] == 1.0 and out[4]["c_step"] == 1.0
    with pytest.raises(KeyError, match="pass key="):
        CostFromInfo(line_env.LineEnv(), key="nope").step(np.array([0.0]))


def test_a_custom_env_trains_through_the_cli_and_runs_under_the_safeguard(tmp_path, capsys):
    """--env module:EnvId: the tiny line world (tests/line_env.py, its cost adapted by CostFromInfo), SGPO for a
    few epochs through the command line, then the trained safeguard on a fresh env of it."""
    args = ["--algo", "sgpo", "--env", "line_env:LineWorld-v0", "--total-steps", "1200", "--logdir", str(tmp_path),
            "--set", "run_name=line", "--set", "num_envs=2", "--set", "steps_per_epoch=400", "--set",
            "tensorboard=false", "--set", "progress_bar=false", "--set", "hidden=[16, 16]"]
    assert trainmod.main(args) == 0
    agent = sgpo_diff.load_agent(tmp_path / "line")
    assert agent.cfg.env == "line_env:LineWorld-v0" and agent.total_steps == 1200
    env = SafeguardWrapper(gym.make("line_env:LineWorld-v0"), agent.safeguard, agent.normalizer)
    obs, info = env.reset(seed=0)
    for _ in range(60):
        obs, _, term, trunc, info = env.step(np.array([1.0], np.float32))  # always towards the goal
        assert np.all(np.abs(info["sg_action"]) <= 1.0) and "cost" in info
        if term or trunc:
            break
    assert trainmod.main(["--env", "line_env:NoSuch-v0", "--logdir", str(tmp_path / "x")]) == 2
    assert "registered no env 'NoSuch-v0'" in capsys.readouterr().err
    # evaluate passes render_mode only to render: the line world's constructor takes none
    from sgpo_diff import evaluate as evalmod

    assert evalmod.main([str(tmp_path / "line"), "--episodes", "2"]) == 0
    assert "LineWorld-v0, 2 episodes" in capsys.readouterr().out
    assert evalmod.main([str(tmp_path / "line"), "--episodes", "1", "--video", str(tmp_path / "v.gif")]) == 2
    err = capsys.readouterr().err
    assert "--video needs an env that takes render_mode='rgb_array'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "v.gif").exists()


def test_env_short_names_work_in_train_as_in_sweep():
    assert cfgmod.resolve("ppo", "PointGoal").env == "envs_bullet/PointGoal-v0"
    assert cfgmod.resolve("ppo", "JackalNav-v0").env == "envs_bullet/JackalNav-v0"
    assert cfgmod.resolve("ppo", "line_env:LineWorld-v0").env == "line_env:LineWorld-v0"


def test_sensitivity_agreement_compares_learned_and_measured_gradients(runs, monkeypatch):
    """The cosine, sign agreement and length ratio of the learned g_i against the oracle's, at the states close to
    a hazard: a hand-computed case with constant gradients (learned (1, 0) and (0, 2) per horizon, measured (1, 1)
    and (0, -1)) and, with near = +inf, no state at all; an agent without a look-ahead safeguard is refused."""
    from sgpo_diff import oracle as oraclemod

    agent = sgpo_diff.load_agent(runs["sgpo"])
    K = len(agent.safeguard.horizons)
    learned = np.tile(np.array([[1.0, 0.0], [0.0, 2.0]]), (K // 2 + 1, 1))[:K]
    measured = np.tile(np.array([[1.0, 1.0], [0.0, -1.0]]), (K // 2 + 1, 1))[:K]

    class Constant:
        horizons = agent.safeguard.horizons

        def forward_numpy(self, obs):
            return np.repeat(learned[None], len(obs), 0), np.full((len(obs), K), -100.0)  # b: never binding

    agent.corrector = agent.safeguard.replace(model=Constant())
    monkeypatch.setattr(oraclemod.OracleLookahead, "rows", lambda self: (measured, np.zeros(K)))
    env = gym.make("envs_bullet/PointGoal-v0", max_episode_steps=40)
    out = oraclemod.sensitivity_agreement(agent, env, steps=30, near=-np.inf)
    assert out["states"] == 30 and out["moved"] == 0.0
    expect_cos = np.where(np.arange(K) % 2 == 0, 1 / np.sqrt(2), -1.0)
    np.testing.assert_allclose(out["cos"], expect_cos, rtol=1e-12)
    np.testing.assert_array_equal(out["agree"], np.arange(K) % 2 == 0)
    np.testing.assert_allclose(out["norm_ratio"], np.where(np.arange(K) % 2 == 0, 1 / np.sqrt(2), 2.0), rtol=1e-12)
    none = oraclemod.sensitivity_agreement(agent, env, steps=5, near=np.inf)
    assert none["states"] == 0 and np.isnan(none["cos"]).all()
    with pytest.raises(ValueError, match="no look-ahead safeguard"):
        oraclemod.sensitivity_agreement(sgpo_diff.load_agent(runs["ppo"]), env, steps=5)
    env.close()
