"""Look-ahead cost networks (eq. 7) and their L1 fit (eq. 12)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sgpo_diff.lookahead import LookaheadNet, fit_lookahead, lookahead_loss, lookahead_targets


def reference_targets(c_step, c_next, terminated, truncated, horizons):
    """Plain loop: walk the window transition by transition."""
    T, N = c_step.shape
    targets, valid = np.zeros((T, N, len(horizons))), np.zeros((T, N, len(horizons)), dtype=bool)
    for n in range(N):
        for t in range(T):
            for k, i in enumerate(horizons):
                for j in range(i):
                    if t + j >= T:
                        break  # past the batch: unknown
                    if j == i - 1:
                        targets[t, n, k], valid[t, n, k] = c_next[t + j, n] - c_step[t, n], True
                        break
                    if terminated[t + j, n]:  # absorbing terminal state
                        targets[t, n, k], valid[t, n, k] = c_next[t + j, n] - c_step[t, n], True
                        break
                    if truncated[t + j, n]:
                        break
    return targets, valid


def test_targets_match_reference_loop_with_episode_ends():
    rng = np.random.default_rng(0)
    T, N, horizons = 40, 3, (1, 2, 6, 11)
    c_step = rng.normal(size=(T, N))
    c_next = np.roll(c_step, -1, axis=0) + 0.01 * rng.normal(size=(T, N))
    terminated = rng.random((T, N)) < 0.05
    truncated = (rng.random((T, N)) < 0.05) & ~terminated
    got = lookahead_targets(c_step, c_next, terminated, truncated, horizons)
    ref = reference_targets(c_step, c_next, terminated, truncated, horizons)
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_allclose(got[0], ref[0])
    assert got[1].any() and not got[1].all()


def test_targets_hand_built():
    c_step = np.array([[0.0], [1.0], [2.0], [3.0]])
    c_next = np.array([[1.0], [2.0], [3.0], [4.0]])
    no = np.zeros((4, 1), dtype=bool)
    targets, valid = lookahead_targets(c_step, c_next, no, no, (1, 2))
    np.testing.assert_allclose(targets[:, 0, 0], [1, 1, 1, 1])
    np.testing.assert_allclose(targets[:3, 0, 1], [2, 2, 2])
    assert valid[:, 0, 1].tolist() == [True, True, True, False]  # the last window runs past the batch
    term = no.copy()
    term[1] = True  # episode terminates on step 1 (reaching c_step 2.0): absorbing
    targets, valid = lookahead_targets(c_step, c_next, term, no, (2,))
    assert valid[:, 0, 0].tolist() == [True, True, True, False]
    np.testing.assert_allclose(targets[:2, 0, 0], [2.0, 1.0])
    trunc = no.copy()
    trunc[1] = True  # truncated on step 1: s_2 = c_next[1] was observed, nothing after it
    targets, valid = lookahead_targets(c_step, c_next, no, trunc, (2, 3))
    assert valid[:, 0, 0].tolist() == [True, False, True, False]
    assert valid[:, 0, 1].tolist() == [False, False, False, False]
    with pytest.raises(ValueError, match="terminated has shape"):
        lookahead_targets(c_step, c_next, np.zeros((3, 1), bool), no, (1,))


def test_untrained_networks_output_zero():
    net = LookaheadNet(5, 2, horizons=(1, 6))
    g, b = net(torch.randn(7, 5))
    assert g.shape == (7, 2, 2) and b.shape == (7, 2)
    assert torch.equal(g, torch.zeros_like(g)) and torch.equal(b, torch.zeros_like(b))
    with pytest.raises(ValueError, match=r"obs has shape \(7, 4\); expected \(B, 5\)"):
        net(torch.randn(7, 4))
    with pytest.raises(ValueError, match="horizons must be increasing"):
        LookaheadNet(5, 2, horizons=(6, 1))


def test_fits_known_linear_cost_model():
    """Synthetic data with a known g_i(s), b_i(s): the fit recovers the predictions and the gradients g_i."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n_obs, m, horizons, n = 4, 2, (1, 6, 11), 6000
    W = rng.normal(size=(len(horizons), m, n_obs)) * 0.5  # g_i(s) = W_i s + w0_i
    w0 = rng.normal(size=(len(horizons), m))
    v = rng.normal(size=(len(horizons), n_obs)) * 0.3  # b_i(s) = tanh(v_i . s)
    obs = rng.normal(size=(n, n_obs))
    act = rng.uniform(-1, 1, size=(n, m))
    g_true = np.einsum("kmo,bo->bkm", W, obs) + w0
    b_true = np.tanh(obs @ v.T)
    y = np.einsum("bkm,bm->bk", g_true, act) + b_true
    t = lambda x: torch.tensor(x, dtype=torch.float32)
    net = LookaheadNet(n_obs, m, horizons, hidden=(64, 64))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    stats = fit_lookahead(net, opt, t(obs), t(act), t(y), torch.ones(n, 3, dtype=torch.bool), iters=1500,
                          batch_size=512, generator=torch.Generator().manual_seed(0))
    scale = np.abs(y).mean(0)
    assert (stats["l1_before"] > 0.8 * scale).all()  # zero init predicts 0
    assert (stats["l1_after"] < 0.1 * scale).all(), (stats, scale)
    test_obs = rng.normal(size=(500, n_obs))
    g, b = net(t(test_obs))
    g_ref = np.einsum("kmo,bo->bkm", W, test_obs) + w0
    err = np.abs(g.detach().numpy() - g_ref).mean() / np.abs(g_ref).mean()
    assert err < 0.15, err


