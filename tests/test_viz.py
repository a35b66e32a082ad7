"""sgpo_diff/notebook/viz.py: feasible polygons, projection Jacobians, the guide loss, toy and training-curve plots."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402

from sgpo_diff.notebook.toy import ToyGrid, run_toy  # noqa: E402
from sgpo_diff.notebook.viz import (  # noqa: E402
    feasible_polygon,
    guide_loss,
    plot_cost_values,
    plot_region,
    plot_runs,
    plot_toy_layout,
    projection_jacobians,
    read_progress,
)
from sgpo_diff.safeguard import project  # noqa: E402

LOW, HIGH = -np.ones(2), np.ones(2)
G = np.array([[1.0, 0.3], [0.2, 1.0], [-1.0, -1.0]])
H = np.array([0.5, 0.4, 1.2])


def _area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1))


def test_feasible_polygon_matches_sampling():
    poly = feasible_polygon(G, H, LOW, HIGH)
    assert (poly @ G.T <= H + 1e-12).all() and (np.abs(poly) <= 1 + 1e-12).all()
    xs = np.random.default_rng(0).uniform(-1, 1, (200_000, 2))
    frac = ((xs @ G.T) <= H).all(1).mean()
    assert abs(_area(poly) - 4 * frac) < 0.02
    assert len(feasible_polygon(np.zeros((0, 2)), np.zeros(0), LOW, HIGH)) == 4
    assert feasible_polygon([[1.0, 0.0]], [-2.0], LOW, HIGH).shape == (0, 2)  # x <= -2: empty


def test_plot_region_draws_rows_and_projections():
    a = np.array([[0.9, 0.9], [0.9, -0.5], [-0.5, -0.5]])
    res = project(a, np.repeat(G[None], 3, 0), np.repeat(H[None], 3, 0), LOW, HIGH)
    fig, ax = plt.subplots()
    plot_region(ax, G, H, LOW, HIGH, num_kept=2, a=a, a_star=res.action)
    assert [line.get_linestyle() for line in ax.lines] == ["-", "-", "--"]  # row 2 dropped
    assert len(ax.patches) == 2  # the box and the kept region
    plt.close(fig)


@pytest.mark.parametrize("a, active", [((0.9, 0.1), "face"), ((0.9, 0.9), "vertex"), ((0.0, 0.0), "inside")])
def test_projection_jacobians_agree_and_mean_what_they_say(a, active):
    J = projection_jacobians(np.array(a), G, H, LOW, HIGH)
    for name in ("a", "G", "h"):
        np.testing.assert_allclose(J["exact"][name], J["fd"][name], atol=1e-6)
        np.testing.assert_allclose(J["cvxpylayers"][name], J["exact"][name], atol=1e-4)
    Ja = J["exact"]["a"]
    if active == "face":  # only row 0 active: the projector onto the line G_0 x = h_0
        n = G[0] / np.linalg.norm(G[0])
        np.testing.assert_allclose(Ja, np.eye(2) - np.outer(n, n), atol=1e-10)
        assert np.abs(J["exact"]["h"][:, 1:]).max() == 0
    elif active == "vertex":
        np.testing.assert_allclose(Ja, 0, atol=1e-10)
    else:
        np.testing.assert_allclose(Ja, np.eye(2), atol=1e-10)
        assert np.abs(J["exact"]["G"]).max() == 0 and np.abs(J["exact"]["h"]).max() == 0


def test_projection_jacobians_dropped_rows_have_no_gradient():
    G2 = np.array([[1.0, 0.0], [-1.0, 0.0]])
    h2 = np.array([0.2, -0.5])  # x <= 0.2 and x >= 0.5: the second row is dropped
    J = projection_jacobians(np.array([0.8, 0.3]), G2, h2, LOW, HIGH, methods=("exact", "fd"))
    assert np.abs(J["exact"]["h"][:, 1]).max() == 0 and np.abs(J["exact"]["G"][:, 1]).max() == 0
    np.testing.assert_allclose(J["exact"]["h"], J["fd"]["h"], atol=1e-6)


def _guide_setup():
    gen = torch.Generator().manual_seed(0)
    eps = torch.randn(64, 2, generator=gen, dtype=torch.float64)
    Gt, ht = torch.tensor(G), torch.tensor(H)
    return eps, Gt, ht, torch.tensor(LOW), torch.tensor(HIGH)


def test_guide_loss_detach_is_pull_towards_corrected_actions():
    eps, Gt, ht, lo, hi = _guide_setup()
    mu = torch.tensor([0.8, 0.8], dtype=torch.float64, requires_grad=True)
    log_std = torch.tensor([-1.0, -1.0], dtype=torch.float64, requires_grad=True)
    loss = guide_loss(mu, log_std, eps, Gt, ht, lo, hi, "detach")
    (g_mu,) = torch.autograd.grad(loss, mu)
    with torch.no_grad():
        a_star = project(mu + log_std.exp() * eps, Gt.expand(64, 3, 2), ht.expand(64, 3), lo, hi).action
        expected = -((a_star - mu) / log_std.exp() ** 2).mean(0)
    np.testing.assert_allclose(g_mu, expected, atol=1e-10)


def test_guide_loss_through_differs_and_matches_finite_differences():
    eps, Gt, ht, lo, hi = _guide_setup()
    mu = torch.tensor([0.8, 0.8], dtype=torch.float64, requires_grad=True)
    log_std = torch.tensor([-1.0, -1.0], dtype=torch.float64, requires_grad=True)
    grads = {k: torch.autograd.grad(guide_loss(mu, log_std, eps, Gt, ht, lo, hi, k), mu)[0] for k in ("detach", "through")}
    assert (grads["detach"] - grads["through"]).abs().max() > 0.1
    f = lambda m: guide_loss(m, log_std, eps, Gt, ht, lo, hi, "through").item()  # noqa: E731
    e = 1e-6
    fd = [(f(mu.detach() + e * d) - f(mu.detach() - e * d)) / (2 * e) for d in torch.eye(2, dtype=torch.float64)]
    np.testing.assert_allclose(grads["through"], fd, atol=1e-5)
    # no correction at all (a big feasible set): a* = mu + sigma eps, so "through" has no gradient in mu
    far = torch.full((3,), 100.0, dtype=torch.float64)
    g0 = torch.autograd.grad(guide_loss(mu, log_std, eps, Gt, far, None, None, "through"), mu)[0]
    np.testing.assert_allclose(g0, 0, atol=1e-12)
    with pytest.raises(ValueError, match="guide_grad"):
        guide_loss(mu, log_std, eps, Gt, ht, lo, hi, "both")


def test_toy_plots_colour_cells_by_threshold():
    env = ToyGrid()
    res = run_toy(env, shielded=False, n_iters=1, n_episodes=10, seed=0)
    ax = plot_toy_layout(env)
    img = ax.images[0].get_array()
    assert np.allclose(img[env.hazard], to_rgb("tab:blue")) and np.allclose(img[env.target_mask], to_rgb("tab:green"))
    plt.close(ax.figure)
    fig = plot_cost_values([res], source="exact")
    assert fig.axes[0].get_ylabel() == "no shield" and len(fig.axes) == 3  # two iterations and the colour bar
    assert fig.axes[-1].get_label() == "<colorbar>" and "red: >= 0.1" in fig.axes[-1].get_ylabel()
    img = fig.axes[0].images[0].get_array()
    v = res.exact_cost_values(0)
    red = np.all(np.isclose(img, to_rgb("tab:red")), -1)
    free = ~env.hazard & ~env.target_mask
    np.testing.assert_array_equal(red[free], (v >= 0.1)[free])
    plt.close(fig)


def _write_progress(path, rows, header):
    path.mkdir(parents=True, exist_ok=True)
    lines = [",".join(header)] + [",".join(str(x) for x in r) for r in rows]
    (path / "progress.csv").write_text("\n".join(lines) + "\n")


def test_read_progress_and_plot_runs(tmp_path):
    header = ["total_steps", "epoch", "ep_return", "ep_cv", "score", "kl", "sg_correction"]
    _write_progress(tmp_path / "a", [(100, 0, 1.0, 3, 0.1, "", 0.5), (200, 1, 2.0, 1, 0.2, 0.01, 0.3)], header)
    _write_progress(tmp_path / "b", [(100, 0, 0.5, 2, 0.05, 0.02, "")], header[:-1] + ["jc"])
    d = read_progress(tmp_path / "a")
    assert d["ep_return"].tolist() == [1.0, 2.0] and np.isnan(d["kl"][0])
    fig = plot_runs([tmp_path / "a", tmp_path / "b"])
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert titles == ["mean episode return", "mean episode CV", "score (eq. 14)", "KL", "sg_correction"]
    assert [line.get_label() for line in fig.axes[0].lines] == ["a", "b"]
    plt.close(fig)
    with pytest.raises(ValueError, match="has data"):
        plot_runs([tmp_path / "a"], columns=["nope"])
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "progress.csv").write_text("total_steps,epoch\n")
    with pytest.raises(ValueError, match="no rows"):
        read_progress(tmp_path / "empty")
