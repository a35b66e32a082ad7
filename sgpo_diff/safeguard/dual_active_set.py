"""The dual active-set method of Goldfarb and Idnani in plain Python: a few instances (a rollout step) at once.

Project onto the box (the clip), then add rows one at a time, nearest first, re-optimising from the previous
optimum; a row that the active constraints make infeasible ends the prefix. No numpy or torch overhead.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from sgpo_diff.safeguard.base import DEPENDENT_SINE, MAX_EXPONENT, NEAR_DEPENDENT_SINE

_NEAR2, _DEP2, _INF = NEAR_DEPENDENT_SINE**2, DEPENDENT_SINE**2, math.inf  # the hot loop's constants


def _dot(u, v) -> float:
    """u . v with the products added in index order from 0.0 (the order of the numpy copies' explicit sums, on every
    Python version: ``sum()`` compensates its additions from 3.12 on); two coordinates, the common action size,
    written out."""
    if len(u) == 2:
        return (0.0 + u[0] * v[0]) + u[1] * v[1]
    s = 0.0
    for p in map(operator.mul, u, v):
        s += p
    return s


def _sq_dist(x, y) -> float:
    """||x - y||^2, the squared differences added in index order from 0.0 (as :func:`_dot`)."""
    if len(x) == 2:
        return (0.0 + (x[0] - y[0]) ** 2) + (x[1] - y[1]) ** 2
    s = 0.0
    for xc, yc in zip(x, y):
        s += (xc - yc) ** 2
    return s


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


def _orthogonalise(N: list, v: list) -> tuple[list, list]:
    """``v = sum_i r_i N_i + z`` with z orthogonal to the rows of N (independent unit normals), by modified
    Gram-Schmidt applied twice: ``(r, z)`` accurate to the rounding of the rows where the normal equations
    (N N^T) r = N v lose twice as many digits (normals nearly dependent, the angle below NEAR_DEPENDENT_SINE)."""
    s = len(N)
    Q, R = [], [[0.0] * s for _ in range(s)]  # N_i = sum_j R[i][j] Q_j, R lower triangular
    for i, row in enumerate(N):
        w = list(row)
        for _ in range(2):
            for j, q in enumerate(Q):
                c = _dot(q, w)
                R[i][j] += c
                w = [wk - c * qk for wk, qk in zip(w, q)]
        R[i][i] = math.sqrt(_dot(w, w))
        Q.append([wk / R[i][i] for wk in w])
    z, c = list(v), [0.0] * s
    for _ in range(2):
        for j, q in enumerate(Q):
            cj = _dot(q, z)
            c[j] += cj
            z = [zk - cj * qk for zk, qk in zip(z, q)]
    r = [0.0] * s  # sum_i r_i N_i = sum_j c_j Q_j  <=>  R^T r = c
    for i in reversed(range(s)):
        r[i] = (c[i] - sum(R[k][i] * r[k] for k in range(i + 1, s))) / R[i][i]
    return r, z


class _Slack:
    """The plain-Python copy of ``base._slack`` (tested bit-equal): row i is violated at x when
    ``A_i x - b_i > tol (|b_i| + |a| + |x - a|)``; a zero row when ``b_i < 0``, exactly."""

    def __init__(self, a: list, A: list, b: list, tol: float) -> None:
        self.a, self.b, self.tol = a, b, tol
        self.norm_a = math.sqrt(_dot(a, a))
        self.zero = [not any(row) for row in A]
        self.orthogonalise = False  # set once nearly dependent normals are active (the instance's state)

    def base(self, x: list) -> float:
        """|a| + |x - a|, the part of the tolerance that depends on x."""
        return self.norm_a + math.sqrt(_sq_dist(x, self.a))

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
    """Goldfarb-Idnani iterations over ``considered`` (in place). False when they are infeasible.

    The step direction comes from the normal equations of the active normals; where they are nearly dependent
    (the new normal within NEAR_DEPENDENT_SINE of their span, and from then on in this instance:
    ``slack.orthogonalise``) it is recomputed by :func:`_orthogonalise`, and only a sine below DEPENDENT_SINE
    counts as dependent."""
    m = len(x)
    zero, tol, two = slack.zero, slack.tol, m == 2
    for _ in range(max_iter):
        p, worst, base = -1, 0.0, slack.base(x)
        x0, x1 = x if two else (0.0, 0.0)
        for i in considered:  # slack.excess(A, x, i, base), inlined (the hot loop of a rollout's corrections)
            if i in active:
                continue
            Ai = A[i]  # A_i . x as _dot adds it
            v = (((0.0 + Ai[0] * x0) + Ai[1] * x1) if two else _dot(Ai, x)) - b[i]
            if not zero[i]:
                v -= tol * (abs(b[i]) + base)
            if v > worst:
                p, worst = i, v
        if p < 0:
            return True
        n_p, u_p = A[p], 0.0
        while True:
            if active:
                N = [A[i] for i in active]
                if not slack.orthogonalise:
                    try:
                        r = _solve_small([[_dot(Ni, Nj) for Nj in N] for Ni in N], [_dot(Ni, n_p) for Ni in N])
                    except ZeroDivisionError:  # normal equations singular to float64
                        slack.orthogonalise = True
                    else:  # m independent active normals span R^m: n_p lies in their span (exactly 0)
                        z = [0.0] * m if len(active) >= m else [n_p[c] - _dot(r, [Ni[c] for Ni in N]) for c in range(m)]
                if slack.orthogonalise or (len(active) < m and _dot(z, z) <= _NEAR2):
                    r, z = _orthogonalise(N, n_p)
                    if len(active) >= m:
                        z = [0.0] * m
            else:
                r, z = [], list(n_p)
            zz = _dot(z, z)
            if _NEAR2 >= zz > _DEP2:
                slack.orthogonalise = True  # p joins nearly dependent normals: orthogonalise from here on
            t2 = (_dot(n_p, x) - b[p]) / zz if zz > _DEP2 else _INF  # full step: row p active
            t1, drop = _INF, -1  # partial step: an active multiplier reaches zero
            for q, rq in enumerate(r):
                if rq > 1e-12 and u[q] / rq < t1:
                    t1, drop = u[q] / rq, q
            if t1 == _INF and t2 == _INF:
                return False  # n_p is a non-positive combination of active normals: infeasible
            t = min(t1, t2)
            if t2 < _INF:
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


def _scaled_instance(a_i: list, G_i: list, h_i: list, hi_i: list, lo_i: list):
    """The plain-Python copy of ``base._unit_rows`` and ``base._instance_scale`` for one instance (tested bit-equal):
    ``(unit rows, their right-hand sides, the row norms or 1, the power of two s)``."""
    rows, rhs, norms = [], [], []
    for g, hk in zip(G_i, h_i):
        big = max(map(abs, g))
        big = big if big > 0 else 1.0
        gs = [u / big for u in g]
        r = math.sqrt(_dot(gs, gs))
        nk = r * big
        safe = nk if nk > 0 else 1.0
        row, rk = [u / safe for u in g], hk / safe
        if nk == math.inf:  # the norm overflows: through the largest entry
            row, rk = [u / r for u in gs], (hk / big) / r
        if not math.isfinite(rk):  # |h| / |G| overflows: the zero row with h = sign(h)
            row, rk = [0.0] * len(g), math.copysign(1.0, hk)
        rows.append(row)
        rhs.append(rk)
        norms.append(safe)
    v = max(map(abs, a_i), default=0.0)
    v = max(v, max((abs(r) for r, row in zip(rhs, G_i) if any(row)), default=0.0))
    v = max(v, max(map(abs, hi_i), default=0.0), max(map(abs, lo_i), default=0.0))
    sc = math.ldexp(1.0, min(math.frexp(v)[1], MAX_EXPONENT)) if v > 0 else 1.0
    return rows, rhs, norms, sc


def _box_rows(m: int, has_low: bool, has_high: bool) -> list:
    """The box faces' unit normals in the constraint order of :class:`enumeration._ActiveSets`: +e_j, then -e_j."""
    eye = [[float(j == c) for c in range(m)] for j in range(m)]
    return (eye if has_high else []) + ([[-v for v in e] for e in eye] if has_low else [])


