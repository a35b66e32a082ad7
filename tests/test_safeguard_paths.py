"""The exact method's fast paths agree with its general ones: the single-instance numpy path with the batched one
(bit for bit), the torch path's values with the numpy path's (bit for bit), its hand-written gradients with
autograd's and finite differences, the unrolled face solve with torch.linalg, and a large batch in blocks on
several threads with one call's result."""

from __future__ import annotations

import math
import multiprocessing

import numpy as np
import pytest
import torch
from test_safeguard import KINDS, check_kkt, make_instances

from sgpo_diff.safeguard import dual_active_set, enumeration, project
from sgpo_diff.safeguard.enumeration import _face_solve, _project_numpy, _project_single

BOXES = ("box", "none", "high", "low", "batch box")


def _box(kind: str, m: int, scale: float, dtype):
    lo, hi = -np.ones(m) * scale, np.ones(m) * scale
    box = {"box": (lo, hi), "none": (None, None), "high": (None, hi), "low": (lo * 0.5, None),
           "batch box": (lo[None] * 2, hi[None])}[kind]
    return tuple(None if v is None else v.astype(dtype) for v in box)


def _bits(res) -> list[bytes]:
    return [np.asarray(v).tobytes() for v in (res.action, res.multipliers, res.box_multipliers, res.num_kept)]


@pytest.mark.parametrize("m,K", [(1, 3), (2, 5), (3, 4), (4, 2), (2, 0)])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_one_instance_takes_the_plain_path_with_the_batched_paths_result(m, K, dtype):
    """project() on a batch of one (the rollout with one env) runs in plain Python from its inputs to its outputs;
    every number is the one the batched numpy path gives for the same instance, at every scale and box."""
    rng = np.random.default_rng(m * 10 + K)
    compared = corrected = 0
    for kind in KINDS:
        a, G, h = make_instances(m * 100 + K, 25, m, K, kind)
        for i in range(len(a)):
            scale = 10.0 ** rng.integers(-30, 31)
            lo, hi = _box(BOXES[i % len(BOXES)], m, scale, dtype)
            args = (a[i : i + 1] * scale).astype(dtype), G[i : i + 1].astype(dtype), (h[i : i + 1] * scale).astype(dtype)
            single = _project_single(*args, lo, hi, 1e-9)
            batched = _project_numpy(*args, lo, hi, 1e-9)
            assert single is not None
            assert _bits(single) == _bits(batched), (kind, i)
            assert single.action.dtype == dtype and single.num_kept.dtype == np.int64
            assert _bits(project(*args, lo, hi)) == _bits(batched)
            compared += 1
            corrected += bool((single.action != args[0]).any())
    assert compared == 4 * 25 and corrected > 25


def test_one_instance_with_bad_or_huge_numbers_takes_the_batched_path():
    """Non-finite inputs raise the batched path's error naming them; finite numbers whose sum overflows are solved;
    an empty box is refused as on every path."""
    a, G, h = make_instances(3, 1, 2, 3, "conflict")
    bad = G.copy()
    bad[0, 1, 0] = np.nan
    assert _project_single(a, bad, h, None, None, 1e-9) is None
    with pytest.raises(ValueError, match="G contains NaN or Inf at batch index 0"):
        project(a, bad, h)
    a_big, h_big = np.array([[1.5e308, -1.5e308]]), h * 1e300  # their sum overflows; every number is finite
    huge = project(a_big, G, h_big)
    small = project(a_big * 2.0**-1000, G, h_big * 2.0**-1000)  # the same problem scaled by a power of two
    assert np.isfinite(huge.action).all()
    assert (huge.action == small.action * 2.0**1000).all() and (huge.num_kept == small.num_kept).all()
    with pytest.raises(ValueError, match="low > high at batch index 0, coordinate 1"):
        project(a, G, h, np.array([0.0, 1.0]), np.array([1.0, 0.5]))


