"""Policy update rules, one per file, each an ``UpdateRule`` (``protocol.py``: the loop's contract); critics are
fitted by the training loop.

    ppo      clipped surrogate (Schulman et al. 2017)
    ppo-lag  PPO on the Lagrangian r - lambda c, lambda by projected gradient ascent on J_C - D
    trpo     natural gradient step in a KL trust region with a line search
    cpo      constrained policy optimisation (Achiam et al. 2017): eq. 11 without the guide loss
    sgpo     the safeguard in the rollout + CPO with the guide loss (eq. 11), look-ahead networks (eq. 12)
    sl       the Safety Layer of Dalal et al.: SGPO with M = {1} and eta = 0 (configs/sl.yaml)
    rrl      Recovery RL (Thananjeyan et al. 2021): PPO task policy, safety critic Q_risk, recovery policy
"""

from __future__ import annotations

from sgpo_diff.algos.cpo import CPO
from sgpo_diff.algos.ppo import PPO
from sgpo_diff.algos.ppo_lag import PPOLag
from sgpo_diff.algos.protocol import UpdateRule
from sgpo_diff.algos.rrl import RRL
from sgpo_diff.algos.sgpo import SGPO
from sgpo_diff.algos.trpo import TRPO
from sgpo_diff.config import ALGO_NAMES

# the names are config.ALGO_NAMES (the one list of them), in its order
ALGOS = dict(zip(ALGO_NAMES, (SGPO, SGPO, CPO, TRPO, PPO, PPOLag, RRL), strict=True))

__all__ = ["ALGOS", "CPO", "PPO", "PPOLag", "RRL", "SGPO", "TRPO", "UpdateRule"]
