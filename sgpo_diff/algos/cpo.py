"""CPO (Achiam et al. 2017), the policy update of eq. 11 without the guide loss (SGPO adds that):

    max_x g^T x  s.t.  c + b^T x <= 0,  0.5 x^T H x <= delta,
    g = grad E[rho A],  b = grad E[rho A_C] / (1 - gamma),  c = J_C(pi_k) - D,  H = Fisher (KL Hessian),

solved by ``sgpo_diff.algos.cpo_dual.cpo_step`` from q, r, s (H^-1 g, H^-1 b by conjugate gradient), then a bounded
backtracking line search that accepts theta_k + coef^j x only if
    mean KL(pi_k || pi) <= delta,
    cost surrogate change  E[rho A_C] / (1 - gamma) - 0  <= max(-c, 0),
    and, when pi_k is feasible (c <= 0, not recovering), the reward surrogate does not decrease;
otherwise the policy is left unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from sgpo_diff.algos.cpo_dual import CASE_CODE, cpo_step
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


class CPO(NoExtras):
    columns = ("cpo_case", "backtracks")  # cpo_dual.CASE_CODE of the step; line-search steps (-1: none)

    def __init__(self, policy: GaussianPolicy, cfg: TrainConfig, generator: torch.Generator, action_space=None):
        self.policy, self.cfg = policy, cfg

    def update(self, batch: Batch, extra_objective: Callable[[], torch.Tensor] | None = None) -> dict[str, float]:
        """One CPO step. ``extra_objective()`` (a differentiable scalar of the current policy, e.g. SGPO's
        -eta * L_guide, eq. 11) is added to the reward surrogate in the linearised objective and the line search."""
        pol, cfg = self.policy, self.cfg
        extra = extra_objective or (lambda: torch.zeros(()))
        with torch.no_grad():
            mu_old, ls_old = pol(batch.obs)

        def kl() -> torch.Tensor:
            return gaussian_kl(mu_old, ls_old, *pol(batch.obs)).mean()

        def surrogates() -> tuple[torch.Tensor, torch.Tensor]:
            ratio = (pol.log_prob(batch.obs, batch.act) - batch.logp).exp()
            return (ratio * batch.adv).mean(), (ratio * batch.cost_adv).mean() / (1.0 - batch.gamma)

        rew_surr, cost_surr = surrogates()
        extra_old = extra()
        g = flat_grad(rew_surr + extra_old, pol, retain_graph=True)
        b = flat_grad(cost_surr, pol)
        fvp = fisher_vector_product(kl, pol, cfg.damping)
        Hinv_g = conjugate_gradient(fvp, g, cfg.cg_iters)
        Hinv_b = conjugate_gradient(fvp, b, cfg.cg_iters)
        q, r, s = float(g @ Hinv_g), float(g @ Hinv_b), float(b @ Hinv_b)
        c = batch.jc - batch.cost_limit
        step = cpo_step(q, r, s, c, cfg.delta, method=cfg.cpo_dual)
        x = step.alpha * Hinv_g + step.beta * Hinv_b
        rew_old, cost_old = float(rew_surr.detach() + extra_old.detach()), float(cost_surr.detach())
        need_improvement = c <= 0 and step.case != "recovery"

        def accept() -> tuple[bool, dict]:
            with torch.no_grad():
                k = float(kl())
                rs, cs = (float(v) for v in surrogates())
                rs += float(extra())
            ok = k <= cfg.delta and cs - cost_old <= max(-c, 0.0) and (rs >= rew_old or not need_improvement)
            return ok, {"kl": k}

        j, st = line_search(pol, flat_params(pol), x, accept, cfg.backtrack_coef, cfg.max_backtracks)
        return {"kl": st["kl"] if j >= 0 else 0.0, "entropy": float(pol.entropy().detach()), "backtracks": j,
                "cpo_case": CASE_CODE[step.case], "cpo_c": c, "cpo_lam": step.lam, "cpo_nu": step.nu}

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
