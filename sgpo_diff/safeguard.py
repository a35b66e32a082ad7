"""The safeguard of SGPO: Algorithm 1, the projection of eq. 8, as an exact differentiable layer.

Given a sampled action ``a`` and look-ahead rows ``G_i a* <= h_i`` (nearest horizon first; for SGPO
``G_i = g_i(s)`` and ``h_i = d_step - c_step(s) - b_i(s)``, see :func:`safeguard_rows`), the safeguard returns

    k*  = the largest k such that  P_k = {x : G_i x <= h_i for i < k,  low <= x <= high}  is non-empty
    a*  = argmin_{x in P_k*} ||x - a||^2                                   (eq. 8 over the kept prefix)

Rows i >= k* are dropped, farthest horizon first (Algorithm 1, lines 3-9). Without ``low``/``high`` the sets are
in R^m, as in the paper's eq. 8 (SGPO then clips a* to the action box itself). With a box, the box is never
dropped, and with every row dropped a* is ``a`` clipped to the box. The KKT conditions of the kept problem read

    2 (a* - a) + sum_i lam_i G_i + sum_j (mu_high_j - mu_low_j) e_j = 0,   lam, mu >= 0,
    lam_i (G_i a* - h_i) = 0,   mu_low_j (low_j - a*_j) = 0,   mu_high_j (a*_j - high_j) = 0.

Two methods solve the same problem:

* ``method="exact"`` enumerates active sets. The optimum of a strictly convex QP over a polyhedron is the
  projection onto the affine hull of some set S of at most m active constraints with linearly independent
  normals, ``x_S = a - A_S^T (A_S A_S^T)^{-1} (A_S a - b_S)``. Every such S is a *candidate*; a candidate
  that satisfies all constraints of P_k is a point of P_k, the optimum is a candidate, so the optimum is the
  feasible candidate of smallest distance (ties broken towards non-negative multipliers). The same candidates
  decide feasibility: P_k is non-empty iff some candidate using rows < k satisfies rows < k and the box, so
  k* = max over candidates of the index of their first violated row. The selection runs in vectorised numpy
  without autograd; the chosen active set is then re-solved in torch so that gradients with respect to
  ``a``, ``G``, ``h``, ``low`` and ``high`` are exact (the Jacobian of the projection on its active face).
  With numpy inputs the whole path stays in numpy: the batch-1 rollout path with no torch overhead.
  A few instances (a rollout step) take the dual active-set method of Goldfarb and Idnani instead.
* ``method="cvxpylayers"`` solves the kept problem with a DPP ``CvxpyLayer`` (built once per shape, cached).
  The prefix k* is decided *before* the layer solves, by LP feasibility checks (scipy's HiGHS), because an
  infeasible instance makes the conic solver return garbage and can fail a whole batch; dropped rows are
  replaced by the trivially satisfied row ``0 . x <= 1``. The returned actions are checked for feasibility.
  Multipliers are recovered from the solution by non-negative least squares on the stationarity condition
  (no gradient flows through them).

Both decide on the same scaled problem, in float64 whatever the input dtype: unit rows (the projection is
invariant to scaling a row by a positive factor) and every number divided by a power of two near the
instance's largest |a|, |h_k| or bound (exact, and equivariant under scaling the whole problem). A constraint
counts as met by a candidate x within ``tol (|h_k| + |a| + |x - a|)``, the size of the terms its residual is
computed from; a zero row exactly when h_k >= 0.
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
from dataclasses import dataclass
from math import comb
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = ["ProjectionResult", "SafeguardLayer", "num_active_sets", "project", "safeguard_rows"]

METHODS = ("exact", "cvxpylayers")
MAX_ACTIVE_SETS = 5000  # beyond this the enumeration is too slow; use method="cvxpylayers"
_CHUNK_ELEMENTS = 1 << 18  # candidates x constraints x batch elements per vectorised chunk
_SMALL_BATCH = 8  # numpy batches with at most this many hard instances use the dual active-set method
_DUAL_PENALTY = 1e30  # added to a candidate's distance when its multipliers are negative (a tie-break)


@dataclass
class ProjectionResult:
    """Output of :func:`project`. Arrays are torch tensors for torch input, numpy arrays for numpy input."""

    action: Any  # (B, m) corrected actions a*
    multipliers: Any  # (B, K) KKT multipliers of the look-ahead rows (0 for dropped rows)
    box_multipliers: Any  # (B, m, 2) multipliers of the low [..., 0] and high [..., 1] bounds
    num_kept: Any  # (B,) length of the kept prefix of rows, 0..K


def safeguard_rows(g: torch.Tensor, b: torch.Tensor, c_step: torch.Tensor, d_step: float):
    """Rows of eq. 8, ``g_i(s)^T a* + b_i(s) + c_step(s) <= d_step``, as ``G a* <= h``.

    ``g``: (B, K, m) look-ahead gradients, ``b``: (B, K) offsets, ``c_step``: (B,). Returns ``(G, h)``.
    """
    return g, d_step - c_step[..., None] - b


# --------------------------------------------------------------------------------------------------------
# Input checking


def _shape_error(name: str, got: tuple, expected: str) -> ValueError:
    return ValueError(f"{name} has shape {tuple(got)}; expected {expected}")


def _check_finite(name: str, x: np.ndarray, dims: str, sizes: tuple) -> None:
    """Raise naming ``name``, the first offending batch index and the expected shape ``dims = sizes``."""
    if math.isfinite(x.sum()):  # NaN or Inf anywhere makes the sum non-finite (overflow: check properly)
        return
    finite = np.isfinite(x)
    if not finite.all():
        bad = int(np.flatnonzero(~finite.reshape(x.shape[0], -1).all(axis=1))[0]) if x.ndim > 1 else 0
        raise ValueError(f"{name} contains NaN or Inf at batch index {bad} ({name} must be finite, shape {dims} = {sizes})")


def _validate(a: np.ndarray, G: np.ndarray, h: np.ndarray, low, high) -> tuple:
    """Check shapes and values; return low/high as given, (m,) or (B, m) (or None)."""
    if a.ndim != 2:
        raise _shape_error("a", a.shape, "(B, m): a batch of B actions of dimension m")
    B, m = a.shape
    if m == 0:
        raise _shape_error("a", a.shape, "(B, m) with m >= 1")
    if G.ndim != 3 or G.shape[0] != B or G.shape[2] != m:
        raise _shape_error("G", G.shape, f"(B, K, m) = ({B}, K, {m}) to match a of shape {a.shape}")
    K = G.shape[1]
    if h.shape != (B, K):
        raise _shape_error("h", h.shape, f"(B, K) = ({B}, {K}) to match G of shape {G.shape}")
    if not math.isfinite(a.sum() + G.sum() + h.sum()):  # one test for the common all-finite case
        _check_finite("a", a, "(B, m)", (B, m))
        _check_finite("G", G, "(B, K, m)", (B, K, m))
        _check_finite("h", h, "(B, K)", (B, K))
    bounds = []
    for name, v in (("low", low), ("high", high)):
        if v is None:
            bounds.append(None)
            continue
        if v.shape != (m,) and v.shape != (B, m):
            raise _shape_error(name, v.shape, f"(m,) = ({m},) or (B, m) = ({B}, {m})")
        _check_finite(name, v, "(m,) or (B, m)", v.shape)
        bounds.append(v)
    low, high = bounds
    if low is not None and high is not None and (low > high).any():
        low, high = np.broadcast_to(low, (B, m)), np.broadcast_to(high, (B, m))
        i, j = (int(t[0]) for t in np.nonzero(low > high))
        raise ValueError(
            f"low > high at batch index {i}, coordinate {j} (low={low[i, j]!r}, high={high[i, j]!r}); "
            "the action box must satisfy low <= high"
        )
    return low, high


# --------------------------------------------------------------------------------------------------------
# Active-set enumeration (method="exact")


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
    ok = np.ones(r[0].shape, dtype=bool)
    for j in range(s):
        d = M[j][j] - sum(L[j][k] * L[j][k] for k in range(j)) if j else M[j][j]
        ok &= d > eps
        L[j][j] = np.sqrt(np.where(d > eps, d, 1.0))
        for i in range(j + 1, s):
            dot = M[i][j] - sum(L[i][k] * L[j][k] for k in range(j)) if j else M[i][j]
            L[i][j] = dot / L[j][j]
    y = [None] * s
    for i in range(s):
        y[i] = (r[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i] if i else r[i] / L[i][i]
    nu = [None] * s
    for i in reversed(range(s)):
        rest = sum(L[k][i] * nu[k] for k in range(i + 1, s)) if i + 1 < s else 0.0
        nu[i] = (y[i] - rest) / L[i][i]
    return nu, ok


DEFAULT_TOL = 1e-9  # relative feasibility tolerance; every decision is taken in float64 (see _tolerance_doc)


def _unit_rows(G: np.ndarray, h: np.ndarray):
    """Rows scaled to unit norm (zero rows stay zero): ``(G_k / |G_k|, h_k / |G_k|, |G_k|)``, overflow-safe.

    The projection and the prefix rule are invariant to scaling a row by a positive factor, so the solvers
    only ever see unit rows.
    """
    big = np.abs(G).max(axis=-1, initial=0.0)
    safe_big = np.where(big > 0, big, 1.0)
    Gs = G / safe_big[..., None]
    norms = np.sqrt(np.einsum("...m,...m->...", Gs, Gs)) * safe_big
    safe = np.where(norms > 0, norms, 1.0)
    return G / safe[..., None], h / safe, norms


def _row_norms_torch(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_unit_rows`' row norms in torch (overflow-safe, differentiable): ``(norms, norms with 0 -> 1)``."""
    big = A.detach().abs().amax(dim=-1, keepdim=True).clamp_min(torch.finfo(A.dtype).tiny)
    norms = torch.linalg.vector_norm(A / big, dim=-1) * big[..., 0]
    return norms, torch.where(norms > 0, norms, torch.ones_like(norms))


