"""The safeguard projection at every scale: row-scaling and problem-scaling invariance, float32 against
float64, degenerate rows, any number of rows, empty batches, unsupported dtypes, on every path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_safeguard import check_kkt, make_instances

from sgpo_diff.safeguard import SafeguardLayer, project

PATHS = ("numpy1", "numpy", "torch64", "torch32", "cvxpylayers")


def run(path: str, a, G, h, low, high):
    """project() on one path; numpy arrays out (batch-1 paths instance by instance)."""
    if path == "numpy1" and len(a):
        parts = [project(a[i : i + 1], G[i : i + 1], h[i : i + 1], low, high) for i in range(len(a))]
        return [np.concatenate([getattr(p, f) for p in parts]) for f in ("action", "num_kept", "multipliers")]
    if path in ("numpy", "numpy1"):
        r = project(a, G, h, low, high)
    else:
        dt = torch.float32 if path == "torch32" else torch.float64
        t = lambda v: None if v is None else torch.as_tensor(np.asarray(v), dtype=dt)  # noqa: E731
        method = "cvxpylayers" if path == "cvxpylayers" else "exact"
        r = project(t(a), t(G), t(h), t(low), t(high), method=method)
    return [np.asarray(v) for v in (r.action, r.num_kept, r.multipliers)]


def assert_safe(x, kept, G, h, low, high, rtol=1e-7):
    """Finite; inside the box exactly; every kept row met up to rtol of the problem's size."""
    assert np.isfinite(x).all()
    if low is not None:
        assert (x >= low).all() and (x <= high).all()
    K = G.shape[1]
    norms = np.linalg.norm(G, axis=-1)
    viol = (np.einsum("bkm,bm->bk", G, x) - h) / np.where(norms > 0, norms, 1.0)
    size = np.abs(h) / np.where(norms > 0, norms, 1.0) + np.abs(x).max(axis=1, keepdims=True) + 1e-300
    keep = np.arange(K)[None] < kept[:, None]
    assert (np.where(keep, viol / size, -1) <= rtol).all()


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), path=st.sampled_from(PATHS), box=st.booleans(),
       log_scale=st.floats(-6, 6), kind=st.sampled_from(["feasible", "touching", "conflict", "zero_rows"]))
def test_invariant_to_row_and_problem_scale(seed, path, box, log_scale, kind):
    """SG(c a; G_k d_k, c h_k d_k; c box) = c SG(a; G, h; box) for c in 1e-6..1e6 and any d_k > 0, with the same
    kept prefix, and never a NaN, a box violation or a kept row violated.

    cvxpylayers is checked on the boxed or well-conditioned kinds: random conflicting rows without a box put a*
    hundreds of units away between nearly parallel rows, where its conic solver is inaccurate at any scale (it
    then says so, or is off by about 1 %); the exact method is checked on every kind."""
    assume(path != "cvxpylayers" or box or kind != "conflict")
    B = 3 if path == "cvxpylayers" else 40
    a, G, h = make_instances(seed, B, 2, 5, kind)
    low, high = (-np.ones(2), np.ones(2)) if box else (None, None)
    rng = np.random.default_rng(seed)
    d = 10 ** rng.uniform(-6, 6, size=(B, 5))
    c = 10.0**log_scale
    x_ref, k_ref, _ = run("numpy", a, G, h, low, high)
    sb = lambda v: None if v is None else c * v  # noqa: E731
    Gs, hs = G * d[..., None], c * h * d
    problem = (c * a, Gs, hs, sb(low), sb(high))
    x, k, _ = run(path, *problem)
    if path == "torch32":  # float32 inputs are rounded: compare with float64 on the rounded problem
        problem = [None if v is None else np.asarray(v, np.float32).astype(np.float64) for v in problem]
        x_ref, k_ref, _ = run("numpy", *problem)
        x_ref = x_ref / c
    np.testing.assert_array_equal(k, k_ref)
    tol = 1e-5 if path == "cvxpylayers" else (2e-6 if path == "torch32" else 1e-7)  # degenerate vertices: 1e-9-close
    size = 1 + np.abs(x_ref).max(axis=1, keepdims=True)
    # nearly parallel rows without a box put a* far away (|a*| up to 1e5 here), where two correct solvers differ
    # by about eps |a*|^3 (the conditioning of the intersection grows with its distance)
    assert (np.abs(x / c - x_ref) <= tol * size + 1e-15 * size**3).all(), np.abs(x / c - x_ref).max()
    assert_safe(x.astype(np.float64), k, *problem[1:], rtol=1e-6 if path in ("torch32", "cvxpylayers") else 1e-8)


