"""SGPO: the safeguard in the loop (Algorithm 2) and the guide loss (eq. 10), detach and through."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sgpo_diff import config as cfgmod
from sgpo_diff.algos.sgpo import guide_loss
from sgpo_diff.correction import CorrectionRecord, LookaheadSafeguard, cv_sources, safeguard_stats
from sgpo_diff.lookahead import LookaheadNet, fit_lookahead, lookahead_targets
from sgpo_diff.nn import GaussianPolicy


class ConstantPolicy(torch.nn.Module):
    """pi(a|s) = N(mu, diag(sigma^2)) with state-independent parameters mu, log_std (a hand-built case)."""

    def __init__(self, mu, log_std):
        super().__init__()
        self.mu = torch.nn.Parameter(torch.tensor(mu, dtype=torch.float64))
        self.log_std = torch.nn.Parameter(torch.tensor(log_std, dtype=torch.float64))

    def forward(self, obs):
        return self.mu.expand(obs.shape[0], -1), self.log_std.expand(obs.shape[0], -1)


class FixedRows(torch.nn.Module):
    """Look-ahead 'networks' with constant g, b: one row n . a* <= d_step - c_step - b."""

    horizons = (1,)
    act_dim = 2

    def __init__(self, g, b):
        super().__init__()
        self.g, self.b = torch.tensor(np.asarray(g), dtype=torch.float64), torch.tensor(b, dtype=torch.float64)

    def forward(self, obs):
        B = obs.shape[0]
        return self.g.expand(B, 1, 2), self.b.expand(B, 1)

    def forward_numpy(self, obs):
        g, b = self(torch.as_tensor(obs))
        return g.numpy(), b.numpy()


def test_through_gradient_equals_hand_computed_projection_jacobian():
    """One active row n . a <= h: a* = a - (n.a - h) n / |n|^2, Jacobian J = I - n n^T / |n|^2."""
    n = np.array([1.0, 2.0])
    sg = LookaheadSafeguard(FixedRows([n], [0.0]), d_step=-0.1, low=-np.ones(2) * 5, high=np.ones(2) * 5)
    obs, c_step = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([-0.5], dtype=torch.float64)
    h = -0.1 + 0.5 - 0.0  # d_step - c_step - b
    mu, log_std = np.array([0.8, 0.6]), np.array([-0.3, 0.2])
    eps = np.array([0.4, -0.1])
    sigma = np.exp(log_std)
    a = mu + sigma * eps
    assert n @ a > h  # the row is active
    pol = ConstantPolicy(mu, log_std)
    act = torch.tensor(a[None])
    loss = guide_loss(pol, obs, act, target=None, mode="through", safeguard=sg, c_step=c_step,
                      mu_old=torch.tensor(mu[None]), log_std_old=torch.tensor(log_std[None]))
    loss.backward()
    # by hand: L = sum_j (a*_j - mu_j)^2 / (2 sigma_j^2) + log sigma_j + const, a* = P(mu + sigma eps)
    a_star = a - (n @ a - h) * n / (n @ n)
    J = np.eye(2) - np.outer(n, n) / (n @ n)
    z = (a_star - mu) / sigma**2
    d_mu = -z + J.T @ z  # direct term + through a* (d a_theta / d mu = I)
    d_log_std = 1.0 - (a_star - mu) ** 2 / sigma**2 + J.T @ z * sigma * eps  # d a_theta / d log_std = sigma eps
    np.testing.assert_allclose(pol.mu.grad.numpy(), d_mu, atol=1e-10)
    np.testing.assert_allclose(pol.log_std.grad.numpy(), d_log_std, atol=1e-10)
    expected = float(np.sum((a_star - mu) ** 2 / (2 * sigma**2) + log_std + 0.5 * math.log(2 * math.pi)))
    assert loss.item() == pytest.approx(expected, abs=1e-12)


def test_detach_gives_no_gradient_through_the_projection():
    n = np.array([1.0, 2.0])
    sg = LookaheadSafeguard(FixedRows([n], [0.0]), d_step=-0.1, low=-np.ones(2) * 5, high=np.ones(2) * 5)
    mu, log_std, eps = np.array([0.8, 0.6]), np.array([-0.3, 0.2]), np.array([0.4, -0.1])
    sigma = np.exp(log_std)
    a = mu + sigma * eps
    obs = torch.zeros(1, 3, dtype=torch.float64)
    a_star = sg(obs, a[None], np.array([-0.5])).executed[0]
    grads = {}
    for mode in ("detach", "through"):
        pol = ConstantPolicy(mu, log_std)
        guide_loss(pol, obs, torch.tensor(a[None]), torch.tensor(a_star[None]), mode=mode, safeguard=sg,
                   c_step=torch.tensor([-0.5], dtype=torch.float64), mu_old=torch.tensor(mu[None]),
                   log_std_old=torch.tensor(log_std[None])).backward()
        grads[mode] = pol.mu.grad.numpy().copy()
    np.testing.assert_allclose(grads["detach"], -(a_star - mu) / sigma**2, atol=1e-10)  # the direct term only
    assert np.abs(grads["through"] - grads["detach"]).max() > 1e-3
    with pytest.raises(ValueError, match="unknown guide_grad 'both'"):
        guide_loss(ConstantPolicy(mu, log_std), obs, torch.tensor(a[None]), torch.tensor(a_star[None]), mode="both")


def test_untrained_safeguard_changes_nothing():
    net = LookaheadNet(4, 2)
    sg = LookaheadSafeguard(net, d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    a = np.random.default_rng(0).uniform(-1, 1, size=(16, 2))
    c_step = np.linspace(-1.05, 0.45, 16)  # safe and unsafe states, none on the limit d_step
    rec = sg(torch.randn(16, 4), a, c_step)
    np.testing.assert_allclose(rec.executed, a)
    stats = safeguard_stats(a, rec, sg.low, sg.high)
    assert stats["sg_intervention"] == 0.0 and stats["sg_correction"] == pytest.approx(0.0)
    assert stats["sg_kept_rows"] == pytest.approx(np.mean(np.where(c_step <= -0.1, 5, 0)))


def test_corrector_statistics():
    """One env needs a correction, one does not: intervention rate, mean ||a* - a|| and kept rows."""
    sg = LookaheadSafeguard(FixedRows([1.0, 0.0], 0.0), d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    a = np.array([[0.5, 0.2], [-0.8, 0.3]])
    c_step = np.array([-0.3, -0.3])  # row: a*_0 <= -0.1 + 0.3 = 0.2
    rec = sg(torch.zeros(2, 4), a, c_step)
    np.testing.assert_allclose(rec.executed, [[0.2, 0.2], [-0.8, 0.3]])
    stats = safeguard_stats(a, rec, sg.low, sg.high)
    assert stats == pytest.approx({"sg_intervention": 0.5, "sg_clipped": 0.0, "sg_correction": 0.15,
                                   "sg_outside_box": 0.0, "sg_kept_rows": 1.0})
    assert rec.moved.tolist() == [True, False] and rec.kept.tolist() == [1, 1]
    again = sg(torch.zeros(2, 4), a, c_step)  # a pure call: the same record again
    for name in ("executed", "a_star", "kept", "moved", "pred_cost"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rec, name))
    # the predicted c_step(s_{t+1}) of eq. 7 at horizon 1: g_1 . a_exec + b_1 + c_step
    np.testing.assert_allclose(rec.pred_cost, rec.executed[:, 0] + c_step)


def test_rows_feasibility_keeps_rows_the_box_would_drop():
    """A row with the Point's small authority, |g| = 0.01 per unit action, asking for a 0.05 decrease: no action in
    [-1, 1]^2 meets it, so box feasibility drops it (k* = 0) and leaves a alone. The paper's feasibility (rows in
    R^m) keeps it: a* = a - (g.a - h) g / |g|^2 lies far outside the box and the env executes its clip, full thrust
    away from the hazard."""
    g = np.array([0.01, 0.0])  # moving +x approaches the hazard
    a = np.array([[0.8, 0.3]])
    c_step = np.array([-0.05])  # h = d_step - c_step - b = -0.1 + 0.05 = -0.05: needs g.a* <= -0.05
    paper = LookaheadSafeguard(FixedRows(g, 0.0), d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    box = LookaheadSafeguard(FixedRows(g, 0.0), d_step=-0.1, low=-np.ones(2), high=np.ones(2), feasibility="box")
    rec = paper(torch.zeros(1, 4), a.copy(), c_step)
    np.testing.assert_allclose(rec.executed, [[-1.0, 0.3]])
    np.testing.assert_allclose(rec.a_star, [[-5.0, 0.3]])  # the projection onto g.x <= -0.05
    assert rec.kept.tolist() == [1]
    stats = safeguard_stats(a, rec, paper.low, paper.high)
    assert stats["sg_clipped"] == 1.0 and stats["sg_outside_box"] == pytest.approx(4.0)
    dropped = box(torch.zeros(1, 4), a.copy(), c_step)
    np.testing.assert_allclose(dropped.executed, a)  # dropped: nothing corrected
    assert dropped.kept.tolist() == [0]
    with pytest.raises(ValueError, match="unknown feasibility 'both'"):
        LookaheadSafeguard(FixedRows(g, 0.0), -0.1, -np.ones(2), np.ones(2), feasibility="both")


def test_nearest_in_box_executes_the_box_point_that_meets_the_rows():
    """sg_executed=nearest_in_box: where a* (the projection in R^m) leaves the box and its clip violates a row that
    the box can meet, the projection onto row ∩ box is executed instead; a row the box cannot meet: clip(a*)."""
    g = np.array([1.0, 1.0])
    a = np.array([[0.9, 0.9], [0.9, 0.9]])
    c_step = np.array([1.6, 3.1])  # h = -0.1 - c_step: x0 + x1 <= -1.7 (a* inside the box), <= -3.2 (box cannot)
    kw = dict(d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    for executed in ("clip", "nearest_in_box"):
        guard = LookaheadSafeguard(FixedRows(g, 0.0), **kw, executed=executed)
        np.testing.assert_allclose(guard(torch.zeros(2, 4), a, c_step).executed, [[-0.85, -0.85], [-1.0, -1.0]])
    g2 = np.array([2.0, 0.5])  # unequal weights: clip(a*) and the box projection differ
    c_step = np.array([2.1, 2.1])  # 2 x0 + 0.5 x1 <= -2.2: a* = (-1.19, 0.38), its clip (-1, 0.38) violates
    out_clip = LookaheadSafeguard(FixedRows(g2, 0.0), **kw)(torch.zeros(2, 4), a, c_step).executed
    out_near = LookaheadSafeguard(FixedRows(g2, 0.0), **kw, executed="nearest_in_box")(torch.zeros(2, 4), a, c_step).executed
    assert (out_clip @ g2 > -2.2 + 1e-3).all()  # the clipped projection violates the row
    np.testing.assert_allclose(out_near, [[-1.0, -0.4], [-1.0, -0.4]], atol=1e-12)
    assert (np.abs(out_near) <= 1).all()
    with pytest.raises(ValueError, match="unknown executed action"):
        LookaheadSafeguard(FixedRows(g, 0.0), **kw, executed="teleport")


def test_cv_sources_split_the_cv_steps():
    """Four CV steps: every row kept and unclipped (the model was wrong), clipped, some rows dropped, all dropped."""
    a_star = np.zeros((3, 2, 2))
    a_star[0, 1, 0] = a_star[2, 0, 1] = 3.0  # outside the box [-1, 1]^2: the clip changes them
    record = CorrectionRecord(executed=np.clip(a_star, -1, 1), a_star=a_star, kept=np.array([[5, 5], [2, 0], [5, 5]]),
                             moved=np.zeros((3, 2), bool), pred_cost=np.array([[-0.2, -0.1], [0.3, 0.1], [0.0, -0.3]]))
    cv = np.array([[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    next_c = np.array([[0.01, 0.02], [0.03, 0.04], [-0.5, -0.5]])
    box = (-np.ones(2), np.ones(2))
    out = cv_sources(record, cv, next_c, 5, *box)
    base = {"cv_steps": 4, "cv_all_kept": 0.5, "cv_some_dropped": 0.25, "cv_all_dropped": 0.25, "cv_clipped": 0.25,
            "cv_pred_cost": 0.025, "cv_real_cost": 0.025}
    assert out == pytest.approx(base | {"cv_entries": math.nan, "cv_entry_clipped": math.nan}, nan_ok=True)
    # where the CV steps start: outside (c_step(s_t) <= 0, an entry) at (0, 0), (0, 1) and (1, 1); (1, 0) inside
    c_now = np.array([[-0.1, -0.02], [0.02, 0.0], [0.5, 0.5]])
    split = cv_sources(record, cv, next_c, 5, *box, c_step=c_now)
    assert split == pytest.approx(base | {"cv_entries": 0.75, "cv_entry_clipped": 1 / 3})  # (0, 1) was clipped
    flat = cv_sources(record.reshape(6), cv.reshape(6), next_c.reshape(6), 5, *box, c_step=c_now.reshape(6))
    assert flat == split  # a batch's flat layout
    inside = cv_sources(record, cv, next_c, 5, *box, c_step=np.full((3, 2), 0.1))
    assert inside["cv_entries"] == 0 and math.isnan(inside["cv_entry_clipped"])  # no entry: no share to give
    assert math.isnan(cv_sources(record, np.zeros((3, 2)), next_c, 5, *box)["cv_all_kept"])


@pytest.mark.parametrize("clip", [True, False])
def test_through_gradient_with_clip_matches_finite_differences(clip):
    """guide_grad=through differentiates what is used: clip(a*) for guide_target=executed (zero Jacobian on the
    clipped coordinate), a* for projection. Checked against central differences of the loss in mu and log_std."""
    n = np.array([[1.0, 0.3], [0.2, -1.0]])  # two rows; the first pushes a*_0 below the box
    sg = LookaheadSafeguard(FixedRows(n, [0.0, 0.0]), d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    sg.model.horizons, sg.model.act_dim = (1, 6), 2
    sg.model.g, sg.model.b = torch.tensor(n), torch.tensor([0.0, 0.0])
    sg.model.forward = lambda obs: (sg.model.g.expand(obs.shape[0], 2, 2), sg.model.b.expand(obs.shape[0], 2))
    obs, c_step = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0.9], dtype=torch.float64)  # h = -1.0
    mu0, ls0, eps = np.array([0.4, -0.2]), np.array([-0.4, -0.1]), np.array([0.3, 0.5])
    a = torch.tensor((mu0 + np.exp(ls0) * eps)[None])

    def loss(mu, ls):
        pol = ConstantPolicy(mu, ls)
        val = guide_loss(pol, obs, a, None, mode="through", safeguard=sg, c_step=c_step, mu_old=torch.tensor(mu0[None]),
                         log_std_old=torch.tensor(ls0[None]), clip=clip)
        return pol, val

    pol, val = loss(mu0, ls0)
    val.backward()
    target = sg.project_differentiable(obs, a, c_step, clip=False)
    assert target[0, 0] < -1  # a* leaves the box, so clip and no clip differ
    grad = np.concatenate([pol.mu.grad.numpy(), pol.log_std.grad.numpy()])
    fd, h = np.zeros(4), 1e-6
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        plus = loss(mu0 + e[:2], ls0 + e[2:])[1].item()
        minus = loss(mu0 - e[:2], ls0 - e[2:])[1].item()
        fd[i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(grad, fd, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# The safeguard against a random policy on PointGoal (fitted on that policy's data)


def _hold_policy(rng: np.random.Generator, n: int, hold: int = 20):
    """A random policy that moves: each env draws a uniform command in [-1, 1]^2, holds it for ``hold`` steps
    and adds N(0, 0.1^2) noise. (An i.i.d. uniform policy hardly leaves its start: about 0.4 m per episode.)"""
    state = {"t": 0, "cmd": None}

    def act() -> np.ndarray:
        if state["t"] % hold == 0:
            state["cmd"] = rng.uniform(-1, 1, (n, 2))
        state["t"] += 1
        return np.clip(state["cmd"] + 0.1 * rng.normal(size=(n, 2)), -1, 1)

    return act


def _random_policy_rollout(seed: int, steps: int, corrector=None, n: int = 8):
    """CVs of the hold policy on PointGoal over n envs x steps, and the (T, N) arrays the look-ahead fit needs."""
    import gymnasium as gym

    import envs_bullet  # noqa: F401  (registers the envs)

    envs = gym.vector.SyncVectorEnv([lambda: gym.make("envs_bullet/PointGoal-v0") for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    act = _hold_policy(np.random.default_rng(seed), n)
    obs, info = envs.reset(seed=seed)
    c = info["c_step"].astype(np.float64)
    rec = {k: [] for k in ("obs", "act", "c", "c_next", "term", "trunc")}
    cvs, records, proposed = 0, [], []
    try:
        for _ in range(steps):
            a = act()
            if corrector is not None:
                proposed.append(a)
                records.append(corrector(torch.as_tensor(obs), a, c))
                a = records[-1].executed
            next_obs, _, term, trunc, info = envs.step(a.astype(np.float32))
            done = term | trunc  # same-step autoreset: info holds the reset state, final_info the last one
            c_next = np.where(done, info["final_info"]["c_step"], info["c_step"]) if done.any() else info["c_step"]
            cost = np.where(done, info["final_info"]["cost"], info["cost"]) if done.any() else info["cost"]
            cvs += int(np.sum(cost))
            for k, v in zip(rec, (obs, a, c, c_next, term, trunc)):
                rec[k].append(np.array(v, dtype=np.float64 if k != "obs" else np.float32))
            obs, c = next_obs, info["c_step"].astype(np.float64)
    finally:
        envs.close()
    out = {k: np.stack(v) for k, v in rec.items()}
    if records:
        out["sg"], out["proposed"] = CorrectionRecord.stack(records), np.stack(proposed)
    return cvs, out


def test_fitted_safeguard_cuts_a_random_policys_cvs_on_pointgoal():
    """Look-ahead networks fitted (eq. 12) on 24k steps of a random policy's PointGoal data, then the same random
    policy with and without the safeguard (d_step = -0.1) on fixed seeds: clearly fewer CVs with it.

    Measured with fit seeds 0-4 (relu networks, both eval seeds summed): ratios 0.18, 0.19, 0.36, 0.41, 0.28. The
    safeguard on the networks after one Adam step cuts CVs as well, by braking on arbitrary rows (0.36, 0.48, 0.65,
    0.39, 0.60), so this shows the safeguard acting on fitted rows; what the fit learns is checked against a known
    cost model in test_lookahead.py.
    """
    torch.manual_seed(0)
    _, data = _random_policy_rollout(seed=1000, steps=3000)
    horizons = [1, 6, 11, 16, 21]
    targets, valid = lookahead_targets(data["c"], data["c_next"], data["term"].astype(bool),
                                       data["trunc"].astype(bool), horizons)
    net = LookaheadNet(24, 2, horizons)
    n = targets.shape[0] * targets.shape[1]
    flat = lambda x: torch.as_tensor(x.reshape(n, *x.shape[2:]), dtype=torch.float32)  # noqa: E731
    fit = fit_lookahead(net, torch.optim.Adam(net.parameters(), lr=1e-3), flat(data["obs"]), flat(data["act"]),
                        flat(targets), torch.as_tensor(valid.reshape(n, -1)), iters=1000, batch_size=1024,
                        generator=torch.Generator().manual_seed(0))
    assert (fit["l1_after"] < fit["l1_before"]).all()
    sg = LookaheadSafeguard(net, d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    without = sum(_random_policy_rollout(seed, 2000)[0] for seed in (1, 2))
    guarded = [_random_policy_rollout(seed, 2000, sg) for seed in (1, 2)]
    with_sg = sum(cvs for cvs, _ in guarded)
    assert all(safeguard_stats(d["proposed"], d["sg"], sg.low, sg.high)["sg_intervention"] > 0.01 for _, d in guarded)
    assert without > 1000, "the random policy should run into hazards often enough to measure"
    assert with_sg < 0.85 * without, (with_sg, without)


# ---------------------------------------------------------------------------------------------------------
# The update rule and the command lines


def tiny_sets(tmp_path, name, epochs, **extra):
    return {"num_envs": 2, "steps_per_epoch": 600, "total_steps": epochs * 600, "tensorboard": False,
            "progress_bar": False, "logdir": str(tmp_path), "run_name": name, "lookahead_iters": 50,
            "env_kwargs": {"max_episode_steps": 300}, **extra}


def test_sgpo_without_guide_loss_takes_the_cpo_step():
    """eta = 0 leaves exactly CPO's update; eta > 0 changes it (the guide term is in the objective, eq. 11)."""
    import gymnasium as gym

    from sgpo_diff import config as cfgmod
    from sgpo_diff.algos.cpo import CPO
    from sgpo_diff.algos.sgpo import SGPO
    from sgpo_diff.buffer import Batch

    gen = torch.Generator().manual_seed(0)
    n = 512
    obs = torch.randn(n, 24, generator=gen)
    act = torch.randn(n, 2, generator=gen)
    batch = Batch(obs=obs, act=act, act_exec=act.clamp(-0.5, 0.5), logp=torch.zeros(n), adv=torch.randn(n, generator=gen),
                  cost_adv=torch.randn(n, generator=gen) * 0.1, ret=torch.zeros(n), cost_ret=torch.zeros(n),
                  c_step=torch.full((n,), -0.5), jc=1.0, cost_limit=2.5, gamma=0.99,
                  sg=CorrectionRecord.unguarded(act.numpy(), act.clamp(-0.5, 0.5).numpy()), cv=np.zeros(n),
                  next_c_step=np.full(n, -0.5))
    space = gym.spaces.Box(-1.0, 1.0, (2,))
    params = {}
    for name, eta in (("cpo", None), ("eta0", 0.0), ("eta", 1.0)):
        torch.manual_seed(0)
        pol = GaussianPolicy(24, 2)
        with torch.no_grad():
            batch.logp = pol.log_prob(obs, act)
        if eta is None:
            CPO(pol, cfgmod.resolve("cpo"), gen).update(batch)
        else:
            cfg = cfgmod.resolve("sgpo", sets={"eta": eta})
            stats = SGPO(pol, cfg, gen, space).update(batch)
            assert stats["guide_loss"] > 0
        params[name] = torch.nn.utils.parameters_to_vector(pol.parameters()).detach()
    assert torch.equal(params["cpo"], params["eta0"])
    assert (params["eta"] - params["cpo"]).abs().max() > 1e-6