def _solve_one(a_i: list, G_i: list, h_i: list, hi_i: list, lo_i: list, box_rows: list, tol: float):
    """One instance (plain lists) scaled by :func:`_scaled_instance`, solved and mapped back: ``(x, k*, active,
    nu)`` in the original units, with the multipliers ``nu`` (n,) of 1/2 ||x - a||^2 and the active indices."""
    K = len(G_i)
    rows, rhs, norms, sc = _scaled_instance(a_i, G_i, h_i, hi_i, lo_i)
    x, active, u, k = _dual_active_set([c / sc for c in a_i], rows + box_rows,
                                       [r / sc for r in rhs] + [c / sc for c in hi_i] + [-(c / sc) for c in lo_i],
                                       K, tol)
    lam = [0.0] * (K + len(box_rows))
    for q, uq in zip(active, u):
        lam[q] = uq * sc / (norms[q] if q < K else 1.0)
    return [c * sc for c in x], k, active, lam


def _solve_few(a, G, h, low, high, tol):
    """Instances one by one with the dual active-set method, all in plain Python (a rollout step's few
    corrections): each is scaled by :func:`_scaled_instance` (the operations of ``base._unit_rows`` and
    ``base._instance_scale``), solved, and mapped back. Returns ``(actions, kept, support, nu)`` in the original units: the support
    padded like :class:`_ActiveSets` and the multipliers ``nu`` (B, n) of 1/2 ||x - a||^2.
    """
    B, K, m = G.shape
    box_rows = _box_rows(m, low is not None, high is not None)
    n = K + len(box_rows)
    high_l = high.tolist() if high is not None else [[]] * B
    low_l = low.tolist() if low is not None else [[]] * B
    actions, kept, support, nu = [], [], [], []
    for a_i, G_i, h_i, hi_i, lo_i in zip(a.tolist(), G.tolist(), h.tolist(), high_l, low_l):
        x, k, active, lam = _solve_one(a_i, G_i, h_i, hi_i, lo_i, box_rows, tol)
        actions.append(x)
        kept.append(k)
        support.append(active + list(range(n + len(active), n + m)))
        nu.append(lam)
    return (np.array(actions).reshape(B, m), np.array(kept, dtype=np.int64),
            np.array(support, dtype=np.int64).reshape(B, m), np.array(nu).reshape(B, n))
