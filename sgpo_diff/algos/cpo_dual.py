"""The CPO step's dual (Achiam et al. 2017): CasADi ``nlpsol`` (IPOPT) or the closed form, and its four cases.
The trust-region tools it is used with (conjugate gradient, Fisher-vector products, the line search) are in
``sgpo_diff.algos.trust_region``.

The step solves (the linearised eq. 11 around the current policy, x = theta - theta_k):

    maximise  g^T x   s.t.   b^T x + c <= 0,   0.5 x^T H x <= delta            (H positive definite)

with g the gradient of the reward surrogate, b the gradient of the cost surrogate, c = J_C(pi_k) - D and H the
Fisher matrix (the Hessian of the mean KL). With q = g^T H^-1 g, r = g^T H^-1 b, s = b^T H^-1 b the Lagrangian
L = g^T x - nu (b^T x + c) - lam (0.5 x^T H x - delta) is maximised by x = (H^-1 g - nu H^-1 b) / lam, and the
dual problem is

    minimise_{lam > 0, nu >= 0}   D(lam, nu) = (q - 2 nu r + nu^2 s) / (2 lam) + lam delta - nu c.

Closed form: for fixed lam the best nu is (lam c + r) / s, projected to nu >= 0. With A = q - r^2/s and
B = 2 delta - c^2/s this leaves two convex pieces of lam,
    nu > 0 (lam c + r > 0):   D_a = A / (2 lam) + B lam / 2 - r c / s,   minimised at lam_a = sqrt(A / B)
    nu = 0 (lam c + r <= 0):  D_b = q / (2 lam) + delta lam,             minimised at lam_b = sqrt(q / (2 delta))
each projected onto its interval; the smaller D wins. If c > 0 and B < 0 no x in the trust region satisfies the
linear constraint (min over the region of b^T x + c is c - sqrt(2 delta s) > 0): the recovery step
x = -sqrt(2 delta / s) H^-1 b is returned instead.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

CASES = ("recovery", "active", "inactive", "degenerate")
CASE_CODE = {name: i for i, name in enumerate(CASES)}  # the integer logged in progress.csv


@dataclass(frozen=True)
class CPOStep:
    """x = alpha H^-1 g + beta H^-1 b.  ``case``:

    - ``recovery``: no feasible x in the trust region; x = -sqrt(2 delta / s) H^-1 b (alpha = 0).
    - ``active``: the linear constraint binds (nu > 0).
    - ``inactive``: it does not (nu = 0); x is the TRPO step sqrt(2 delta / q) H^-1 g.
    - ``degenerate``: g = 0 (q ~ 0) or b = 0 (s ~ 0); see ``cpo_step``.
    ``lam``, ``nu``: the duals of the trust region and of the linear constraint (nan where they do not apply).
    """

    alpha: float
    beta: float
    case: str
    lam: float
    nu: float


def _dual_value(lam: float, nu: float, q: float, r: float, s: float, c: float, delta: float) -> float:
    return (q - 2 * nu * r + nu * nu * s) / (2 * lam) + lam * delta - nu * c


def _degenerate(q: float, r: float, s: float, c: float, delta: float, eps: float) -> CPOStep | None:
    if s <= eps:  # b = 0: the constraint reads c <= 0 whatever x is
        if c > 0 or q <= eps:
            return CPOStep(0.0, 0.0, "degenerate", math.nan, math.nan)  # nothing to improve / cannot fix c
        lam = math.sqrt(q / (2 * delta))
        return CPOStep(1 / lam, 0.0, "inactive", lam, 0.0)
    if q <= eps:  # g = 0: every feasible x is optimal; take the smallest one that satisfies b^T x + c <= 0
        beta = -max(c, 0.0) / s
        return CPOStep(0.0, beta, "degenerate", math.nan, math.nan)
    return None


def _parallel(q: float, r: float, s: float, c: float, delta: float) -> CPOStep | None:
    """b = kappa g with kappa > 0 (r^2 = q s, r > 0): the dual optimum sits at lam -> 0 and the formulas above
    cancel catastrophically. The step is x = t H^-1 g with t = min(sqrt(2 delta / q), -c / r): as far along g as
    the trust region or the halfspace allows. When the halfspace binds first the trust region is slack (lam = 0,
    nu = q / r)."""
    if r <= 0 or q * s - r * r > 1e-10 * q * s:
        return None
    t_tr, t_lin = math.sqrt(2 * delta / q), -c / r
    if t_tr <= t_lin:
        return CPOStep(t_tr, 0.0, "inactive", 1 / t_tr, 0.0)
    return CPOStep(t_lin, 0.0, "active", 0.0, q / r)


def _recovery(s: float, c: float, delta: float) -> CPOStep | None:
    if c > 0 and c * c / s - 2 * delta >= 0:
        return CPOStep(0.0, -math.sqrt(2 * delta / s), "recovery", math.nan, math.nan)
    return None


def _from_duals(lam: float, nu: float, tol: float = 1e-9) -> CPOStep:
    if nu <= tol:  # the linear constraint does not bind (an interior-point solver returns nu ~ 1e-9, not 0)
        return CPOStep(1 / lam, 0.0, "inactive", lam, 0.0)
    return CPOStep(1 / lam, -nu / lam, "active", lam, nu)


def cpo_step_closed_form(q: float, r: float, s: float, c: float, delta: float, eps: float = 1e-10) -> CPOStep:
    """The CPO step from the analytic dual (Achiam et al. 2017, appendix), signs as in the module docstring."""
    special = _degenerate(q, r, s, c, delta, eps) or _recovery(s, c, delta) or _parallel(q, r, s, c, delta)
    if special is not None:
        return special
    A, B = max(q - r * r / s, 0.0), 2 * delta - c * c / s
    lam_min = 1e-12
    # intervals of lam: Lambda_a = {lam c + r > 0} (nu > 0), Lambda_b its complement
    if c > 0:
        split = max(0.0, -r / c)
        la, lb = (split, math.inf), (0.0, split)
    elif c < 0:
        split = max(0.0, -r / c)  # = r / |c| when r > 0
        la, lb = ((0.0, split) if r > 0 else None), (split, math.inf)
    else:
        la, lb = ((0.0, math.inf), None) if r > 0 else (None, (0.0, math.inf))
    candidates = []
    if la is not None and la[1] > la[0]:
        lam_a = math.sqrt(A / B) if B > 0 else math.inf
        lam_a = min(max(lam_a, la[0], lam_min), la[1])
        if math.isfinite(lam_a):
            nu_a = max(0.0, (lam_a * c + r) / s)
            candidates.append((_dual_value(lam_a, nu_a, q, r, s, c, delta), lam_a, nu_a))
    if lb is not None and lb[1] > lb[0]:
        lam_b = min(max(math.sqrt(q / (2 * delta)), lb[0], lam_min), lb[1])
        candidates.append((_dual_value(lam_b, 0.0, q, r, s, c, delta), lam_b, 0.0))
    _, lam, nu = min(candidates)
    return _from_duals(lam, nu)


@functools.lru_cache(maxsize=1)
def _casadi_solver():
    import casadi as ca

    z, p = ca.SX.sym("z", 2), ca.SX.sym("p", 5)  # z = (lam, nu); p = (q, r, s, c, delta)
    lam, nu = z[0], z[1]
    q, r, s, c, delta = p[0], p[1], p[2], p[3], p[4]
    f = (q - 2 * nu * r + nu * nu * s) / (2 * lam) + lam * delta - nu * c
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
            "ipopt.max_iter": 500}
    return ca.nlpsol("cpo_dual", "ipopt", {"x": z, "p": p, "f": f}, opts)


def cpo_step_casadi(q: float, r: float, s: float, c: float, delta: float, eps: float = 1e-10) -> CPOStep:
    """The CPO step with the dual min_{lam > 0, nu >= 0} D(lam, nu) solved numerically by CasADi/IPOPT."""
    special = _degenerate(q, r, s, c, delta, eps) or _recovery(s, c, delta) or _parallel(q, r, s, c, delta)
    if special is not None:
        return special
    solver = _casadi_solver()
    # Normalise the scales (D(k lam, k nu; k^2 q, k^2 r, k^2 s, k c, delta) = k^2 D...): divide g and b by their
    # H^-1 norms so that IPOPT sees O(1) numbers, then map the duals back.
    kg, kb = math.sqrt(q), math.sqrt(s)
    qn, rn, sn = 1.0, r / (kg * kb), 1.0
    cn = c / kb  # b -> b / kb scales the constraint b^T x + c <= 0 to (b/kb)^T x + c/kb <= 0
    x0 = [math.sqrt(qn / (2 * delta)), 0.0]
    sol = solver(x0=x0, p=[qn, rn, sn, cn, delta], lbx=[1e-12, 0.0], ubx=[math.inf, math.inf])
    if not solver.stats()["success"]:
        raise RuntimeError(f"IPOPT did not solve the CPO dual: {solver.stats()['return_status']} "
                           f"(q={q}, r={r}, s={s}, c={c}, delta={delta}); use cpo_step(..., method='closed_form')")
    lam_n, nu_n = (float(v) for v in sol["x"].full().ravel())
    # x = (H^-1 g/kg - nu_n H^-1 b/kb) / lam_n  =  (1/(kg lam_n)) H^-1 g - (nu_n/(kb lam_n)) H^-1 b
    lam = lam_n * kg          # alpha = 1 / lam
    nu = nu_n * kg / kb       # beta = -nu / lam
    return _from_duals(lam, nu, tol=1e-7 * max(1.0, kg / kb))


def cpo_step(q: float, r: float, s: float, c: float, delta: float, method: str = "casadi") -> CPOStep:
    """Solve max g^T x s.t. b^T x + c <= 0, 0.5 x^T H x <= delta; x = alpha H^-1 g + beta H^-1 b.

    q = g^T H^-1 g, r = g^T H^-1 b, s = b^T H^-1 b. ``method``: ``casadi`` (the dual by IPOPT) or ``closed_form``.
    """
    vals = {"q": q, "r": r, "s": s, "c": c, "delta": delta}
    for name, v in vals.items():
        if not math.isfinite(float(v)):
            raise ValueError(f"cpo_step: {name} = {v} is not finite")
    if q < -1e-8 or s < -1e-8 or delta <= 0:
        raise ValueError(f"cpo_step needs q >= 0, s >= 0 (H positive definite) and delta > 0; got {vals}")
    q, s = max(float(q), 0.0), max(float(s), 0.0)
    if method == "casadi":
        return cpo_step_casadi(q, float(r), s, float(c), float(delta))
    if method == "closed_form":
        return cpo_step_closed_form(q, float(r), s, float(c), float(delta))
    raise ValueError(f"unknown cpo_step method {method!r}; choose 'casadi' or 'closed_form'")
