"""The adaptive safeguard margin (sg_margin_lr > 0, beyond the paper): rows tightened by mu_i, mu adapted by dual
ascent on the predicted breach rate, saved and restored with the run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgpo_diff import config as cfgmod
from sgpo_diff.algos.sgpo import adapt_margin, predicted_breach
from sgpo_diff.correction import LookaheadSafeguard
from sgpo_diff.lookahead import LookaheadNet
from sgpo_diff.safeguard import project, safeguard_rows


def _net(seed: int = 0, horizons=(1, 6, 11)) -> LookaheadNet:
    torch.manual_seed(seed)
    net = LookaheadNet(5, 2, horizons, (16,))
    with torch.no_grad():  # a non-zero output layer, so g and b vary with the state
        net.out.weight.normal_(0.0, 0.3)
        net.out.bias.normal_(0.0, 0.1)
    return net


def test_margin_tightens_each_row_by_its_own_mu():
    """SG with margin mu equals project() on the rows of eq. 8 with h_i - mu_i (an independent construction of the
    same problem), and a uniform margin equals the plain safeguard with d_step - mu."""
    net, rng = _net(), np.random.default_rng(1)
    obs, a, c = torch.randn(64, 5), rng.uniform(-1.5, 1.5, (64, 2)), rng.uniform(-0.3, 0.1, 64)
    low, high = -np.ones(2), np.ones(2)
    mu = np.array([0.0, 0.05, 0.2])
    rec = LookaheadSafeguard(net, -0.1, low, high, margin=mu)(obs, a.copy(), c)
    g, b = net.forward_numpy(obs.numpy())
    G, h = safeguard_rows(g.astype(np.float64), b, c, -0.1)
    ref = project(a.copy(), G, h - mu)
    np.testing.assert_array_equal(rec.a_star, ref.action)
    np.testing.assert_array_equal(rec.kept, ref.num_kept)
    assert (rec.a_star != LookaheadSafeguard(net, -0.1, low, high)(obs, a.copy(), c).a_star).any()
    uniform = LookaheadSafeguard(net, -0.1, low, high, margin=np.full(3, 0.07))(obs, a.copy(), c)
    shifted = LookaheadSafeguard(net, -0.17, low, high)(obs, a.copy(), c)
    np.testing.assert_allclose(uniform.a_star, shifted.a_star, rtol=0, atol=1e-12)
    # the torch rows (guide_grad: through) carry the same margin
    G_t, h_t = LookaheadSafeguard(net, -0.1, low, high, margin=mu).rows(obs, c)
    np.testing.assert_allclose(h_t.numpy(), h - mu, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("margin", [np.zeros(2), np.array([0.1, -0.01]), np.array([np.nan, 0.0, 0.0]), [0.1, 0.2]])
def test_a_margin_must_be_one_finite_non_negative_number_per_horizon(margin):
    with pytest.raises(ValueError, match="margin must be 3 finite numbers >= 0"):
        LookaheadSafeguard(_net(), -0.1, -np.ones(2), np.ones(2), margin=margin)


def test_adapt_margin_is_projected_dual_ascent():
    mu = adapt_margin(np.array([0.0, 0.1, 0.45]), np.array([0.0, 0.03, 0.5]), lr=2.0, target=0.01, upper=0.5)
    np.testing.assert_allclose(mu, [0.0, 0.14, 0.5])  # clipped at 0 below and at the upper bound above
    assert adapt_margin(np.array([0.2]), np.array([0.01]), 5.0, 0.01, 1.0).tolist() == [0.2]  # at the target: still


def test_predicted_breach_counts_executed_actions_predicted_past_d_step():
    net, gen = _net(2), torch.Generator().manual_seed(3)
    obs, act = torch.randn(200, 5, generator=gen), torch.rand(200, 2, generator=gen) * 2 - 1
    c = torch.rand(200, generator=gen) * 0.4 - 0.3
    breach = predicted_breach(net, obs, act, c, -0.1)
    with torch.no_grad():
        g, b = net(obs)
    for k in range(3):
        pred = [float(g[t, k] @ act[t] + b[t, k] + c[t]) for t in range(200)]
        assert breach[k] == pytest.approx(np.mean(np.array(pred) > -0.1))
    assert 0 < breach.min() and breach.max() < 1  # the case is not degenerate


def test_margin_keys_are_checked():
    for sets, key in (({"sg_margin_lr": -1.0}, "sg_margin_lr"), ({"sg_margin_target": 1.0}, "sg_margin_target"),
                      ({"sg_margin_max": -0.1}, "sg_margin_max")):
        with pytest.raises(cfgmod.ConfigError, match=key):
            cfgmod.resolve("sgpo", sets=sets)


def test_training_adapts_saves_and_resumes_the_margin(tmp_path):
    """Two epochs with the adaptive margin: the breach and margin columns are logged, the margin follows the dual
    ascent of the logged breaches, the checkpoint holds it, --resume and load_agent restore it, and a config
    without the margin refuses the checkpoint (and the other way round)."""
    from sgpo_diff import checkpoint as ckptmod
    from sgpo_diff.agent import load_agent
    from sgpo_diff.notebook.viz import read_progress
    from sgpo_diff.train import main

    sets = {"num_envs": 2, "steps_per_epoch": 600, "total_steps": 1200, "tensorboard": False, "progress_bar": False,
            "logdir": str(tmp_path), "run_name": "m", "lookahead_iters": 50, "env_kwargs": {"max_episode_steps": 300},
            "sg_margin_lr": 0.5, "sg_margin_target": 0.0, "sg_margin_max": 5.0, "d_step": -0.6}  # d_step: breaches in a short run
    assert main([x for k, v in sets.items() for x in ("--set", f"{k}={v}")]) == 0
    run = tmp_path / "m"
    rows = read_progress(run)
    H = tuple(cfgmod.resolve("sgpo").horizons)  # the default env's M
    breach = np.stack([rows[f"sg_breach_{i}"] for i in H], axis=1)
    margin = np.stack([rows[f"sg_margin_{i}"] for i in H], axis=1)
    expect = np.zeros(len(H))
    for q in breach:
        expect = adapt_margin(expect, q, 0.5, 0.0, 5.0)
    np.testing.assert_allclose(margin[-1], expect, rtol=1e-12, atol=1e-15)
    assert margin[-1].max() > 0 and (margin[-1] < 5.0).all()  # some breaches, not all clipped at the bound
    state = ckptmod.load(run / "checkpoints" / "last.pt")
    np.testing.assert_allclose(np.asarray(state["algo"]["sg_margin"]), margin[-1])
    agent = load_agent(run)
    np.testing.assert_allclose(agent.corrector.margin, margin[-1])
    assert main(["--resume", str(run), "--total-steps", "1800"]) == 0
    assert list(read_progress(run)["epoch"]) == [1, 2, 3]

    import gymnasium as gym

    from sgpo_diff.algos.sgpo import SGPO
    from sgpo_diff.nn import GaussianPolicy

    plain = SGPO(GaussianPolicy(24, 2), cfgmod.resolve("sgpo"), torch.Generator().manual_seed(0),
                 gym.spaces.Box(-1.0, 1.0, (2,)))
    with pytest.raises(ValueError, match="adaptive safeguard margin does not match"):
        plain.load_state_dict(state["algo"])
    assert "sg_margin_1" not in plain.columns and "sg_margin" not in plain.state_dict()


def test_safeguard_options_and_inputs_are_checked_at_construction():
    net = _net()
    low, high = -np.ones(2), np.ones(2)
    for kwargs, message in (({"method": "bogus"}, "unknown method 'bogus'"), ({"d_step": float("nan")}, "d_step must"),
                            ({"low": np.ones(2), "high": -np.ones(2)}, "low <= high")):
        args = {"model": net, "d_step": -0.1, "low": low, "high": high, **kwargs}
        with pytest.raises(ValueError, match=message):
            LookaheadSafeguard(**args)
        with pytest.raises(ValueError, match=message):
            LookaheadSafeguard(net, -0.1, low, high).replace(**kwargs)
    for name in ("G", "h", "low", "high"):  # complex values are refused, not cut to their real part
        args = {"a": np.zeros((1, 2)), "G": np.ones((1, 1, 2)), "h": np.ones((1, 1)), "low": low, "high": high}
        args[name] = args[name] * (1 + 1j)
        with pytest.raises(TypeError, match=f"{name} is complex"):
            project(args["a"], args["G"], args["h"], args["low"], args["high"])
        with pytest.raises(TypeError, match=f"{name} is complex"):
            project(torch.zeros(1, 2), *(torch.as_tensor(args[k]) for k in ("G", "h", "low", "high")))
