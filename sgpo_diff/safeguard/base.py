"""Shared pieces of the safeguard: the result type, the rows of eq. 8, input validation and the scaling to unit rows.

Every decision of every method is taken on the same scaled problem, in float64: unit rows (the projection is
invariant to scaling a row by a positive factor) and every number divided by a power of two near the instance's
largest |a|, |h_k| or bound (exact, and equivariant under scaling the whole problem).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

METHODS = ("exact", "cvxpylayers")


MAX_ACTIVE_SETS = 5000  # beyond this the enumeration is too slow; use method="cvxpylayers"


_CHUNK_ELEMENTS = 1 << 18  # candidates x constraints x batch elements per vectorised chunk


_SMALL_BATCH = 8  # numpy batches with at most this many hard instances use the dual active-set method


_DUAL_PENALTY = 1e30  # added to a candidate's distance when its multipliers are negative (a tie-break)


MAX_EXPONENT = 1023  # 2**1023 is the largest finite power of two: the instance scale is at most that


# Unit normals closer than this sine (about 1e-6 rad, the pivot 1e-12 of the normal equations) are solved by the
# orthogonalising path (dual_active_set._orthogonalise); closer than DEPENDENT_SINE they count as linearly dependent
# (a few hundred roundings of a unit vector).
NEAR_DEPENDENT_SINE = 1e-6
DEPENDENT_SINE = 1e-13


@dataclass
class ProjectionResult:
    """Output of :func:`project`. Arrays are torch tensors for torch input, numpy arrays for numpy input."""

    action: Any  # (B, m) corrected actions a*
    multipliers: Any  # (B, K) KKT multipliers of the look-ahead rows (0 for dropped rows)
    box_multipliers: Any  # (B, m, 2) multipliers of the low [..., 0] and high [..., 1] bounds
    num_kept: Any  # (B,) length of the kept prefix of rows, 0..K


def safeguard_rows(g: torch.Tensor, b: torch.Tensor, c_step: torch.Tensor, d_step: float):
    """Rows of eq. 8, ``g_i(s)^T a* + b_i(s) + c_step(s) <= d_step``, as ``G a* <= h``.

    ``g``: (B, K, m) look-ahead gradients, ``b``: (B, K) offsets, ``c_step``: (B,). Returns ``(G, h)``.
    """
    return g, d_step - c_step[..., None] - b


def _shape_error(name: str, got: tuple, expected: str) -> ValueError:
    return ValueError(f"{name} has shape {tuple(got)}; expected {expected}")


def _sum(x: np.ndarray) -> float:
    """The sum of x's entries, inf or NaN where one is not finite (and where finite numbers overflow the sum: the
    callers then check properly), without numpy's warnings; small arrays (a rollout step) in plain Python."""
    if x.size <= 256:
        return sum(x.ravel().tolist())
    with np.errstate(over="ignore", invalid="ignore"):
        return float(x.sum())


def _check_finite(name: str, x: np.ndarray, dims: str, sizes: tuple) -> None:
    """Raise naming ``name``, the first offending batch index and the expected shape ``dims = sizes``."""
    if math.isfinite(_sum(x)):  # NaN or Inf anywhere makes the sum non-finite (overflow: check properly)
        return
    finite = np.isfinite(x)
    if not finite.all():
        bad = int(np.flatnonzero(~finite.reshape(x.shape[0], -1).all(axis=1))[0]) if x.ndim > 1 else 0
        raise ValueError(f"{name} contains NaN or Inf at batch index {bad} ({name} must be finite, shape {dims} = {sizes})")


def _validate(a: np.ndarray, G: np.ndarray, h: np.ndarray, low, high) -> tuple:
    """Check shapes and values; return low/high as given, (m,) or (B, m) (or None)."""
    if a.ndim != 2:
        raise _shape_error("a", a.shape, "(B, m): a batch of B actions of dimension m")
    B, m = a.shape
    if m == 0:
        raise _shape_error("a", a.shape, "(B, m) with m >= 1")
    if G.ndim != 3 or G.shape[0] != B or G.shape[2] != m:
        raise _shape_error("G", G.shape, f"(B, K, m) = ({B}, K, {m}) to match a of shape {a.shape}")
    K = G.shape[1]
    if h.shape != (B, K):
        raise _shape_error("h", h.shape, f"(B, K) = ({B}, {K}) to match G of shape {G.shape}")
    if not math.isfinite(_sum(a) + _sum(G) + _sum(h)):  # one test for the common all-finite case
        _check_finite("a", a, "(B, m)", (B, m))
        _check_finite("G", G, "(B, K, m)", (B, K, m))
        _check_finite("h", h, "(B, K)", (B, K))
    bounds = []
    for name, v in (("low", low), ("high", high)):
        if v is None:
            bounds.append(None)
            continue
        if v.shape != (m,) and v.shape != (B, m):
            raise _shape_error(name, v.shape, f"(m,) = ({m},) or (B, m) = ({B}, {m})")
        _check_finite(name, v, "(m,) or (B, m)", v.shape)
        bounds.append(v)
    low, high = bounds
    if low is not None and high is not None and (low > high).any():
        low, high = np.broadcast_to(low, (B, m)), np.broadcast_to(high, (B, m))
        i, j = (int(t[0]) for t in np.nonzero(low > high))
        raise ValueError(
            f"low > high at batch index {i}, coordinate {j} (low={low[i, j]!r}, high={high[i, j]!r}); "
            "the action box must satisfy low <= high"
        )
    return low, high


DEFAULT_TOL = 1e-9  # relative feasibility tolerance; every decision is taken in float64 (see _tolerance_doc)
MAX_TOL = 1e-3  # a larger relative tolerance would let kept rows be violated by a visible amount