def _instance_scale(a, hn, norms, low, high) -> np.ndarray:
    """A power of two per instance near max(|a|, |h_k| of the non-zero rows, |box|); 1 where all are zero.

    Dividing by it is exact, keeps every number of the scaled problem below 1 in magnitude (no overflow in
    the squared terms at any scale) and makes the solver's arithmetic the same at every scale.
    """
    v = np.abs(a).max(axis=1, initial=0.0)
    v = np.maximum(v, np.where(norms > 0, np.abs(hn), 0.0).max(axis=1, initial=0.0))
    for bound in (low, high):
        if bound is not None:
            v = np.maximum(v, np.abs(bound).max(axis=1, initial=0.0))
    return np.where(v > 0, np.ldexp(1.0, np.frexp(v)[1]), 1.0)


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
    P = np.zeros((n + m, n + m, B))  # indices n.. : the virtual padding constraints
    P[:n, :n] = (A @ np.swapaxes(A, 1, 2)).transpose(1, 2, 0)
    P[range(n, n + m), range(n, n + m)] = 1.0
    r = np.zeros((n + m, B))
    r[:n] = (np.einsum("bnm,bm->bn", A, a) - b).T
    nonzero = (np.abs(A).max(axis=2) > 0).T  # (n, B)

    sup = sets.support
    M = [[P[sup[:, i], sup[:, j]] for j in range(m)] for i in range(m)]  # (C, B) each
    rS = [r[sup[:, i]] for i in range(m)]
    nu, independent = _spd_solve(M, rS, 1e-12)
    resid = r[None, :n] - nu[0][:, None, :] * P[sup[:, 0], :n]  # (C, n, B): A x_S - b
    for k in range(1, m):
        resid -= nu[k][:, None, :] * P[sup[:, k], :n]
    dist2 = sum(nu[k] * rS[k] for k in range(m))  # (C, B)
    size = np.sqrt((a * a).sum(axis=1))[None] + np.sqrt(np.abs(dist2))  # |a| + |x_S - a|
    slack = tol * (np.abs(b).T[None] + size[:, None, :]) * nonzero[None]
    violated = resid > slack

    row_bad = violated[:, :K]
    first_bad = np.where(row_bad.any(axis=1), row_bad.argmax(axis=1), K)  # (C, B), K: no row violated
    usable = independent & ~violated[:, K:].any(axis=1) & (first_bad > sets.maxrow[:, None])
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