def _planar_instances():
    """Two-coordinate instances for the planar path: every kind at scales 1e-300..1e300 with no box and a two-sided
    one; rows within 1e-9..3e-7 rad of (anti)parallel; rows whose h / |G| overflows; and a zero row with h < 0."""
    rng = np.random.default_rng(41)
    for kind in KINDS:
        for K in (1, 5, 13):
            a, G, h = make_instances(K + 400, 30, 2, K, kind)
            for i in range(len(a)):
                scale = 10.0 ** rng.choice([-300, -30, 0, 30, 300])
                box = ([1.0 * scale, 0.7 * scale], [-0.5 * scale, -1.0 * scale]) if i % 2 else ([], [])
                yield (a[i] * scale).tolist(), (G[i] * 10.0 ** rng.integers(-5, 6)).tolist(), (h[i] * scale).tolist(), *box
    for theta in (3e-7, 1e-7, 1e-9):
        for sign in (1.0, -1.0):  # a row within theta of the first row's normal or of its opposite
            G = [[1.0, 0.0], [sign * math.cos(theta), sign * math.sin(theta)], [0.3, -1.0]]
            yield [0.3, 0.2], G, [-0.5, 0.4 * sign, 0.1], [], []
            yield [0.3, 0.2], G, [-0.5, 0.4 * sign, 0.1], [2.0, 2.0], [-2.0, -2.0]
    yield [2.0, -1.0], [[1e-300, 1e-300], [1.0, 1.0]], [1e10, 0.5], [], []  # |h| / |G| overflows: met by every x
    yield [2.0, -1.0], [[1.5e308, 1.5e308], [1.0, -1.0]], [1e308, 0.5], [3.0, 3.0], [-3.0, -3.0]  # |G| overflows
    yield [1e-310, 3e-310], [[5e-324, -1e-320], [1.0, 1.0]], [-1e-315, 1e-311], [], []  # subnormal numbers
    yield [2.0, -1.0], [[1.0, 1.0], [0.0, 0.0], [1.0, -1.0]], [0.5, -1.0, 0.2], [1.0, 1.0], [-1.0, -1.0]


def test_the_planar_path_is_the_general_dual_active_sets_result_bit_for_bit(monkeypatch):
    """Two coordinates with no box or a two-sided one take the dual active-set method on scalars
    (``_solve_planar``): its a*, k*, active set and multipliers are the general list-based method's bit for bit;
    where active normals come nearly dependent it leaves the instance to the general method (None)."""
    general_planar = dual_active_set._solve_planar
    seen = {"planar": 0, "left to the general method": 0}
    hexed = lambda res: (tuple(v.hex() for v in res[0]), res[1], tuple(res[2]), tuple(v.hex() for v in res[3]))  # noqa: E731
    for a, G, h, hi, lo in _planar_instances():
        fast = general_planar(a, G, h, hi, lo, 1e-9)
        monkeypatch.setattr(dual_active_set, "_solve_planar", lambda *args: None)
        general = dual_active_set._solve_one(a, G, h, hi, lo, dual_active_set._box_rows(2, bool(lo), bool(hi)), 1e-9)
        monkeypatch.undo()
        if fast is None:
            seen["left to the general method"] += 1
        else:
            seen["planar"] += 1
            assert hexed(fast) == hexed(general), (a, G, h, hi, lo)
    assert seen["planar"] > 300 and seen["left to the general method"] >= 6, seen


@pytest.mark.parametrize("m,K", [(2, 5), (3, 4), (1, 2)])
@pytest.mark.parametrize("box", [True, False])
def test_torch_values_are_the_numpy_paths_bit_for_bit(m, K, box):
    """The torch path's a*, multipliers and k* are the selection's (float64), identical to the numpy path's."""
    for kind in KINDS:
        a, G, h = make_instances(20 + m, 96, m, K, kind)
        lo, hi = (-np.ones(m), np.ones(m)) if box else (None, None)
        ref = project(a, G, h, lo, hi)
        t = lambda v: None if v is None else torch.tensor(v, dtype=torch.float64)  # noqa: E731
        res = project(t(a), t(G), t(h), t(lo), t(hi))
        assert _bits(res) == _bits(ref), kind