def _max_last(x: np.ndarray, initial: float = 0.0) -> np.ndarray:
    """``x.max(axis=-1, initial=initial)`` as elementwise maxima over the last axis's entries: the same numbers (a
    maximum does not depend on the order) without numpy's reduction over a short last axis, which costs about five
    times as much on a rollout's or a minibatch's arrays."""
    out = np.full(x.shape[:-1], initial, dtype=x.dtype)
    for j in range(x.shape[-1]):
        out = np.maximum(out, x[..., j])
    return out


def _sum_last(x: np.ndarray) -> np.ndarray:
    """``x.sum(axis=-1)`` as elementwise additions over the last axis's entries in numpy's order for fewer than 8 of
    them (one after the other, from 0.0), the same numbers faster (see :func:`_max_last`); from 8 on, numpy's
    pairwise sum itself."""
    m = x.shape[-1]
    if not 1 <= m < 8:
        return x.sum(axis=-1)
    out = 0.0 + x[..., 0]
    for j in range(1, m):
        out = out + x[..., j]
    return out


def _unit_rows(G: np.ndarray, h: np.ndarray):
    """Rows scaled to unit norm (zero rows stay zero): ``(G_k / |G_k|, h_k / |G_k|, |G_k|)``, overflow-safe.

    The projection and the prefix rule are invariant to scaling a row by a positive factor, so the solvers
    only ever see unit rows. At the ends of the float64 range: a row whose norm overflows is scaled through its
    largest entry; a row whose |h_k| / |G_k| overflows (a tiny G_k against a finite h_k) is met by every action the
    solvers can represent when h_k > 0 and by none when h_k < 0, so it becomes the zero row with h = sign(h_k).
    """
    big = _max_last(np.abs(G))
    safe_big = np.where(big > 0, big, 1.0)
    Gs = G / safe_big[..., None]
    sq = Gs[..., 0] * Gs[..., 0]  # the sum of squares in index order, as the plain-Python copy adds them
    for j in range(1, G.shape[-1]):
        sq = sq + Gs[..., j] * Gs[..., j]
    r = np.sqrt(sq)
    with np.errstate(over="ignore"):  # a norm beyond float64 is handled below
        norms = r * safe_big
    safe = np.where(norms > 0, norms, 1.0)
    with np.errstate(over="ignore", invalid="ignore"):  # the ends of the float64 range, handled below
        Gn, hn = G / safe[..., None], h / safe
    if not (np.isfinite(norms).all() and np.isfinite(hn).all()):  # the ends of the float64 range (rare)
        huge = ~np.isfinite(norms)  # |G_k| > max float: through the largest entry, r in [1, sqrt(m)]
        r_safe = np.where(huge, r, 1.0)
        Gn = np.where(huge[..., None], Gs / r_safe[..., None], Gn)
        with np.errstate(over="ignore"):
            hn = np.where(huge, (h / safe_big) / r_safe, hn)
        beyond = ~np.isfinite(hn)
        Gn = np.where(beyond[..., None], 0.0, Gn)
        hn = np.where(beyond, np.sign(h), hn)
    return Gn, hn, norms


def _slack(b: np.ndarray, size: np.ndarray, nonzero: np.ndarray, tol: float,
           out: np.ndarray | None = None) -> np.ndarray:
    """The feasibility test of every method (its one definition; ``dual_active_set._Slack`` is the plain-Python
    copy, tested bit-equal): on the scaled unit-row problem, constraint k counts as violated by a candidate x when
    its residual ``A_k x - b_k`` exceeds ``tol (|b_k| + |a| + |x - a|)`` (``size = |a| + |x - a|``), the size of the
    terms the residual is computed from; a zero row (``nonzero`` False) exactly when its residual -b_k > 0.
    ``out``: an array of the broadcast shape to write the slack into."""
    slack = np.add(np.abs(b), size, out=out)
    slack *= tol
    if not nonzero.all():
        slack *= nonzero  # (multiplying by True changes nothing)
    return slack


def _row_norms_torch(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_unit_rows`' row norms in torch (overflow-safe, differentiable): ``(norms, norms with 0 -> 1)``."""
    big = A.detach().abs().amax(dim=-1, keepdim=True).clamp_min(torch.finfo(A.dtype).tiny)
    norms = torch.linalg.vector_norm(A / big, dim=-1) * big[..., 0]
    return norms, torch.where(norms > 0, norms, torch.ones_like(norms))


def _instance_scale(a, hn, norms, low, high) -> np.ndarray:
    """A power of two per instance near max(|a|, |h_k| of the non-zero rows, |box|); 1 where all are zero.

    Dividing by it is exact, keeps every number of the scaled problem below 1 in magnitude (below 2 when the
    instance's largest number is beyond 2**1023; no overflow in the squared terms at any scale) and makes the
    solver's arithmetic the same at every scale. ``dual_active_set._scaled_instance`` is the plain-Python copy.
    """
    v = _max_last(np.abs(a))
    v = np.maximum(v, _max_last(np.where(norms > 0, np.abs(hn), 0.0)))
    for bound in (low, high):
        if bound is not None:
            v = np.maximum(v, _max_last(np.abs(bound)))
    # 2**e > v >= 2**(e - 1); e is capped at 1023, the largest finite power of two (v < 2**1024)
    return np.where(v > 0, np.ldexp(1.0, np.minimum(np.frexp(v)[1], MAX_EXPONENT)), 1.0)


_DTYPES = (np.float32, np.float64)


def _dtype_error(dtype) -> TypeError:
    return TypeError(f"project() supports float32 and float64 inputs, got {dtype}; cast the inputs first "
                     "(numpy: .astype(np.float32), torch: .float())")
