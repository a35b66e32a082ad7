"""PPO: maximise E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)], rho = pi(a|s) / pi_k(a|s), by minibatch Adam."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from sgpo_diff.algos.protocol import NoExtras
from sgpo_diff.buffer import Batch
from sgpo_diff.nn import GaussianPolicy, gaussian_kl

if TYPE_CHECKING:
    from sgpo_diff.config import TrainConfig


def clipped_surrogate(policy: GaussianPolicy, obs: torch.Tensor, act: torch.Tensor, logp_old: torch.Tensor,
                      adv: torch.Tensor, clip: float) -> torch.Tensor:
    """The PPO objective (to maximise) on a minibatch."""
    ratio = (policy.log_prob(obs, act) - logp_old).exp()
    return torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()


def ppo_epochs(policy: GaussianPolicy, opt: torch.optim.Optimizer, batch: Batch, adv: torch.Tensor, cfg: TrainConfig,
               generator: torch.Generator) -> dict[str, float]:
    """``cfg.ppo_epochs`` passes of minibatch ascent on the clipped surrogate (+ entropy bonus); stops early when the
    mean KL to pi_k exceeds ``cfg.target_kl`` (if > 0). Returns KL and entropy after the update."""
    with torch.no_grad():
        mu_old, ls_old = policy(batch.obs)
    n = batch.obs.shape[0]
    mb = max(1, n // cfg.ppo_minibatches)
    for _ in range(cfg.ppo_epochs):
        perm = torch.randperm(n, generator=generator)
        for start in range(0, n - mb + 1, mb):
            idx = perm[start : start + mb]
            obj = clipped_surrogate(policy, batch.obs[idx], batch.act[idx], batch.logp[idx], adv[idx], cfg.clip_ratio)
            loss = -(obj + cfg.entropy_coef * policy.entropy())
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
            opt.step()
        with torch.no_grad():
            kl = float(gaussian_kl(mu_old, ls_old, *policy(batch.obs)).mean())
        if cfg.target_kl > 0 and kl > cfg.target_kl:
            break
    return {"kl": kl, "entropy": float(policy.entropy().detach())}


class PPO(NoExtras):
    """Plain PPO on the reward (costs are logged, not used)."""

    def __init__(self, policy: GaussianPolicy, cfg: TrainConfig, generator: torch.Generator, action_space=None):
        self.policy, self.cfg, self.gen = policy, cfg, generator
        self.opt = torch.optim.Adam(policy.parameters(), lr=cfg.pi_lr)

    def update(self, batch: Batch) -> dict[str, float]:
        return ppo_epochs(self.policy, self.opt, batch, batch.adv, self.cfg, self.gen)

    def state_dict(self) -> dict:
        return {"opt": self.opt.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state["opt"])