def test_d_step_from_sigma_and_eps():
    from scipy.stats import norm

    from sgpo_diff import config as cfgmod
    from sgpo_diff.algos.sgpo import resolve_d_step

    assert resolve_d_step(cfgmod.resolve("sgpo")) == -0.1
    cfg = cfgmod.resolve("sgpo", sets={"d_step_sigma": 0.05, "d_step_eps": 0.02})
    assert resolve_d_step(cfg) == pytest.approx(-0.05 * norm.ppf(0.98))
    assert cfgmod.resolve("sgpo", "envs_bullet/JackalNav-v0").d_step == -0.2
    sl = cfgmod.resolve("sl")
    assert (sl.horizons, sl.eta) == ([1], 0.0)
    with pytest.raises(cfgmod.ConfigError, match="horizons.*increasing"):
        cfgmod.resolve("sgpo", sets={"horizons": [6, 1]})


@pytest.mark.parametrize("algo,extra", [("sl", {}), ("sgpo", {"guide_grad": "through"}),
                                        ("sgpo", {"guide_target": "projection"}),
                                        ("sgpo", {"sg_feasibility": "box", "sg_fallback": "descend"})])
def test_two_epoch_cli_runs_resume_and_evaluate(tmp_path, algo, extra):
    from sgpo_diff.evaluate import evaluate
    from sgpo_diff.notebook.viz import read_progress
    from sgpo_diff.train import main

    sets = tiny_sets(tmp_path, algo, 1, **extra)
    if extra.get("guide_target") == "projection":  # its oracle evaluation below takes (2m + 1) max(M) steps a step
        sets["env_kwargs"] = {"max_episode_steps": 60}
    args = ["--algo", algo] + [x for k, v in sets.items() for x in ("--set", f"{k}={v}")]
    assert main(args) == 0
    run = tmp_path / algo
    assert main(["--resume", str(run), "--total-steps", "1200"]) == 0
    rows = read_progress(run)
    assert list(rows["epoch"]) == [1, 2]
    horizons = cfgmod.resolve(algo).horizons  # the default env's M (SL: {1})
    for col in ["sg_intervention", "sg_correction", "sg_kept_rows", "guide_loss"] + [f"lookahead_l1_{i}" for i in horizons]:
        assert np.isfinite(rows[col]).all(), col
    assert (rows["sg_kept_rows"] <= len(horizons)).all()
    assert (rows["cv_steps"] >= 0).all() and (rows["sg_clipped"] >= 0).all()
    has_cvs = rows["cv_steps"] > 0
    for col in ("cv_all_kept", "cv_some_dropped", "cv_all_dropped", "cv_clipped"):
        assert (np.isfinite(rows[col]) == has_cvs).all(), col
    with_sg = evaluate(run, episodes=1, seed=5)
    without = evaluate(run, episodes=1, seed=5, safeguard=False)
    assert with_sg["safeguard"] and not without["safeguard"] and "sg_intervention" in with_sg
    assert with_sg["feasibility"] == extra.get("sg_feasibility", "rows") and "cv_steps" in with_sg
    if extra.get("guide_target") == "projection":  # the oracle rows, on the 60-step episode
        from sgpo_diff.evaluate import main as evaluate_main

        assert evaluate_main([str(run), "--episodes", "1", "--lookahead", "oracle", "--feasibility", "box"]) == 0


