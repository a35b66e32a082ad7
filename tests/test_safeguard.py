"""The safeguard projection (Algorithm 1, eq. 8): KKT conditions, agreement with general solvers, gradients,
the prefix rule and bad input."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from sgpo_diff.safeguard import SafeguardLayer, num_active_sets, project, safeguard_rows
from sgpo_diff.safeguard.enumeration import _active_sets

KINDS = ("feasible", "touching", "conflict", "zero_rows")


def make_instances(seed: int, B: int, m: int, K: int, kind: str):
    """Random instances of one kind: all rows feasible with slack; every row through one point (the feasible
    set touches it); random offsets (later rows often conflict and get dropped); or some zero rows."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(B, m)) * 1.5
    G = rng.normal(size=(B, K, m))
    x0 = rng.uniform(-0.5, 0.5, size=(B, m))
    if kind == "feasible":
        h = np.einsum("bkm,bm->bk", G, x0) + rng.uniform(0.05, 1.0, size=(B, K))
    elif kind == "touching":
        h = np.einsum("bkm,bm->bk", G, x0)
    elif kind == "conflict":
        h = rng.normal(size=(B, K)) * 0.7
    elif kind == "zero_rows":
        h = rng.normal(size=(B, K)) * 0.7 + 0.5
        zero = rng.random(size=(B, K)) < 0.3
        G[zero] = 0.0
        h[zero] = np.where(rng.random(size=zero.sum()) < 0.5, 0.3, -0.3)
    else:
        raise ValueError(kind)
    return a, G, h


def check_kkt(a, G, h, low, high, res, atol=1e-8):
    """Stationarity, primal and dual feasibility, complementary slackness of the kept problem.

    The tolerance is ``atol`` for every instance whose scale (1 + max multiplier)(1 + max |a*|) is at most
    1e3; random nearly parallel rows can put a* thousands of units away (without a box) or need multipliers
    of 1e7, and such ill-conditioned instances get ``atol`` times their scale / 1e3.
    """
    B, K, m = G.shape
    x, lam, mu, kept = (np.asarray(v) for v in (res.action, res.multipliers, res.box_multipliers, res.num_kept))
    assert x.shape == (B, m) and lam.shape == (B, K) and mu.shape == (B, m, 2) and kept.shape == (B,)
    scale = (1 + np.maximum(lam.max(axis=1, initial=0), mu.max(axis=(1, 2)))) * (1 + np.abs(x).max(axis=1))
    tol = atol * np.maximum(1.0, scale / 1e3)
    col = tol[:, None]
    stat = 2 * (x - a) + np.einsum("bkm,bk->bm", G, lam) - mu[..., 0] + mu[..., 1]
    assert (np.abs(stat) <= col).all(), np.abs(stat).max()
    keep = np.arange(K)[None, :] < kept[:, None]
    slack = np.einsum("bkm,bm->bk", G, x) - h
    assert (np.where(keep, slack, -np.inf) <= col).all(), slack[keep].max()
    assert (lam >= -col).all() and (mu >= -tol[:, None, None]).all()
    assert (lam[~keep] == 0).all(), "dropped rows must have zero multipliers"
    assert (np.abs(lam * np.where(keep, slack, 0)) <= col).all(), np.abs(lam * np.where(keep, slack, 0)).max()
    for j, bound, sign in ((0, low, -1.0), (1, high, 1.0)):
        if bound is None:
            assert (mu[..., j] == 0).all()
            continue
        gap = sign * (x - np.broadcast_to(bound, (B, m)))  # <= 0 when feasible
        assert (gap <= col).all()
        assert (np.abs(mu[..., j] * gap) <= col).all()
    return scale


def lp_feasible(G, h, low, high) -> bool:
    m = G.shape[1]
    bounds = [(None if low is None else low[j], None if high is None else high[j]) for j in range(m)]
    res = linprog(np.zeros(m), A_ub=G if len(h) else None, b_ub=h if len(h) else None, bounds=bounds, method="highs")
    return res.status == 0