def _select_batch(a, A, b, K, sets, tol):
    """:func:`_select` over the batch in chunks that keep the candidate arrays in cache."""
    B, n, _ = A.shape
    chunk = max(1, _CHUNK_ELEMENTS // (len(sets.maxrow) * n))
    if B <= chunk:
        return _select(a, A, b, K, sets, tol)
    parts = [_select(a[i : i + chunk], A[i : i + chunk], b[i : i + chunk], K, sets, tol) for i in range(0, B, chunk)]
    return tuple(np.concatenate(p) for p in zip(*parts))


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
    sup = np.broadcast_to(n + np.arange(m), (B, m)).copy()
    if high is not None:
        sup = np.where(a > high, K + np.arange(m), sup)
    if low is not None:
        sup = np.where(a < low, K + m * (high is not None) + np.arange(m), sup)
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
    nonzero = np.abs(G).max(axis=-1, initial=0.0) > 0
    size = np.sqrt((a * a).sum(axis=1)) + np.sqrt(((x - a) ** 2).sum(axis=1))
    slack = tol * (np.abs(h) + size[:, None]) * nonzero  # the test of _select
    violated = np.einsum("bkm,bm->bk", G, x) - h > slack
    if low is None or high is None:
        alone_infeasible = ~nonzero & (h < 0)
    else:
        box_min = np.minimum(G * low[:, None, :], G * high[:, None, :])  # low, high: (B, m)
        alone_infeasible = box_min.sum(axis=-1) - h > slack
    k_inf = np.where(alone_infeasible.any(axis=1), alone_infeasible.argmax(axis=1), K)
    ok = ~(violated & (np.arange(K) < k_inf[:, None])).any(axis=1)
    return ok, k_inf


def _dot(u, v) -> float:
    return sum(map(operator.mul, u, v))


def _solve_small(M: list, c: list) -> list:
    """Gaussian elimination with partial pivoting on a tiny dense system (plain Python lists)."""
    s = len(c)
    if s == 1:
        return [c[0] / M[0][0]]
    if s == 2:
        det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
        return [(c[0] * M[1][1] - c[1] * M[0][1]) / det, (c[1] * M[0][0] - c[0] * M[1][0]) / det]
    T = [list(row) + [ci] for row, ci in zip(M, c)]
    for j in range(s):
        p = max(range(j, s), key=lambda i: abs(T[i][j]))
        T[j], T[p] = T[p], T[j]
        for i in range(j + 1, s):
            f = T[i][j] / T[j][j]
            T[i] = [tij - f * tjj for tij, tjj in zip(T[i], T[j])]
    x = [0.0] * s
    for i in reversed(range(s)):
        x[i] = (T[i][s] - sum(T[i][k] * x[k] for k in range(i + 1, s))) / T[i][i]
    return x


class _Slack:
    """The feasibility test of :func:`_select` for the plain-Python path: row i is violated at x when
    ``A_i x - b_i > tol (|b_i| + |a| + |x - a|)``; a zero row when ``b_i < 0``, exactly."""

    def __init__(self, a: list, A: list, b: list, tol: float) -> None:
        self.a, self.b, self.tol = a, b, tol
        self.norm_a = math.sqrt(_dot(a, a))
        self.zero = [not any(row) for row in A]

    def base(self, x: list) -> float:
        """|a| + |x - a|, the part of the tolerance that depends on x."""
        return self.norm_a + math.sqrt(sum((xc - ac) ** 2 for xc, ac in zip(x, self.a)))

    def excess(self, A: list, x: list, i: int, base: float | None = None) -> float:
        """A_i x - b_i minus the tolerance (``base``: :meth:`base` of x, if already computed): > 0 iff violated."""
        v = _dot(A[i], x) - self.b[i]
        if self.zero[i]:
            return v
        return v - self.tol * (abs(self.b[i]) + (self.base(x) if base is None else base))


def _dual_active_set(a: list, A: list, b: list, K: int, tol: float, max_iter: int = 200):
    """Algorithm 1 for one instance by the dual active-set method of Goldfarb and Idnani (plain Python).

    Solves  min 1/2 ||x - a||^2  over the box, then adds the look-ahead rows one by one, nearest horizon
    first, re-optimising from the previous optimum (dual feasibility is kept throughout). Adding a violated
    row p moves along  z = n_p - N (N^T N)^{-1} N^T n_p  (N: active normals) while the multipliers change by
    -(N^T N)^{-1} N^T n_p; when z = 0 and no multiplier can decrease, row p is inconsistent with the
    active constraints, so the prefix that ends with p is infeasible and the previous optimum is the
    answer. ``A`` rows are unit vectors (zero rows allowed), constraints K.. are the box faces.
    Returns ``(x, active, u, kept)`` with multipliers ``u`` of 1/2 ||x - a||^2 on the ``active`` indices.
    """
    n = len(A)
    slack = _Slack(a, A, b, tol)
    x, active, u = list(a), [], []
    for i in range(K, n):  # the box: its projection is the clip, multipliers from 2 (x - a) = -mu n
        j = (i - K) % len(a)  # face i bounds coordinate j, with normal +e_j (high) or -e_j (low)
        over = A[i][j] * a[j] - b[i]
        if over > 0:
            x[j] = b[i] * A[i][j]
            active.append(i)
            u.append(over)
    considered = list(range(K, n))
    for k in range(K):
        if slack.zero[k]:  # a zero row: satisfied iff 0 <= h
            if b[k] < 0:
                return x, active, u, k
            continue
        considered.append(k)
        if slack.excess(A, x, k) <= 0:
            continue  # the previous optimum satisfies row k: it stays optimal
        saved = (list(x), list(active), list(u))
        if not _dual_active_set_solve(x, active, u, A, b, considered, slack, max_iter):
            return (*saved, k)
    return x, active, u, K


def _dual_active_set_solve(x, active, u, A, b, considered, slack, max_iter) -> bool:
    """Goldfarb-Idnani iterations over ``considered`` (in place). False when they are infeasible."""
    m = len(x)
    for _ in range(max_iter):
        p, worst, base = -1, 0.0, slack.base(x)
        for i in considered:
            v = slack.excess(A, x, i, base)
            if v > worst and i not in active:
                p, worst = i, v
        if p < 0:
            return True
        n_p, u_p = A[p], 0.0
        while True:
            if active:
                N = [A[i] for i in active]
                r = _solve_small([[_dot(Ni, Nj) for Nj in N] for Ni in N], [_dot(Ni, n_p) for Ni in N])
                # m independent active normals span R^m: n_p lies in their span (exactly 0, whatever rounding says)
                z = [0.0] * m if len(active) >= m else [n_p[c] - sum(ri * Ni[c] for ri, Ni in zip(r, N)) for c in range(m)]
            else:
                r, z = [], list(n_p)
            zz = _dot(z, z)
            t2 = (_dot(n_p, x) - b[p]) / zz if zz > 1e-12 else float("inf")  # full step: row p active
            t1, drop = float("inf"), -1  # partial step: an active multiplier reaches zero
            for q, rq in enumerate(r):
                if rq > 1e-12 and u[q] / rq < t1:
                    t1, drop = u[q] / rq, q
            if t1 == float("inf") and t2 == float("inf"):
                return False  # n_p is a non-positive combination of active normals: infeasible
            t = min(t1, t2)
            if t2 < float("inf"):
                for c in range(m):
                    x[c] -= t * z[c]
            for q in range(len(u)):
                u[q] -= t * r[q]
            u_p += t
            if t2 <= t1:
                active.append(p)
                u.append(u_p)
                break
            del active[drop], u[drop]
    raise RuntimeError("the dual active-set method did not converge; use the batched exact path")


def _solve_few(a, G, h, low, high, tol):
    """Instances one by one with the dual active-set method, all in plain Python (a rollout step's few
    corrections): each is scaled as :func:`_unit_rows` and :func:`_instance_scale` do, with the same floating-point
    operations, solved, and mapped back. Returns ``(actions, kept, support, nu)`` in the original units: the support
    padded like :class:`_ActiveSets` and the multipliers ``nu`` (B, n) of 1/2 ||x - a||^2.
    """
    B, K, m = G.shape
    n = K + m * ((low is not None) + (high is not None))
    eye = [[float(j == c) for c in range(m)] for j in range(m)]
    box_rows = (eye if high is not None else []) + ([[-v for v in e] for e in eye] if low is not None else [])
    high_l = high.tolist() if high is not None else [[]] * B
    low_l = low.tolist() if low is not None else [[]] * B
    actions, kept, support, nu = [], [], [], []
    for a_i, G_i, h_i, hi_i, lo_i in zip(a.tolist(), G.tolist(), h.tolist(), high_l, low_l):
        rows, rhs, norms = [], [], []
        for g, hk in zip(G_i, h_i):  # unit rows (zero rows stay zero), overflow-safe
            big = max(map(abs, g))
            big = big if big > 0 else 1.0
            nk = math.sqrt(sum(v * v for v in (u / big for u in g))) * big
            safe = nk if nk > 0 else 1.0
            rows.append([u / safe for u in g])
            rhs.append(hk / safe)
            norms.append(safe)
        v = max(map(abs, a_i), default=0.0)
        v = max(v, max((abs(r) for r, row in zip(rhs, G_i) if any(row)), default=0.0))
        v = max(v, max(map(abs, hi_i), default=0.0), max(map(abs, lo_i), default=0.0))
        sc = math.ldexp(1.0, math.frexp(v)[1]) if v > 0 else 1.0  # the power of two of _instance_scale
        x, active, u, k = _dual_active_set([c / sc for c in a_i], rows + box_rows,
                                           [r / sc for r in rhs] + [c / sc for c in hi_i] + [-(c / sc) for c in lo_i],
                                           K, tol)
        lam = [0.0] * n
        for q, uq in zip(active, u):
            lam[q] = uq * sc / (norms[q] if q < K else 1.0)
        actions.append([c * sc for c in x])
        kept.append(k)
        support.append(active + list(range(n + len(active), n + m)))
        nu.append(lam)
    return (np.array(actions).reshape(B, m), np.array(kept, dtype=np.int64),
            np.array(support, dtype=np.int64).reshape(B, m), np.array(nu).reshape(B, n))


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
    few = todo  # the instances for the plain-Python dual active-set method
    if todo.size > _SMALL_BATCH:
        Gn, hn, norms = _unit_rows(G[todo], h[todo])
        lo_t, hi_t = (None if v is None else v[todo] for v in (low, high))
        s = _instance_scale(a[todo], hn, norms, lo_t, hi_t)
        sc = lambda v: None if v is None else v / s[:, None]  # noqa: E731
        a_s, h_s, lo_s, hi_s = sc(a[todo]), hn / s[:, None], sc(lo_t), sc(hi_t)
        easy, k_easy = _fast_path(action[todo] / s[:, None], a_s, Gn, h_s, lo_s, hi_s, tol)
        kstar[todo] = k_easy
        hard = np.flatnonzero(~easy)
        few = todo[hard] if hard.size <= _SMALL_BATCH else few[:0]
        if hard.size > _SMALL_BATCH:  # many corrections: the enumeration, vectorised
            idx = todo[hard]
            pick = lambda v: None if v is None else v[hard]  # noqa: E731
            A, b = _constraints(Gn[hard], h_s[hard], pick(lo_s), pick(hi_s))
            best, k, x, nu_s = _select_batch(a_s[hard], A, b, K, sets, tol)
            nu_h = np.zeros((hard.size, n + m))
            np.put_along_axis(nu_h, sets.support[best], nu_s, axis=1)  # padding lands in columns n..
            sh = s[hard][:, None]
            action[idx], kstar[idx] = x * sh, k
            if need_support:
                support[idx] = sets.support[best]
            scale = np.concatenate([np.where(norms[hard] > 0, norms[hard], 1.0), np.ones((hard.size, n - K))], axis=1)
            nu[idx] = nu_h[:, :n] * sh / scale
    if few.size:  # few corrections (a rollout over envs); the dual active-set method covers the shortcuts' cases
        pick = lambda v: None if v is None else v[few]  # noqa: E731
        action[few], kstar[few], sup, nu[few] = _solve_few(a[few], G[few], h[few], pick(low), pick(high), tol)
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


def _project_exact_torch(a, G, h, low, high, tol) -> ProjectionResult:
    """Select the active set in float64 numpy, then re-solve it in torch (float64) so that autograd gives the
    exact Jacobian: the projection onto the active face, ``x = a - A_S^T (A_S A_S^T)^{-1} (A_S a - b_S)``."""
    B, K, m = G.shape
    has_low, has_high = low is not None, high is not None
    host = lambda t: None if t is None else t.detach().cpu().numpy().astype(np.float64, copy=False)  # noqa: E731
    sets = _active_sets(m, K, has_low, has_high)
    _, kstar, support, _, _ = _solve(host(a), host(G), host(h), host(low), host(high), tol, sets, need_support=True)

    f64 = lambda t: None if t is None else t.to(torch.float64)  # noqa: E731
    a64 = f64(a)
    A, b = _constraints(f64(G), f64(h), f64(low), f64(high))  # (B, n, m), (B, n) with autograd
    _, scale = _row_norms_torch(A)
    n = sets.n  # a zero row n stands in for the padded slots (and for every slot when there is no constraint)
    An = torch.cat([A / scale[..., None], A.new_zeros(B, 1, m)], dim=1)
    bn = torch.cat([b / scale, b.new_zeros(B, 1)], dim=1)
    scale = torch.cat([scale, scale.new_ones(B, 1)], dim=1)
    sup = torch.from_numpy(support).to(a.device)  # (B, m), padded with n..n+m-1
    real = sup < n
    mask = real.to(torch.float64)
    idx = torch.where(real, sup, torch.full_like(sup, n))
    AS = torch.gather(An, 1, idx[..., None].expand(B, m, m)) * mask[..., None]  # active unit normals (rows)
    bS = torch.gather(bn, 1, idx) * mask
    # x = a - A_S^T nu  with  (A_S A_S^T) nu = A_S a - b_S;  padded slots solve nu = 0
    M = AS @ AS.transpose(1, 2) + torch.diag_embed(1.0 - mask)
    nu = torch.linalg.solve(M, (AS @ a64[..., None])[..., 0] - bS) * mask
    action = a64 - (AS.transpose(1, 2) @ nu[..., None])[..., 0]
    if has_low or has_high:  # a bound in the support is met exactly; the rest stays in the box
        lo, hi = f64(low), f64(high)
        face = torch.arange(m, device=a.device)
        if hi is not None:
            action = torch.where((sup[:, :, None] == K + face).any(dim=1), hi, action)
        if lo is not None:
            action = torch.where((sup[:, :, None] == K + m * has_high + face).any(dim=1), lo, action)
        action = torch.clamp(action, lo, hi)
    lam_full = torch.zeros(B, n + 1, dtype=torch.float64, device=a.device)
    lam_full = lam_full.scatter_add(1, idx, 2 * nu / torch.gather(scale, 1, idx))[:, :n]
    lam_rows, lam_box = _split_multipliers(lam_full, K, m, has_low, has_high)
    cast = lambda t: t.to(a.dtype)  # noqa: E731
    return ProjectionResult(cast(action), cast(lam_rows), cast(lam_box), torch.from_numpy(kstar).to(a.device))


# --------------------------------------------------------------------------------------------------------
# cvxpylayers (method="cvxpylayers")


@functools.lru_cache(maxsize=32)
def _layer(m: int, K: int, has_low: bool, has_high: bool):
    """The DPP problem  min ||x - a||^2  s.t.  G x <= h, low <= x <= high  as a cached CvxpyLayer."""
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    x, a = cp.Variable(m), cp.Parameter(m)
    G, h = cp.Parameter((K, m)), cp.Parameter(K)
    params, cons = [a, G, h], [G @ x <= h]
    if has_low:
        low = cp.Parameter(m)
        params.append(low)
        cons.append(x >= low)
    if has_high:
        high = cp.Parameter(m)
        params.append(high)
        cons.append(x <= high)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - a)), cons)
    assert problem.is_dpp()
    return CvxpyLayer(problem, parameters=params, variables=[x])


