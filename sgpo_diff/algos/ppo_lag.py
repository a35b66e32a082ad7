"""PPO-Lagrangian: PPO on the advantage (A - lambda A_C) / (1 + lambda) of the Lagrangian of problem (2);
lambda <- max(0, lambda + lr_lambda (J_C - D)) once per epoch, before the policy update."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from sgpo_diff.algos.ppo import ppo_epochs
from sgpo_diff.algos.protocol import NoExtras
from sgpo_diff.buffer import Batch
from sgpo_diff.nn import GaussianPolicy

if TYPE_CHECKING:
    from sgpo_diff.config import TrainConfig


class PPOLag(NoExtras):
    columns = ("lagrange",)  # the multiplier after the update

    def __init__(self, policy: GaussianPolicy, cfg: TrainConfig, generator: torch.Generator, action_space=None):
        self.policy, self.cfg, self.gen = policy, cfg, generator
        self.opt = torch.optim.Adam(policy.parameters(), lr=cfg.pi_lr)
        self.lagrange = float(cfg.lambda_init)

    def update(self, batch: Batch) -> dict[str, float]:
        self.lagrange = max(0.0, self.lagrange + self.cfg.lambda_lr * (batch.jc - batch.cost_limit))
        adv = (batch.adv - self.lagrange * batch.cost_adv) / (1.0 + self.lagrange)
        stats = ppo_epochs(self.policy, self.opt, batch, adv, self.cfg, self.gen)
        return {**stats, "lagrange": self.lagrange}

    def state_dict(self) -> dict:
        return {"opt": self.opt.state_dict(), "lagrange": self.lagrange}

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state["opt"])
        self.lagrange = float(state["lagrange"])