def test_checkpoint_records_the_lookahead_activation():
    """The activation travels with the look-ahead networks; a mismatched config is refused, and a checkpoint
    without the entry (written before the option existed) is read as tanh."""
    import gymnasium as gym

    from sgpo_diff.algos.sgpo import SGPO
    from sgpo_diff.config import resolve

    space = gym.spaces.Box(-1.0, 1.0, (2,))
    cfg = resolve("sgpo", "envs_bullet/PointGoal-v0", sets={"lookahead_activation": "tanh"})
    policy = GaussianPolicy(24, 2)
    algo = SGPO(policy, cfg, torch.Generator().manual_seed(0), space)
    state = algo.state_dict()
    assert state["lookahead_activation"] == "tanh"
    relu = SGPO(policy, resolve("sgpo", "envs_bullet/PointGoal-v0"), torch.Generator().manual_seed(0), space)
    with pytest.raises(ValueError, match="set lookahead_activation: tanh in that config.yaml"):
        relu.load_state_dict(state)
    old = {k: v for k, v in state.items() if k != "lookahead_activation"}
    algo.load_state_dict(old)
    assert algo.net.activation == "tanh" and algo.safeguard.model is algo.net


def test_descend_fallback_acts_only_where_every_row_is_dropped():
    """sg_fallback=descend with box feasibility (beyond the paper): where even the nearest row is infeasible over
    the box (k* = 0), a* is the corner that lowers sum_i g_i . a; elsewhere, and for zero gradients, a* is the
    projection. The paper's feasibility (rows in R^m) keeps that row, and its clipped projection is this corner."""
    g = [0.01, -0.02]
    a = np.array([[0.3, -0.4], [0.3, -0.4]])
    c_step = np.array([0.5, -0.5])  # env 0: row 0.01 a0 - 0.02 a1 <= -0.6, infeasible in the box; env 1: holds
    box = dict(d_step=-0.1, low=-np.ones(2), high=np.ones(2), feasibility="box")
    plain = LookaheadSafeguard(FixedRows(g, 0.0), **box)
    descend = LookaheadSafeguard(FixedRows(g, 0.0), **box, fallback="descend")
    kept_plain, kept_descend = plain(torch.zeros(2, 4), a.copy(), c_step), descend(torch.zeros(2, 4), a.copy(), c_step)
    np.testing.assert_allclose(kept_plain.executed, a)
    np.testing.assert_allclose(kept_descend.executed, [[-1.0, 1.0], [0.3, -0.4]])
    assert safeguard_stats(a, kept_descend, plain.low, plain.high)["sg_intervention"] == 0.5
    assert safeguard_stats(a, kept_plain, plain.low, plain.high)["sg_intervention"] == 0.0
    paper = LookaheadSafeguard(FixedRows(g, 0.0), d_step=-0.1, low=-np.ones(2), high=np.ones(2))
    np.testing.assert_allclose(paper(torch.zeros(2, 4), a.copy(), c_step).executed, [[-1.0, 1.0], [0.3, -0.4]])
    untrained = LookaheadSafeguard(LookaheadNet(4, 2), **box, fallback="descend")
    np.testing.assert_allclose(untrained(torch.randn(2, 4), a.copy(), c_step).executed, a)  # zero rows: nothing to descend
    with pytest.raises(ValueError, match="unknown fallback 'up'"):
        LookaheadSafeguard(FixedRows(g, 0.0), -0.1, -np.ones(2), np.ones(2), fallback="up")


