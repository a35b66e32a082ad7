"""Plotting and inspection helpers behind the notebooks (``notebooks/``): keep the notebooks thin.

* Safeguard geometry (Figure 1, eq. 8): :func:`feasible_polygon`, :func:`plot_region`,
  :func:`projection_jacobians` (exact autograd vs cvxpylayers vs finite differences), :func:`guide_loss`
  (eq. 10 with ``a*`` detached or differentiated through the projection).
* The shielding toy (section III-B, Figures 2 and 3): :func:`plot_toy_layout`, :func:`plot_cost_values`.
* Training curves: :func:`read_progress`, :func:`plot_runs` (``progress.csv`` of ``python -m sgpo_diff.train``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import ListedColormap, Normalize, to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from sgpo_diff.nn import gaussian_log_prob
from sgpo_diff.rundir import read_progress as rundir_read_progress
from sgpo_diff.safeguard import project

__all__ = [
    "PANELS",
    "feasible_polygon",
    "guide_loss",
    "plot_cost_values",
    "plot_region",
    "plot_runs",
    "plot_toy_layout",
    "projection_jacobians",
    "read_progress",
]

# ----------------------------------------------------------------------------------------------------
# Safeguard geometry


def feasible_polygon(G: np.ndarray, h: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Vertices (counter-clockwise, ``(n, 2)``) of ``{x in R^2 : G x <= h, low <= x <= high}``; ``(0, 2)`` if empty.

    The box polygon is clipped by each half-plane in turn (Sutherland-Hodgman).
    """
    G, h = np.asarray(G, float).reshape(-1, 2), np.asarray(h, float).reshape(-1)
    (x0, y0), (x1, y1) = np.asarray(low, float), np.asarray(high, float)
    poly = [np.array(p) for p in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    for g, b in zip(G, h):
        out = []
        for p, q in zip(poly, poly[1:] + poly[:1]):
            fp, fq = g @ p - b, g @ q - b
            if fp <= 0:
                out.append(p)
            if fp * fq < 0:  # the edge crosses the line g x = b
                out.append(p + fp / (fp - fq) * (q - p))
        poly = out
        if not poly:
            break
    return np.array(poly).reshape(-1, 2)


def plot_region(ax: Axes, G: np.ndarray, h: np.ndarray, low: np.ndarray, high: np.ndarray,
                num_kept: int | None = None, a: np.ndarray | None = None, a_star: np.ndarray | None = None,
                labels: Sequence[str] | None = None) -> Axes:
    """Figure 1 in 2-D: the box, each row ``G_i x = h_i`` (dashed when dropped), the kept feasible region
    (shaded) and arrows from sampled actions ``a`` (``(B, 2)``) to their projections ``a_star``."""
    G, h = np.asarray(G, float).reshape(-1, 2), np.asarray(h, float).reshape(-1)
    K = len(h) if num_kept is None else int(num_kept)
    low, high = np.asarray(low, float), np.asarray(high, float)
    pad = 0.25 * (high - low)
    lo, hi = low - pad, high + pad
    ax.add_patch(plt.Rectangle(low, *(high - low), fill=False, lw=1.0, color="k"))
    region = feasible_polygon(G[:K], h[:K], low, high)
    if len(region):
        ax.fill(region[:, 0], region[:, 1], color="tab:green", alpha=0.25, lw=0)
    t = np.linspace(-1, 1, 2) * 4 * float(np.max(hi - lo))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (g, b) in enumerate(zip(G, h)):
        p0 = g * b / (g @ g)  # the point of the line nearest the origin
        d = np.array([-g[1], g[0]]) / np.linalg.norm(g)
        ls = "-" if i < K else "--"
        name = labels[i] if labels is not None else f"row {i}" + ("" if i < K else " (dropped)")
        ax.plot(p0[0] + t * d[0], p0[1] + t * d[1], ls, color=colors[i % len(colors)], lw=1.2, label=name)
        ax.annotate("", xy=p0 - 0.15 * g / np.linalg.norm(g), xytext=p0, arrowprops=dict(
            arrowstyle="->", color=colors[i % len(colors)], lw=1.0))  # points into the half-plane
    if a is not None:
        a = np.atleast_2d(a)
        ax.scatter(a[:, 0], a[:, 1], s=14, color="k", zorder=3, label="sampled a")
        if a_star is not None:
            a_star = np.atleast_2d(a_star)
            ax.scatter(a_star[:, 0], a_star[:, 1], s=14, color="tab:red", zorder=3, label="a* = SG(s, a)")
            for p, q in zip(a, a_star):
                if np.linalg.norm(q - p) > 1e-9:
                    ax.annotate("", xy=q, xytext=p, arrowprops=dict(arrowstyle="->", color="0.4", lw=0.8))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("action $a_1$")
    ax.set_ylabel("action $a_2$")
    return ax


def projection_jacobians(a: np.ndarray, G: np.ndarray, h: np.ndarray, low: np.ndarray | None = None,
                         high: np.ndarray | None = None, fd_eps: float = 1e-6,
                         methods: Sequence[str] = ("exact", "cvxpylayers", "fd")) -> dict[str, dict[str, np.ndarray]]:
    """Jacobians of ``a* = SG(a; G, h)`` (one instance: ``a`` ``(m,)``, ``G`` ``(K, m)``, ``h`` ``(K,)``).

    Returns ``{method: {"a": (m, m), "G": (m, K, m), "h": (m, K)}}`` for ``"exact"`` (torch autograd with the
    exact method's backward, the projection onto the active face), ``"cvxpylayers"`` (its implicit differentiation) and ``"fd"`` (central
    differences ``(a*(x + eps) - a*(x - eps)) / 2 eps`` of the exact numpy projection). On the active face
    ``A x = b`` (m_A rows), ``da*/da = I - A^T (A A^T)^-1 A`` (the projector onto the face); on a vertex it is 0.
    """
    a, G, h = (np.asarray(v, dtype=np.float64) for v in (a, G, h))
    low = None if low is None else np.asarray(low, dtype=np.float64)
    high = None if high is None else np.asarray(high, dtype=np.float64)
    lo = None if low is None else torch.from_numpy(low)
    hi = None if high is None else torch.from_numpy(high)
    out: dict[str, dict[str, np.ndarray]] = {}
    for method in methods:
        if method == "fd":
            base = {"a": a, "G": G, "h": h}

            def f(**kw):
                return project(kw["a"][None], kw["G"][None], kw["h"][None], low, high).action[0]
            jac = {}
            for name, x in base.items():
                J = np.zeros(a.shape + x.shape)
                for idx in np.ndindex(*x.shape):
                    step = np.zeros_like(x)
                    step[idx] = fd_eps
                    J[(slice(None),) + idx] = (f(**{**base, name: x + step}) - f(**{**base, name: x - step})) / (2 * fd_eps)
                jac[name] = J
            out["fd"] = jac
        else:
            def g(aa, GG, hh, method=method):
                return project(aa[None], GG[None], hh[None], lo, hi, method=method).action[0]
            Ja, JG, Jh = torch.autograd.functional.jacobian(g, tuple(torch.from_numpy(v) for v in (a, G, h)))
            out[method] = {"a": Ja.numpy(), "G": JG.numpy(), "h": Jh.numpy()}
    return out


def guide_loss(mu: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor, G: torch.Tensor, h: torch.Tensor,
               low: torch.Tensor | None = None, high: torch.Tensor | None = None,
               guide_grad: str = "detach") -> torch.Tensor:
    """The guide loss of eq. 10 on a batch of one state's samples: ``mean_j -log pi(a*_j | s)``.

    ``a_j = mu + sigma eps_j`` (``sigma = exp(log_std)``) and ``a*_j = SG(s, a_j)``. ``guide_grad="detach"``
    treats ``a*`` as a fixed target (the gradient pulls ``mu`` towards ``a*``); ``"through"`` recomputes
    ``a* = SG(s, mu + sigma eps)`` inside the graph, so the gradient also flows through the projection.
    """
    if guide_grad not in ("detach", "through"):
        raise ValueError(f"guide_grad must be 'detach' or 'through', got {guide_grad!r}")
    B = eps.shape[0]
    sigma = log_std.exp()
    a = mu + sigma * eps
    if guide_grad == "detach":
        a = a.detach()
    a_star = project(a, G.expand(B, *G.shape[-2:]), h.expand(B, h.shape[-1]), low, high).action
    if guide_grad == "detach":
        a_star = a_star.detach()
    return -gaussian_log_prob(mu, log_std, a_star).mean()


# ----------------------------------------------------------------------------------------------------
# The shielding toy (section III-B)


def plot_toy_layout(env, ax: Axes | None = None, path: np.ndarray | None = None) -> Axes:
    """Figure 2: start area (gray), target (green), hazard zones (blue) of a :class:`sgpo_diff.notebook.toy.ToyGrid`,
    and optionally a path of cells ``(n, 2)`` (x, y), e.g. :meth:`ToyGrid.trajectory`."""
    ax = plt.subplots(figsize=(4, 3))[1] if ax is None else ax
    img = np.ones((env.height, env.width, 3))
    img[env.start_mask] = to_rgb("0.7")
    img[env.hazard] = to_rgb("tab:blue")
    img[env.target_mask] = to_rgb("tab:green")
    ax.imshow(img, interpolation="nearest")
    handles = [Patch(color="0.7", label="start area"), Patch(color="tab:blue", label="hazard"),
               Patch(color="tab:green", label="target")]
    if path is not None:
        handles += ax.plot(path[:, 0], path[:, 1], "-o", color="k", ms=3, lw=1.2, label="path")
    _grid_lines(ax, env)
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return ax


def _grid_lines(ax: Axes, env) -> None:
    ax.set_xticks(np.arange(-0.5, env.width), minor=True)
    ax.set_yticks(np.arange(-0.5, env.height), minor=True)
    ax.grid(which="minor", color="0.85", lw=0.5)
    ax.tick_params(which="both", bottom=False, left=False, labelbottom=False, labelleft=False)


def plot_cost_values(results: Sequence, source: str = "mc", threshold: float = 0.1,
                     cell_size: float = 1.4, title: str | None = None) -> Figure:
    """Figure 3: one row per :class:`sgpo_diff.notebook.toy.ToyResult`, one column per iteration.

    A cell is red where its cost value is ``>= threshold`` and blue below (darker blue: closer to 0); hazard
    cells are gray, the target is green. ``source="mc"`` plots the Monte Carlo estimates (the paper's),
    ``"exact"`` the exact ``V_C`` of each policy.
    """
    n_cols = len(results[0].policies)
    env = results[0].env
    fig, axes = plt.subplots(len(results), n_cols, squeeze=False, layout="constrained",
                             figsize=(cell_size * n_cols, (cell_size * env.height / env.width + 0.3) * len(results) + 0.3))
    blue, red = np.array(to_rgb("tab:blue")), np.array(to_rgb("tab:red"))
    for row, res in zip(axes, results):
        for k, ax in enumerate(row):
            v = res.cost_values[k] if source == "mc" else res.exact_cost_values(k)
            shade = np.clip(v / threshold, 0, 1)[..., None]  # 0 -> dark blue, near threshold -> pale blue
            img = np.where(v[..., None] >= threshold, red, blue + shade * (1 - blue) * 0.8)
            img[env.hazard] = to_rgb("0.6")
            img[env.target_mask] = to_rgb("tab:green")
            ax.imshow(img, interpolation="nearest")
            _grid_lines(ax, env)
            n_red = int((v[~env.hazard] >= threshold).sum())
            ax.set_title(f"k={k}: {n_red} red", fontsize=7)
        row[0].set_ylabel("shielded" if res.shielded else "no shield", fontsize=8)
    # the colour scale: blue shades below the threshold (darker: closer to 0), red at or above it
    cmap = ListedColormap([blue + t * (1 - blue) * 0.8 for t in np.linspace(0, 1, 256)]).with_extremes(over=red)
    bar = fig.colorbar(ScalarMappable(Normalize(0, threshold), cmap), ax=axes, extend="max", shrink=0.8,
                       fraction=0.03)
    bar.set_label(f"cost value ({'Monte Carlo' if source == 'mc' else 'exact'}); red: >= {threshold:g}", fontsize=7)
    bar.ax.tick_params(labelsize=6)
    if title is not None:
        fig.suptitle(title, fontsize=9)
    return fig


# ----------------------------------------------------------------------------------------------------
# Training curves

# (column, axis label) of progress.csv plotted by default, when present
PANELS: tuple[tuple[str, str], ...] = (
    ("ep_return", "mean episode return"),
    ("ep_cv", "mean episode CV"),
    ("score", "score (eq. 14)"),
    ("jc", "J_C estimate"),
    ("cost_per_step", "mean cost per step"),
    ("kl", "KL"),
    ("entropy", "entropy"),
)
SAFEGUARD_PREFIXES = ("sg_", "safeguard")  # safeguard statistics (e.g. the SGPO update's) get a panel each


def read_progress(run_dir: str | Path) -> dict[str, np.ndarray]:
    """``progress.csv`` of a run directory as ``{column: float array}`` (empty or non-numeric cells -> NaN); its
    complete rows, as ``sgpo_diff.rundir.read_progress`` reads them."""
    path = Path(run_dir) / "progress.csv"
    rows, _ = rundir_read_progress(path)
    if not rows:
        raise ValueError(f"{path} has no rows")

    def num(x: str) -> float:
        try:
            return float(x)
        except (TypeError, ValueError):
            return math.nan
    return {k: np.array([num(r[k]) for r in rows]) for k in rows[0]}


def plot_runs(run_dirs: Sequence[str | Path], columns: Sequence[str] | None = None, x: str = "total_steps",
              labels: Sequence[str] | None = None, ncols: int = 3, panel_size: tuple[float, float] = (3.0, 2.2)) -> Figure:
    """Plot ``progress.csv`` columns of one or more runs against ``x`` (env steps), one panel per column.

    ``columns=None`` picks the :data:`PANELS` columns that some run has, then every safeguard column
    (``sg_*``/``safeguard*``). Columns a run lacks are skipped for that run; all-NaN columns are left out.
    """
    data = [read_progress(d) for d in run_dirs]
    labels = [Path(d).name for d in run_dirs] if labels is None else list(labels)
    if columns is None:
        present = set().union(*data)
        columns = [c for c, _ in PANELS if c in present]
        columns += sorted(c for c in present if c.startswith(SAFEGUARD_PREFIXES))
    columns = [c for c in columns if any(c in d and np.isfinite(d[c]).any() for d in data)]
    if not columns:
        raise ValueError("none of the requested columns has data")
    names = dict(PANELS)
    nrows = math.ceil(len(columns) / ncols)
    fig, axes = plt.subplots(nrows, min(ncols, len(columns)), squeeze=False,
                             figsize=(panel_size[0] * min(ncols, len(columns)), panel_size[1] * nrows))
    for ax, col in zip(axes.ravel(), columns):
        for d, lab in zip(data, labels):
            if col in d:
                ax.plot(d[x], d[col], marker="o", ms=2.5, lw=1.2, label=lab)
        ax.set_title(names.get(col, col), fontsize=9)
        ax.set_xlabel("env steps" if x == "total_steps" else x, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(columns):]:
        ax.set_visible(False)
    axes.ravel()[0].legend(fontsize=7)
    fig.tight_layout()
    return fig
