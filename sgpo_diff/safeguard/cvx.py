"""The cvxpylayers backend: the kept problem as a DPP CvxpyLayer (cached per shape).

The prefix k* is decided first by LP feasibility checks (scipy's HiGHS), dropped rows become 0 . x <= 1, the
returned actions are checked for feasibility, and the multipliers come from non-negative least squares on the
stationarity condition. An instance that the conic solver or the LP cannot solve (diffcp's SolverError, a HiGHS
failure, an infeasible or non-finite answer) does not fail its batch: the batch is solved again instance by
instance, and those that still fail take the exact method's answer, with a warning that names them.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import torch

from sgpo_diff.safeguard.base import ProjectionResult, _instance_scale, _row_norms_torch
from sgpo_diff.safeguard.enumeration import _constraints, _split_multipliers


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
    """k* for each instance by binary search over prefixes (feasibility is monotone in k), and where the LP failed.

    A zero row is decided exactly, as in the exact method: it holds iff h >= 0 (an LP solver would accept a
    slightly negative h within its feasibility tolerance), so the first zero row with h < 0 caps the prefix.
    """
    B, K, _ = G.shape
    out = np.empty(B, dtype=np.int64)
    zero_bad = ~(np.abs(G).max(axis=-1, initial=0.0) > 0) & (h < 0)
    cap = np.where(zero_bad.any(axis=1), zero_bad.argmax(axis=1), K)
    failed = np.zeros(B, dtype=bool)
    for i in range(B):
        lo_i = None if low is None else low[i]
        hi_i = None if high is None else high[i]
        try:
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
        except RuntimeError:  # HiGHS could not decide: the instance takes the exact method's answer
            out[i], failed[i] = 0, True
    return out, failed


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


def _project_cvxpylayers(a, G, h, low, high, solver_args, tol) -> ProjectionResult:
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
    kstar, failed = _kept_prefix_lp(Gnp, hnp, lon, hin)

    keep = torch.from_numpy(np.arange(K)[None, :] < kstar[:, None]).to(a.device)
    G_kept = torch.where(keep[..., None], Gn, torch.zeros_like(Gn))  # dropped row: 0 . x <= 1
    h_kept = torch.where(keep, h_s, torch.ones_like(h_s))
    params = [a_s, G_kept, h_kept] + [t for t in (lo_s, hi_s) if t is not None]
    args = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 100_000}
    args.update(solver_args or {})
    layer = _layer(m, K, has_low, has_high)
    from diffcp import SolverError

    try:
        (y,) = layer(*params, solver_args=args)
    except SolverError:  # one instance fails the whole batch: solve them one by one
        rows = []
        for i in range(B):
            try:
                rows.append(layer(*(p[i : i + 1] for p in params), solver_args=args)[0])
            except SolverError:
                failed[i] = True
                rows.append(a_s[i : i + 1])  # a placeholder, replaced by the exact method's answer below
        y = torch.cat(rows)
    if has_low or has_high:
        y = torch.clamp(y, lo_s, hi_s)  # the conic solver meets the box only to its tolerance

    yn = y.detach().cpu().numpy()
    A, b = _constraints(host(G_kept), host(h_kept), lon, hin)
    viol = np.einsum("bnm,bm->bn", A, yn) - b
    failed |= ~np.isfinite(yn).all(axis=1) | (viol > 1e-6 * (1 + np.abs(b))).any(axis=1)
    yn = np.where(failed[:, None], 0.0, yn)
    lam_full = _multipliers_nnls(host(a_s), yn, A, b)
    row_scale = np.concatenate([host(safe), np.ones((B, A.shape[1] - K))], axis=1)
    lam_rows, lam_box = _split_multipliers(lam_full * s_np[:, None] / row_scale, K, m, has_low, has_high)
    as_t = lambda v: torch.as_tensor(v, dtype=a.dtype, device=a.device)  # noqa: E731
    out = ProjectionResult((y * s).to(a.dtype), as_t(lam_rows), as_t(lam_box), torch.from_numpy(kstar).to(a.device))
    if failed.any():
        out = _exact_where(failed, out, a, G, h, low, high, tol)
    return out


def _exact_where(failed: np.ndarray, res: ProjectionResult, a, G, h, low, high, tol) -> ProjectionResult:
    """``res`` with the exact method's answer for the instances ``failed`` (a warning names them)."""
    from sgpo_diff.safeguard.enumeration import _project_exact_torch

    idx = np.flatnonzero(failed)
    warnings.warn(f"cvxpylayers could not solve batch instance(s) {idx[:10].tolist()}"
                  f"{' ...' if idx.size > 10 else ''} ({idx.size} of {len(failed)}); they take the exact method's "
                  f"answer (method='exact')", RuntimeWarning, stacklevel=4)
    t = torch.from_numpy(idx).to(a.device)
    pick = lambda v: None if v is None else v[t]  # noqa: E731
    exact = _project_exact_torch(a[t], G[t], h[t], pick(low), pick(high), tol)
    return ProjectionResult(*(got.index_copy(0, t, alt.to(got.dtype)) for got, alt in zip(
        (res.action, res.multipliers, res.box_multipliers, res.num_kept),
        (exact.action, exact.multipliers, exact.box_multipliers, exact.num_kept))))