def _autograd_face_projection(a, G, h, low, high, res):
    """The reference gradient: the active face of ``res`` re-solved with torch.linalg under autograd."""
    K, m = G.shape[1:]
    x = np.asarray(res.action.detach())
    lam, mu = res.multipliers.detach().numpy(), res.box_multipliers.detach().numpy()
    out = []
    for i in range(a.shape[0]):
        rows, rhs = [], []
        for k in range(int(res.num_kept[i])):
            if lam[i, k] > 0:
                rows.append(G[i, k])
                rhs.append(h[i, k])
        for j in range(m):
            if mu[i, j, 1] > 0:
                rows.append(torch.eye(m, dtype=a.dtype)[j])
                rhs.append(high[i, j])
            if mu[i, j, 0] > 0:
                rows.append(-torch.eye(m, dtype=a.dtype)[j])
                rhs.append(-low[i, j])
        if not rows:
            out.append(a[i])
            continue
        N, b = torch.stack(rows), torch.stack(rhs)
        nu = torch.linalg.solve(N @ N.T, N @ a[i] - b)
        out.append(a[i] - N.T @ nu)
    assert np.allclose(torch.stack(out).detach().numpy(), x, atol=1e-9)
    return torch.stack(out)


def test_torch_gradients_are_those_of_the_active_face():
    """The hand-written backward (a, G, h, low, high; actions and multipliers) against autograd through an explicit
    re-solve of the same active face, on instances with rows and box faces active, and finite differences."""
    a0, G0, h0 = make_instances(31, 64, 2, 5, "conflict")
    rng = np.random.default_rng(0)
    w = torch.tensor(rng.normal(size=(64, 2)))
    t = lambda v: torch.tensor(v, dtype=torch.float64, requires_grad=True)  # noqa: E731
    lo, hi = np.tile(-np.ones(2), (64, 1)), np.tile(np.ones(2), (64, 1))
    args = [t(v) for v in (a0, G0, h0, lo, hi)]
    res = project(*args)
    (res.action * w).sum().backward()
    ours = [v.grad.clone() for v in args]
    ref_args = [t(v) for v in (a0, G0, h0, lo, hi)]
    ref = _autograd_face_projection(*ref_args, res)
    (ref * w).sum().backward()
    for name, g, r in zip(("a", "G", "h", "low", "high"), ours, ref_args):
        np.testing.assert_allclose(g.numpy(), r.grad.numpy(), atol=1e-9, err_msg=name)
    assert all(g.abs().sum() > 0 for g in ours)  # rows and both box sides were active somewhere
    sub = [torch.tensor(v[:6], dtype=torch.float64, requires_grad=True) for v in (a0, G0, h0, lo, hi)]
    assert torch.autograd.gradcheck(lambda *z: project(*z).box_multipliers, sub, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 6])
def test_the_face_solve_agrees_with_torch_linalg_and_flags_dependent_normals(m):
    """Unrolled Cholesky (m <= 4) or torch.linalg (m > 4): the solution of N N^T nu = r for independent unit normals,
    and the flag (with a finite nu) where two normals coincide."""
    rng = np.random.default_rng(m)
    N = rng.normal(size=(32, m, m))
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    if m > 1:
        N[:4, 1] = N[:4, 0]  # dependent: singular Gram matrix
    M = N @ np.swapaxes(N, 1, 2)
    r = rng.normal(size=(32, m))
    nu, singular = _face_solve(M, r)
    assert singular.tolist() == [m > 1] * 4 + [False] * 28
    ok = ~singular
    expected = torch.linalg.solve(torch.tensor(M[ok]), torch.tensor(r[ok])).numpy()
    np.testing.assert_allclose(nu[ok], expected, rtol=1e-7, atol=1e-9)
    assert np.isfinite(nu).all()


def test_kkt_of_the_single_path_with_a_box():
    """The plain single-instance path meets the KKT conditions of the kept problem."""
    a, G, h = make_instances(41, 200, 2, 5, "conflict")
    lo, hi = -np.ones(2), np.ones(2)
    res = [project(a[i : i + 1], G[i : i + 1], h[i : i + 1], lo, hi) for i in range(len(a))]
    stacked = type(res[0])(*(np.concatenate([getattr(r, f) for r in res]) for f in
                              ("action", "multipliers", "box_multipliers", "num_kept")))
    check_kkt(a, G, h, lo, hi, stacked)


