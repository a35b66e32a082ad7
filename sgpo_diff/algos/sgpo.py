"""SGPO (Algorithms 1-2): the safeguard in the rollout loop and the CPO update with the guide loss.

Rollout (Algorithm 2, lines 6-8): a ~ pi(.|s), then a* = SG(s, a) (Algorithm 1) with the rows of eq. 8,

    g_i(s)^T a* <= d_step - c_step(s) - b_i(s),    i in M, nearest horizon first,

solved for the whole batch of envs by ``safeguard.project(..., method="exact")``; the env executes a*.

Update (eq. 11): CPO on the modified CMDP (eq. 9; the ratios use the sampled a, whose log-probabilities the
buffer holds) with the guide loss of eq. 10 in the objective,

    max  E[rho A] - eta * L_guide,      L_guide = E[-log pi(a* | s)].

``guide_grad="detach"`` (default) is eq. 10 with a* a fixed target. ``guide_grad="through"`` recomputes
a* = SG(s, a_theta) inside the update with a_theta = mu_theta(s) + sigma_theta * eps and eps recovered from the
stored sample (eps = (a - mu_k(s)) / sigma_k), so the guide term's gradient also flows through the projection
(its Jacobian: the projection onto the active face) into theta.
"""

from __future__ import annotations

import numpy as np
import torch

from sgpo_diff.lookahead import LookaheadNet
from sgpo_diff.nn import GaussianPolicy, gaussian_log_prob
from sgpo_diff.safeguard import project, safeguard_rows


class LookaheadSafeguard:
    """a* = SG(s, a): the corrector the rollout calls each step (``ActionCorrector`` of ``sgpo_diff.rollout``).

    Keeps running statistics of its corrections for the epoch's log (``pop_stats``).
    """

    def __init__(self, net: LookaheadNet, d_step: float, low: np.ndarray, high: np.ndarray) -> None:
        self.net, self.d_step = net, float(d_step)
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self._reset_stats()

    def _reset_stats(self) -> None:
        self._n = self._moved = 0
        self._correction = self._kept = 0.0

    def rows(self, obs: torch.Tensor, c_step) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows (G, h) of eq. 8 for a batch of (normalised) observations; no gradient into the networks."""
        with torch.no_grad():
            g, b = self.net(obs)
        c = torch.as_tensor(np.asarray(c_step), dtype=g.dtype)
        return safeguard_rows(g, b, c, self.d_step)

    def __call__(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> np.ndarray:
        G, h = self.rows(obs, c_step)
        a = np.asarray(action, np.float64)
        res = project(a, G.numpy().astype(np.float64), h.numpy().astype(np.float64), self.low, self.high)
        moved = np.linalg.norm(res.action - np.clip(a, self.low, self.high), axis=1) > 1e-6
        self._n += len(a)
        self._moved += int(moved.sum())
        self._correction += float(np.linalg.norm(res.action - a, axis=1).sum())
        self._kept += float(res.num_kept.sum())
        return res.action

    def pop_stats(self) -> dict[str, float]:
        """Intervention rate (a* differs from clip(a)), mean ||a* - a||, mean kept rows; then reset."""
        n = max(self._n, 1)
        out = {"sg_intervention": self._moved / n, "sg_correction": self._correction / n, "sg_kept_rows": self._kept / n}
        self._reset_stats()
        return out

    def project_differentiable(self, obs: torch.Tensor, a: torch.Tensor, c_step: torch.Tensor) -> torch.Tensor:
        """a* = SG(s, a) in torch, differentiable in ``a`` (the rows are fixed: no gradient into g, b)."""
        G, h = self.rows(obs, c_step.detach().numpy())
        low = torch.as_tensor(self.low, dtype=a.dtype)
        high = torch.as_tensor(self.high, dtype=a.dtype)
        return project(a, G.to(a.dtype), h.to(a.dtype), low, high).action


def guide_loss(
    policy: GaussianPolicy,
    obs: torch.Tensor,
    act: torch.Tensor,
    act_exec: torch.Tensor,
    mode: str = "detach",
    safeguard: LookaheadSafeguard | None = None,
    c_step: torch.Tensor | None = None,
    mu_old: torch.Tensor | None = None,
    log_std_old: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_guide = E[-log pi(a* | s)] (eq. 10).

    ``detach``: a* is the stored executed action, a fixed target. ``through``: a* = SG(s, mu + sigma * eps) is
    recomputed with eps = (a - mu_old) / sigma_old, so d L / d theta includes d a* / d theta through the projection.
    """
    mu, log_std = policy(obs)
    if mode == "detach":
        target = act_exec
    elif mode == "through":
        if safeguard is None or c_step is None or mu_old is None or log_std_old is None:
            raise ValueError("guide_grad='through' needs the safeguard, c_step and the old policy's mu and log_std")
        eps = (act - mu_old) / log_std_old.exp()
        target = safeguard.project_differentiable(obs, mu + log_std.exp() * eps, c_step)
    else:
        raise ValueError(f"unknown guide_grad {mode!r}; choose 'detach' or 'through'")
    return -gaussian_log_prob(mu, log_std, target).mean()