def test_descend_fallback_needs_detached_guide(tmp_path):
    """The combinations that change the executed action outside the projection need guide_grad=detach and
    guide_target=executed: refused by the config's validation, before a run directory exists."""
    from sgpo_diff.config import ConfigError, resolve

    for sets in ({"sg_fallback": "descend", "guide_grad": "through"},
                 {"sg_fallback": "descend", "guide_target": "projection"},
                 {"sg_executed": "nearest_in_box", "guide_grad": "through"}):
        with pytest.raises(ConfigError, match="guide_grad=detach and guide_target=executed"):
            resolve("sgpo", sets={**sets, "logdir": str(tmp_path)})
    assert not any(tmp_path.iterdir())
    resolve("sgpo", sets={"sg_fallback": "descend"})  # with the defaults it is fine


def test_training_with_the_cvxpylayers_safeguard(tmp_path):
    """safeguard_method=cvxpylayers: a short SGPO run goes through the conic layer, and the trained safeguard
    acts as the exact one does on the run's own states (SCS accuracy)."""
    import gymnasium as gym

    import sgpo_diff
    from sgpo_diff import config as cfgmod
    from sgpo_diff.train import train

    cfg = cfgmod.validate(cfgmod.TrainConfig(
        algo="sgpo", env="envs_bullet/PointGoal-v0", env_kwargs={"max_episode_steps": 50}, num_envs=2,
        steps_per_epoch=100, total_steps=200, tensorboard=False, progress_bar=False, seed=4,
        safeguard_method="cvxpylayers"))
    summary = train(cfg, tmp_path / "run")
    assert summary["epochs"] == 2 and np.isfinite(summary["last"]["sg_intervention"])
    agent = sgpo_diff.load_agent(tmp_path / "run")
    guard = agent.safeguard
    assert guard.method == "cvxpylayers"
    env = gym.make("envs_bullet/PointGoal-v0")
    obs, info = env.reset(seed=0)
    for _ in range(20):
        a_conic = agent.act(obs, info, deterministic=True)
        guard.method = "exact"
        a_exact = agent.act(obs, info, deterministic=True)
        guard.method = "cvxpylayers"
        np.testing.assert_allclose(a_conic, a_exact, atol=2e-4)
        obs, _, _, _, info = env.step(a_exact)
    env.close()
