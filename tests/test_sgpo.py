"""SGPO: the safeguard in the loop (Algorithm 2) and the guide loss (eq. 10), detach and through."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sgpo_diff.algos.sgpo import LookaheadSafeguard, guide_loss
from sgpo_diff.lookahead import LookaheadNet


class ConstantPolicy(torch.nn.Module):
    """pi(a|s) = N(mu, diag(sigma^2)) with state-independent parameters mu, log_std (a hand-built case)."""

    def __init__(self, mu, log_std):
        super().__init__()
        self.mu = torch.nn.Parameter(torch.tensor(mu, dtype=torch.float64))
        self.log_std = torch.nn.Parameter(torch.tensor(log_std, dtype=torch.float64))

    def forward(self, obs):
        return self.mu.expand(obs.shape[0], -1), self.log_std.expand(obs.shape[0], -1)


class FixedRows(torch.nn.Module):
    """Look-ahead 'networks' with constant g, b: one row n . a* <= d_step - c_step - b."""

    horizons = (1,)
    act_dim = 2

    def __init__(self, g, b):
        super().__init__()
        self.g, self.b = torch.tensor(np.asarray(g), dtype=torch.float64), torch.tensor(b, dtype=torch.float64)

    def forward(self, obs):
        B = obs.shape[0]
        return self.g.expand(B, 1, 2), self.b.expand(B, 1)


def test_through_gradient_equals_hand_computed_projection_jacobian():
    """One active row n . a <= h: a* = a - (n.a - h) n / |n|^2, Jacobian J = I - n n^T / |n|^2."""
    n = np.array([1.0, 2.0])
    sg = LookaheadSafeguard(FixedRows([n], [0.0]), d_step=-0.1, low=-np.ones(2) * 5, high=np.ones(2) * 5)
    obs, c_step = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([-0.5], dtype=torch.float64)
    h = -0.1 + 0.5 - 0.0  # d_step - c_step - b
    mu, log_std = np.array([0.8, 0.6]), np.array([-0.3, 0.2])
    eps = np.array([0.4, -0.1])
    sigma = np.exp(log_std)
    a = mu + sigma * eps
    assert n @ a > h  # the row is active
    pol = ConstantPolicy(mu, log_std)
    act = torch.tensor([a])
    loss = guide_loss(pol, obs, act, act_exec=None, mode="through", safeguard=sg, c_step=c_step,
                      mu_old=torch.tensor([mu]), log_std_old=torch.tensor([log_std]))
    loss.backward()
    # by hand: L = sum_j (a*_j - mu_j)^2 / (2 sigma_j^2) + log sigma_j + const, a* = P(mu + sigma eps)
    a_star = a - (n @ a - h) * n / (n @ n)
    J = np.eye(2) - np.outer(n, n) / (n @ n)
    z = (a_star - mu) / sigma**2
    d_mu = -z + J.T @ z  # direct term + through a* (d a_theta / d mu = I)
    d_log_std = 1.0 - (a_star - mu) ** 2 / sigma**2 + J.T @ z * sigma * eps  # d a_theta / d log_std = sigma eps
    np.testing.assert_allclose(pol.mu.grad.numpy(), d_mu, atol=1e-10)
    np.testing.assert_allclose(pol.log_std.grad.numpy(), d_log_std, atol=1e-10)
    expected = float(np.sum((a_star - mu) ** 2 / (2 * sigma**2) + log_std + 0.5 * math.log(2 * math.pi)))
    assert loss.item() == pytest.approx(expected, abs=1e-12)


def test_detach_gives_no_gradient_through_the_projection():
    n = np.array([1.0, 2.0])
    sg = LookaheadSafeguard(FixedRows([n], [0.0]), d_step=-0.1, low=-np.ones(2) * 5, high=np.ones(2) * 5)
    mu, log_std, eps = np.array([0.8, 0.6]), np.array([-0.3, 0.2]), np.array([0.4, -0.1])
    sigma = np.exp(log_std)
    a = mu + sigma * eps
    obs = torch.zeros(1, 3, dtype=torch.float64)
    a_star = sg(obs, a[None], np.array([-0.5]))[0]
    grads = {}
    for mode in ("detach", "through"):
        pol = ConstantPolicy(mu, log_std)
        guide_loss(pol, obs, torch.tensor([a]), torch.tensor([a_star]), mode=mode, safeguard=sg,
                   c_step=torch.tensor([-0.5], dtype=torch.float64), mu_old=torch.tensor([mu]),
                   log_std_old=torch.tensor([log_std])).backward()
        grads[mode] = pol.mu.grad.numpy().copy()
    np.testing.assert_allclose(grads["detach"], -(a_star - mu) / sigma**2, atol=1e-10)  # the direct term only
    assert np.abs(grads["through"] - grads["detach"]).max() > 1e-3
    with pytest.raises(ValueError, match="unknown guide_grad 'both'"):
        guide_loss(ConstantPolicy(mu, log_std), obs, torch.tensor([a]), torch.tensor([a_star]), mode="both")


def test_untrained_safeguard_changes_nothing():
    net = LookaheadNet(4, 2)
    sg = LookaheadSafeguard(net, d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    a = np.random.default_rng(0).uniform(-1, 1, size=(16, 2))
    c_step = np.linspace(-1.05, 0.45, 16)  # safe and unsafe states, none on the limit d_step
    np.testing.assert_allclose(sg(torch.randn(16, 4), a, c_step), a)
    stats = sg.pop_stats()
    assert stats["sg_intervention"] == 0.0 and stats["sg_correction"] == pytest.approx(0.0)
    assert stats["sg_kept_rows"] == pytest.approx(np.mean(np.where(c_step <= -0.1, 5, 0)))
