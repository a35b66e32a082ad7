"""cpo_step against the primal problem solved directly by cvxpy, CasADi vs closed form, FVP, CG, CPO update KL."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cvxpy as cp
import numpy as np
import pytest
import torch

from sgpo_diff.algos.cpo import CPO
from sgpo_diff.algos.cpo_dual import cpo_step
from sgpo_diff.algos.trust_region import (
    conjugate_gradient,
    fisher_vector_product,
    flat_params,
    set_flat_params,
)
from sgpo_diff.buffer import Batch
from sgpo_diff.nn import GaussianPolicy, gaussian_kl


def random_instance(seed: int):
    """H PD, g, b with a random correlation, delta in [1e-3, 0.1], c = kappa sqrt(2 delta s), kappa in [-2.5, 2.5]."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 7))
    A = rng.normal(size=(n, n))
    H = A @ A.T + 0.1 * np.eye(n)
    g = rng.normal(size=n)
    rho = rng.uniform(-1, 1)
    b = rho * g + math.sqrt(1 - rho**2) * rng.normal(size=n)
    delta = float(10 ** rng.uniform(-3, -1))
    Hinv = np.linalg.inv(H)
    q, r, s = g @ Hinv @ g, g @ Hinv @ b, b @ Hinv @ b
    c = float(rng.uniform(-2.5, 2.5) * math.sqrt(2 * delta * s))
    return H, g, b, c, delta, Hinv, (float(q), float(r), float(s))


def solve_primal(H, g, b, c, delta):
    """max g^T x s.t. b^T x + c <= 0, 0.5 x^T H x <= delta, solved by cvxpy in the whitened variable y = L^T x
    (H = L L^T), where the trust region is the ball |y| <= sqrt(2 delta): the same problem, well conditioned."""
    L = np.linalg.cholesky(H)
    Linv_T = np.linalg.inv(L).T  # x = L^-T y
    y = cp.Variable(len(g))
    prob = cp.Problem(cp.Maximize((Linv_T.T @ g) @ y),
                      [(Linv_T.T @ b) @ y + c <= 0, cp.norm(y) <= math.sqrt(2 * delta)])
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return prob.status, (None if y.value is None else Linv_T @ np.asarray(y.value))


@pytest.mark.parametrize("method", ["casadi", "closed_form"])
def test_cpo_step_matches_cvxpy_primal_in_every_case(method):
    seen = set()
    for seed in range(120):
        H, g, b, c, delta, Hinv, (q, r, s) = random_instance(seed)
        step = cpo_step(q, r, s, c, delta, method=method)
        x = step.alpha * Hinv @ g + step.beta * Hinv @ b
        status, x_ref = solve_primal(H, g, b, c, delta)
        seen.add(step.case)
        if step.case == "recovery":
            assert status == cp.INFEASIBLE, (seed, status)
            assert step.alpha == 0.0
            # the recovery step minimises the violation b^T x over the trust region, on its boundary
            L = np.linalg.cholesky(H)
            y = cp.Variable(len(g))
            cp.Problem(cp.Minimize(b @ np.linalg.solve(L.T, np.eye(len(g))) @ y),
                       [cp.norm(y) <= math.sqrt(2 * delta)]).solve(solver=cp.CLARABEL)
            np.testing.assert_allclose(x, np.linalg.solve(L.T, y.value), atol=1e-5 * (1 + np.abs(x).max()))
            continue
        assert status == cp.OPTIMAL, (seed, status, step)
        scale = 1 + np.abs(x_ref).max()
        np.testing.assert_allclose(x, x_ref, atol=2e-5 * scale, err_msg=f"seed {seed}: {step}")
        assert b @ x + c <= 1e-7 * scale                       # linear constraint
        assert 0.5 * x @ H @ x <= delta * (1 + 1e-7)           # trust region
        assert g @ x >= g @ x_ref - 1e-6 * scale              # optimal
        if step.case == "active":
            assert abs(b @ x + c) < 1e-6 * scale and step.nu > 0
        else:
            assert step.nu == 0.0
            np.testing.assert_allclose(x, math.sqrt(2 * delta / q) * Hinv @ g, atol=1e-7 * scale)
    assert {"recovery", "active", "inactive"} <= seen, seen


