"""Active-set enumeration: every set S of at most m active constraints with independent normals gives the candidate

    x_S = a - A_S^T (A_S A_S^T)^{-1} (A_S a - b_S);

the optimum is the feasible candidate nearest to a, and P_k is non-empty iff some candidate using rows < k meets
them, so one vectorised pass gives k* and a*. For torch inputs the gradients are those of the projection onto the
chosen face (:class:`_FaceProjection`); a batch of one numpy instance runs in plain Python (:func:`_project_single`).
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from math import comb

import numpy as np
import torch

from sgpo_diff.safeguard.base import (
    _CHUNK_ELEMENTS,
    _DUAL_PENALTY,
    _SMALL_BATCH,
    DEPENDENT_SINE,
    MAX_ACTIVE_SETS,
    NEAR_DEPENDENT_SINE,
    ProjectionResult,
    _instance_scale,
    _max_last,
    _slack,
    _sum_last,
    _unit_rows,
)
from sgpo_diff.safeguard.dual_active_set import _box_rows, _dot, _solve_few, _solve_one


@dataclass(frozen=True)
class _ActiveSets:
    """Every candidate active set for (m, K, box), as constraint indices padded to length m.

    Constraint order: look-ahead rows 0..K-1, then ``x_j <= high_j``, then ``-x_j <= -low_j``. Slot k of a
    set of size s < m is padded with index n + k, a virtual constraint whose unit normal is orthogonal to
    all others and whose residual is zero, so a padded slot gets a zero multiplier.
    """

    support: np.ndarray  # (C, m) constraint indices of each candidate, slot k padded with n + k
    maxrow: np.ndarray  # (C,) largest look-ahead row index in the candidate, -1 if none
    n: int  # number of real constraints

    @functools.cached_property
    def pairs(self) -> list:
        """``pairs[i][j]`` (j <= i): the flat index ``support[:, i] (n + m) + support[:, j]`` of each candidate's
        entry (i, j) in an (n + m, n + m) matrix (the lower triangle of its normal equations)."""
        sup, nm = self.support, self.n + self.support.shape[1]
        return [[sup[:, i] * nm + sup[:, j] for j in range(i + 1)] for i in range(sup.shape[1])]


def num_active_sets(m: int, K: int, has_low: bool = True, has_high: bool = True) -> int:
    """Number of candidate active sets the exact method enumerates (44 for m=2, K=5 and a box).

    All subsets of at most m of the K + (box) constraints, less those holding both bounds of a coordinate
    (their normals are parallel). Counting those too gives the 46 of a naive count for m=2, K=5.
    """
    n_other = K + m * (has_low != has_high)  # constraints outside any {low_j, high_j} pair
    pairs = m if (has_low and has_high) else 0
    # choose p pairs that contribute one member each (2 ways), the rest from the other constraints
    return sum(comb(pairs, p) * 2**p * comb(n_other, s - p) for s in range(m + 1) for p in range(min(s, pairs) + 1))


@functools.lru_cache(maxsize=64)
def _active_sets(m: int, K: int, has_low: bool, has_high: bool) -> _ActiveSets:
    count = num_active_sets(m, K, has_low, has_high)
    if count > MAX_ACTIVE_SETS:
        raise ValueError(
            f"method='exact' would enumerate {count} active sets for m={m} actions and K={K} rows "
            f"(limit {MAX_ACTIVE_SETS}); use method='cvxpylayers' for problems this large"
        )
    n = K + m * (has_low + has_high)
    opposite = {K + j: K + m + j for j in range(m)} if (has_low and has_high) else {}
    support, maxrow = [], []
    for s in range(m + 1):
        for c in itertools.combinations(range(n), s):
            if any(opposite.get(i) in c for i in c):
                continue
            support.append(list(c) + [n + k for k in range(s, m)])
            maxrow.append(max([i for i in c if i < K], default=-1))
    assert len(support) == count
    return _ActiveSets(np.array(support, dtype=np.int64).reshape(-1, m), np.array(maxrow, dtype=np.int64), n)


def _constraints(G, h, low, high):
    """Stack rows and box as A x <= b: A (B, n, m), b (B, n). Works for numpy arrays and torch tensors."""
    B, K, m = G.shape
    if isinstance(G, torch.Tensor):
        eye, cat = torch.eye(m, dtype=G.dtype, device=G.device).expand(B, m, m), torch.cat
    else:
        eye, cat = np.broadcast_to(np.eye(m, dtype=G.dtype), (B, m, m)), np.concatenate
    A, b = [G], [h]
    if high is not None:
        A.append(eye)
        b.append(high)
    if low is not None:
        A.append(-eye)
        b.append(-low)
    return cat(A, 1), cat(b, 1)


def _spd_solve(M: list, r: list, eps: float) -> tuple[list, np.ndarray]:
    """Solve M nu = r for a small SPD system of arrays, by unrolled Cholesky (batch dimensions last).

    ``M[i][j]`` and ``r[i]`` are arrays of the batch shape. Returns ``(nu, ok)``; ``ok`` is False where a
    pivot (for unit rows: the squared sine of the angle between a normal and the span of the previous
    ones) is below ``eps``, i.e. the normals are linearly dependent.
    """
    s = len(r)
    L = [[None] * s for _ in range(s)]
    ok = None
    for j in range(s):
        d = M[j][j] - _sum_squares([L[j][k] for k in range(j)]) if j else M[j][j]
        pivot = d > eps
        ok = pivot if ok is None else ok & pivot
        L[j][j] = np.sqrt(np.where(pivot, d, 1.0))
        for i in range(j + 1, s):
            dot = M[i][j] - sum(L[i][k] * L[j][k] for k in range(j)) if j else M[i][j]
            L[i][j] = dot / L[j][j]
    y = [None] * s
    for i in range(s):
        y[i] = (r[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i] if i else r[i] / L[i][i]
    nu = [None] * s
    for i in reversed(range(s)):
        rest = y[i] - sum(L[k][i] * nu[k] for k in range(i + 1, s)) if i + 1 < s else y[i]  # (y - 0.0 is y)
        nu[i] = rest / L[i][i]
    return nu, ok


def _sum_squares(terms: list):
    """``sum(t * t for t in terms)``, the same numbers with one addition fewer: sum() starts from 0, and 0 + x is x
    for every square x (never -0.0)."""
    return functools.reduce(operator.add, [t * t for t in terms])


def _select(a: np.ndarray, A: np.ndarray, b: np.ndarray, K: int, sets: _ActiveSets, tol: float):
    """Algorithm 1 by active-set enumeration over a batch of scaled unit-row instances (float64 numpy).

    Everything is expressed through P = A A^T and r = A a - b: a candidate S solves  P[S, S] nu = r[S]  and has
    x_S = a - A_S^T nu,  residuals  A x_S - b = r - P[:, S] nu  and  ||x_S - a||^2 = nu . r[S].  Constraint k
    counts as violated by candidate S when its residual exceeds ``tol (|b_k| + |a| + |x_S - a|)`` (0 for a
    zero row, whose residual -b_k is exact): the size of the terms that the residual is computed from, so the
    test means the same at every scale of the problem. Arrays keep the batch as their last axis so every
    operation runs over long contiguous loops. Returns the chosen candidate (B,), the kept prefix k* (B,),
    a* (B, m) and the multipliers nu (B, m) of 1/2 ||x - a||^2 on the chosen support (0 on padding).
    """
    B, n, m = A.shape
    nm = n + m
    P = np.zeros((nm, nm, B))  # indices n.. : the virtual padding constraints
    P[:n, :n] = (A @ np.swapaxes(A, 1, 2)).transpose(1, 2, 0)
    P[range(n, nm), range(n, nm)] = 1.0
    r = np.zeros((nm, B))
    r[:n] = (np.einsum("bnm,bm->bn", A, a) - b).T
    nonzero = functools.reduce(np.logical_or, [A[..., j] != 0 for j in range(m)]).T  # (n, B)

    sup = sets.support
    flat = P.reshape(nm * nm, B)
    # (C, B) each; _spd_solve reads the lower triangle only
    M = [[flat[sets.pairs[i][j]] if j <= i else None for j in range(m)] for i in range(m)]
    rS = [r[sup[:, i]] for i in range(m)]
    nu, independent = _spd_solve(M, rS, 1e-12)
    # constraint-major (n, C, B) arrays, so that each constraint's slice below is contiguous
    Pt = P[:, :n].transpose(1, 0, 2)  # Pt[k, s] = P[s, k]
    resid = np.multiply(nu[0], Pt[:, sup[:, 0]])
    np.subtract(r[:n, None], resid, out=resid)  # A x_S - b = r - P[:, S] nu
    work = np.empty_like(resid)
    for k in range(1, m):
        resid -= np.multiply(nu[k], Pt[:, sup[:, k]], out=work)
    # (C, B); from the first term, not sum()'s 0 (its 0 + -0.0 = +0.0 reaches only |dist2| and comparisons)
    dist2 = functools.reduce(operator.add, [nu[k] * rS[k] for k in range(m)])
    size = np.sqrt(_sum_last(a * a))[None] + np.sqrt(np.abs(dist2))  # |a| + |x_S - a|
    violated = resid > _slack(b.T[:, None], size, nonzero[:, None], tol, out=work)

    first_bad = np.full(violated.shape[1:], K)  # (C, B): the first violated row, K where none is
    for k in range(K - 1, -1, -1):
        np.copyto(first_bad, k, where=violated[k])
    usable = independent & (first_bad > sets.maxrow[:, None])
    if n > K:  # the box must hold
        usable &= ~violated[K:].any(axis=0)
    kstar = np.where(usable, first_bad, -1).max(axis=0)  # the longest feasible prefix, >= 0

    # among candidates feasible for the kept prefix, the nearest is a*; ties prefer non-negative duals
    dual_ok = functools.reduce(np.minimum, nu) >= -10 * tol * size
    key = np.where(usable & (first_bad == kstar), dist2 + np.where(dual_ok, 0.0, _DUAL_PENALTY), np.inf)
    best = key.argmin(axis=0)
    cols = np.arange(B)
    nu_best = np.stack([v[best, cols] for v in nu], axis=1)  # (B, m)
    sup_best = sup[best]
    A_pad = np.concatenate([A, np.zeros((B, m, m))], axis=1)
    action = a - np.einsum("bk,bkm->bm", nu_best, A_pad[cols[:, None], sup_best])
    return best, kstar.astype(np.int64), action, nu_best


_POOLS: dict = {}  # (process id, threads) -> ThreadPoolExecutor; a forked child makes its own


def _pool(threads: int) -> ThreadPoolExecutor:
    key = (os.getpid(), threads)
    if key not in _POOLS:
        _POOLS[key] = ThreadPoolExecutor(threads, thread_name_prefix="safeguard")
    return _POOLS[key]


_BLOCK = 4096  # instances per block of the per-instance stages of _solve (the scaling, the fast path, the pair test)
_THREADED_BLOCKS = 4  # fewer blocks run on the calling thread (B = 1024 read no faster on threads)


def _in_blocks(fn, arrays: tuple, block: int) -> tuple:
    """``fn(*arrays)`` over blocks of at most ``block`` instances (the first axis; ``None`` entries pass through),
    concatenated. For an ``fn`` that treats every instance on its own this is one call's result bit for bit; from
    ``_THREADED_BLOCKS`` blocks on, they run on ``torch.get_num_threads()`` threads (numpy releases the GIL in its
    loops)."""
    starts = range(0, len(arrays[0]), block)
    if len(starts) <= 1:
        return fn(*arrays)
    part = lambda i: fn(*(None if v is None else v[i : i + block] for v in arrays))  # noqa: E731
    threads = min(torch.get_num_threads(), len(starts)) if len(starts) >= _THREADED_BLOCKS else 1
    parts = list(_pool(threads).map(part, starts)) if threads > 1 else [part(i) for i in starts]
    return tuple(None if p[0] is None else np.concatenate(p) for p in zip(*parts))


def _select_batch(a, A, b, K, sets, tol):
    """:func:`_select` over the batch in chunks that keep the candidate arrays in cache (on several threads)."""
    chunk = max(1, _CHUNK_ELEMENTS // (len(sets.maxrow) * A.shape[1]))
    return _in_blocks(lambda a_, A_, b_: _select(a_, A_, b_, K, sets, tol), (a, A, b), chunk)


def _split_multipliers(lam_full, K: int, m: int, has_low: bool, has_high: bool):
    """(B, n) multipliers of A x <= b -> rows (B, K) and box (B, m, 2) [low, high]."""
    if isinstance(lam_full, torch.Tensor):
        zeros, stack = lam_full.new_zeros((lam_full.shape[0], m)), torch.stack
    else:
        zeros, stack = np.zeros((lam_full.shape[0], m), dtype=lam_full.dtype), np.stack
    high_l = lam_full[:, K : K + m] if has_high else zeros
    start = K + m * has_high
    low_l = lam_full[:, start : start + m] if has_low else zeros
    return lam_full[:, :K], stack([low_l, high_l], -1)


def _clip_support(a, low, high, K: int) -> np.ndarray:
    """The active set of clip(a) in the padded layout of :class:`_ActiveSets`: slot j is the bound that clips
    coordinate j, else the padding index n + j."""
    B, m = a.shape
    n = K + m * ((low is not None) + (high is not None))
    j = np.arange(m)
    sup = np.empty((B, m), dtype=np.int64)
    sup[:] = n + j
    if high is not None:
        np.copyto(sup, K + j, where=a > high)
    if low is not None:
        np.copyto(sup, K + m * (high is not None) + j, where=a < low)
    return sup


def _fast_path(x, a, G, h, low, high, tol):
    """The common cases, where x = clip(a) is the projection (unit rows); returns ``(ok, k*)`` per instance.

    Row k alone is infeasible over the box when ``min_{low <= x <= high} G_k x = sum_j min(G_kj low_j, G_kj high_j)``
    exceeds h_k, so no prefix that holds it is feasible and k* <= k for the first such k (k_inf). If clip(a)
    satisfies every row before k_inf, that prefix is feasible and its projection is clip(a): k* = k_inf
    (k_inf = K when no row is infeasible on its own: the plain case "clip(a) satisfies every row").
    Without a two-sided box only a zero row with h_k < 0 is infeasible on its own.
    """
    K = G.shape[1]
    nonzero = _max_last(np.abs(G)) > 0
    size = np.sqrt(_sum_last(a * a)) + np.sqrt(_sum_last((x - a) ** 2))
    slack = _slack(h, size[:, None], nonzero, tol)
    violated = np.einsum("bkm,bm->bk", G, x) - h > slack
    if low is None or high is None:
        alone_infeasible = ~nonzero & (h < 0)
    else:
        box_min = np.minimum(G * low[:, None, :], G * high[:, None, :])  # low, high: (B, m)
        alone_infeasible = _sum_last(box_min) - h > slack
    k_inf = np.where(alone_infeasible.any(axis=1), alone_infeasible.argmax(axis=1), K)
    ok = ~(violated & (np.arange(K) < k_inf[:, None])).any(axis=1)
    return ok, k_inf


def _near_dependent(A: np.ndarray, K: int) -> np.ndarray:
    """Instances (B,) with two unit normals of A (B, n, m) (rows 0..K-1, then box faces) whose sine lies in
    [DEPENDENT_SINE, NEAR_DEPENDENT_SINE): closer than the enumeration's normal equations resolve, yet not parallel
    (their vertex exists, far away). Pairs only: in m >= 3 three normals can be nearly dependent without a close
    pair, which this test does not see. Box faces are orthogonal or opposite to each other, so only pairs with a
    row are tested; |cos| >= 1 - NEAR_DEPENDENT_SINE**2 is a pre-filter (a close pair has 1 - |cos| < 5e-13)."""
    B = A.shape[0]
    rows = A[:, :K]
    P = np.abs(rows @ np.swapaxes(A, 1, 2))  # (B, K, n): every row against every constraint
    P[:, range(K), range(K)] = 0.0
    out = np.zeros(B, dtype=bool)
    close = np.argwhere(P >= 1.0 - NEAR_DEPENDENT_SINE**2)  # 1 - |cos| ~ sine^2 / 2
    close = close[close[:, 1] < close[:, 2]]  # each pair once (row i < constraint j)
    if len(close):
        ui, uj = A[close[:, 0], close[:, 1]], A[close[:, 0], close[:, 2]]
        w = ui - np.einsum("km,km->k", ui, uj)[:, None] * uj  # accurate where 1 - cos^2 is not
        sine = np.sqrt(np.einsum("km,km->k", w, w))
        out[close[(sine >= DEPENDENT_SINE) & (sine < NEAR_DEPENDENT_SINE), 0]] = True
    return out


def _scaled_problem(a, G, h, low, high, x, tol):
    """The scaled unit-row problem of instances whose clip x = clip(a) misses a row, and the fast path's verdict
    on it: ``(G_hat, h_hat, |G_k|, s, a_hat, low_hat, high_hat, easy, k_easy)``."""
    Gn, hn, norms = _unit_rows(G, h)
    s = _instance_scale(a, hn, norms, low, high)
    sc = lambda v: None if v is None else v / s[:, None]  # noqa: E731
    a_s, h_s, lo_s, hi_s = sc(a), hn / s[:, None], sc(low), sc(high)
    easy, k_easy = _fast_path(x / s[:, None], a_s, Gn, h_s, lo_s, hi_s, tol)
    return Gn, h_s, norms, s, a_s, lo_s, hi_s, easy, k_easy


def _enumerable(Gn, h_s, lo_s, hi_s, K: int):
    """``(A, b, enumerable)``: the constraints A x <= b of scaled instances, and which of them the enumeration
    solves (not those with nearly dependent normals, whose vertices its normal equations lose)."""
    A, b = _constraints(Gn, h_s, lo_s, hi_s)
    return A, b, ~_near_dependent(A, K)


def _solve(a, G, h, low, high, tol, sets: _ActiveSets, need_support: bool = False):
    """Algorithm 1 for a float64 batch: ``(a*, k*, support, row multipliers, box multipliers)`` (the support, in
    the padded layout of :class:`_ActiveSets`, only with ``need_support``).

    The cheap cases first (clip(a) is the answer); the rest is solved on the scaled unit-row problem
    (:func:`_unit_rows`, :func:`_instance_scale`), by the dual active-set method for a few instances and by the
    enumeration for many, and mapped back: x = s x_hat, lambda_k = 2 s nu_k / |G_k|, mu = 2 s nu.
    """
    B, K, m = G.shape
    has_low, has_high = low is not None, high is not None
    n = sets.n
    action = np.clip(a, low, high) if has_low or has_high else a.copy()
    kstar = np.full(B, K, dtype=np.int64)
    Gx = np.matmul(G, action[..., None])[..., 0]
    todo = np.flatnonzero(~(Gx <= h).all(axis=1))  # the rollout's usual case: clip(a) meets every row exactly
    support = _clip_support(a, low, high, K) if need_support else None
    nu = np.zeros((B, n))
    if high is not None:
        nu[:, K : K + m] = np.maximum(a - high, 0)  # stationarity of the clip: x - a = -nu n
    if low is not None:
        nu[:, K + m * has_high : n] = np.maximum(low - a, 0)
    take = lambda i, *arrays: tuple(None if v is None else v[i] for v in arrays)  # noqa: E731
    few = todo  # the instances for the plain-Python dual active-set method
    if todo.size > _SMALL_BATCH:
        Gn, h_s, norms, s, a_s, lo_s, hi_s, easy, k_easy = _in_blocks(
            lambda *v: _scaled_problem(*v, tol), take(todo, a, G, h, low, high, action), _BLOCK)
        kstar[todo] = k_easy
        hard = np.flatnonzero(~easy)
        enumerate_ = np.zeros(hard.size, dtype=bool)  # the rest: few corrections, or nearly dependent normals
        if hard.size > _SMALL_BATCH:  # many corrections: the enumeration, vectorised
            A, b, enumerate_ = _in_blocks(lambda *v: _enumerable(*v, K), take(hard, Gn, h_s, lo_s, hi_s), _BLOCK)
            if enumerate_.sum() <= _SMALL_BATCH:
                enumerate_[:] = False
        few = todo[hard[~enumerate_]]  # the dual active-set method
        if enumerate_.any():
            hard, A, b = hard[enumerate_], A[enumerate_], b[enumerate_]
            idx = todo[hard]
            best, k, x, nu_s = _select_batch(a_s[hard], A, b, K, sets, tol)
            nu_h = np.zeros((hard.size, n + m))
            nu_h[np.arange(hard.size)[:, None], sets.support[best]] = nu_s  # padding lands in columns n..
            sh = s[hard][:, None]
            action[idx], kstar[idx] = x * sh, k
            if need_support:
                support[idx] = sets.support[best]
            scale = np.concatenate([np.where(norms[hard] > 0, norms[hard], 1.0), np.ones((hard.size, n - K))], axis=1)
            nu[idx] = nu_h[:, :n] * sh / scale
    if few.size:  # few corrections (a rollout over envs); the dual active-set method covers the shortcuts' cases
        action[few], kstar[few], sup, nu[few] = _solve_few(*take(few, a, G, h, low, high), tol)
        if need_support:
            support[few] = sup
    if has_low or has_high:  # the box holds exactly (a*'s bound coordinates equal the bound)
        np.clip(action, low, high, out=action)
    lam_rows, lam_box = _split_multipliers(2 * nu, K, m, has_low, has_high)
    return action, kstar, support, lam_rows, lam_box


def _project_numpy(a, G, h, low, high, tol) -> ProjectionResult:
    B, K, m = G.shape
    sets = _active_sets(m, K, low is not None, high is not None)  # also enforces the size limit on every path
    f64 = lambda v: None if v is None else np.broadcast_to(np.asarray(v, np.float64), (B, m))  # noqa: E731
    action, kstar, _, lam_rows, lam_box = _solve(a.astype(np.float64, copy=False), G.astype(np.float64, copy=False),
                                                 h.astype(np.float64, copy=False), f64(low), f64(high), tol, sets)
    out = lambda v: v.astype(a.dtype, copy=False)  # noqa: E731
    return ProjectionResult(out(action), out(lam_rows), out(lam_box), kstar)


def _is_single(a, G, h, low, high) -> bool:
    """Whether the numpy inputs are one well-shaped instance: a (1, m), G (1, K, m), h (1, K), box (m,) or (1, m)."""
    if a.ndim != 2 or a.shape[0] != 1 or a.shape[1] == 0 or G.ndim != 3 or G.shape[0] != 1:
        return False
    m = a.shape[1]
    return (G.shape[2] == m and h.shape == (1, G.shape[1])
            and all(v is None or v.shape == (m,) or v.shape == (1, m) for v in (low, high)))


def _clip_list(x: list, lo: list, hi: list) -> list:
    """np.clip(x, lo, hi) = min(max(x, lo), hi) on plain lists (an empty bound list: no bound)."""
    out = list(x)
    for bound, beyond in ((lo, operator.lt), (hi, operator.gt)):
        for j, v in enumerate(bound):
            if beyond(out[j], v):
                out[j] = v
    return out


def _project_single(a, G, h, low, high, tol) -> ProjectionResult | None:
    """One numpy instance (B = 1: a rollout with one env) in plain Python from its inputs to its outputs, the same
    operations as :func:`_solve` on a batch of one: the clip, the exact test that it meets every row, else the dual
    active-set method. ``None`` where an input is not finite or the box is empty (the batched path then raises the
    error that names it, or, for finite numbers whose sum overflows, solves it)."""
    K, m = G.shape[1], G.shape[2]
    a_l, G_l, h_l = a[0].tolist(), G[0].tolist(), h[0].tolist()
    hi_l = [] if high is None else high.reshape(m).tolist()
    lo_l = [] if low is None else low.reshape(m).tolist()
    if not math.isfinite(sum(a_l) + sum(map(sum, G_l)) + sum(h_l) + sum(hi_l) + sum(lo_l)):
        return None
    if any(lo > hi for lo, hi in zip(lo_l, hi_l)):
        return None
    _active_sets(m, K, low is not None, high is not None)  # the size limit of every path
    x = _clip_list(a_l, lo_l, hi_l)
    if all(_dot(g, x) <= hk for g, hk in zip(G_l, h_l)):  # the rollout's usual case: clip(a) meets every row
        kstar, lam = K, [0.0] * K + [max(c - v, 0.0) for c, v in zip(a_l, hi_l)] + [max(v - c, 0.0) for c, v in zip(a_l, lo_l)]
    else:
        x, kstar, _, lam = _solve_one(a_l, G_l, h_l, hi_l, lo_l, _box_rows(m, low is not None, high is not None), tol)
        x = _clip_list(x, lo_l, hi_l)  # the box holds exactly
    lam_high = lam[K : K + len(hi_l)] if hi_l else [0.0] * m
    lam_low = lam[K + len(hi_l) :] if lo_l else [0.0] * m
    out = lambda v: np.array(v, dtype=a.dtype)  # noqa: E731
    return ProjectionResult(out([x]), out([[2 * v for v in lam[:K]]]),
                            out([[[2 * lo, 2 * hi] for lo, hi in zip(lam_low, lam_high)]]), np.array([kstar], np.int64))


_UNROLLED_M = 4  # the backward factorises faces of up to this many normals elementwise (no LAPACK call)


def _face_solve(M: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve the SPD systems M nu = r, M (B, m, m) float64 (the lower triangle is read): ``(nu, singular)``, where
    ``singular`` (B,) marks a Cholesky pivot that is not positive (normals dependent to float64; nu there is finite
    but meaningless). Up to m = 4 by Cholesky unrolled over the batch (elementwise numpy operations: batched LAPACK
    calls on tiny matrices cost more in dispatch than they compute at small B); beyond, ``torch.linalg``."""
    m = M.shape[-1]
    if m > _UNROLLED_M:
        Mt = torch.from_numpy(M)
        singular = torch.linalg.cholesky_ex(Mt)[1] != 0
        eye = torch.eye(m, dtype=Mt.dtype).expand_as(Mt)
        nu = torch.linalg.solve(torch.where(singular[:, None, None], eye, Mt), torch.from_numpy(r))
        return nu.numpy(), singular.numpy()
    L = [[None] * m for _ in range(m)]
    singular = None
    for j in range(m):
        d = M[:, j, j] - _sum_squares([L[j][k] for k in range(j)]) if j else M[:, j, j]
        bad = ~(d > 0)
        singular = bad if singular is None else singular | bad
        # torch's square root, whose last bit can differ from numpy's: the torch path's numbers
        L[j][j] = torch.sqrt(torch.from_numpy(np.where(bad, 1.0, d))).numpy()
        for i in range(j + 1, m):
            dot = M[:, i, j] - sum(L[i][k] * L[j][k] for k in range(j)) if j else M[:, i, j]
            L[i][j] = dot / L[j][j]
    y = [None] * m
    for i in range(m):
        y[i] = (r[:, i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i] if i else r[:, i] / L[i][i]
    nu = [None] * m
    for i in reversed(range(m)):
        rest = y[i] - sum(L[k][i] * nu[k] for k in range(i + 1, m)) if i + 1 < m else y[i]  # (y - 0.0 is y)
        nu[i] = rest / L[i][i]
    return np.stack(nu, axis=1), singular


@functools.lru_cache(maxsize=64)
def _box_faces(m: int, has_high: bool, has_low: bool) -> np.ndarray:
    """The box faces' normals in constraint order (+e_j for high, -e_j for low), then a zero row for padding slots:
    ``(m * (has_high + has_low) + 1, m)``, read-only (shared by every call)."""
    faces = np.concatenate([np.eye(m)] * has_high + [-np.eye(m)] * has_low + [np.zeros((1, m))])
    faces.flags.writeable = False
    return faces


def _face_norms(N: np.ndarray) -> np.ndarray:
    """The row norms of N (B, s, m), 1 for a zero row: :func:`base._row_norms_torch`'s numbers (its elementwise steps
    in numpy, its ``vector_norm`` in torch, whose rounding they keep) without its autograd."""
    big = np.maximum(_max_last(np.abs(N)), np.finfo(np.float64).tiny)[..., None]
    norms = torch.linalg.vector_norm(torch.from_numpy(N / big), dim=-1).numpy() * big[..., 0]
    return np.where(norms > 0, norms, 1.0)


def _project_exact_torch(a, G, h, low, high, tol) -> ProjectionResult:
    """The exact method for torch tensors: the selection of :func:`_solve` (float64, on the host) gives a*, k* and
    the multipliers, bit for bit those of the numpy path; :class:`_FaceProjection` gives their exact gradients."""
    lam_rows, lam_box, action, kstar = _FaceProjection.apply(a, G, h, low, high, tol)
    return ProjectionResult(action, lam_rows, lam_box, kstar)


def _host(t: torch.Tensor | None) -> np.ndarray | None:
    """A tensor's values as a float64 numpy array on the host (no copy where it already is one)."""
    return None if t is None else t.detach().cpu().numpy().astype(np.float64, copy=False)


class _FaceProjection(torch.autograd.Function):
    """a* and its multipliers as a differentiable function of (a, G, h, low, high): on the active face of the
    selection (constraints N x = b_S, unnormalised rows, multipliers nu = lambda / 2 of 1/2 ||x - a||^2),

        x = a - N^T nu,    nu = (N N^T)^{-1} (N a - b_S).

    Given dL/dx = g and dL/dnu = q, with y = (N N^T)^{-1} (N g - q):

        dL/da = g - N^T y,    dL/db_S = y,    dL/dN_i = -(y_i x + nu_i dL/da),

    computed in float64 on the host, where the selection ran (numpy, with torch's batched products and row norms),
    with unit rows (N = D N_hat, y = y_hat / D), and returned on the inputs' device. Where the active normals are
    dependent to float64 (a Cholesky pivot of N_hat N_hat^T not positive) the instance has no gradient."""

    @staticmethod
    def forward(ctx, a, G, h, low, high, tol):
        B, K, m = G.shape
        sets = _active_sets(m, K, low is not None, high is not None)
        x, kstar, support, lam_rows, lam_box = _solve(_host(a), _host(G), _host(h), _host(low), _host(high), tol, sets,
                                                      need_support=True)
        dev = lambda v, dtype=a.dtype: torch.from_numpy(v).to(device=a.device, dtype=dtype)  # noqa: E731
        out = dev(lam_rows), dev(lam_box), dev(x), dev(kstar, torch.int64)
        ctx.mark_non_differentiable(out[3])
        ctx.set_materialize_grads(False)  # an output the loss does not use gets None, not a tensor of zeros
        ctx.save_for_backward(a, G, h, low, high)  # (autograd's check that they are not changed in place)
        ctx.face = x, lam_rows, lam_box, support
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_rows, g_box, g_x, _):
        a, G, h, low, high = ctx.saved_tensors
        x, lam_rows, lam_box, sup = ctx.face
        B, K, m = G.shape
        has_low, has_high = low is not None, high is not None
        n = K + m * (has_low + has_high)  # constraint order: rows, high, low
        lam = [lam_rows] + ([lam_box[..., 1]] if has_high else []) + ([lam_box[..., 0]] if has_low else [])
        pad = lambda parts, v: np.concatenate([*parts, np.full((B, 1), v)], 1)  # noqa: E731
        real = sup < n
        mask = real.astype(np.float64)
        idx = np.where(real, sup, n)  # slot -> constraint; n: a zero row for padding
        rows = np.arange(B)
        slot = rows[:, None]  # (slot, idx): instance b's slot -> its constraint
        N = _box_faces(m, has_high, has_low)[np.maximum(idx - K, 0)]  # (B, slots, m): the normals of the active face
        if K:
            N = np.where((idx < K)[..., None], _host(G)[slot, np.minimum(idx, K - 1)], N)
        nrm = _face_norms(N)  # 1 on the padded (zero) slots
        N = N / nrm[..., None] * mask[..., None]  # unit normals of the active face
        nu = pad(lam, 0.0)[slot, idx] * mask / 2
        g_t = torch.zeros((B, m), dtype=torch.float64) if g_x is None else g_x.detach().cpu().to(torch.float64)
        g = g_t.numpy()
        N_t = torch.from_numpy(N)
        unit = np.zeros((B, m * m))
        unit[:, :: m + 1] = 1.0 - mask  # the diagonal
        unit = unit.reshape(B, m, m)
        gram = (N_t @ N_t.transpose(1, 2)).numpy() + unit
        rhs = (N_t @ g_t[..., None])[..., 0].numpy()
        if g_rows is not None or g_box is not None:  # (without, dL/dnu is +0.0 and rhs - 0.0 is rhs)
            zero = lambda v, shape: np.zeros(shape) if v is None else _host(v)  # noqa: E731
            g_box = zero(g_box, (B, m, 2))
            dlam = [zero(g_rows, (B, K))] + ([g_box[..., 1]] if has_high else []) + ([g_box[..., 0]] if has_low else [])
            rhs = rhs - pad(dlam, 0.0)[slot, idx] * mask * 2 / nrm  # dL/dnu = 2 dL/dlambda
        y_hat, singular = _face_solve(gram, rhs)
        keep = (~singular).astype(np.float64)[:, None]
        y_hat = y_hat * mask * keep
        da = (g - (N_t.transpose(1, 2) @ torch.from_numpy(y_hat)[..., None])[..., 0].numpy()) * keep
        y = y_hat / nrm
        dN = -(y[..., None] * x[:, None, :] + nu[..., None] * da[:, None, :])  # (B, slots, m)
        dA, db = np.zeros((B, n + 1, m)), np.zeros((B, n + 1))
        for k in range(m):  # an instance's real slots hold distinct constraints; padding lands in column n
            dA[rows, idx[:, k]] += dN[:, k]
            db[rows, idx[:, k]] += y[:, k]
        cast = lambda v, i, like: (None if like is None or not ctx.needs_input_grad[i]  # noqa: E731
                                   else torch.from_numpy(v).to(device=like.device, dtype=like.dtype))
        d_low = -db[:, K + m * has_high : n] if has_low else None
        d_high = db[:, K : K + m] if has_high else None
        return (cast(da, 0, a), cast(dA[:, :K], 1, G), cast(db[:, :K], 2, h), cast(d_low, 3, low),
                cast(d_high, 4, high), None)
