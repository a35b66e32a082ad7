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
  without autograd (a large batch in blocks, on ``torch.get_num_threads()`` threads); for torch inputs its a* and
  multipliers are the values (the same bits as the numpy path's), and the gradients with respect to ``a``,
  ``G``, ``h``, ``low`` and ``high`` are exact: those of the projection onto the active face, written out in a
  custom backward on the inputs' device (no autograd graph). With numpy inputs the whole path stays in numpy, and
  a batch of one instance (a rollout with one env) in plain Python.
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

The package: ``base`` (the result type, the rows of eq. 8, validation, the scaling), ``enumeration`` (the batched
exact solver), ``dual_active_set`` (the exact solver for a few instances), ``cvx`` (the cvxpylayers backend),
here :func:`project`, the one entry point, and :class:`SafeguardLayer`. The package imports nothing else of
sgpo_diff: it is a projection library that stands alone. SGPO's safeguard as a filter on a look-ahead model
(``LookaheadSafeguard``) is one of the correction steps of ``sgpo_diff.correction``, which calls :func:`project`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from sgpo_diff.safeguard.base import (
    _DTYPES,
    DEFAULT_TOL,
    MAX_ACTIVE_SETS,
    MAX_TOL,
    METHODS,
    ProjectionResult,
    _dtype_error,
    _validate,
    safeguard_rows,
)
from sgpo_diff.safeguard.cvx import _project_cvxpylayers
from sgpo_diff.safeguard.enumeration import (
    _is_single,
    _project_exact_torch,
    _project_numpy,
    _project_single,
    num_active_sets,
)

__all__ = ["DEFAULT_TOL", "MAX_ACTIVE_SETS", "MAX_TOL", "METHODS", "ProjectionResult", "SafeguardLayer",
           "num_active_sets", "project", "safeguard_rows"]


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
        tol: relative feasibility tolerance of the exact method (default 1e-9, at most MAX_TOL = 1e-3): on the unit-row problem, row k
            counts as met by x when ``G_k x - h_k <= tol (|h_k| + |a| + |x - a|)``, a zero row when h_k >= 0.
            Every decision is taken in float64 whatever the input dtype, so results do not change when a row
            is scaled by a positive factor or the whole problem by any factor.
        solver_args: extra solver arguments for ``method="cvxpylayers"``.

    Torch tensors in give torch tensors out (differentiable in a, G, h, low, high). Numpy arrays in run
    the exact method entirely in numpy (one instance in plain Python) and give numpy arrays out. Inputs are
    float32 or float64 (integers are read as float64); B = 0 and K = 0 are allowed.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if tol is not None and not (math.isfinite(tol) and 0 <= tol <= MAX_TOL):
        raise ValueError(f"tol must be a number in [0, {MAX_TOL:g}] (a relative feasibility tolerance; the default is "
                         f"{DEFAULT_TOL:g}), got {tol!r}: a larger one lets kept rows be violated")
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
    _refuse_complex(G=G, h=h, low=low, high=high)
    conv = lambda v: None if v is None else np.asarray(v, dtype=a.dtype)  # noqa: E731
    G, h, low, high = map(conv, (G, h, low, high))
    if _is_single(a, G, h, low, high):  # one instance (a rollout with one env): plain Python throughout
        res = _project_single(a, G, h, low, high, tol)
        if res is not None:
            return res
    low, high = _validate(a, G, h, low, high)
    return _project_numpy(a, G, h, low, high, tol)


def _refuse_complex(**arrays) -> None:
    """TypeError for a complex G, h, low or high (a cast to float would drop the imaginary part silently)."""
    for name, v in arrays.items():
        if v is None:
            continue
        if type(v) is np.ndarray:  # the rollout's case, without iscomplexobj's call
            complex_ = v.dtype.kind == "c"
        else:
            complex_ = v.is_complex() if isinstance(v, torch.Tensor) else np.iscomplexobj(v)
        if complex_:
            raise TypeError(f"project() takes real inputs; {name} is complex")


def _project_torch(a, G, h, low, high, method, tol, solver_args) -> ProjectionResult:
    if not a.is_floating_point() and not a.is_complex():
        a = a.to(torch.float64)
    if a.dtype not in (torch.float32, torch.float64):
        raise _dtype_error(a.dtype)
    for name, v in (("G", G), ("h", h), ("low", low), ("high", high)):
        if isinstance(v, torch.Tensor) and v.is_floating_point() and v.dtype not in (torch.float32, torch.float64):
            raise _dtype_error(f"{v.dtype} (argument {name})")
    _refuse_complex(G=G, h=h, low=low, high=high)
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
        return _project_cvxpylayers(a, G, h, low, high, solver_args, tol)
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