BOXES = {"box": (-np.ones(2), np.ones(2)), "nobox": (None, None), "high_only": (None, 0.8 * np.ones(2))}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("box", list(BOXES))
def test_kkt_batched_numpy(kind, box):
    low, high = BOXES[box]
    a, G, h = make_instances(0, 2000, 2, 5, kind)
    scale = check_kkt(a, G, h, low, high, project(a, G, h, low, high))
    # the strict 1e-8 tolerance applies to nearly every instance (unboxed random rows are worse conditioned)
    assert (scale <= 1e3).mean() > (0.98 if box == "box" else 0.9)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("box", list(BOXES))
def test_kkt_batch1_path(kind, box):
    """The plain-Python dual active-set path (small batches) meets the same KKT conditions."""
    low, high = BOXES[box]
    a, G, h = make_instances(1, 400, 2, 5, kind)
    for i in range(0, 400, 4):
        sl = slice(i, i + (1 if i % 8 == 0 else 4))
        check_kkt(a[sl], G[sl], h[sl], low, high, project(a[sl], G[sl], h[sl], low, high))


@pytest.mark.parametrize("m,K", [(1, 3), (3, 4), (4, 5)])
def test_kkt_other_dimensions(m, K):
    for kind in ("feasible", "conflict"):
        a, G, h = make_instances(2, 600, m, K, kind)
        low, high = -np.ones(m), np.ones(m)
        check_kkt(a, G, h, low, high, project(a, G, h, low, high))
        check_kkt(a[:5], G[:5], h[:5], low, high, project(a[:5], G[:5], h[:5], low, high))


@pytest.mark.parametrize("kind", KINDS)
def test_kkt_torch_float64(kind):
    a, G, h = make_instances(3, 1000, 2, 5, kind)
    low, high = -np.ones(2), np.ones(2)
    t = lambda v: torch.tensor(v, dtype=torch.float64)
    res = project(t(a), t(G), t(h), t(low), t(high))
    assert isinstance(res.action, torch.Tensor) and res.action.dtype == torch.float64
    check_kkt(a, G, h, low, high, res)
    ref = project(a, G, h, low, high)
    np.testing.assert_allclose(res.action.numpy(), ref.action, atol=1e-10)
    np.testing.assert_array_equal(res.num_kept.numpy(), ref.num_kept)


def test_small_and_batched_paths_agree():
    """The dual active-set path and the enumeration give the same answer instance by instance."""
    for m, K in ((2, 5), (3, 3)):
        a, G, h = make_instances(4, 600, m, K, "conflict")
        low, high = -np.ones(m), np.ones(m)
        big = project(a, G, h, low, high)
        small = [project(a[i : i + 1], G[i : i + 1], h[i : i + 1], low, high) for i in range(600)]
        np.testing.assert_array_equal(np.concatenate([r.num_kept for r in small]), big.num_kept)
        np.testing.assert_allclose(np.concatenate([r.action for r in small]), big.action, atol=1e-9)
        np.testing.assert_allclose(np.concatenate([r.multipliers for r in small]), big.multipliers, atol=1e-7)


def test_rows_infeasible_over_the_box_are_dropped_without_a_solve():
    """The rollout's other common case: a row that no action in the box can satisfy (a tiny g against a large
    violation, e.g. the robot already inside a hazard). clip(a) is then the answer with k* = that row's index,
    the same as the dual active-set path gives instance by instance."""
    rng = np.random.default_rng(11)
    B, K = 8, 5
    a = rng.normal(size=(B, 2)) * 1.5
    G = rng.normal(size=(B, K, 2)) * 1e-3
    h = rng.uniform(0.01, 0.5, size=(B, K))  # rows before the infeasible one hold comfortably
    first_bad = rng.integers(0, K, size=B)
    for i, k in enumerate(first_bad):
        h[i, k:] = -0.05  # |g| * |box| < 0.05: infeasible on its own
    low, high = -np.ones(2), np.ones(2)
    res = project(a, G, h, low, high)
    np.testing.assert_array_equal(res.num_kept, first_bad)
    np.testing.assert_array_equal(res.action, np.clip(a, low, high))
    assert (res.multipliers == 0).all()
    for i in range(B):  # the independent per-instance path
        one = project(a[i : i + 1], G[i : i + 1], h[i : i + 1], low, high)
        assert one.num_kept[0] == first_bad[i]
        np.testing.assert_allclose(one.action[0], res.action[i], atol=1e-12)
    check_kkt(a, G, h, low, high, res)


