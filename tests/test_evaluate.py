"""python -m sgpo_diff.evaluate on a tiny real run: numbers, reproducibility, video output, errors."""


import numpy as np
import pytest

from sgpo_diff import config as cfgmod
from sgpo_diff.correction import ClipToBox, CorrectionRecord
from sgpo_diff.evaluate import evaluate, main
from sgpo_diff.train import train


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    cfg = cfgmod.resolve("ppo", sets={"num_envs": 2, "steps_per_epoch": 400, "total_steps": 400,
                                      "tensorboard": False, "progress_bar": False, "logdir": str(tmp),
                                      "run_name": "r", "env_kwargs": {"max_episode_steps": 100}})
    train(cfg, tmp / "r")
    return tmp / "r"


def test_evaluate_is_reproducible_and_consistent(run_dir):
    a = evaluate(run_dir, episodes=3, deterministic=True)
    b = evaluate(run_dir, episodes=3, deterministic=True)
    assert a == b
    s1 = evaluate(run_dir, episodes=3, seed=7)
    assert s1 == evaluate(run_dir, episodes=3, seed=7)
    assert s1["return_mean"] != a["return_mean"]
    for r in (a, s1):
        assert np.isfinite(r["return_mean"]) and r["cv_mean"] >= 0 and r["episodes"] == 3
        assert r["env"] == "envs_bullet/PointGoal-v0"
        assert r["length_mean"] == 100 and r["terminated"] == 0.0  # the goal tasks only end at the time limit
    # deterministic without a safeguard: the executed action is the policy's mean action, clipped to the box
    assert a["action_mean"] == pytest.approx(a["policy_action_mean"])
    assert s1["action_mean"] != pytest.approx(s1["policy_action_mean"])  # sampled
    assert all(-1 <= v <= 1 for v in a["policy_action_mean"]) and len(a["action_mean"]) == 2


def test_episode_length_and_terminations_are_counted(monkeypatch):
    """A Jackal agent that never brakes ends every episode at a wall: evaluate counts them as terminated."""
    from sgpo_diff import evaluate as ev
    from sgpo_diff.nn import GaussianPolicy, ObsNormalizer

    class FullAhead:
        cfg = cfgmod.resolve("ppo", "envs_bullet/JackalNav-v0")
        total_steps, obs_dim, safeguard = 0, 31, None
        policy, normalizer = GaussianPolicy(31, 2), ObsNormalizer(31)
        corrector = ClipToBox(-np.ones(2), np.ones(2))

        def act(self, obs, info=None, deterministic=True, safeguard=True, generator=None):
            return np.array([0.0, 1.0])

        def act_record(self, obs, info=None, deterministic=True, safeguard=True, generator=None, corrector=None):
            a = np.array([[0.0, 1.0]])  # shaped as the real agent's: one observation, one call
            record = CorrectionRecord.unguarded(a, a)
            return (a[0], record.reshape()) if np.ndim(obs) == 1 else (a, record)

    monkeypatch.setattr(ev, "load_agent", lambda run_dir, warn=None: FullAhead())
    res = ev.evaluate("unused", episodes=2)
    assert res["terminated"] == 1.0 and res["length_mean"] < 500  # the time limit is 500 steps
    assert res["action_mean"] == [0.0, 1.0] and res["policy_action_mean"] == [0.0, 1.0]


@pytest.mark.parametrize("terminal_cost,estimator", [("absorbing", "rate"), ("zero", "rate"),
                                                     ("absorbing", "episode")])
def test_jc_is_training_s_estimate_recomputed_by_hand(monkeypatch, terminal_cost, estimator):
    """J_C of an evaluation, against the episodes replayed here: eq. 3's cost of every step, and with absorbing
    terminations each crash's cost counted on to the time limit; the rate estimate
    (sum_t c_t + sum_T R c_T) / (steps + sum_T R) / (1 - gamma), or the mean discounted sum from s_0."""
    from sgpo_diff import envs
    from sgpo_diff import evaluate as ev
    from sgpo_diff.costs import cost_from_c_step
    from sgpo_diff.nn import GaussianPolicy, ObsNormalizer

    cfg = cfgmod.resolve("ppo", "envs_bullet/JackalNav-v0", sets={"terminal_cost": terminal_cost,
                                                                  "jc_estimator": estimator})

    class FullAhead:  # crashes into a wall: every episode ends in a termination
        total_steps, obs_dim, safeguard = 0, 31, None
        policy, normalizer = GaussianPolicy(31, 2), ObsNormalizer(31)
        corrector = ClipToBox(-np.ones(2), np.ones(2))

        def act_record(self, obs, info=None, deterministic=True, safeguard=True, generator=None, corrector=None):
            a = np.array([[0.0, 1.0]])
            record = CorrectionRecord.unguarded(a, a)
            return (a[0], record.reshape()) if np.ndim(obs) == 1 else (a, record)

    FullAhead.cfg = cfg
    monkeypatch.setattr(ev, "load_agent", lambda run_dir, warn=None: FullAhead())
    res = ev.evaluate("unused", episodes=2, seed=5)
    g, T, total, n, disc = cfg.gamma, 500, 0.0, 0, []
    env = envs.make(cfg.env)
    for ep in range(2):
        env.reset(seed=5 + ep)
        done, costs, term = False, [], False
        while not done:
            _, _, term, trunc, info = env.step(np.array([0.0, 1.0], np.float32))
            costs.append(float(cost_from_c_step(info["c_step"], cfg.cost_sharpness)))
            done = term or trunc
        assert term and len(costs) < T
        tail = T - len(costs) if terminal_cost == "absorbing" else 0
        total, n = total + sum(costs) + tail * costs[-1], n + len(costs) + tail
        disc.append(sum(g**t * c for t, c in enumerate(costs))
                    + sum(g**t * costs[-1] for t in range(len(costs), len(costs) + tail)))
    env.close()
    want = total / n / (1 - g) if estimator == "rate" else sum(disc) / 2
    assert res["jc"] == pytest.approx(want, rel=1e-9) and res["jc"] > 0
    assert res["jc_limit"] == pytest.approx(cfg.cost_limit_per_step / (1 - g))