def test_casadi_dual_equals_closed_form():
    for seed in range(200, 260):
        *_, c, delta, _, (q, r, s) = random_instance(seed)
        a = cpo_step(q, r, s, c, delta, method="casadi")
        f = cpo_step(q, r, s, c, delta, method="closed_form")
        assert a.case == f.case, (seed, a, f)
        np.testing.assert_allclose([a.alpha, a.beta], [f.alpha, f.beta], rtol=1e-5, atol=1e-7 * (1 + abs(f.beta)))
        if a.case != "recovery":
            np.testing.assert_allclose([a.lam, a.nu], [f.lam, f.nu], rtol=1e-5, atol=1e-7)


def test_cpo_step_hand_cases_and_signs():
    # H = I, g = e1, b = e1: maximise x1 s.t. x1 + c <= 0, |x|^2 <= 2 delta
    delta = 0.5  # radius 1
    inactive = cpo_step(1.0, 1.0, 1.0, -2.0, delta)          # x1 <= 2 never binds inside the unit ball
    assert inactive.case == "inactive" and inactive.alpha == pytest.approx(1.0) and inactive.beta == 0.0
    active = cpo_step(1.0, 1.0, 1.0, -0.5, delta)            # x1 <= 0.5 binds: x = 0.5 e1
    assert active.case == "active"
    assert active.alpha + active.beta == pytest.approx(0.5, abs=1e-6)
    infeasible_start = cpo_step(1.0, 1.0, 1.0, 0.5, delta)   # x1 <= -0.5: still the boundary of the halfspace
    assert infeasible_start.case == "active"
    assert infeasible_start.alpha + infeasible_start.beta == pytest.approx(-0.5, abs=1e-6)
    rec = cpo_step(1.0, 1.0, 1.0, 1.5, delta)                # x1 <= -1.5: outside the unit ball -> recovery
    assert rec.case == "recovery" and rec.alpha == 0.0 and rec.beta == pytest.approx(-1.0)
    # degenerate: g = 0 and feasible -> no step; b = 0 and feasible -> TRPO step; b = 0 and infeasible -> no step
    assert cpo_step(0.0, 0.0, 1.0, -1.0, delta).beta == 0.0
    assert cpo_step(1.0, 0.0, 0.0, -1.0, delta).alpha == pytest.approx(1.0)
    z = cpo_step(1.0, 0.0, 0.0, 1.0, delta)
    assert (z.alpha, z.beta, z.case) == (0.0, 0.0, "degenerate")


def test_cpo_step_rejects_bad_input():
    with pytest.raises(ValueError, match="not finite"):
        cpo_step(float("nan"), 0.0, 1.0, 0.0, 0.01)
    with pytest.raises(ValueError, match="q >= 0"):
        cpo_step(-1.0, 0.0, 1.0, 0.0, 0.01)
    with pytest.raises(ValueError, match="method"):
        cpo_step(1.0, 0.0, 1.0, 0.0, 0.01, method="newton")


def _tiny_policy_and_data(seed=0, n=64):
    torch.manual_seed(seed)
    pol = GaussianPolicy(3, 2, hidden=(5,))
    obs = torch.randn(n, 3)
    with torch.no_grad():
        act = pol.sample(obs, torch.Generator().manual_seed(seed))
        logp = pol.log_prob(obs, act)
        mu_old, ls_old = pol(obs)
    return pol, obs, act, logp, mu_old, ls_old


