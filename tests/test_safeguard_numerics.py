"""The safeguard projection at the edges of float64: nearly dependent rows, rows and problems near 1e-308 and
1e308, an instance the conic solver cannot solve inside a batch; and the plain-Python copies of the scaling and
of the slack test, bit-equal to their one definition in ``safeguard.base``."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from test_safeguard import make_instances
from test_safeguard_scale import assert_safe

from sgpo_diff.safeguard import project
from sgpo_diff.safeguard.base import _instance_scale, _max_last, _slack, _sum_last, _unit_rows
from sgpo_diff.safeguard.dual_active_set import _dot, _scaled_instance, _Slack, _sq_dist

EXACT_PATHS = ("numpy1", "numpy", "torch64")


def solve(path: str, a, G, h, low=None, high=None):
    """project() on one exact path: (a* (B, m), k* (B,)) as numpy; numpy1 instance by instance."""
    if path == "numpy1":
        parts = [project(a[i : i + 1], G[i : i + 1], h[i : i + 1], low, high) for i in range(len(a))]
        return np.concatenate([p.action for p in parts]), np.concatenate([p.num_kept for p in parts])
    if path == "numpy":
        r = project(a, G, h, low, high)
        return r.action, r.num_kept
    t = lambda v: None if v is None else torch.as_tensor(np.asarray(v), dtype=torch.float64)  # noqa: E731
    r = project(t(a), t(G), t(h), t(low), t(high))
    return r.action.numpy(), r.num_kept.numpy()


def antiparallel_far_vertex(theta: float):
    """x_0 <= -0.5 and a row within theta of its opposite, x_0 cos(theta) + x_1 sin(theta) >= -0.4: both hold only
    for x_1 >= about 0.1 / theta, so the prefix of both rows is feasible and a* is their vertex, far from a."""
    G = np.array([[1.0, 0.0], [-math.cos(theta), -math.sin(theta)]])
    h = np.array([-0.5, 0.4])
    return np.array([0.3, 0.2]), G, h, np.linalg.solve(G, h)


@pytest.mark.parametrize("theta", [3e-7, 1e-7, 1e-9])
@pytest.mark.parametrize("path", EXACT_PATHS)
def test_nearly_antiparallel_rows_keep_their_far_vertex(theta, path):
    """Rows less than 1e-6 rad from antiparallel: the normal equations lose their vertex (the pivot 1 - cos^2 is
    below their resolution), which used to drop the second row on a feasible prefix (k* = 1, a* breaking the
    dropped row). The orthogonalising path keeps it: k* = 2 and a* is the vertex."""
    a, G, h, vertex = antiparallel_far_vertex(theta)
    B = 64 if path == "numpy" else 1  # the enumeration's batch, or one instance
    x, k = solve(path, np.repeat(a[None], B, 0), np.repeat(G[None], B, 0), np.repeat(h[None], B, 0))
    assert (k == 2).all()
    np.testing.assert_allclose(x, np.repeat(vertex[None], B, 0), rtol=1e-6)
    assert_safe(x, k, np.repeat(G[None], B, 0), np.repeat(h[None], B, 0), None, None, rtol=1e-7)


def test_nearly_dependent_instances_in_a_batch_leave_the_others_to_the_enumeration():
    """A batch of ordinary instances with two far-vertex instances among them: every instance is answered as when
    it is solved alone (the near ones by the dual active-set method, the rest by the enumeration)."""
    a, G, h = make_instances(5, 40, 2, 2, "conflict")
    for i, theta in ((7, 1e-7), (23, 1e-8)):
        a[i], G[i], h[i], _ = antiparallel_far_vertex(theta)
    x, k = solve("numpy", a, G, h)
    x1, k1 = solve("numpy1", a, G, h)
    np.testing.assert_array_equal(k, k1)
    np.testing.assert_allclose(x, x1, rtol=1e-7, atol=1e-9)
    assert k[7] == k[23] == 2


def test_rows_whose_h_over_g_overflows_are_met_by_every_action_or_by_none():
    """Row norms near 1e-310 (subnormal) against |h| of order 1: |h| / |G| is beyond float64, so the row reads
    'true' for h > 0 and 'false' for h < 0 (it used to raise OverflowError on the dual active-set path). k* is the
    first row with h < 0, and a* = a."""
    rng = np.random.default_rng(0)
    B, K = 24, 4
    a = rng.normal(size=(B, 2))
    G = rng.normal(size=(B, K, 2)) * 1e-300 * 1e-10
    h = rng.choice([-1.0, 1.0], size=(B, K)) * rng.uniform(0.5, 2.0, size=(B, K))
    first_neg = np.where((h < 0).any(axis=1), (h < 0).argmax(axis=1), K)
    for path in EXACT_PATHS:
        x, k = solve(path, a, G, h)
        np.testing.assert_array_equal(k, first_neg, err_msg=path)
        np.testing.assert_array_equal(x, a, err_msg=path)


@pytest.mark.parametrize("box", [False, True])
def test_problems_near_the_float64_maximum_scale_exactly(box):
    """SG(c a; G, c h; c box) = c SG(a; G, h; box) for c = 2**1000 (exact: a power of two) and rows of norm near
    1e308: the instance scale is capped at 2**1023 (it used to be 2**1024 = inf, an OverflowError or zeros) and a
    row norm that overflows is taken through its largest entry."""
    a, G, h = make_instances(11, 40, 2, 4, "conflict")
    low, high = (-np.ones(2), np.ones(2)) if box else (None, None)
    c = 2.0**1000
    for path in EXACT_PATHS:
        x_ref, k_ref = solve(path, a, G, h, low, high)
        cb = (None, None) if not box else (c * low, c * high)
        x, k = solve(path, c * a, G, c * h, *cb)
        np.testing.assert_array_equal(k, k_ref, err_msg=path)
        np.testing.assert_allclose(x / c, x_ref, rtol=1e-12, atol=1e-12, err_msg=path)
        # rows scaled by 1.5e308 / max(|G_k|, |h_k|): entries up to 1.5e308, norms up to 2.1e308 (overflow)
        mx = np.maximum(np.abs(G).max(axis=-1), np.abs(h))
        mx = np.where(mx > 0, mx, 1.0)
        Gs, hs = G / mx[..., None], h / mx  # the same rows with max(|G_k|, |h_k|) = 1
        x_ref, k_ref = solve(path, a, Gs, hs, low, high)
        with np.errstate(over="ignore"):
            x, k = solve(path, a, Gs * 1.5e308, hs * 1.5e308, low, high)
        np.testing.assert_array_equal(k, k_ref, err_msg=path)
        np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-12, err_msg=path)


@pytest.mark.parametrize("B", [1, 3])
def test_a_float32_multiplier_beyond_float32_rounds_to_inf_and_the_action_stays_exact(B):
    """a = (3e38, 3e38), the row x_1 + x_2 <= -3e38: a* = (-1.5e38, -1.5e38) fits float32, its multiplier
    2 (G a - h) / |G|^2 = 9e38 does not. In float32 the multiplier is the float64 answer rounded, inf (documented
    in docs/safeguard.md), and the action is the float64 one rounded, finite; float64 gives both finite."""
    a, G, h = np.full((B, 2), 3e38), np.ones((B, 1, 2)), np.full((B, 1), -3e38)
    ref = project(a, G, h)
    np.testing.assert_allclose(ref.action, -1.5e38, rtol=1e-15)
    np.testing.assert_allclose(ref.multipliers, 9e38, rtol=1e-15)
    with np.errstate(over="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        f32 = project(a.astype(np.float32), G.astype(np.float32), h.astype(np.float32))
    t32 = project(*(torch.tensor(v, dtype=torch.float32) for v in (a, G, h)))
    for action, lam in ((f32.action, f32.multipliers), (t32.action.numpy(), t32.multipliers.numpy())):
        assert action.dtype == np.float32 and lam.dtype == np.float32
        np.testing.assert_array_equal(action, ref.action.astype(np.float32))
        assert np.isposinf(lam).all()
    np.testing.assert_array_equal(f32.num_kept, ref.num_kept)


def test_cvxpylayers_answers_the_instances_it_cannot_solve_with_the_exact_method():
    """A far-vertex instance makes the conic solver fail (diffcp's SolverError, which used to fail the whole batch):
    the batch is solved instance by instance, and the failing one takes the exact method's answer, named in a
    warning; the others are cvxpylayers' own."""
    a, G, h = make_instances(9, 6, 2, 2, "feasible")
    a[4] = [-4.543901249572247, 2.1919428210345426]  # found by a fuzz of nearly parallel row pairs
    G[4] = [[0.3331816847010001, -2.4575635902058073], [-0.07363742798218839, 0.5431530918792671]]
    h[4] = [-0.1349838820427824, -0.08448010748760747]
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = project(t(a), t(G), t(h), method="cvxpylayers")
    exact = project(a, G, h)
    np.testing.assert_array_equal(res.num_kept.numpy(), exact.num_kept)
    np.testing.assert_allclose(res.action.numpy(), exact.action, rtol=1e-6, atol=1e-6)
    named = [str(w.message) for w in caught if "cvxpylayers could not solve" in str(w.message)]
    assert named and "[4]" in named[0]


def _edge_instances(seed: int, B: int, m: int, K: int):
    """Random rows at every scale, with zero rows, rows of norm near 1e-308 and 1e308, and h near 0."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(B, m)) * 10.0 ** rng.integers(-300, 300, size=(B, 1))
    G = rng.normal(size=(B, K, m)) * 10.0 ** rng.choice([-308, -200, -5, 0, 5, 200, 307], size=(B, K, 1))
    G[rng.random((B, K)) < 0.15] = 0.0
    G[:, :, 0] = np.where(rng.random((B, K)) < 0.1, 1.7e308, G[:, :, 0])
    h = rng.normal(size=(B, K)) * 10.0 ** rng.choice([-300, -3, 0, 3, 300], size=(B, K))
    low = -np.abs(rng.normal(size=(B, m))) * 10.0 ** rng.integers(-5, 300, size=(B, 1))
    return a, G, h, low, -low


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6])
def test_the_plain_scaling_is_bit_equal_to_its_definition(m):
    """dual_active_set._scaled_instance (plain Python, for speed) against base._unit_rows and base._instance_scale
    (vectorised, the definition): the same unit rows, right-hand sides, norms and scale, bit for bit."""
    a, G, h, low, high = _edge_instances(m, 200, m, 5)
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        Gn, hn, norms = _unit_rows(G, h)
        s = _instance_scale(a, hn, norms, low, high)
    for i in range(len(a)):
        rows, rhs, nk, sc = _scaled_instance(a[i].tolist(), G[i].tolist(), h[i].tolist(), high[i].tolist(),
                                             low[i].tolist())
        assert np.array_equal(np.array(rows), Gn[i]) and np.array_equal(np.array(rhs), hn[i]), i
        assert np.array_equal(np.array(nk), np.where(norms[i] > 0, norms[i], 1.0)) and sc == s[i], i
    assert np.isfinite(Gn).all() and np.isfinite(hn).all() and np.isfinite(s).all()


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6])
def test_the_plain_slack_test_is_bit_equal_to_its_definition(m):
    """dual_active_set._Slack (plain Python) decides 'violated' exactly where base._slack does, with each path's own
    residual and |a| + |x - a|, on residuals placed at the tolerance's edge."""
    rng = np.random.default_rng(m)
    tol = 1e-9
    for _ in range(300):
        a, x = rng.uniform(-1, 1, m), rng.uniform(-1, 1, m)
        A = rng.normal(size=(4, m))
        A /= np.linalg.norm(A, axis=1, keepdims=True)
        A[rng.random(4) < 0.2] = 0.0
        nonzero = np.abs(A).max(axis=1) > 0
        size = np.sqrt((a * a).sum()) + np.sqrt(((x - a) ** 2).sum())
        edge = A @ x - tol * (np.abs(rng.normal(size=4)) + size)  # b at the edge of the tolerance
        b = edge + rng.choice([-1, 0, 1], size=4) * np.spacing(edge) * rng.integers(0, 3, size=4)
        b[~nonzero] = rng.choice([-1e-300, 0.0, 1e-300], size=(~nonzero).sum())
        plain = _Slack(a.tolist(), A.tolist(), b.tolist(), tol)
        got = [plain.excess(A.tolist(), x.tolist(), i) > 0 for i in range(4)]
        want = (np.einsum("km,m->k", A, x) - b) > _slack(b, size, nonzero, tol)
        resid_same = [(_dot(A[i].tolist(), x.tolist()) - b[i]) == (A[i] @ x - b[i]) for i in range(4)]
        assert [g for g, r in zip(got, resid_same) if r] == [w for w, r in zip(want.tolist(), resid_same) if r]


@pytest.mark.parametrize("m", [1, 2, 3, 4, 6])
def test_the_plain_dot_adds_in_index_order_on_every_python(m):
    """dual_active_set._dot and _sq_dist add their terms in index order from 0.0, as the vectorised definitions'
    explicit sums do (Python 3.12's sum() would compensate: 1e16 + 1 - 1e16 gives 1 there, 0 in index order)."""
    rng = np.random.default_rng(m)
    for _ in range(300):
        u, v = (rng.normal(size=m) * 10.0 ** rng.integers(-5, 17, size=m)).tolist(), rng.normal(size=m).tolist()
        want = 0.0
        for p, q in zip(u, v):
            want += p * q
        assert _dot(u, v) == want
        d2 = 0.0
        for p, q in zip(u, v):
            d2 += (p - q) ** 2
        assert _sq_dist(u, v) == d2
    if m >= 3:
        assert _dot([1e16, 1.0, -1e16] + [0.0] * (m - 3), [1.0] * m) == 0.0


def test_random_nearly_parallel_pairs_keep_every_prefix_an_lp_finds_and_witness_the_rest():
    """A fuzz of instances with one pair of rows within 1e-10..1e-6 rad of parallel or antiparallel (the recipe
    that found k* too short on 98 of 1,500 instances): no error; k* is never shorter than a prefix the LP shows
    feasible with a margin; and a* meets every kept row to 1e-12 of its size (the witness that the kept prefix is
    feasible where the LP, which cannot reach a vertex 1e9 away, says it is not)."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(7)
    for _ in range(150):
        m, K = int(rng.choice([2, 3])), int(rng.integers(2, 6))
        G = rng.normal(size=(K, m))
        i, j = sorted(rng.choice(K, 2, replace=False))
        theta = 10 ** rng.uniform(-10, -6)
        u = G[i] / np.linalg.norm(G[i])
        v = rng.normal(size=m)
        v -= (v @ u) * u
        G[j] = (math.cos(theta) * u + math.sin(theta) * v / np.linalg.norm(v)) * rng.choice([1.0, -1.0])
        h = rng.normal(scale=0.3, size=K)
        if rng.random() < 0.5:
            h[j] = h[i] / np.linalg.norm(G[i]) * np.sign(G[j] @ u) + rng.normal() * 10 ** rng.uniform(-7, -3)
        a = rng.normal(size=m) * rng.choice([0.5, 2, 5])
        lp_k = 0
        for k in range(1, K + 1):  # the longest prefix with margin: G x + t |G| <= h, t > 1e-6
            A = np.hstack([G[:k], np.linalg.norm(G[:k], axis=1, keepdims=True)])
            r = linprog(np.r_[np.zeros(m), -1.0], A_ub=A, b_ub=h[:k], bounds=[(None, None)] * m + [(None, 1.0)],
                        method="highs")
            if r.status != 0 or -r.fun <= 1e-6:
                break
            lp_k = k
        for path in EXACT_PATHS:
            x, kept = solve(path, a[None], G[None], h[None])
            assert kept[0] >= lp_k, (path, kept[0], lp_k)
            resid = (G[: kept[0]] @ x[0] - h[: kept[0]]) / np.linalg.norm(G[: kept[0]], axis=1)
            assert (resid <= 1e-12 * max(1.0, np.abs(x).max())).all(), path


@pytest.mark.parametrize("m", [0, 1, 2, 3, 5, 7, 8, 11])
def test_the_columnwise_reductions_are_numpys_bit_for_bit(m):
    """base._max_last and base._sum_last (elementwise over the last axis, for speed) give numpy's max(axis=-1,
    initial=0) and sum(axis=-1) bit for bit: the order of numpy's sum below 8 entries, its pairwise sum from 8 on;
    at every scale and with signed zeros."""
    rng = np.random.default_rng(m)
    x = rng.normal(size=(300, 4, m)) * 10.0 ** rng.integers(-300, 300, size=(300, 4, m))
    x[rng.random(x.shape) < 0.1] = -0.0
    assert _max_last(np.abs(x)).tobytes() == np.abs(x).max(axis=-1, initial=0.0).tobytes()
    with np.errstate(over="ignore", invalid="ignore"):  # sums beyond float64 (inf, or nan from inf - inf) included
        assert _sum_last(x).tobytes() == x.sum(axis=-1).tobytes()
        assert _sum_last(x * x).tobytes() == (x * x).sum(axis=-1).tobytes()


@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_the_sum_of_squares_is_sums_bit_for_bit(count):
    """enumeration._sum_squares (from its first term) gives sum(t * t for t in terms) (from 0) bit for bit: at every
    scale, with signed zeros, overflow and NaN among the terms."""
    from sgpo_diff.safeguard.enumeration import _sum_squares

    rng = np.random.default_rng(count)
    terms = [rng.normal(size=400) * 10.0 ** rng.integers(-200, 200, size=400) for _ in range(count)]
    for t in terms:
        t[rng.random(400) < 0.1] = -0.0
        t[rng.random(400) < 0.02] = np.nan
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        assert _sum_squares(terms).tobytes() == sum(t * t for t in terms).tobytes()


def test_the_slack_written_into_an_array_is_the_slack():
    """base._slack(..., out=) (the enumeration's buffer) gives the numbers of base._slack without it, zero rows
    included."""
    rng = np.random.default_rng(0)
    b, size = rng.normal(size=(9, 1, 50)) * 1e3, np.abs(rng.normal(size=(44, 50)))
    for nonzero in (np.ones((9, 1, 50), dtype=bool), rng.random((9, 1, 50)) < 0.7):
        out = np.empty((9, 44, 50))
        got = _slack(b, size, nonzero, 1e-9, out=out)
        assert got is out and got.tobytes() == _slack(b, size, nonzero, 1e-9).tobytes()
        assert got.tobytes() == (1e-9 * (np.abs(b) + size) * nonzero).tobytes()