def _prefix_feasible(G: np.ndarray, h: np.ndarray, low, high) -> bool:
    """Is {G x <= h, low <= x <= high} non-empty? An LP feasibility check with HiGHS."""
    from scipy.optimize import linprog

    m = G.shape[1]
    if G.shape[0] == 0:
        return True
    bounds = [(None if low is None else low[j], None if high is None else high[j]) for j in range(m)]
    res = linprog(np.zeros(m), A_ub=G, b_ub=h, bounds=bounds, method="highs")
    if res.status not in (0, 2):
        raise RuntimeError(f"LP feasibility check failed: {res.message}")
    return res.status == 0


def _kept_prefix_lp(G, h, low, high) -> np.ndarray:
    """k* for each instance by binary search over prefixes (feasibility is monotone in k).

    A zero row is decided exactly, as in the exact method: it holds iff h >= 0 (an LP solver would accept a
    slightly negative h within its feasibility tolerance), so the first zero row with h < 0 caps the prefix.
    """
    B, K, _ = G.shape
    out = np.empty(B, dtype=np.int64)
    zero_bad = ~(np.abs(G).max(axis=-1, initial=0.0) > 0) & (h < 0)
    cap = np.where(zero_bad.any(axis=1), zero_bad.argmax(axis=1), K)
    for i in range(B):
        lo_i = None if low is None else low[i]
        hi_i = None if high is None else high[i]
        if _prefix_feasible(G[i, : cap[i]], h[i, : cap[i]], lo_i, hi_i):
            out[i] = cap[i]
            continue
        good, bad = 0, int(cap[i])  # prefix `good` is feasible, prefix `bad` is not
        while bad - good > 1:
            mid = (good + bad) // 2
            if _prefix_feasible(G[i, :mid], h[i, :mid], lo_i, hi_i):
                good = mid
            else:
                bad = mid
        out[i] = good
    return out


