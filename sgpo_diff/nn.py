"""Networks: Gaussian MLP policy with state-independent log-std, value networks, running observation normaliser.

pi(a|s) = N(mu_phi(s), diag(exp(2 log_std))), log_std a free parameter (not a function of s).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def mlp(sizes: list[int], activation: type[nn.Module] = nn.Tanh, out_gain: float = 1.0) -> nn.Sequential:
    """Linear layers with ``activation`` between them; orthogonal init (gain sqrt 2, last layer ``out_gain``)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=out_gain if last else math.sqrt(2.0))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(activation())
    return nn.Sequential(*layers)


class GaussianPolicy(nn.Module):
    """pi(a|s) = N(mu(s), diag(sigma^2)) with sigma = exp(log_std) independent of s."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (64, 64), log_std_init: float = -0.5):
        super().__init__()
        self.mu = mlp([obs_dim, *hidden, act_dim], out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std (broadcast to the batch)."""
        mu = self.mu(obs)
        return mu, self.log_std.expand_as(mu)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log pi(a|s), summed over action dimensions."""
        mu, log_std = self(obs)
        return gaussian_log_prob(mu, log_std, act)

    def entropy(self) -> torch.Tensor:
        """H(pi(.|s)) = sum_j (log_std_j + 0.5 log(2 pi e)); the same for every s."""
        return (self.log_std + 0.5 * math.log(2 * math.pi * math.e)).sum()

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """a = mu(s) + sigma * eps with eps ~ N(0, I) drawn from ``generator`` (reproducible)."""
        mu, log_std = self(obs)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        return mu + log_std.exp() * eps


def numpy_mlp(seq: nn.Sequential):
    """A float32 numpy copy of a Linear/Tanh ``mlp`` for fast small-batch forward passes in rollouts (a snapshot:
    rebuild it after the parameters change)."""
    layers = []
    for m in seq:
        if isinstance(m, nn.Linear):
            layers.append((m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy()))
        elif not isinstance(m, nn.Tanh):
            raise TypeError(f"numpy_mlp supports Linear and Tanh layers, got {type(m).__name__}")

    def forward(x: np.ndarray) -> np.ndarray:
        for i, (w, b) in enumerate(layers):
            x = x @ w + b
            if i < len(layers) - 1:
                x = np.tanh(x)
        return x

    return forward


def gaussian_log_prob(mu: torch.Tensor, log_std: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    z = (act - mu) / log_std.exp()
    return (-0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_kl(mu0: torch.Tensor, log_std0: torch.Tensor, mu1: torch.Tensor, log_std1: torch.Tensor) -> torch.Tensor:
    """KL(N0 || N1) per state for diagonal Gaussians, summed over action dimensions."""
    var0, var1 = (2 * log_std0).exp(), (2 * log_std1).exp()
    kl = log_std1 - log_std0 + (var0 + (mu0 - mu1).pow(2)) / (2 * var1) - 0.5
    return kl.sum(-1)


class ValueNet(nn.Module):
    """V(s): an MLP with a scalar output (used for the reward value V and the cost value V_C)."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (64, 64)):
        super().__init__()
        self.net = mlp([obs_dim, *hidden, 1], out_gain=1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class ObsNormalizer(nn.Module):
    """Running mean/variance normaliser (parallel Welford); its statistics are buffers, so they are saved with the model.

    normalise(x) = clip((x - mean) / sqrt(var + 1e-8), -clip, clip).
    """

    def __init__(self, dim: int, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: np.ndarray) -> None:
        """Merge the batch ``x`` (..., dim) into the running statistics (numpy views on the float64 buffers)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.mean.numel())
        mean, var, count = self.mean.numpy(), self.var.numpy(), float(self.count)
        b_mean, b_var, b_n = x.mean(0), x.var(0), x.shape[0]
        delta, tot = b_mean - mean, count + b_n
        m2 = var * count + b_var * b_n + delta**2 * count * b_n / tot
        mean += delta * b_n / tot
        var[:] = m2 / tot
        self.count.fill_(tot)

    @torch.no_grad()
    def normalize(self, x: np.ndarray) -> torch.Tensor:
        """Normalised float32 tensor of ``x`` (numpy, any leading shape)."""
        z = (np.asarray(x, dtype=np.float64) - self.mean.numpy()) / np.sqrt(self.var.numpy() + 1e-8)
        return torch.from_numpy(np.clip(z, -self.clip, self.clip).astype(np.float32))


def fit_critic(
    net: ValueNet,
    opt: torch.optim.Optimizer,
    obs: torch.Tensor,
    target: torch.Tensor,
    epochs: int,
    minibatches: int,
    generator: torch.Generator,
) -> float:
    """Minimise the mean squared error 0.5 (V(s) - target)^2 by minibatch Adam; returns the final full-batch loss."""
    n = obs.shape[0]
    mb = max(1, n // minibatches)
    for _ in range(epochs):
        perm = torch.randperm(n, generator=generator)
        for start in range(0, n - mb + 1, mb):
            idx = perm[start : start + mb]
            loss = 0.5 * (net(obs[idx]) - target[idx]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        return float(0.5 * (net(obs) - target).pow(2).mean())