def test_loss_ignores_invalid_windows():
    net = LookaheadNet(3, 2, horizons=(1, 6))
    obs, act = torch.randn(10, 3), torch.randn(10, 2)
    targets = torch.randn(10, 2)
    valid = torch.ones(10, 2)
    valid[:, 1] = 0
    targets_bad = targets.clone()
    targets_bad[:, 1] = 1e6
    loss, per = lookahead_loss(net, obs, act, targets_bad, valid)
    assert per[1] == 0 and torch.isclose(loss, targets[:, 0].abs().mean())


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_numpy_forward_matches_torch(activation):
    torch.manual_seed(0)
    net = LookaheadNet(6, 3, horizons=(1, 4, 9), hidden=(16, 8), activation=activation)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    obs = torch.randn(11, 6)
    g, b = net(obs)
    gn, bn = net.forward_numpy(obs.numpy())
    np.testing.assert_allclose(gn, g.detach().numpy(), atol=1e-5)
    np.testing.assert_allclose(bn, b.detach().numpy(), atol=1e-5)


def test_each_horizon_is_its_own_network_with_the_chosen_activation():
    """Horizon k's outputs follow a hand-written MLP with horizon k's parameters (relu or tanh); bad names fail."""
    torch.manual_seed(1)
    for activation, f in (("relu", torch.relu), ("tanh", torch.tanh)):
        net = LookaheadNet(5, 2, horizons=(1, 6), hidden=(7,), activation=activation)
        with torch.no_grad():
            for p in net.parameters():
                p.normal_(0.0, 0.5)
        obs = torch.randn(4, 5)
        g, b = net(obs)
        for k in range(2):
            hid = f(obs @ net.hidden[0].weight[k] + net.hidden[0].bias[k])
            out = hid @ net.out.weight[k] + net.out.bias[k]
            torch.testing.assert_close(g[:, k], out[:, :2])
            torch.testing.assert_close(b[:, k], out[:, 2])
    with pytest.raises(ValueError, match="unknown activation 'gelu'"):
        LookaheadNet(5, 2, activation="gelu")


@pytest.mark.parametrize("hold", [1, 3, 30])
def test_held_actions_average_the_window_within_the_episode(hold):
    """held_actions against a plain loop: the mean of a_t .. a_{t+j-1}, j = min(i, hold), stopping after the step
    that ends the episode (termination or truncation) and at the batch end."""
    from sgpo_diff.lookahead import held_actions

    rng = np.random.default_rng(0)
    T, N, horizons = 40, 3, (1, 6, 11)
    act = rng.normal(size=(T, N, 2))
    term, trunc = rng.random((T, N)) < 0.05, rng.random((T, N)) < 0.05
    out = held_actions(act, term, trunc, horizons, hold)
    for t in range(T):
        for n in range(N):
            for k, i in enumerate(horizons):
                steps = []
                for j in range(min(i, hold)):
                    if t + j >= T:
                        break
                    steps.append(act[t + j, n])
                    if term[t + j, n] or trunc[t + j, n]:
                        break
                np.testing.assert_allclose(out[t, n, k], np.mean(steps, axis=0), rtol=1e-12)
    if hold == 1:
        np.testing.assert_array_equal(out, np.repeat(act[:, :, None], 3, axis=2))
