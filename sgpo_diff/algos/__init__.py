"""Policy update rules, one per file: ``update(batch) -> stats``; critics are fitted by the training loop.

    ppo      clipped surrogate (Schulman et al. 2017)
    ppo-lag  PPO on the Lagrangian r - lambda c, lambda by projected gradient ascent on J_C - D
    trpo     natural gradient step in a KL trust region with a line search
    cpo      constrained policy optimisation (Achiam et al. 2017): eq. 11 without the guide loss
"""

from __future__ import annotations

from sgpo_diff.algos.cpo import CPO
from sgpo_diff.algos.ppo import PPO
from sgpo_diff.algos.ppo_lag import PPOLag
from sgpo_diff.algos.trpo import TRPO

ALGOS = {"cpo": CPO, "trpo": TRPO, "ppo": PPO, "ppo-lag": PPOLag}

__all__ = ["ALGOS", "CPO", "PPO", "PPOLag", "TRPO"]
