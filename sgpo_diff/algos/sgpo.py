"""SGPO (Algorithms 1-2): the safeguard in the rollout loop and the CPO update with the guide loss.

Rollout (Algorithm 2, lines 6-8): a ~ pi(.|s), then a* = SG(s, a) (Algorithm 1) with the rows of eq. 8,

    g_i(s)^T a* <= d_step - c_step(s) - b_i(s),    i in M, nearest horizon first,

solved for the whole batch of envs by ``safeguard.project(..., method="exact")``. Where the rows are feasible
is decided as the paper does, in R^m (``sg_feasibility: rows``, the default): the prefix rule drops rows only
when the rows themselves conflict, a* is their projection, and the env executes a* clipped to its action box.
``sg_feasibility: box`` decides feasibility and projects inside the box instead (a row that no action in the
box can meet is dropped; with the Point's small per-action authority that is every row that binds), kept
for comparison.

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

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from sgpo_diff.algos.cpo import CPO
from sgpo_diff.algos.protocol import NoExtras
from sgpo_diff.buffer import Batch, RolloutBuffer
from sgpo_diff.config import CHOICES
from sgpo_diff.costs import d_step_from_sigma_eps
from sgpo_diff.lookahead import LookaheadNet, fit_lookahead, lookahead_targets
from sgpo_diff.nn import GaussianPolicy, gaussian_log_prob
from sgpo_diff.safeguard import project, safeguard_rows

if TYPE_CHECKING:
    from sgpo_diff.config import TrainConfig

FEASIBILITY = CHOICES["sg_feasibility"]  # where Algorithm 1 decides feasibility: R^m (the paper) or the action box
FALLBACKS = CHOICES["sg_fallback"]  # what the safeguard does where every row is dropped (k* = 0); none is the paper
EXECUTED = CHOICES["sg_executed"]  # rows feasibility: execute clip(a*) (the paper) or the kept rows' nearest box point
GUIDE_TARGETS = ("executed", "projection")  # the guide loss imitates clip(a*) or a*
# where the CVs of an epoch came from (see cv_sources): progress.csv columns of SGPO and SL
CV_SOURCE_COLUMNS = ["cv_steps", "cv_all_kept", "cv_some_dropped", "cv_all_dropped", "cv_clipped",
                     "cv_pred_cost", "cv_real_cost"]


class LookaheadSafeguard:
    """a* = SG(s, a): the corrector the rollout calls each step (``ActionCorrector`` of ``sgpo_diff.rollout``).

    Returns the action the env executes: clip(a*) for ``feasibility="rows"``, a* for ``"box"``. Keeps running
    statistics of its corrections for the epoch's log (``pop_stats``) and a per-call trace (kept rows, whether
    the clip changed a*, a* itself, the predicted next step cost) that :func:`cv_sources` and the guide loss read
    (``pop_trace``): one entry per call, so a rollout's trace is time-major like its buffer.
    """

    def __init__(self, net: LookaheadNet, d_step: float, low: np.ndarray, high: np.ndarray,
                 fallback: str = "none", feasibility: str = "rows", executed: str = "clip",
                 method: str = "exact") -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {fallback!r}; choose one of {FALLBACKS}")
        if feasibility not in FEASIBILITY:
            raise ValueError(f"unknown feasibility {feasibility!r}; choose one of {FEASIBILITY}")
        if executed not in EXECUTED:
            raise ValueError(f"unknown executed action {executed!r}; choose one of {EXECUTED}")
        self.net, self.d_step, self.fallback, self.feasibility = net, float(d_step), fallback, feasibility
        self.executed, self.method = executed, method  # method: project()'s solver, exact or cvxpylayers
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self._trace: list[tuple] = []  # per call: a, a*, executed, kept, moved, g_1, b_1, c_step
        self._stats_from = 0  # the first call of the trace not yet counted in _sums
        self._stack: tuple = (0, ())  # (number of calls, their stacked arrays), see _stacked
        self._sums = np.zeros(6)  # steps, moved, clipped, ||a_exec - a||, ||a* - clip(a*)||, kept rows
        self.record = True  # keep the per-call record (training, evaluate); a loaded agent acting turns it off

    def rows(self, obs: torch.Tensor, c_step) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows (G, h) of eq. 8 for a batch of (normalised) observations; no gradient into the networks."""
        with torch.no_grad():
            g, b = self.net(obs)
        c = torch.as_tensor(np.asarray(c_step), dtype=g.dtype)
        return safeguard_rows(g, b, c, self.d_step)

    def _box(self):
        return (self.low, self.high) if self.feasibility == "box" else (None, None)

    def __call__(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> np.ndarray:
        g, b = self.net.forward_numpy(obs.numpy())  # numpy: no torch overhead per rollout step
        c_step = np.array(c_step, np.float64)  # a copy: the trace keeps it
        G, h = safeguard_rows(g.astype(np.float64), b, c_step, self.d_step)
        a = np.array(action, np.float64)
        res = project(a, G, h, *self._box(), method=self.method)
        a_star = res.action
        out = np.clip(a_star, self.low, self.high)
        if self.executed == "nearest_in_box":
            clipped = (out != a_star).any(axis=1)
            if clipped.any():
                out = self._nearest_in_box(a, G, h, res.num_kept, out, clipped)
        # a* differs from a exactly when a kept row has a positive multiplier (stationarity of eq. 8)
        moved = res.multipliers.any(axis=1)
        if self.fallback == "descend":
            out, moved = self._descend(out, moved, G, res.num_kept)
        # the statistics are computed from this record, for the whole epoch at once (pop_stats, trace)
        if self.record:
            self._trace.append((a, a_star, out, res.num_kept, moved, g[:, 0], b[:, 0], c_step))
        self.last = (a_star, res.num_kept)  # for wrappers that report a* and the kept rows
        return out

    def _nearest_in_box(self, a, G, h, kept, out, clipped):
        """Beyond the paper (``sg_executed: nearest_in_box``): where clip(a*) differs from a* and the kept rows
        meet the action box, execute the projection of a onto (kept rows) ∩ box, the nearest action the env can
        run that meets them; elsewhere clip(a*)."""
        idx = np.flatnonzero(clipped)
        K = G.shape[1]
        keep = np.arange(K)[None, :] < kept[idx, None]
        Gk = np.where(keep[..., None], G[idx], 0.0)  # dropped rows become 0 . x <= 1
        hk = np.where(keep, h[idx], 1.0)
        res = project(a[idx], Gk, hk, self.low, self.high, method=self.method)
        inside = res.num_kept == K
        out[idx[inside]] = res.action[inside]
        return out

    def _descend(self, out: np.ndarray, moved: np.ndarray, G: np.ndarray, kept: np.ndarray):
        """Beyond the paper (``sg_fallback: descend``): where not even the nearest row can be met (k* = 0), act
        with the box corner that minimises the summed predicted look-ahead change sum_i g_i(s)^T a, coordinate by
        coordinate; a coordinate with zero summed gradient (e.g. untrained networks) keeps a*."""
        stuck = np.flatnonzero(kept == 0)
        if stuck.size:
            slope = G[stuck].sum(axis=1)  # (n, m)
            low, high = np.broadcast_to(self.low, out.shape)[stuck], np.broadcast_to(self.high, out.shape)[stuck]
            out[stuck] = np.where(slope > 0, low, np.where(slope < 0, high, out[stuck]))
            moved[stuck] |= (slope != 0).any(axis=1)
        return out, moved

    def _stacked(self, start: int = 0) -> tuple:
        """The trace's calls from ``start`` on, stacked; the stack of the whole trace is kept until it grows (the
        epoch's statistics and its trace read the same arrays)."""
        if start == 0 and self._stack[0] == len(self._trace):
            return self._stack[1]
        out = tuple(np.stack(v) for v in zip(*self._trace[start:]))
        if start == 0:
            self._stack = (len(self._trace), out)
        return out

    def _count(self) -> None:
        """Add the calls not yet counted to the running sums of the statistics (vectorised over the calls)."""
        if len(self._trace) > self._stats_from:
            a, a_star, out, kept, moved, *_ = self._stacked(self._stats_from)
            clip = np.clip(a_star, self.low, self.high)
            norm = lambda x: np.sqrt((x * x).sum(axis=-1)).sum()  # noqa: E731
            self._sums += (kept.size, moved.sum(), (clip != a_star).any(axis=-1).sum(), norm(out - a),
                           norm(a_star - clip), kept.sum())
            self._stats_from = len(self._trace)

    def pop_stats(self) -> dict[str, float]:
        """Over the calls since the last ``pop_stats``: the intervention rate (a kept row moved a), the share of
        steps where the clip changed a*, mean ||a_exec - a||, mean ||a* - clip(a*)||, mean kept rows; then reset."""
        self._count()
        n, *sums = self._sums
        self._sums = np.zeros(6)
        keys = ("sg_intervention", "sg_clipped", "sg_correction", "sg_outside_box", "sg_kept_rows")
        return {k: float(v / max(n, 1)) for k, v in zip(keys, sums)}

    def trace(self) -> dict[str, np.ndarray]:
        """The calls since the last ``pop_trace``, stacked: ``kept`` (T, N), ``clipped`` (T, N: the clip changed
        a*), ``a_star`` (T, N, m), ``pred`` (T, N: the predicted c_step(s_{t+1}) = g_1 . a_exec + b_1 + c_step(s_t),
        eq. 7, NaN when M does not start at 1)."""
        if not self._trace:
            return {}
        a, a_star, out, kept, moved, g1, b1, c = self._stacked()
        pred = np.einsum("...m,...m->...", g1, out) + b1 + c if self.net.horizons[0] == 1 else np.full(kept.shape, np.nan)
        clipped = (np.clip(a_star, self.low, self.high) != a_star).any(axis=-1)
        return {"kept": kept, "clipped": clipped, "a_star": a_star, "pred": pred}

    def pop_trace(self) -> dict[str, np.ndarray]:
        """The trace (see ``trace``), then forget it; the statistics of its calls stay for ``pop_stats``."""
        self._count()
        out = self.trace()
        self._trace, self._stats_from, self._stack = [], 0, (0, ())
        return out

    def project_differentiable(self, obs: torch.Tensor, a: torch.Tensor, c_step: torch.Tensor,
                               clip: bool = True) -> torch.Tensor:
        """SG(s, a) in torch, differentiable in ``a`` (the rows are fixed: no gradient into g, b); ``clip``: the
        executed action clip(a*), whose Jacobian is zero on the clipped coordinates."""
        G, h = self.rows(obs, c_step.detach().numpy())
        low = torch.as_tensor(self.low, dtype=a.dtype)
        high = torch.as_tensor(self.high, dtype=a.dtype)
        box = (low, high) if self.feasibility == "box" else (None, None)
        a_star = project(a, G.to(a.dtype), h.to(a.dtype), *box, method=self.method).action
        return torch.clamp(a_star, low, high) if clip else a_star


def cv_sources(trace: dict[str, np.ndarray], cv: np.ndarray, next_c_step: np.ndarray, K: int) -> dict[str, float]:
    """Where the CVs came from: over the steps t that were CVs (``cv[t] > 0``: s_{t+1} in a hazard), the share
    whose safeguard call kept every row, dropped some, dropped all (k* = 0), and where the clip to the box changed
    a*; and the mean predicted c_step(s_{t+1}) (horizon 1, with the executed action) against the realised one.

    Every row kept and no clip means the safeguard did what its look-ahead model asked: the model was wrong.
    Dropped rows or a clipped a* mean the safeguard could not act as the model asked.
    """
    steps = cv > 0
    n = int(steps.sum())
    out = {"cv_steps": float(n)}
    if n == 0 or not trace:
        return out | {k: math.nan for k in CV_SOURCE_COLUMNS[1:]}
    kept = trace["kept"][steps]
    out["cv_all_kept"] = float(np.mean(kept == K))
    out["cv_some_dropped"] = float(np.mean((kept > 0) & (kept < K)))
    out["cv_all_dropped"] = float(np.mean(kept == 0))
    out["cv_clipped"] = float(np.mean(trace["clipped"][steps]))
    out["cv_pred_cost"] = float(np.mean(trace["pred"][steps]))
    out["cv_real_cost"] = float(np.mean(next_c_step[steps]))
    return out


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
        self.columns = (*CPO.columns, "sg_intervention", "sg_clipped", "sg_correction", "sg_outside_box", "sg_kept_rows",
                        "guide_loss", *(f"lookahead_l1_{i}" for i in self.net.horizons), *CV_SOURCE_COLUMNS)

    def update(self, batch: Batch) -> dict[str, float]:
        stats = self.safeguard.pop_stats()  # the corrections of the rollout that produced this batch
        with torch.no_grad():
            mu_old, log_std_old = self.policy(batch.obs)

        clip = self.cfg.guide_target == "executed"
        if clip:
            target = batch.act_exec
        else:  # a* of the rollout's safeguard calls, time-major like the batch
            a_star = self.safeguard.trace()["a_star"]
            target = torch.as_tensor(a_star.reshape(-1, a_star.shape[-1]), dtype=batch.act.dtype)

        def guide() -> torch.Tensor:  # eq. 10
            return guide_loss(self.policy, batch.obs, batch.act, target, self.cfg.guide_grad,
                              self.safeguard, batch.c_step, mu_old, log_std_old, clip)

        with torch.no_grad():
            stats["guide_loss"] = float(guide())
        eta = self.cfg.eta
        stats.update(self.cpo.update(batch, extra_objective=(lambda: -eta * guide()) if eta > 0 else None))
        return stats

    def fit_models(self, buf: RolloutBuffer) -> dict[str, float]:
        """Algorithm 2, line 12: eq. 12 on the epoch's transitions, with the executed actions a*.

        The inputs are the epoch's states normalised as the *next* rollout will normalise them
        (``buf.obs_renormalized``), since that rollout is where the safeguard uses the fitted networks; with
        ``buf.obs`` the first epochs' networks would see inputs on another scale (the normaliser starts at the
        identity and absorbs each epoch after its rollout).
        """
        stats = cv_sources(self.safeguard.pop_trace(), buf.cv, buf.next_c_step, len(self.net.horizons))
        targets, valid = lookahead_targets(buf.c_step, buf.next_c_step, buf.terminated, buf.truncated,
                                           self.net.horizons)
        n = buf.T * buf.N
        flat = lambda x: torch.as_tensor(x.reshape(n, *x.shape[2:]), dtype=torch.float32)  # noqa: E731
        fit = fit_lookahead(self.net, self.opt, flat(buf.obs_renormalized), flat(buf.act_exec), flat(targets),
                            torch.as_tensor(valid.reshape(n, -1)), self.cfg.lookahead_iters,
                            self.cfg.lookahead_batch, self.cfg.lookahead_holdout, self.gen)
        return stats | {f"lookahead_l1_{i}": float(v) for i, v in zip(self.net.horizons, fit["l1_after"])}

    def state_dict(self) -> dict:
        return {"lookahead": self.net.state_dict(), "lookahead_activation": self.net.activation,
                "lookahead_opt": self.opt.state_dict(), "cpo": self.cpo.state_dict()}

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
