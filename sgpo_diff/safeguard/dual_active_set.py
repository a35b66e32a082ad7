"""The dual active-set method of Goldfarb and Idnani in plain Python: a few instances (a rollout step) at once.

Project onto the box (the clip), then add rows one at a time, nearest first, re-optimising from the previous
optimum; a row that the active constraints make infeasible ends the prefix. No numpy or torch overhead.
"""

from __future__ import annotations

import functools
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


def _ratio_test(u: list, r) -> tuple[float, int]:
    """The partial step of a Goldfarb-Idnani iteration: the step length at which the first active multiplier u_q,
    falling at rate r_q, reaches zero, and its slot (inf and -1 where none falls)."""
    t1, drop = _INF, -1
    for q, rq in enumerate(r):
        if rq > 1e-12 and u[q] / rq < t1:
            t1, drop = u[q] / rq, q
    return t1, drop


def _dual_step(active: list, u: list, r, t: float, p: int, u_p: float, drop: int) -> float:
    """The multipliers' side of a step of length t (in place): u_q -= t r_q and u_p += t; then the active slot
    ``drop`` leaves, or with ``drop`` -1 (the full step) constraint p joins with u_p. Returns u_p."""
    for q in range(len(u)):
        u[q] -= t * r[q]
    u_p += t
    if drop < 0:
        active.append(p)
        u.append(u_p)
    else:
        del active[drop], u[drop]
    return u_p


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
            t1, drop = _ratio_test(u, r)
            if t1 == _INF and t2 == _INF:
                return False  # n_p is a non-positive combination of active normals: infeasible
            t = min(t1, t2)
            if t2 < _INF:
                for c in range(m):
                    x[c] -= t * z[c]
            u_p = _dual_step(active, u, r, t, p, u_p, drop if t2 > t1 else -1)
            if t2 <= t1:
                break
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


@functools.lru_cache(maxsize=64)
def _box_rows(m: int, has_low: bool, has_high: bool) -> tuple:
    """The box faces' unit normals in the constraint order of :class:`enumeration._ActiveSets`: +e_j, then -e_j
    (tuples: shared by every call)."""
    eye = tuple(tuple(float(j == c) for c in range(m)) for j in range(m))
    return (eye if has_high else ()) + (tuple(tuple(-v for v in e) for e in eye) if has_low else ())