def test_kept_prefix_is_longest_feasible():
    """num_kept is a prefix whose problem is feasible while one more row makes it infeasible (by LP)."""
    a, G, h = make_instances(5, 300, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    res = project(a, G, h, low, high)
    assert 0 < (res.num_kept < 5).mean() < 1, "the instances should mix kept and dropped rows"
    for i in range(300):
        k = res.num_kept[i]
        assert lp_feasible(G[i, :k], h[i, :k], low, high)
        if k < 5:
            assert not lp_feasible(G[i, : k + 1], h[i, : k + 1], low, high)


def test_agrees_with_cvxpy_clarabel():
    """exact vs cvxpy solved by Clarabel at tight tolerance, on the prefix the exact method kept."""
    a, G, h = make_instances(6, 150, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    res = project(a, G, h, low, high)
    for i in range(150):
        k = res.num_kept[i]
        x = cp.Variable(2)
        cons = [x >= low, x <= high] + ([G[i, :k] @ x <= h[i, :k]] if k else [])
        cp.Problem(cp.Minimize(cp.sum_squares(x - a[i])), cons).solve(
            solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12
        )
        np.testing.assert_allclose(res.action[i], x.value, atol=1e-6)


@pytest.mark.parametrize("box", ["box", "nobox"])
def test_agrees_with_cvxpylayers(box):
    low, high = BOXES[box]
    a, G, h = make_instances(7, 64, 2, 5, "conflict")
    a[:16], G[:16], h[:16] = make_instances(8, 16, 2, 5, "feasible")
    t = lambda v: None if v is None else torch.tensor(v, dtype=torch.float64)
    ex = project(t(a), t(G), t(h), t(low), t(high))
    cl = project(t(a), t(G), t(h), t(low), t(high), method="cvxpylayers")
    np.testing.assert_array_equal(ex.num_kept.numpy(), cl.num_kept.numpy())
    np.testing.assert_allclose(ex.action.numpy(), cl.action.numpy(), atol=1e-6)
    np.testing.assert_allclose(ex.multipliers.numpy(), cl.multipliers.numpy(), atol=1e-4)
    np.testing.assert_allclose(ex.box_multipliers.numpy(), cl.box_multipliers.numpy(), atol=1e-4)
    check_kkt(a, G, h, low, high, cl, atol=1e-5)


def test_cvxpylayers_survives_infeasible_instance_in_batch():
    """One instance whose full row set is infeasible must not spoil the others (prefix decided first)."""
    a, G, h = make_instances(9, 8, 2, 3, "feasible")
    G[3, 2], h[3, 2] = -G[3, 0], -h[3, 0] - 1.0  # row 3 contradicts row 1 in instance 3
    t = lambda v: torch.tensor(v, dtype=torch.float64)
    res = project(t(a), t(G), t(h), method="cvxpylayers")
    assert res.num_kept.tolist() == [3, 3, 3, 2, 3, 3, 3, 3]
    np.testing.assert_allclose(res.action.numpy(), project(a, G, h).action, atol=1e-6)


def strictly_complementary(a, G, h, low, high, margin=1e-3):
    """Instances whose active set is unambiguous (gradients exist and finite differences are smooth)."""
    res = project(a, G, h, low, high)
    K = G.shape[1]
    slack = h - np.einsum("bkm,bm->bk", G, res.action)
    keep = np.arange(K)[None] < res.num_kept[:, None]
    lam = res.multipliers
    rows_ok = np.where(keep, (lam > margin) | (slack > margin), True).all(axis=1)
    mu = res.box_multipliers
    box_slack = np.stack([res.action - low, high - res.action], axis=-1)
    box_ok = ((mu > margin) | (box_slack > margin)).all(axis=(1, 2))
    return np.flatnonzero(rows_ok & box_ok)


def test_gradients_match_finite_differences():
    """exact autograd vs central finite differences (torch.autograd.gradcheck) for a, G, h, low, high."""
    a, G, h = make_instances(10, 64, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    idx = strictly_complementary(a, G, h, low, high)[:12]
    assert len(idx) >= 8
    res = project(a[idx], G[idx], h[idx], low, high)
    assert (res.num_kept < 5).any() and (np.abs(res.action - a[idx]).max(axis=1) > 1e-3).sum() >= 4
    t = lambda v: torch.tensor(v, dtype=torch.float64, requires_grad=True)
    args = (t(a[idx]), t(G[idx]), t(h[idx]), t(np.tile(low, (len(idx), 1))), t(np.tile(high, (len(idx), 1))))
    assert torch.autograd.gradcheck(lambda *z: project(*z).action, args, eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda *z: project(*z).multipliers, args, eps=1e-6, atol=1e-5)


def test_gradients_small_batch_path():
    a, G, h = make_instances(11, 64, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    idx = strictly_complementary(a, G, h, low, high)[:4]
    t = lambda v: torch.tensor(v, dtype=torch.float64, requires_grad=True)
    args = (t(a[idx]), t(G[idx]), t(h[idx]))
    assert torch.autograd.gradcheck(lambda *z: project(*z, low=low, high=high).action, args, eps=1e-6, atol=1e-6)


def test_gradients_agree_with_cvxpylayers():
    a, G, h = make_instances(12, 64, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    idx = strictly_complementary(a, G, h, low, high)[:16]
    w = torch.tensor(np.random.default_rng(0).normal(size=(len(idx), 2)))
    grads = {}
    for method in ("exact", "cvxpylayers"):
        args = [torch.tensor(v[idx], dtype=torch.float64, requires_grad=True) for v in (a, G, h)]
        res = project(*args, low=torch.tensor(low), high=torch.tensor(high), method=method)
        (res.action * w).sum().backward()
        grads[method] = [x.grad.numpy() for x in args]
    for ge, gc in zip(grads["exact"], grads["cvxpylayers"]):
        np.testing.assert_allclose(ge, gc, atol=1e-4)


def test_prefix_rule_hand_built():
    """Row 3 conflicts with row 1: rows 3.. are dropped, rows 1-2 kept and enforced."""
    a = np.array([[0.9, 0.9]])
    G = np.array([[[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]])
    h = np.array([[0.5, 0.5, -0.7, 0.0]])  # x <= 0.5, y <= 0.5, x >= 0.7 (conflicts with row 1), y >= 0
    for method in ("exact", "cvxpylayers"):
        res = project(torch.tensor(a), torch.tensor(G), torch.tensor(h), method=method)
        assert res.num_kept.tolist() == [2]
        np.testing.assert_allclose(res.action.numpy(), [[0.5, 0.5]], atol=1e-7)
        np.testing.assert_allclose(res.multipliers.numpy(), [[0.8, 0.8, 0.0, 0.0]], atol=1e-5)
    res = project(a, G, h, low=np.array([-1.0, -1.0]), high=np.array([0.6, 1.0]))  # box stays, rows 3.. dropped
    assert res.num_kept.tolist() == [2]
    # every row dropped: the answer is a clipped to the box
    res = project(a, G[:, [2]], np.array([[-2.0]]), low=np.zeros(2), high=np.full(2, 0.5))
    assert res.num_kept.tolist() == [0]
    np.testing.assert_allclose(res.action, [[0.5, 0.5]])
    np.testing.assert_allclose(res.box_multipliers[0, :, 1], [0.8, 0.8])


def test_zero_rows():
    a = np.array([[2.0, 0.0]])
    G = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    res = project(a, G, np.array([[0.0, 1.0]]))  # 0 <= 0 holds: kept, row 2 enforced
    assert res.num_kept.tolist() == [2]
    np.testing.assert_allclose(res.action, [[1.0, 0.0]])
    res = project(a, G, np.array([[-1.0, 1.0]]))  # 0 <= -1 is infeasible: dropped with all after it
    assert res.num_kept.tolist() == [0]
    np.testing.assert_allclose(res.action, a)
    big = project(np.repeat(a, 20, 0), np.repeat(G, 20, 0), np.repeat([[-1.0, 1.0]], 20, 0))
    assert (big.num_kept == 0).all()


def test_active_set_count_and_limit():
    assert num_active_sets(2, 5) == 44  # the "46" of a naive count includes both bounds of one coordinate
    assert num_active_sets(2, 5, has_low=False, has_high=False) == 1 + 5 + 10
    for m, K, lo, hi in ((2, 5, True, True), (3, 4, True, False), (4, 2, True, True)):
        assert len(_active_sets(m, K, lo, hi).maxrow) == num_active_sets(m, K, lo, hi)
    for B in (1, 50):  # both exact paths refuse the same sizes
        with pytest.raises(ValueError, match="75440 active sets.*use method='cvxpylayers'"):
            project(np.zeros((B, 6)), np.zeros((B, 10, 6)), np.ones((B, 10)), -np.ones(6), np.ones(6))


def test_float32_torch_and_layer():
    a, G, h = make_instances(13, 300, 2, 5, "conflict")
    low, high = -np.ones(2), np.ones(2)
    ref = project(a, G, h, low, high)
    f = lambda v: torch.tensor(v, dtype=torch.float32)
    layer = SafeguardLayer(low=low, high=high)
    res = layer(f(a), f(G), f(h))
    assert res.action.dtype == torch.float32
    assert (res.num_kept.numpy() == ref.num_kept).mean() > 0.99  # float32 tolerance may flip borderline cases
    same = res.num_kept.numpy() == ref.num_kept
    np.testing.assert_allclose(res.action.numpy()[same], ref.action[same], atol=1e-4)
    layer64 = SafeguardLayer(low=low, high=high, method="cvxpylayers").to(torch.float64)
    assert layer64.low.dtype == torch.float64 and "cvxpylayers" in repr(layer64)
    r64 = layer64(*(torch.tensor(v[:8]) for v in (a, G, h)))
    np.testing.assert_allclose(r64.action.numpy(), ref.action[:8], atol=1e-6)


def test_layer_inside_a_model_backpropagates():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2, dtype=torch.float64)
    layer = SafeguardLayer(low=-torch.ones(2), high=torch.ones(2))
    s = torch.randn(16, 3, dtype=torch.float64)
    G = torch.tensor([[1.0, 1.0]], dtype=torch.float64).expand(16, 1, 2)
    h = torch.full((16, 1), -0.5, dtype=torch.float64)
    out = layer(net(s) * 3, G, h)
    out.action.pow(2).sum().backward()
    assert net.weight.grad is not None and torch.isfinite(net.weight.grad).all()
    assert net.weight.grad.abs().sum() > 0


def test_safeguard_rows_build_eq8():
    g = torch.tensor([[[1.0, 2.0], [0.5, 0.0]]])
    b = torch.tensor([[0.1, -0.2]])
    c_step = torch.tensor([-0.3])
    G, h = safeguard_rows(g, b, c_step, d_step=-0.1)
    assert torch.equal(G, g)
    np.testing.assert_allclose(h.numpy(), [[-0.1 + 0.3 - 0.1, -0.1 + 0.3 + 0.2]], atol=1e-7)


def test_box_shapes_and_one_sided():
    a, G, h = make_instances(14, 50, 2, 5, "conflict")
    low = np.tile([-1.0, -0.5], (50, 1))
    high = np.tile([1.0, 0.5], (50, 1))
    r1 = project(a, G, h, low, high)
    r2 = project(a, G, h, low[0], high[0])
    np.testing.assert_allclose(r1.action, r2.action)
    r3 = project(a, G, h, low=low[0])
    check_kkt(a, G, h, low[0], None, r3)


# ---------------------------------------------------------------------------------------------------------
# Bad input and idempotence (property-based)


@settings(max_examples=60, deadline=None)
@given(
    B=st.integers(1, 12),
    K=st.integers(1, 5),
    which=st.sampled_from(["a", "G", "h", "low", "high"]),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
    data=st.data(),
)
def test_non_finite_input_names_argument_and_index(B, K, which, bad, data):
    m = 2
    arrays = {"a": np.zeros((B, m)), "G": np.ones((B, K, m)), "h": np.ones((B, K)), "low": -np.ones((B, m)), "high": np.ones((B, m))}
    i = data.draw(st.integers(0, B - 1))
    arrays[which][i].flat[data.draw(st.integers(0, arrays[which][i].size - 1))] = bad
    for to in (np.asarray, torch.tensor):
        with pytest.raises(ValueError, match=rf"{which} contains NaN or Inf at batch index {i}\b"):
            project(*(to(arrays[k]) for k in ("a", "G", "h")), low=to(arrays["low"]), high=to(arrays["high"]))


@settings(max_examples=40, deadline=None)
@given(B=st.integers(1, 6), K=st.integers(1, 4), m=st.integers(1, 3), which=st.sampled_from(["a", "G", "h", "low"]))
def test_shape_errors_name_argument_and_expected_shape(B, K, m, which):
    shapes = {"a": (B, m), "G": (B, K, m), "h": (B, K), "low": (m,)}
    wrong = {"a": (B, m, 1), "G": (B, K, m + 1), "h": (B, K + 1), "low": (m + 1,)}
    arrays = {k: np.zeros(wrong[k] if k == which else s) for k, s in shapes.items()}
    arrays["h"] += 1
    with pytest.raises(ValueError, match=rf"^{which} has shape .*expected"):
        project(arrays["a"], arrays["G"], arrays["h"], low=arrays["low"])


@settings(max_examples=30, deadline=None)
@given(B=st.integers(1, 5), i=st.integers(0, 4), j=st.integers(0, 1))
def test_low_above_high(B, i, j):
    i = i % B
    low, high = -np.ones((B, 2)), np.ones((B, 2))
    low[i, j] = 2.0
    with pytest.raises(ValueError, match=rf"low > high at batch index {i}, coordinate {j}"):
        project(np.zeros((B, 2)), np.zeros((B, 1, 2)), np.ones((B, 1)), low, high)


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown method 'osqp'"):
        project(np.zeros((1, 2)), np.zeros((1, 1, 2)), np.ones((1, 1)), method="osqp")


@pytest.mark.parametrize("tol", [1e6, 1e-2, -1e-9, float("nan"), float("inf")])
def test_a_tolerance_that_would_let_kept_rows_be_violated_is_refused(tol):
    """tol=1e6 used to be accepted, and kept rows were then violated by 2.97."""
    with pytest.raises(ValueError, match=r"tol must be a number in \[0, 0.001\]"):
        project(np.array([[3.0, 0.0]]), np.array([[[1.0, 0.0]]]), np.array([[0.0]]), tol=tol)
    res = project(np.array([[3.0, 0.0]]), np.array([[[1.0, 0.0]]]), np.array([[0.0]]), tol=1e-3)
    assert res.action[0, 0] <= 1e-3 * 6


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    B=st.sampled_from([1, 3, 20]),
    kind=st.sampled_from(KINDS),
    box=st.sampled_from(list(BOXES)),
)
def test_idempotence(seed, B, kind, box):
    """Projecting a* again changes nothing: it is feasible for the same kept prefix."""
    low, high = BOXES[box]
    a, G, h = make_instances(seed, B, 2, 5, kind)
    first = project(a, G, h, low, high)
    again = project(first.action, G, h, low, high)
    np.testing.assert_allclose(again.action, first.action, atol=1e-9)
    np.testing.assert_array_equal(again.num_kept, first.num_kept)
