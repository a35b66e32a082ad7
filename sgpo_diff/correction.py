"""The correction step: what stands between the policy's sampled action and the env, in one place.

Every rollout step calls a corrector, ``corrector(obs, a, c_step) -> CorrectionRecord`` (the :class:`ActionCorrector`
protocol), for a batch of envs at once; the env executes ``record.executed``. Three correctors exist:

* :class:`ClipToBox`, the plain algorithms' (CPO, TRPO, PPO, PPO-Lagrangian): a_exec = clip(a, low, high);
* :class:`LookaheadSafeguard`, SGPO's and SL's: a* = SG(s, a), Algorithm 1 on the rows of eq. 8 from a look-ahead
  model (``sgpo_diff.lookahead.LookaheadModel``: the trained networks of eq. 7 or the simulator's oracle),

      g_i(s)^T a* <= d_step - c_step(s) - b_i(s),    i in M, nearest horizon first,

  solved for every env at once by :func:`sgpo_diff.safeguard.project`;
* :class:`RecoverySwitch`, Recovery RL's: the recovery policy's action where the safety critic flags the task
  action.

A corrector keeps nothing between calls: it returns a :class:`CorrectionRecord` (the executed action, a*, k*,
whether a kept row moved a, the predicted next step cost). The rollout stores the records in its buffer, a training
batch carries them, and the epoch's statistics (:func:`safeguard_stats`) and the sources of its CVs
(:func:`cv_sources`) are functions of those records: the same functions read an evaluation's records.

Where the safeguard's rows are feasible is decided as the paper does, in R^m (``feasibility="rows"``, the default):
the prefix rule drops rows only when the rows themselves conflict, a* is their projection, and the env executes a*
clipped to its action box. ``feasibility="box"`` decides feasibility and projects inside the box instead (a row
that no action in the box can meet is dropped), kept for comparison. Beyond the paper: ``executed="nearest_in_box"``
and ``fallback="descend"`` (see their methods).

This module sits below the rollout, the buffer and the update rules; it uses the projection library
(``sgpo_diff.safeguard``, which stands alone) and the option names of ``sgpo_diff.config``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from sgpo_diff.config import CHOICES
from sgpo_diff.lookahead import LookaheadModel
from sgpo_diff.nn import numpy_mlp
from sgpo_diff.safeguard import METHODS, project, safeguard_rows

__all__ = ["CV_SOURCE_COLUMNS", "EXECUTED", "FALLBACKS", "FEASIBILITY", "STAT_COLUMNS", "ActionCorrector",
           "ClipToBox", "CorrectionRecord", "LookaheadSafeguard", "RecoverySwitch", "cv_sources", "safeguard_stats"]

FEASIBILITY = CHOICES["sg_feasibility"]  # where Algorithm 1 decides feasibility: R^m (the paper) or the action box
FALLBACKS = CHOICES["sg_fallback"]  # what the safeguard does where every row is dropped (k* = 0); none is the paper
EXECUTED = CHOICES["sg_executed"]  # rows feasibility: execute clip(a*) (the paper) or the kept rows' nearest box point
STAT_COLUMNS = ["sg_intervention", "sg_clipped", "sg_correction", "sg_outside_box", "sg_kept_rows"]
# where the CVs of an epoch came from (see cv_sources): progress.csv columns of SGPO and SL
CV_SOURCE_COLUMNS = ["cv_steps", "cv_all_kept", "cv_some_dropped", "cv_all_dropped", "cv_clipped",
                     "cv_pred_cost", "cv_real_cost", "cv_entries", "cv_entry_clipped"]


@dataclass
class CorrectionRecord:
    """What the correction step did, per env: arrays of one call (N, ...), of a rollout (T, N, ...) in the buffer,
    or flat (T * N, ...) in a training batch. Correction steps without look-ahead rows (the clip of the plain
    algorithms, RRL's switch) give :meth:`unguarded` records."""

    executed: np.ndarray   # (..., m) float64: the action the env executes
    a_star: np.ndarray     # (..., m) float64: a*, the projection of eq. 8 (the proposed a where there are no rows)
    kept: np.ndarray       # (...,) int64: k*, the length of the kept prefix of rows (0 without rows)
    moved: np.ndarray      # (...,) bool: a kept row moved a (it has a positive multiplier)
    pred_cost: np.ndarray  # (...,) float64: g_1 . executed + b_1 + c_step(s_t), the predicted c_step(s_{t+1})
    #                        (eq. 7; NaN where M does not start at 1 or there are no rows)

    @classmethod
    def unguarded(cls, proposed: np.ndarray, executed: np.ndarray) -> CorrectionRecord:
        """The record of a correction step without look-ahead rows: a* = a, k* = 0, nothing moved, no prediction
        (those three read-only, shared by every record of the same shape: one per rollout step)."""
        shape = np.shape(proposed)[:-1]
        if shape not in _UNGUARDED:
            constants = (np.zeros(shape, np.int64), np.zeros(shape, bool), np.full(shape, np.nan))
            for v in constants:
                v.flags.writeable = False
            _UNGUARDED[shape] = constants
        return cls(np.asarray(executed, np.float64), np.array(proposed, np.float64), *_UNGUARDED[shape])

    @classmethod
    def zeros(cls, shape: tuple[int, ...], act_dim: int) -> CorrectionRecord:
        """Storage for ``shape`` (e.g. (T, N)) calls' records."""
        return cls(np.zeros((*shape, act_dim)), np.zeros((*shape, act_dim)), np.zeros(shape, np.int64),
                   np.zeros(shape, bool), np.zeros(shape))

    @classmethod
    def stack(cls, records: list[CorrectionRecord]) -> CorrectionRecord:
        """Records of consecutive calls, stacked along a new first (time) axis."""
        return cls(*(np.stack([getattr(r, f.name) for r in records]) for f in dataclasses.fields(cls)))

    def __setitem__(self, index, record: CorrectionRecord) -> None:
        for name in _RECORD_FIELDS:
            getattr(self, name)[index] = getattr(record, name)

    def reshape(self, *shape: int) -> CorrectionRecord:
        """The same record with leading dimensions ``shape`` (e.g. (T * N,) for a batch)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.reshape((*shape, *v.shape[self.kept.ndim:]))
        return CorrectionRecord(**out)


_RECORD_FIELDS = tuple(f.name for f in dataclasses.fields(CorrectionRecord))
_UNGUARDED: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # k*, moved, predicted cost


def safeguard_stats(proposed: np.ndarray, record: CorrectionRecord, low: np.ndarray, high: np.ndarray) -> dict[str, float]:
    """Over the calls of ``record`` (proposed actions ``proposed``): the intervention rate (a kept row moved a), the
    share of calls where the clip to the box changed a*, mean ||a_exec - a||, mean ||a* - clip(a*)||, mean k*."""
    a = np.asarray(proposed, np.float64)
    clip = np.clip(record.a_star, low, high)
    norm = lambda x: np.sqrt((x * x).sum(axis=-1)).sum()  # noqa: E731
    n = max(record.kept.size, 1)
    sums = (record.moved.sum(), (clip != record.a_star).any(axis=-1).sum(), norm(record.executed - a),
            norm(record.a_star - clip), record.kept.sum())
    return {k: float(np.float64(v) / n) for k, v in zip(STAT_COLUMNS, sums)}


def cv_sources(record: CorrectionRecord, cv: np.ndarray, next_c_step: np.ndarray, num_rows: int, low: np.ndarray,
               high: np.ndarray, c_step: np.ndarray | None = None) -> dict[str, float]:
    """Where the CVs came from: over the steps t that were CVs (``cv[t] > 0``: s_{t+1} in a hazard), the share
    whose safeguard call kept every row, dropped some, dropped all (k* = 0), and where the clip to the box changed
    a*; and the mean predicted c_step(s_{t+1}) (horizon 1, with the executed action) against the realised one.

    Every row kept and no clip means the safeguard did what its look-ahead model asked: the model was wrong.
    Dropped rows or a clipped a* mean the safeguard could not act as the model asked.

    With ``c_step`` (c_step(s_t)), the CV steps are split by where they start: ``cv_entries`` is the share that
    enter a hazard (c_step(s_t) <= 0 < c_step(s_{t+1})), and ``cv_entry_clipped`` the share of those entries
    whose a* was clipped. The other CV steps start inside a hazard, where the horizon-1 row (leave it within one
    step) is out of the box's reach by the geometry alone, so a* is clipped there whatever the model.
    """
    steps = np.asarray(cv) > 0
    n = int(steps.sum())
    out = {"cv_steps": float(n)}
    if n == 0 or record.kept.size == 0:
        return out | {k: math.nan for k in CV_SOURCE_COLUMNS[1:]}
    kept = record.kept[steps]
    clipped = (np.clip(record.a_star, low, high) != record.a_star).any(axis=-1)
    out["cv_all_kept"] = float(np.mean(kept == num_rows))
    out["cv_some_dropped"] = float(np.mean((kept > 0) & (kept < num_rows)))
    out["cv_all_dropped"] = float(np.mean(kept == 0))
    out["cv_clipped"] = float(np.mean(clipped[steps]))
    out["cv_pred_cost"] = float(np.mean(record.pred_cost[steps]))
    out["cv_real_cost"] = float(np.mean(np.asarray(next_c_step)[steps]))
    out["cv_entries"] = out["cv_entry_clipped"] = math.nan
    if c_step is not None:
        entries = steps & (np.asarray(c_step).reshape(steps.shape) <= 0)
        out["cv_entries"] = float(entries.sum() / n)
        out["cv_entry_clipped"] = float(np.mean(clipped[entries])) if entries.any() else math.nan
    return out


@runtime_checkable
class ActionCorrector(Protocol):
    """(normalised obs (N, obs_dim), sampled actions (N, m), c_step(s) (N,)) -> the record of the correction, whose
    ``executed`` (N, m) the envs execute. ``needs_c_step``: whether the result depends on c_step (a caller
    without it may pass zeros otherwise)."""

    needs_c_step: bool

    def __call__(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> CorrectionRecord: ...


class ClipToBox:
    """The identity correction of the plain algorithms, made explicit: a* = clip(a, low, high), which is what the
    env executes anyway (it clips actions outside its box)."""

    needs_c_step = False

    def __init__(self, low: np.ndarray, high: np.ndarray):
        self.low, self.high = np.asarray(low), np.asarray(high)

    def __call__(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> CorrectionRecord:
        return CorrectionRecord.unguarded(action, np.clip(action, self.low, self.high))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def switch(q_task: np.ndarray, a_task: np.ndarray, a_rec: np.ndarray, eps_risk: float) -> np.ndarray:
    """The Recovery RL switch: the recovery action where Q_risk(s, a_task) > eps_risk, else the task action."""
    return np.where((q_task > eps_risk)[:, None], a_rec, a_task)


class RecoverySwitch:
    """Recovery RL's correction step (Thananjeyan et al. 2021): a_task = clip(a), then

        a_exec = pi_rec(s)   where  Q_risk(s, a_task) = max_j sigmoid(q_j(s, a_task)) > eps_risk,   else a_task,

    with pi_rec(s) = low + (tanh(f(s)) + 1) / 2 (high - low) plus Gaussian noise of std ``rec_noise`` (drawn from
    ``generator``), clipped to the box. Until ``fitted`` (the critic has seen data) it passes a_task through.
    ``q_nets`` are the twin critics q_j (an ``nn.ModuleList`` of two MLPs on (s, a)), ``rec_net`` is f; the switch
    runs on numpy snapshots of them, taken by :meth:`refresh` (call it after their parameters change). No look-ahead
    rows: its records are unguarded."""

    needs_c_step = False

    def __init__(self, q_nets: torch.nn.ModuleList, rec_net: torch.nn.Sequential, low: np.ndarray, high: np.ndarray,
                 eps_risk: float, rec_noise: float, generator: torch.Generator, fitted: bool = False) -> None:
        self.q_nets, self.rec_net = q_nets, rec_net
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.eps_risk, self.rec_noise, self.gen, self.fitted = float(eps_risk), float(rec_noise), generator, fitted
        self.refresh()

    def refresh(self) -> None:
        """numpy snapshots of the critics and pi_rec (a rollout step pays no torch overhead)."""
        self._q_np = [numpy_mlp(q) for q in self.q_nets]
        self._rec_np = numpy_mlp(self.rec_net)

    def __call__(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> CorrectionRecord:
        return CorrectionRecord.unguarded(action, self.executed(obs, action))

    def executed(self, obs: torch.Tensor, action: np.ndarray) -> np.ndarray:
        a_task = np.clip(action, self.low, self.high)
        if not self.fitted:
            return a_task
        o = obs.numpy()
        x = np.concatenate([o, a_task], -1)
        q = np.maximum(_sigmoid(self._q_np[0](x)), _sigmoid(self._q_np[1](x)))[:, 0]
        a_rec = self.low + (np.tanh(self._rec_np(o)) + 1.0) * 0.5 * (self.high - self.low)
        if self.rec_noise > 0:
            a_rec = a_rec + self.rec_noise * torch.randn(a_rec.shape, generator=self.gen).numpy()
        return switch(q, a_task, np.clip(a_rec, self.low, self.high), self.eps_risk)


class LookaheadSafeguard:
    """a* = SG(s, a) (Algorithm 1) on the rows of ``model``: a pure filter, ``safeguard(obs, a, c_step) -> record``.

    ``model`` is a :class:`~sgpo_diff.lookahead.LookaheadModel`; ``d_step`` the step-wise limit of eq. 6;
    ``low``/``high`` the action box; ``method`` project()'s solver (exact or cvxpylayers). The options are fixed at
    construction; :meth:`replace` gives a safeguard with some of them changed (another model, feasibility).

    ``margin`` (beyond the paper): mu_i >= 0 per horizon, which tightens row i to ``g_i^T a* + b_i + c_step <=
    d_step - mu_i``; zero (the default) is eq. 8. It is read at every call, so the adaptive margin of SGPO
    (``sgpo_diff.algos.sgpo.adapt_margin``) updates it in place between epochs, as the optimiser updates the model.
    """

    needs_c_step = True  # the rows' right-hand side holds c_step(s)

    def __init__(self, model: LookaheadModel, d_step: float, low: np.ndarray, high: np.ndarray,
                 fallback: str = "none", feasibility: str = "rows", executed: str = "clip",
                 method: str = "exact", margin=None) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {fallback!r}; choose one of {FALLBACKS}")
        if feasibility not in FEASIBILITY:
            raise ValueError(f"unknown feasibility {feasibility!r}; choose one of {FEASIBILITY}")
        if executed not in EXECUTED:
            raise ValueError(f"unknown executed action {executed!r}; choose one of {EXECUTED}")
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
        if not math.isfinite(float(d_step)):
            raise ValueError(f"d_step must be a finite number, got {d_step!r}")
        self.model, self.d_step, self.fallback, self.feasibility = model, float(d_step), fallback, feasibility
        self.executed, self.method = executed, method
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        if self.low.shape != self.high.shape or not (self.low <= self.high).all():
            raise ValueError(f"the action box needs low <= high of one shape, got low={self.low}, high={self.high}")
        n_rows = len(model.horizons)
        self.margin = np.zeros(n_rows) if margin is None else np.asarray(margin, np.float64)
        if self.margin.shape != (n_rows,) or not (np.isfinite(self.margin).all() and (self.margin >= 0).all()):
            raise ValueError(f"margin must be {n_rows} finite numbers >= 0 (one per horizon), got {margin!r}")

    def replace(self, **changes) -> LookaheadSafeguard:
        """A new safeguard with the given constructor arguments changed (e.g. ``model=``, ``feasibility=``)."""
        kw = dict(model=self.model, d_step=self.d_step, low=self.low, high=self.high, fallback=self.fallback,
                  feasibility=self.feasibility, executed=self.executed, method=self.method,
                  margin=self.margin)
        return LookaheadSafeguard(**(kw | changes))

    @property
    def horizons(self) -> tuple[int, ...]:
        return tuple(self.model.horizons)

    def rows(self, obs: torch.Tensor, c_step) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows (G, h) of eq. 8 for a batch of (normalised) observations; no gradient into the model."""
        with torch.no_grad():
            g, b = self.model(obs)
        c = torch.as_tensor(np.asarray(c_step), dtype=g.dtype)
        G, h = safeguard_rows(g, b, c, self.d_step)
        return (G, h - torch.as_tensor(self.margin, dtype=h.dtype)) if self.margin.any() else (G, h)

    def _box(self):
        return (self.low, self.high) if self.feasibility == "box" else (None, None)

    def __call__(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> CorrectionRecord:
        """The filter: (normalised obs (N, n), proposed actions (N, m), c_step(s) (N,)) -> the record of the call."""
        g, b = self.model.forward_numpy(obs.numpy())  # numpy: no torch overhead per rollout step
        c_step = np.array(c_step, np.float64)
        G, h = safeguard_rows(g.astype(np.float64), b, c_step, self.d_step)
        if self.margin.any():
            h = h - self.margin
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
        if self.horizons[0] == 1:  # eq. 7 at horizon 1 with the executed action
            pred = np.einsum("...m,...m->...", g[:, 0], out) + b[:, 0] + c_step
        else:
            pred = np.full(len(a), np.nan)
        return CorrectionRecord(out, a_star, res.num_kept, moved, pred)

    def _nearest_in_box(self, a, G, h, kept, out, clipped):
        """Beyond the paper (``sg_executed: nearest_in_box``): where clip(a*) differs from a* and the kept rows
        meet the action box, execute the projection of a onto (kept rows) ∩ box, the nearest action the env can
        run that meets them; elsewhere clip(a*)."""
        idx = np.flatnonzero(clipped)
        n_rows = G.shape[1]
        keep = np.arange(n_rows)[None, :] < kept[idx, None]
        Gk = np.where(keep[..., None], G[idx], 0.0)  # dropped rows become 0 . x <= 1
        hk = np.where(keep, h[idx], 1.0)
        res = project(a[idx], Gk, hk, self.low, self.high, method=self.method)
        inside = res.num_kept == n_rows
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