def _multipliers_nnls(a, x, A, b, tol=1e-6):
    """Recover KKT multipliers from a solution: min ||A_act^T lam - 2 (a - x)||, lam >= 0 (NNLS)."""
    from scipy.optimize import nnls

    B, n, _ = A.shape
    lam = np.zeros((B, n))
    slack = b - np.einsum("bnm,bm->bn", A, x)
    for i in range(B):
        act = np.flatnonzero((slack[i] <= tol * (1 + np.abs(b[i]))) & (np.abs(A[i]).sum(-1) > 0))
        if act.size:
            lam[i, act] = nnls(A[i, act].T, 2 * (a[i] - x[i]))[0]
    return lam


def _project_cvxpylayers(a, G, h, low, high, solver_args) -> ProjectionResult:
    """The kept problem solved by a CvxpyLayer on the scaled unit-row instance (so that the conic solver's
    absolute tolerances mean the same at every scale), mapped back like :func:`_solve`."""
    B, K, m = G.shape
    has_low, has_high = low is not None, high is not None
    to64 = lambda t: None if t is None else t.to(torch.float64)  # noqa: E731
    a64, G64, h64, low64, high64 = map(to64, (a, G, h, low, high))
    norms, safe = _row_norms_torch(G64)
    Gn, hn = G64 / safe[..., None], h64 / safe
    host = lambda t: None if t is None else t.detach().cpu().numpy()  # noqa: E731
    s_np = _instance_scale(host(a64), host(hn), host(norms), host(low64), host(high64))
    s = torch.from_numpy(s_np).to(a.device)[:, None]
    sc = lambda t: None if t is None else t / s  # noqa: E731
    a_s, h_s, lo_s, hi_s = sc(a64), hn / s, sc(low64), sc(high64)
    Gnp, hnp, lon, hin = host(Gn), host(h_s), host(lo_s), host(hi_s)
    kstar = _kept_prefix_lp(Gnp, hnp, lon, hin)

    keep = torch.from_numpy(np.arange(K)[None, :] < kstar[:, None]).to(a.device)
    G_kept = torch.where(keep[..., None], Gn, torch.zeros_like(Gn))  # dropped row: 0 . x <= 1
    h_kept = torch.where(keep, h_s, torch.ones_like(h_s))
    params = [a_s, G_kept, h_kept] + [t for t in (lo_s, hi_s) if t is not None]
    args = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 100_000}
    args.update(solver_args or {})
    (y,) = _layer(m, K, has_low, has_high)(*params, solver_args=args)
    if has_low or has_high:
        y = torch.clamp(y, lo_s, hi_s)  # the conic solver meets the box only to its tolerance

    yn = y.detach().cpu().numpy()
    A, b = _constraints(host(G_kept), host(h_kept), lon, hin)
    viol = np.einsum("bnm,bm->bn", A, yn) - b
    bad = ~np.isfinite(yn).all(axis=1) | (viol > 1e-6 * (1 + np.abs(b))).any(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise RuntimeError(
            f"cvxpylayers returned an infeasible or non-finite action at batch index {i} "
            f"(max violation {viol[i].max():.3g} on the scaled problem); try tighter solver_args or method='exact'"
        )
    lam_full = _multipliers_nnls(host(a_s), yn, A, b)
    row_scale = np.concatenate([host(safe), np.ones((B, A.shape[1] - K))], axis=1)
    lam_rows, lam_box = _split_multipliers(lam_full * s_np[:, None] / row_scale, K, m, has_low, has_high)
    as_t = lambda v: torch.as_tensor(v, dtype=a.dtype, device=a.device)  # noqa: E731
    return ProjectionResult((y * s).to(a.dtype), as_t(lam_rows), as_t(lam_box), torch.from_numpy(kstar).to(a.device))


# --------------------------------------------------------------------------------------------------------
# Public API

_DTYPES = (np.float32, np.float64)


def _dtype_error(dtype) -> TypeError:
    return TypeError(f"project() supports float32 and float64 inputs, got {dtype}; cast the inputs first "
                     "(numpy: .astype(np.float32), torch: .float())")


def project(
    a,
    G,
    h,
    low=None,
    high=None,
    method: str = "exact",
    *,
    tol: float | None = None,
    solver_args: dict | None = None,
) -> ProjectionResult:
    """The safeguard projection of Algorithm 1 / eq. 8 (see the module docstring for the maths).

    Args:
        a: (B, m) sampled actions.
        G: (B, K, m) look-ahead rows, nearest horizon first; row i reads ``G[:, i] @ a* <= h[:, i]``.
        h: (B, K) right-hand sides.
        low, high: optional (m,) or (B, m) action box, never dropped. Leave both out for the paper's eq. 8,
            whose feasible set is a set in R^m (the caller clips a* to the action box afterwards).
        method: ``"exact"`` (active-set enumeration, autograd) or ``"cvxpylayers"``.
        tol: relative feasibility tolerance of the exact method (default 1e-9): on the unit-row problem, row k
            counts as met by x when ``G_k x - h_k <= tol (|h_k| + |a| + |x - a|)``, a zero row when h_k >= 0.
            Every decision is taken in float64 whatever the input dtype, so results do not change when a row
            is scaled by a positive factor or the whole problem by any factor.
        solver_args: extra solver arguments for ``method="cvxpylayers"``.

    Torch tensors in give torch tensors out (differentiable in a, G, h, low, high). Numpy arrays in run
    the exact method entirely in numpy (the fast batch-1 rollout path) and give numpy arrays out. Inputs are
    float32 or float64 (integers are read as float64); B = 0 and K = 0 are allowed.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if tol is not None and not (math.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    tol = DEFAULT_TOL if tol is None else float(tol)
    if isinstance(a, torch.Tensor):
        return _project_torch(a, G, h, low, high, method, tol, solver_args)
    a = np.asarray(a)
    if a.dtype.kind in "biu":
        a = a.astype(np.float64)
    if a.dtype not in _DTYPES:
        raise _dtype_error(a.dtype)
    if method == "cvxpylayers":
        res = _project_torch(torch.from_numpy(np.ascontiguousarray(a)), G, h, low, high, method, tol, solver_args)
        return ProjectionResult(*(v.numpy() for v in (res.action, res.multipliers, res.box_multipliers, res.num_kept)))
    conv = lambda v: None if v is None else np.asarray(v, dtype=a.dtype)  # noqa: E731
    G, h, low, high = map(conv, (G, h, low, high))
    low, high = _validate(a, G, h, low, high)
    return _project_numpy(a, G, h, low, high, tol)


def _project_torch(a, G, h, low, high, method, tol, solver_args) -> ProjectionResult:
    if not a.is_floating_point() and not a.is_complex():
        a = a.to(torch.float64)
    if a.dtype not in (torch.float32, torch.float64):
        raise _dtype_error(a.dtype)
    for name, v in (("G", G), ("h", h), ("low", low), ("high", high)):
        if isinstance(v, torch.Tensor) and v.is_floating_point() and v.dtype not in (torch.float32, torch.float64):
            raise _dtype_error(f"{v.dtype} (argument {name})")
    conv = lambda v: None if v is None else torch.as_tensor(v, dtype=a.dtype, device=a.device)  # noqa: E731
    G, h, low, high = map(conv, (G, h, low, high))
    _validate(*(None if v is None else v.detach().cpu().numpy() for v in (a, G, h, low, high)))
    B, m = a.shape
    if low is not None and low.shape == (m,):
        low = low.expand(B, m)
    if high is not None and high.shape == (m,):
        high = high.expand(B, m)
    if method == "cvxpylayers":
        if B == 0 or G.shape[1] == 0:  # nothing for the conic solver: the exact path's answer (the clip)
            return _project_exact_torch(a, G, h, low, high, tol)
        return _project_cvxpylayers(a, G, h, low, high, solver_args)
    return _project_exact_torch(a, G, h, low, high, tol)


class SafeguardLayer(nn.Module):
    """The safeguard (Algorithm 1) as a module: ``layer(a, G, h) -> ProjectionResult``.

    The action box is a fixed buffer of the module; ``method`` picks the exact solver or cvxpylayers.
    """

    def __init__(self, low=None, high=None, method: str = "exact", tol: float | None = None) -> None:
        super().__init__()
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
        self.method, self.tol = method, tol
        self.register_buffer("low", None if low is None else torch.as_tensor(low, dtype=torch.get_default_dtype()))
        self.register_buffer("high", None if high is None else torch.as_tensor(high, dtype=torch.get_default_dtype()))

    def forward(self, a: torch.Tensor, G: torch.Tensor, h: torch.Tensor) -> ProjectionResult:
        return project(a, G, h, self.low, self.high, method=self.method, tol=self.tol)

    def extra_repr(self) -> str:
        return f"method={self.method!r}"