@pytest.mark.parametrize("box", [True, False])
def test_float32_agrees_with_float64_up_to_1e6(box):
    """float32 in, float64 decisions: the float32 result is the float64 answer rounded (|a|, |a*| up to 1e6)."""
    low, high = (-np.ones(2), np.ones(2)) if box else (None, None)
    for scale in (1.0, 3.0, 1e4, 1e6):
        a, G, h = make_instances(int(scale) % 1000, 8192, 2, 5, "conflict")
        a32, G32, h32 = (np.asarray(v * s, np.float32) for v, s in ((a, scale), (G, 1.0), (h, scale)))
        lo, hi = (None, None) if not box else (np.float32(-scale) * np.ones(2), np.float32(scale) * np.ones(2))
        ref = project(*(v.astype(np.float64) for v in (a32, G32, h32)), lo, hi)
        for res in (project(a32, G32, h32, lo, hi), project(torch.from_numpy(a32), torch.from_numpy(G32),
                                                            torch.from_numpy(h32), lo, hi)):
            x = np.asarray(res.action)
            assert x.dtype == np.float32
            np.testing.assert_array_equal(np.asarray(res.num_kept), ref.num_kept)
            err = np.abs(x - ref.action) / (1 + np.abs(ref.action).max(axis=1, keepdims=True))
            assert err.max() <= 1e-6, (scale, err.max())