def test_gradients_beyond_the_unrolled_size_match_finite_differences():
    """m = 5 (the backward's face solve by torch.linalg): actions and multipliers against finite differences."""
    a, G, h = make_instances(51, 64, 5, 6, "conflict")
    res = project(a, G, h)
    slack = h - np.einsum("bkm,bm->bk", G, res.action)
    kept = np.arange(6)[None] < res.num_kept[:, None]
    clear = np.where(kept, (res.multipliers > 1e-3) | (slack > 1e-3), True).all(axis=1)
    idx = np.flatnonzero(clear & (res.multipliers > 1e-3).any(axis=1))[:3]
    assert len(idx) == 3
    args = [torch.tensor(v[idx], dtype=torch.float64, requires_grad=True) for v in (a, G, h)]
    assert torch.autograd.gradcheck(lambda *z: project(*z).action, args, eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(lambda *z: project(*z).multipliers, args, eps=1e-6, atol=1e-5)


def test_bench_compare_times_every_row_in_both_trees(tmp_path, capsys):
    """`python -m sgpo_diff.bench compare --other PATH` against this same checkout: every row timed in both workers;
    a path that is not a checkout and a missing --other are one-line errors."""
    from pathlib import Path

    from sgpo_diff.bench import main
    from sgpo_diff.bench.compare import compare

    root = Path(__file__).resolve().parents[1]
    table = compare(root, rounds=1, quick=True)
    rows = [line for line in table.splitlines() if line.startswith("| exact")]
    assert len(rows) == 12  # 2 x batch 1, 4 x batch 8, B = 64 and 1024 forward and forward+backward, f64 B = 1 and 64
    for line in rows:
        other, this = (float(v.replace(",", "")) for v in line.split("|")[2:4])
        assert other > 0 and this > 0
    assert main(["compare", "--other", str(tmp_path)]) == 2
    assert "is not a checkout of this project" in capsys.readouterr().err
    assert main(["compare"]) == 2
    assert "compare needs --other PATH" in capsys.readouterr().err


def _large_batch(seed: int, B: int = 6000, m: int = 2, K: int = 5):
    """Every kind of instance in one batch: conflicting and feasible rows, zero rows, nearly parallel pairs (the
    dual active-set method's instances), rows scaled by 1e-3..1e3 and instances by 1e-20..1e20."""
    parts = [make_instances(seed + i, B // len(KINDS), m, K, kind) for i, kind in enumerate(KINDS)]
    a, G, h = (np.concatenate(v) for v in zip(*parts))
    rng = np.random.default_rng(seed)
    near = rng.random(len(a)) < 0.02
    G[near, 1] = G[near, 0] + rng.normal(size=(near.sum(), m)) * 1e-8
    G = G * rng.choice([1e-3, 1.0, 1e3], size=(len(a), K, 1))
    scale = 10.0 ** rng.integers(-20, 21, size=(len(a), 1))
    return a * scale, G, h * scale, -scale * rng.uniform(0.5, 1.5, size=(len(a), m)), scale * np.ones(m)


@pytest.mark.parametrize("box", [True, False])
def test_a_large_batch_in_blocks_on_threads_is_one_calls_result_bit_for_bit(box, monkeypatch):
    """The per-instance stages of the batched solve (the scaling, the fast path, the pair test, the enumeration)
    run over blocks of instances, on torch.get_num_threads() threads: with 1, 2 and 3 threads, numpy and torch,
    every output is the one a single block gives."""
    a, G, h, lo, hi = _large_batch(7)
    box_ = (lo, hi) if box else (None, None)
    as_torch = [None if v is None else torch.tensor(v, dtype=torch.float32) for v in (a, G, h, *box_)]
    threads = torch.get_num_threads()
    try:
        with monkeypatch.context() as mp:  # the reference: one block, one chunk, one thread
            mp.setattr(enumeration, "_BLOCK", 10**9)
            mp.setattr(enumeration, "_CHUNK_ELEMENTS", 10**12)
            torch.set_num_threads(1)
            ref = project(a, G, h, *box_)
            ref_t = project(*as_torch)
        assert 0 < (ref.num_kept < 5).sum() < len(a)  # rows dropped in some instances, not all
        monkeypatch.setattr(enumeration, "_BLOCK", 1000)  # six blocks of the scaling stages, nine of the enumeration
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            assert _bits(project(a, G, h, *box_)) == _bits(ref), n
            assert _bits(project(*as_torch)) == _bits(ref_t), n
    finally:
        torch.set_num_threads(threads)


def _project_in_child(queue):
    torch.set_num_threads(2)
    a, G, h, lo, hi = _large_batch(3)
    queue.put(project(a, G, h, lo, hi).action.tobytes())


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs the fork start method")
def test_a_forked_process_projects_a_large_batch_on_its_own_threads():
    """The thread pool is per process: a child forked after the parent used it (a sweep's worker, a DataLoader)
    makes its own instead of waiting on threads it does not have."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        a, G, h, lo, hi = _large_batch(3)
        expected = project(a, G, h, lo, hi).action.tobytes()  # the parent's pool now exists
        ctx = multiprocessing.get_context("fork")
        queue = ctx.Queue()
        child = ctx.Process(target=_project_in_child, args=(queue,), daemon=True)
        child.start()
        try:
            got = queue.get(timeout=60)  # a child waiting on its parent's threads never answers
            child.join(timeout=60)
        finally:
            child.kill()
        assert child.exitcode == 0 and got == expected
    finally:
        torch.set_num_threads(threads)


def test_the_backwards_row_norms_are_base_row_norms_bit_for_bit():
    """enumeration._face_norms (numpy with torch's vector_norm, for the backward's speed) gives the numbers of
    base._row_norms_torch (its definition) on random, zero, huge and subnormal rows."""
    from sgpo_diff.safeguard.base import _row_norms_torch
    from sgpo_diff.safeguard.enumeration import _face_norms

    rng = np.random.default_rng(5)
    N = rng.normal(size=(400, 3, 2)) * 10.0 ** rng.integers(-300, 300, size=(400, 3, 1))
    N[::7, 1] = 0.0
    N[::11, 2] = [5e-324, -1e-320]
    assert _face_norms(N).tobytes() == _row_norms_torch(torch.from_numpy(N))[1].numpy().tobytes()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_an_output_the_loss_leaves_out_gives_the_gradient_of_a_zero_weight(dtype):
    """The backward skips an output the loss does not use (autograd passes None for it, not zeros): its gradients
    are bit for bit those of the same loss with that output in it at weight 0."""
    rng = np.random.default_rng(3)
    B, K, m = 64, 5, 2
    a, G, h = rng.normal(size=(B, m)) * 1.5, rng.normal(size=(B, K, m)), rng.normal(size=(B, K)) * 0.7
    w = [torch.tensor(rng.normal(size=s), dtype=dtype) for s in ((B, m), (B, K), (B, m, 2))]
    for box in ((-np.ones(m), np.ones(m)), (None, np.ones(m)), (None, None)):
        for used in ((0,), (1,), (2,), (0, 1), (1, 2), (0, 2)):
            grads = []
            for weights in ([w[i] if i in used else None for i in range(3)],
                            [w[i] if i in used else torch.zeros_like(w[i]) for i in range(3)]):
                args = [torch.tensor(v, dtype=dtype, requires_grad=True) for v in (a, G, h)]
                lo, hi = (None if v is None else torch.tensor(v, dtype=dtype, requires_grad=True) for v in box)
                r = project(*args, lo, hi)
                outs = (r.action, r.multipliers, r.box_multipliers)
                sum((o * wi).sum() for o, wi in zip(outs, weights) if wi is not None).backward()
                grads.append(b"".join(v.grad.numpy().tobytes() for v in (*args, lo, hi) if v is not None))
            assert grads[0] == grads[1], (box, used)