def test_fisher_vector_product_equals_explicit_kl_hessian():
    pol, obs, _, _, mu_old, ls_old = _tiny_policy_and_data()
    theta0 = flat_params(pol)
    names = [(n_, p.shape) for n_, p in pol.named_parameters()]

    def kl_of(theta):
        params, i = {}, 0
        for name, shape in names:
            k = int(np.prod(shape))
            params[name] = theta[i : i + k].view(shape)
            i += k
        mu, ls = torch.func.functional_call(pol, params, (obs,))
        return gaussian_kl(mu_old, ls_old, mu, ls).mean()

    Hess = torch.autograd.functional.hessian(kl_of, theta0)
    damping = 0.05
    fvp = fisher_vector_product(lambda: gaussian_kl(mu_old, ls_old, *pol(obs)).mean(), pol, damping)
    for k in range(3):
        v = torch.randn(theta0.numel(), generator=torch.Generator().manual_seed(k))
        torch.testing.assert_close(fvp(v), Hess @ v + damping * v, rtol=1e-4, atol=1e-6)


def test_conjugate_gradient_solves_spd_system():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(12, 12))
    M = torch.tensor(A @ A.T + np.eye(12))
    b = torch.tensor(rng.normal(size=12))
    x = conjugate_gradient(lambda v: M @ v, b, iters=50, tol=1e-20)
    torch.testing.assert_close(M @ x, b, rtol=1e-7, atol=1e-7)


def test_cpo_update_keeps_kl_in_trust_region_and_moves():
    for c_sign in (-1.0, +1.0):
        pol, obs, act, logp, mu_old, ls_old = _tiny_policy_and_data(seed=1, n=256)
        gen = torch.Generator().manual_seed(0)
        adv = torch.randn(256, generator=gen)
        cadv = torch.randn(256, generator=gen)
        batch = Batch(obs=obs, act=act, act_exec=act, logp=logp, adv=(adv - adv.mean()) / adv.std(),
                      cost_adv=cadv - cadv.mean(), ret=adv, cost_ret=cadv, c_step=torch.zeros(256),
                      jc=2.5 + 0.05 * c_sign, cost_limit=2.5,
                      gamma=0.99)
        cfg = SimpleNamespace(delta=0.01, damping=0.1, cg_iters=10, backtrack_coef=0.8, max_backtracks=15,
                              cpo_dual="casadi")
        theta0 = flat_params(pol).clone()
        stats = CPO(pol, cfg, gen).update(batch)
        assert stats["backtracks"] >= 0, stats
        assert not torch.equal(flat_params(pol), theta0)
        with torch.no_grad():
            kl = float(gaussian_kl(mu_old, ls_old, *pol(obs)).mean())
            ratio = (pol.log_prob(obs, act) - logp).exp()
            cost_change = float((ratio * batch.cost_adv).mean()) / (1 - 0.99)
        assert 0 < kl <= cfg.delta and kl == pytest.approx(stats["kl"])
        assert cost_change <= max(-(batch.jc - batch.cost_limit), 0.0) + 1e-9
        set_flat_params(pol, theta0)


def test_parallel_g_and_b_objective_matches_cvxpy():
    # b = kappa g: the optimum may be a face of the halfspace; compare objective values and feasibility
    for seed, kappa, c_frac in [(0, 2.0, -0.5), (1, 0.5, 0.3), (2, 3.0, -2.0), (3, -1.5, 0.5)]:
        H, g, _, _, delta, Hinv, _ = random_instance(seed)
        b = kappa * g
        q, r, s = g @ Hinv @ g, g @ Hinv @ b, b @ Hinv @ b
        c = c_frac * math.sqrt(2 * delta * s)
        for method in ("casadi", "closed_form"):
            step = cpo_step(q, r, s, c, delta, method=method)
            x = step.alpha * Hinv @ g + step.beta * Hinv @ b
            status, x_ref = solve_primal(H, g, b, c, delta)
            assert status == cp.OPTIMAL
            assert g @ x == pytest.approx(g @ x_ref, abs=1e-6)
            assert b @ x + c <= 1e-9 and 0.5 * x @ H @ x <= delta * (1 + 1e-7)