def test_tiny_and_huge_rows_give_no_nan():
    """Rows scaled by 1e-20 (their squares are float32 subnormals) or 1e100 are the same constraints."""
    a, G, h = make_instances(3, 64, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    ref = project(a, G, h, low, high)
    for f in (1e-20, 1e100):
        dt = np.float32 if f == 1e-20 else np.float64
        res = project(a.astype(dt), (G * f).astype(dt), (h * f).astype(dt), low, high)
        assert np.isfinite(res.action).all()
        np.testing.assert_array_equal(res.num_kept, ref.num_kept)
        np.testing.assert_allclose(res.action, ref.action, atol=1e-5 if dt == np.float32 else 1e-9)
    for f in (1e12, 1e100):  # cvxpylayers used to drop such rows silently or be off by 0.4
        res = project(*(torch.tensor(v) for v in (a[:4], G[:4] * f, h[:4] * f)), torch.tensor(low),
                      torch.tensor(high), method="cvxpylayers")
        np.testing.assert_allclose(res.action.numpy(), ref.action[:4], atol=1e-6)


def test_nearly_antiparallel_rows_without_a_box():
    """Two rows within 1e-6 rad of antiparallel and a third row: the dual active-set path used to collect three
    active normals in R^2 and fail on an inhomogeneous support (about 1 in 14k random batches)."""
    a = np.array([[-0.74308059, -3.93280932]])
    G = np.array([[[-0.81247666, -0.58299372], [0.92314401, -0.38445434], [0.3494485, 0.93695557],
                   [0.8124773, 0.58299282], [-0.94642543, -0.32292245]]])
    h = np.array([[-4.43378049, -4.02089787, 83.94499472, -1.60591308, 1.77345345]])
    one = project(a, G, h)
    assert np.isfinite(one.action).all()
    batch = project(np.repeat(a, 20, 0), np.repeat(G, 20, 0), np.repeat(h, 20, 0))  # the enumeration
    assert (batch.num_kept == one.num_kept[0]).all()
    np.testing.assert_allclose(batch.action[0], one.action[0], rtol=1e-6)
    check_kkt(a, G, h, None, None, one, atol=1e-6)


def test_random_unboxed_batches_never_fail():
    """The recipe that found the failure above: batches of 1-8, K = 5, row norms 1e-3..1, h ~ N(0, 0.05)."""
    rng = np.random.default_rng(1)
    for _ in range(3000):
        B = int(rng.integers(1, 9))
        a = rng.normal(size=(B, 2)) * 10 ** rng.uniform(-2, 1)
        G = rng.normal(size=(B, 5, 2))
        G *= 10 ** rng.uniform(-3, 0, size=(B, 5, 1)) / np.linalg.norm(G, axis=-1, keepdims=True)
        h = rng.normal(size=(B, 5)) * 0.05
        res = project(a, G, h)
        assert np.isfinite(res.action).all()
        assert_safe(res.action, res.num_kept, G, h, None, None, rtol=1e-7)


@pytest.mark.parametrize("path", ["numpy", "torch64", "torch32"])
def test_first_violated_row_for_many_rows(path):
    """K = 56 (the float32/float64 bit-coding limit was K = 25/54): row 0 is x <= -0.5, every later row x >= 0,
    so only row 0 can be kept."""
    B, K = 16, 56
    G = np.zeros((B, K, 2))
    G[:, 0], G[:, 1:] = [1.0, 0.0], [-1.0, 0.0]
    h = np.zeros((B, K))
    h[:, 0] = -0.5
    a = np.tile([0.9, 0.1], (B, 1))
    x, k, _ = run(path, a, G, h, -np.ones(2), np.ones(2))
    assert (k == 1).all()
    np.testing.assert_allclose(x, np.tile([-0.5, 0.1], (B, 1)), atol=1e-7)


@pytest.mark.parametrize("path", PATHS)
def test_empty_batch_and_no_rows(path):
    low, high = -np.ones(2), np.ones(2)
    x, k, lam = run(path, np.zeros((0, 2)), np.zeros((0, 3, 2)), np.zeros((0, 3)), low, high)
    assert x.shape == (0, 2) and k.shape == (0,) and lam.shape == (0, 3)
    a = np.array([[2.0, -0.5], [-3.0, 0.2]])
    x, k, lam = run(path, a, np.zeros((2, 0, 2)), np.zeros((2, 0)), low, high)
    np.testing.assert_allclose(x, np.clip(a, low, high))
    assert (k == 0).all() and lam.shape == (2, 0)
    x, k, _ = run(path, a, np.zeros((2, 0, 2)), np.zeros((2, 0)), None, None)
    np.testing.assert_allclose(x, a)
    layer = SafeguardLayer(low=low, high=high)
    assert layer(torch.zeros(0, 2), torch.zeros(0, 1, 2), torch.zeros(0, 1)).action.shape == (0, 2)


def test_unsupported_dtypes_are_named():
    a, G, h = make_instances(0, 4, 2, 3, "conflict")
    with pytest.raises(TypeError, match="float16"):
        project(a.astype(np.float16), G, h)
    for dt in (torch.float16, torch.bfloat16):
        with pytest.raises(TypeError, match=str(dt)):
            project(torch.tensor(a, dtype=dt), torch.tensor(G, dtype=dt), torch.tensor(h, dtype=dt))
        with pytest.raises(TypeError, match=str(dt)):
            project(torch.tensor(a, dtype=torch.float32), torch.tensor(G, dtype=dt), torch.tensor(h))
    with pytest.raises(ValueError, match="tol"):
        project(a, G, h, tol=-1.0)
