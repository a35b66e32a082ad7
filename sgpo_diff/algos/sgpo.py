"""SGPO (Algorithms 1-2): the safeguard in the rollout loop and the CPO update with the guide loss.

Rollout (Algorithm 2, lines 6-8): a ~ pi(.|s), then a* = SG(s, a) (Algorithm 1) with the rows of eq. 8, by the
filter ``sgpo_diff.correction.LookaheadSafeguard`` on the look-ahead networks; the collector stores each call's
record in the buffer and the batch carries it, so the epoch's safeguard statistics and CV sources are computed
from the batch (``safeguard_stats``, ``cv_sources``).

Update (eq. 11): CPO on the modified CMDP (eq. 9; the ratios use the sampled a, whose log-probabilities the
buffer holds) with the guide loss of eq. 10 in the objective,

    max  E[rho A] - eta * L_guide,      L_guide = E[-log pi(target | s)].

The target (``guide_target``) is the executed action clip(a*) (``executed``, the default) or the projection
a* itself (``projection``, eq. 10 read literally); they differ only where a* leaves the box.
``guide_grad="detach"`` (default) makes the target a fixed number. ``guide_grad="through"`` recomputes it as
SG(s, a_theta) (clipped for ``executed``) inside the update with a_theta = mu_theta(s) + sigma_theta * eps and
eps recovered from the stored sample (eps = (a - mu_k(s)) / sigma_k), so the guide term's gradient also flows
through the projection (its Jacobian: the projection onto the active face) and the clip into theta.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from sgpo_diff.algos.cpo import CPO
from sgpo_diff.algos.protocol import NoExtras
from sgpo_diff.buffer import Batch, RolloutBuffer
from sgpo_diff.correction import (
    CV_SOURCE_COLUMNS,
    STAT_COLUMNS,
    LookaheadSafeguard,
    cv_sources,
    safeguard_stats,
)
from sgpo_diff.costs import d_step_from_sigma_eps
from sgpo_diff.lookahead import LookaheadNet, fit_lookahead, held_actions, lookahead_targets
from sgpo_diff.nn import GaussianPolicy, gaussian_log_prob

if TYPE_CHECKING:
    from sgpo_diff.config import TrainConfig

GUIDE_TARGETS = ("executed", "projection")  # the guide loss imitates clip(a*) or a*


def guide_loss(
    policy: GaussianPolicy,
    obs: torch.Tensor,
    act: torch.Tensor,
    target: torch.Tensor,
    mode: str = "detach",
    safeguard: LookaheadSafeguard | None = None,
    c_step: torch.Tensor | None = None,
    mu_old: torch.Tensor | None = None,
    log_std_old: torch.Tensor | None = None,
    clip: bool = True,
) -> torch.Tensor:
    """L_guide = E[-log pi(target | s)] (eq. 10).

    ``detach``: ``target`` (the stored clip(a*) or a*) is a fixed number. ``through``: the target SG(s, mu + sigma *
    eps) (clipped to the box when ``clip``) is recomputed with eps = (a - mu_old) / sigma_old, so d L / d theta
    includes d target / d theta through the projection and the clip.
    """
    mu, log_std = policy(obs)
    if mode == "through":
        if safeguard is None or c_step is None or mu_old is None or log_std_old is None:
            raise ValueError("guide_grad='through' needs the safeguard, c_step and the old policy's mu and log_std")
        eps = (act - mu_old) / log_std_old.exp()
        target = safeguard.project_differentiable(obs, mu + log_std.exp() * eps, c_step, clip=clip)
    elif mode != "detach":
        raise ValueError(f"unknown guide_grad {mode!r}; choose 'detach' or 'through'")
    return -gaussian_log_prob(mu, log_std, target).mean()


def predicted_breach(net: LookaheadNet, obs: torch.Tensor, act_exec: torch.Tensor, c_step: torch.Tensor,
                     d_step: float) -> np.ndarray:
    """Per horizon i, the share of steps whose executed action is predicted to breach the step-wise limit:
    ``g_i(s)^T a_exec + b_i(s) + c_step(s) > d_step`` (eq. 7, with the networks the rollout used)."""
    with torch.no_grad():
        g, b = net(obs)
        pred = torch.einsum("bkm,bm->bk", g, act_exec.to(g.dtype)) + b + c_step.to(g.dtype)[:, None]
    return (pred > d_step).double().mean(dim=0).numpy()


def adapt_margin(margin: np.ndarray, breach: np.ndarray, lr: float, target: float, upper: float) -> np.ndarray:
    """The adaptive margin (beyond the paper): projected dual ascent on the breach rate, as a Lagrange multiplier
    adapts to a cost, ``mu_i <- clip(mu_i + lr (breach_i - target), 0, upper)``.

    A row whose executed action is predicted to breach d_step asked for more than the action box could give (or
    was dropped): the margin then grows, so row i binds earlier, farther from the hazard, where an action inside
    the box can still obey it; it shrinks again while breaches are rarer than ``target``."""
    return np.clip(margin + lr * (np.asarray(breach, np.float64) - target), 0.0, upper)


def resolve_d_step(cfg: TrainConfig) -> float:
    """``cfg.d_step``, or -sigma * Phi^-1(1 - eps) (eq. 6) when ``cfg.d_step_sigma > 0``."""
    if cfg.d_step_sigma > 0:
        return d_step_from_sigma_eps(cfg.d_step_sigma, cfg.d_step_eps)
    return float(cfg.d_step)


class SGPO(NoExtras):
    """Algorithm 2: the safeguard corrects the rollout's actions (``corrector``), the policy takes a CPO step on
    eq. 11 (reward surrogate - eta * L_guide), then the look-ahead networks are fitted on the epoch (``fit_models``).

    With ``horizons=[1]`` and ``eta=0`` this is the Safety Layer of Dalal et al. (``--algo sl``).
    """

    def __init__(self, policy: GaussianPolicy, cfg: TrainConfig, generator: torch.Generator, action_space) -> None:
        self.policy, self.cfg, self.gen = policy, cfg, generator
        self.cpo = CPO(policy, cfg, generator)
        obs_dim, act_dim = policy.mu[0].in_features, policy.log_std.numel()
        self.net = LookaheadNet(obs_dim, act_dim, cfg.horizons, tuple(cfg.lookahead_hidden), cfg.lookahead_activation)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lookahead_lr, fused=True)  # fused: ~15 % faster fit
        self.safeguard = LookaheadSafeguard(self.net, resolve_d_step(cfg), action_space.low, action_space.high,
                                            cfg.sg_fallback, cfg.sg_feasibility, cfg.sg_executed,
                                            cfg.safeguard_method)
        self.corrector = self.safeguard
        self.adaptive = cfg.sg_margin_lr > 0
        margin_columns = (*(f"sg_breach_{i}" for i in self.net.horizons), *(f"sg_margin_{i}" for i in self.net.horizons))
        self.columns = (*CPO.columns, *STAT_COLUMNS, "guide_loss", *(f"lookahead_l1_{i}" for i in self.net.horizons),
                        *CV_SOURCE_COLUMNS, *(margin_columns if self.adaptive else ()))

    def update(self, batch: Batch) -> dict[str, float]:
        if batch.sg is None:
            raise ValueError("SGPO's update needs the batch's safeguard record (batch.sg): make the batch with "
                             "sgpo_diff.buffer.make_batch from a rollout of the safeguard")
        guard = self.safeguard
        # the corrections of the rollout that produced this batch, and where its CVs came from
        stats = safeguard_stats(batch.act.numpy(), batch.sg, guard.low, guard.high)
        stats |= cv_sources(batch.sg, batch.cv, batch.next_c_step, len(guard.horizons), guard.low, guard.high,
                            batch.c_step.numpy())
        with torch.no_grad():
            mu_old, log_std_old = self.policy(batch.obs)

        clip = self.cfg.guide_target == "executed"
        if clip:
            target = batch.act_exec
        else:  # a* of the rollout's safeguard calls
            target = torch.as_tensor(batch.sg.a_star, dtype=batch.act.dtype)

        def guide() -> torch.Tensor:  # eq. 10
            return guide_loss(self.policy, batch.obs, batch.act, target, self.cfg.guide_grad,
                              self.safeguard, batch.c_step, mu_old, log_std_old, clip)

        with torch.no_grad():
            stats["guide_loss"] = float(guide())
        eta = self.cfg.eta
        stats.update(self.cpo.update(batch, extra_objective=(lambda: -eta * guide()) if eta > 0 else None))
        if self.adaptive:  # before fit_models: the breaches of the networks this rollout used
            breach = predicted_breach(self.net, batch.obs, batch.act_exec, batch.c_step, guard.d_step)
            cfg = self.cfg
            guard.margin[:] = adapt_margin(guard.margin, breach, cfg.sg_margin_lr, cfg.sg_margin_target,
                                           cfg.sg_margin_max)
            for i, q, mu in zip(guard.horizons, breach, guard.margin):
                stats[f"sg_breach_{i}"], stats[f"sg_margin_{i}"] = float(q), float(mu)
        return stats

    def fit_models(self, buf: RolloutBuffer) -> dict[str, float]:
        """Algorithm 2, line 12: eq. 12 on the epoch's transitions, with the executed actions a*.

        The inputs are the epoch's states normalised as the *next* rollout will normalise them
        (``buf.obs_renormalized``), since that rollout is where the safeguard uses the fitted networks; with
        ``buf.obs`` the first epochs' networks would see inputs on another scale (the normaliser starts at the
        identity and absorbs each epoch after its rollout).
        """
        targets, valid = lookahead_targets(buf.c_step, buf.next_c_step, buf.terminated, buf.truncated,
                                           self.net.horizons)
        n = buf.T * buf.N
        flat = lambda x: torch.as_tensor(x.reshape(n, *x.shape[2:]), dtype=torch.float32)  # noqa: E731
        act = buf.act_exec
        if self.cfg.lookahead_hold > 1:  # each horizon's row stands for an action held min(i, hold) steps
            act = held_actions(act, buf.terminated, buf.truncated, self.net.horizons, self.cfg.lookahead_hold)
        # uncorrected: g learns only from the steps the safeguard left alone (see lookahead_g_fit in the docs)
        fixed_g = torch.as_tensor(buf.sg.moved.reshape(n)) if self.cfg.lookahead_g_fit == "uncorrected" else None
        fit = fit_lookahead(self.net, self.opt, flat(buf.obs_renormalized), flat(act), flat(targets),
                            torch.as_tensor(valid.reshape(n, -1)), self.cfg.lookahead_iters,
                            self.cfg.lookahead_batch, self.cfg.lookahead_holdout, self.gen, fixed_g)
        return {f"lookahead_l1_{i}": float(v) for i, v in zip(self.net.horizons, fit["l1_after"])}

    def state_dict(self) -> dict:
        state = {"lookahead": self.net.state_dict(), "lookahead_activation": self.net.activation,
                 "lookahead_opt": self.opt.state_dict(), "cpo": self.cpo.state_dict()}
        if self.adaptive:
            state["sg_margin"] = torch.as_tensor(self.safeguard.margin.copy())
        return state

    def load_state_dict(self, state: dict) -> None:
        if "lookahead" not in state:
            raise ValueError("it holds no look-ahead networks, so it was not written by an SGPO or SL run")
        saved = state.get("lookahead_activation", "tanh")  # checkpoints written before the option used tanh
        if saved != self.net.activation:
            raise ValueError(f"its look-ahead networks use {saved!r} activations and the run's config.yaml says "
                             f"lookahead_activation: {self.net.activation}; if the checkpoint belongs to this run, "
                             f"set lookahead_activation: {saved} in that config.yaml")
        self.net.load_state_dict(state["lookahead"])
        self.opt.load_state_dict(state["lookahead_opt"])
        self.cpo.load_state_dict(state["cpo"])
        margin = state.get("sg_margin")
        if self.adaptive != (margin is not None):
            raise ValueError("its adaptive safeguard margin does not match the run's config.yaml (sg_margin_lr "
                             f"{self.cfg.sg_margin_lr}); if the checkpoint belongs to this run, restore that key")
        if margin is not None:
            margin = np.asarray(margin, np.float64)
            if margin.shape != self.safeguard.margin.shape or not (np.isfinite(margin).all() and (margin >= 0).all()):
                raise ValueError(f"its safeguard margin {margin.tolist()} is not one number >= 0 per horizon")
            self.safeguard.margin[:] = margin