def test_cli_prints_results_and_writes_gif(run_dir, tmp_path, capsys):
    assert main([str(run_dir), "--episodes", "1", "--deterministic", "--video", str(tmp_path / "v.gif")]) == 0
    out = capsys.readouterr().out
    assert "return" in out and "CV" in out and "score" in out
    from PIL import Image

    with Image.open(tmp_path / "v.gif") as im:
        assert im.n_frames == 100 and im.size == (256, 256)


def test_mp4_is_encoded_by_the_packaged_ffmpeg_for_the_first_or_every_episode(run_dir, tmp_path, capsys):
    """No system ffmpeg is needed: imageio-ffmpeg ships the binary. Two episodes of 100 steps: --video records
    the first (100 frames) unless --record-episodes says more (all: 200); the CLI shows a progress bar."""
    import imageio_ffmpeg

    res = evaluate(run_dir, episodes=2, deterministic=True, video=tmp_path / "all.mp4", record_episodes=None)
    assert "imageio-ffmpeg" in res["video"]
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "all.mp4"))[0] == 200
    assert main([str(run_dir), "--episodes", "2", "--video", str(tmp_path / "one.mp4")]) == 0
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "one.mp4"))[0] == 100
    assert "episode" in capsys.readouterr().err  # tqdm writes to stderr
    for bad in (["--record-episodes", "2"], ["--video", str(tmp_path / "x.gif"), "--record-episodes", "0"],
                ["--video", str(tmp_path / "x.gif"), "--record-episodes", "some"]):
        with pytest.raises(SystemExit):
            main([str(run_dir), *bad])
    assert not (tmp_path / "x.gif").exists()


def test_evaluate_and_act_both_sample_by_default_and_say_so(run_dir, capsys):
    """One default for both: actions sampled from the policy (as in training); --deterministic / deterministic=True
    take the mean. act's samples come from the agent's own generator, seeded by load_agent: reproducible."""
    import gymnasium as gym

    import sgpo_diff

    assert main([str(run_dir), "--episodes", "1"]) == 0
    assert "actions sampled from the policy" in capsys.readouterr().out
    assert main([str(run_dir), "--episodes", "1", "--deterministic"]) == 0
    assert "the policy's mean (--deterministic)" in capsys.readouterr().out
    first, again = sgpo_diff.load_agent(run_dir), sgpo_diff.load_agent(run_dir)
    obs, info = gym.make(first.cfg.env, **first.cfg.env_kwargs).reset(seed=0)
    a1, a2 = first.act(obs, info), first.act(obs, info)
    assert not np.allclose(a1, a2)  # sampled: two calls, two draws
    np.testing.assert_array_equal(again.act(obs, info), a1)  # the same seed, the same draws
    np.testing.assert_array_equal(first.act(obs, info, deterministic=True), again.act(obs, info, deterministic=True))


def test_missing_run_dir_is_a_clear_error(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 2
    assert "no config.yaml" in capsys.readouterr().err


def test_several_runs_append_csv_rows(run_dir, tmp_path, capsys):
    import csv

    out = tmp_path / "eval.csv"
    assert main([str(run_dir), str(run_dir), "--episodes", "2", "--deterministic", "--csv", str(out)]) == 0
    assert main([str(run_dir), "--episodes", "2", "--deterministic", "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 3 and rows[0]["run_dir"] == str(run_dir) and rows[0]["safeguard"] == "False"
    ref = evaluate(run_dir, episodes=2, deterministic=True)
    assert float(rows[2]["return_mean"]) == pytest.approx(ref["return_mean"])
    assert capsys.readouterr().out.count("episodes (the policy's mean (--deterministic)") == 3


def test_safeguard_options_on_a_run_without_safeguard_are_an_error(run_dir, capsys):
    assert main([str(run_dir), "--episodes", "1", "--lookahead", "oracle"]) == 2
    assert "ppo run without one" in capsys.readouterr().err
    assert main([str(run_dir), "--episodes", "1", "--feasibility", "box"]) == 2


def test_a_renderer_that_fails_is_one_line_and_closes_the_env():
    """--video on an env whose render() raises (e.g. no OpenGL back end): a ConfigError naming the env."""
    from sgpo_diff.config import ConfigError
    from sgpo_diff.evaluate import _render

    class Broken:
        closed = False

        def render(self):
            raise RuntimeError("no display\nsecond line")

        def close(self):
            self.closed = True

    env = Broken()
    with pytest.raises(ConfigError, match="--video: my:Env-v0 cannot render: RuntimeError: no display") as e:
        _render(env, "my:Env-v0")
    assert env.closed and "\n" not in str(e.value)