def _solve_one(a_i: list, G_i: list, h_i: list, hi_i: list, lo_i: list, box_rows: list, tol: float):
    """One instance (plain lists) scaled by :func:`_scaled_instance`, solved and mapped back: ``(x, k*, active,
    nu)`` in the original units, with the multipliers ``nu`` (n,) of 1/2 ||x - a||^2 and the active indices."""
    if len(a_i) == 2 and len(hi_i) == len(lo_i):  # two coordinates, no box or a two-sided one: on scalars
        res = _solve_planar(a_i, G_i, h_i, hi_i, lo_i, tol)
        if res is not None:
            return res
    K = len(G_i)
    rows, rhs, norms, sc = _scaled_instance(a_i, G_i, h_i, hi_i, lo_i)
    x, active, u, k = _dual_active_set([c / sc for c in a_i], rows + list(box_rows),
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


class _Fallback(Exception):
    """The planar path leaves the instance to :func:`_solve_one` (nearly dependent normals, or no convergence)."""


def _solve_planar(a_i: list, G_i: list, h_i: list, hi_i: list, lo_i: list, tol: float):
    """:func:`_solve_one` for two coordinates with no box or a two-sided one, on scalars: the operations of
    :func:`_scaled_instance`, :func:`_dual_active_set` and :func:`_dual_active_set_solve` in their order, so its
    result is theirs bit for bit, without their lists and calls. ``None`` where active normals come within
    NEAR_DEPENDENT_SINE of each other (the orthogonalising path) or the iterations do not converge:
    :func:`_solve_one` then takes the instance from its start and meets the same numbers up to that point."""
    box = bool(hi_i)
    # _scaled_instance: unit rows (n0, n1), right-hand sides, norms, and the power of two sc
    a0, a1 = a_i
    e0, e1 = abs(a0), abs(a1)
    v = e1 if e1 > e0 else e0
    rows, norms = [], []
    for (g0, g1), hk in zip(G_i, h_i):
        e0, e1 = abs(g0), abs(g1)
        big = e1 if e1 > e0 else e0
        if not big > 0:
            big = 1.0
        s0, s1 = g0 / big, g1 / big
        r = math.sqrt((0.0 + s0 * s0) + s1 * s1)
        nk = r * big
        safe = nk if nk > 0 else 1.0
        n0, n1, rk = g0 / safe, g1 / safe, hk / safe
        if nk == _INF:
            n0, n1, rk = s0 / r, s1 / r, (hk / big) / r
        if not math.isfinite(rk):
            n0, n1, rk = 0.0, 0.0, math.copysign(1.0, hk)
        if (g0 or g1) and abs(rk) > v:
            v = abs(rk)
        rows.append((n0, n1, rk))
        norms.append(safe)
    if box:
        for c in (*hi_i, *lo_i):
            if abs(c) > v:
                v = abs(c)
    sc = math.ldexp(1.0, min(math.frexp(v)[1], MAX_EXPONENT)) if v > 0 else 1.0
    K = len(rows)
    # the constraints of the scaled problem: rows, then x_j <= high_j, then -x_j <= -low_j
    A0 = [row[0] for row in rows]
    A1 = [row[1] for row in rows]
    b = [row[2] / sc for row in rows]
    if box:
        A0 += [1.0, 0.0, -1.0, -0.0]
        A1 += [0.0, 1.0, -0.0, -1.0]
        b += [hi_i[0] / sc, hi_i[1] / sc, -(lo_i[0] / sc), -(lo_i[1] / sc)]
    a0, a1 = a0 / sc, a1 / sc
    try:
        x0, x1, active, u, kept = _planar_dual_active_set(a0, a1, A0, A1, b, K, tol)
    except _Fallback:
        return None
    lam = [0.0] * len(b)
    for q, uq in zip(active, u):
        lam[q] = uq * sc / (norms[q] if q < K else 1.0)
    return [x0 * sc, x1 * sc], kept, active, lam


def _planar_dual_active_set(a0, a1, A0, A1, b, K, tol, max_iter: int = 200):
    """:func:`_dual_active_set` for two coordinates on scalars (see :func:`_solve_planar`)."""
    n = len(b)
    norm_a = math.sqrt((0.0 + a0 * a0) + a1 * a1)
    x0, x1, active, u = a0, a1, [], []
    if n > K:  # the box: its projection is the clip (the faces' normals are +-e_j, so A_ij a_j = +-a_j exactly)
        for i, j in ((K, 0), (K + 1, 1), (K + 2, 0), (K + 3, 1)):
            over = (a0 if j == 0 else a1) * (1.0 if i < K + 2 else -1.0) - b[i]
            if over > 0:
                if j == 0:
                    x0 = b[i] * (1.0 if i < K + 2 else -1.0)
                else:
                    x1 = b[i] * (1.0 if i < K + 2 else -1.0)
                active.append(i)
                u.append(over)
    considered = list(range(K, n))
    for k in range(K):
        if not (A0[k] or A1[k]):  # a zero row: satisfied iff 0 <= h
            if b[k] < 0:
                return x0, x1, active, u, k
            continue
        considered.append(k)
        base = norm_a + math.sqrt((0.0 + (x0 - a0) ** 2) + (x1 - a1) ** 2)
        if (((0.0 + A0[k] * x0) + A1[k] * x1) - b[k]) - tol * (abs(b[k]) + base) <= 0:
            continue  # the previous optimum satisfies row k: it stays optimal
        saved = (x0, x1, list(active), list(u))
        feasible, x0, x1 = _planar_solve(x0, x1, a0, a1, norm_a, active, u, A0, A1, b, considered, tol, max_iter)
        if not feasible:
            return (*saved, k)
    return x0, x1, active, u, K


def _planar_solve(x0, x1, a0, a1, norm_a, active, u, A0, A1, b, considered, tol, max_iter):
    """:func:`_dual_active_set_solve` for two coordinates on scalars: ``(feasible, x0, x1)``, active and u in place.
    Considered constraints are never zero rows; at most two are active."""
    for _ in range(max_iter):
        p, worst = -1, 0.0
        base = norm_a + math.sqrt((0.0 + (x0 - a0) ** 2) + (x1 - a1) ** 2)
        for i in considered:
            if i in active:
                continue
            bi = b[i]
            v = (((0.0 + A0[i] * x0) + A1[i] * x1) - bi) - tol * (abs(bi) + base)
            if v > worst:
                p, worst = i, v
        if p < 0:
            return True, x0, x1
        p0, p1, u_p = A0[p], A1[p], 0.0
        while True:
            s = len(active)
            if s == 0:
                r, z0, z1 = (), p0, p1
            elif s == 1:
                q0 = active[0]
                N00, N01 = A0[q0], A1[q0]
                M00 = (0.0 + N00 * N00) + N01 * N01
                if M00 == 0:
                    raise _Fallback
                r0 = ((0.0 + N00 * p0) + N01 * p1) / M00
                r = (r0,)
                z0, z1 = p0 - (0.0 + r0 * N00), p1 - (0.0 + r0 * N01)
                if (0.0 + z0 * z0) + z1 * z1 <= _NEAR2:
                    raise _Fallback
            else:
                q0, q1 = active
                N00, N01, N10, N11 = A0[q0], A1[q0], A0[q1], A1[q1]
                M00 = (0.0 + N00 * N00) + N01 * N01
                M01 = (0.0 + N00 * N10) + N01 * N11
                M11 = (0.0 + N10 * N10) + N11 * N11
                c0 = (0.0 + N00 * p0) + N01 * p1
                c1 = (0.0 + N10 * p0) + N11 * p1
                det = M00 * M11 - M01 * M01
                if det == 0:
                    raise _Fallback
                r = ((c0 * M11 - c1 * M01) / det, (c1 * M00 - c0 * M01) / det)
                z0 = z1 = 0.0
            zz = (0.0 + z0 * z0) + z1 * z1
            if _NEAR2 >= zz > _DEP2:
                raise _Fallback
            t2 = (((0.0 + p0 * x0) + p1 * x1) - b[p]) / zz if zz > _DEP2 else _INF  # full step: row p active
            t1, drop = _ratio_test(u, r)
            if t1 == _INF and t2 == _INF:
                return False, x0, x1  # n_p is a non-positive combination of active normals: infeasible
            t = min(t1, t2)
            if t2 < _INF:
                x0 -= t * z0
                x1 -= t * z1
            u_p = _dual_step(active, u, r, t, p, u_p, drop if t2 > t1 else -1)
            if t2 <= t1:
                break
    raise _Fallback
