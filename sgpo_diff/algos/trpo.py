"""TRPO: x = sqrt(2 delta / q) H^-1 g (H^-1 g by conjugate gradient on Fisher-vector products), then a bounded
backtracking line search that keeps the first step with mean KL <= delta and an improved surrogate."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from sgpo_diff.algos.protocol import NoExtras
from sgpo_diff.algos.trust_region import (
    conjugate_gradient,
    fisher_vector_product,
    flat_grad,
    flat_params,
    line_search,
)
from sgpo_diff.buffer import Batch
from sgpo_diff.nn import GaussianPolicy, gaussian_kl

if TYPE_CHECKING:
    from sgpo_diff.config import TrainConfig


class TRPO(NoExtras):
    columns = ("backtracks",)  # line-search steps taken (-1: no step)

    def __init__(self, policy: GaussianPolicy, cfg: TrainConfig, generator: torch.Generator, action_space=None):
        self.policy, self.cfg = policy, cfg

    def update(self, batch: Batch) -> dict[str, float]:
        pol, cfg = self.policy, self.cfg
        with torch.no_grad():
            mu_old, ls_old = pol(batch.obs)

        def kl() -> torch.Tensor:
            return gaussian_kl(mu_old, ls_old, *pol(batch.obs)).mean()

        def surrogate() -> torch.Tensor:  # E[rho A], rho = pi / pi_k
            return ((pol.log_prob(batch.obs, batch.act) - batch.logp).exp() * batch.adv).mean()

        surr_old = surrogate()
        g = flat_grad(surr_old, pol)
        Hinv_g = conjugate_gradient(fisher_vector_product(kl, pol, cfg.damping), g, cfg.cg_iters)
        q = float(g @ Hinv_g)
        if not q > 0:
            return {"kl": 0.0, "entropy": float(pol.entropy().detach()), "backtracks": -1}
        step = math.sqrt(2 * cfg.delta / q) * Hinv_g
        surr_old = float(surr_old.detach())

        def accept() -> tuple[bool, dict]:
            with torch.no_grad():
                k, s = float(kl()), float(surrogate())
            return k <= cfg.delta and s > surr_old, {"kl": k}

        j, st = line_search(pol, flat_params(pol), step, accept, cfg.backtrack_coef, cfg.max_backtracks)
        return {"kl": st["kl"] if j >= 0 else 0.0, "entropy": float(pol.entropy().detach()), "backtracks": j}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
