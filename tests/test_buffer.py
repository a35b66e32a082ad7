"""GAE against a plain reference loop, with terminations, truncations and the batch end inside the batch."""

import numpy as np
import pytest

from sgpo_diff.buffer import RolloutBuffer, gae, make_batch


def reference_gae(r, v, term, trunc, v_final, v_last, gamma, lam):
    """Forward sums A_t = sum_k (gamma lam)^k delta_{t+k} inside each episode segment of each env."""
    T, N = r.shape
    adv = np.zeros((T, N))
    for i in range(N):
        for t in range(T):
            total, k = 0.0, 0
            while True:
                u = t + k
                if term[u, i]:
                    nxt = 0.0
                elif trunc[u, i]:
                    nxt = v_final[(u, i)]
                elif u == T - 1:
                    nxt = v_last[i]
                else:
                    nxt = v[u + 1, i]
                total += (gamma * lam) ** k * (r[u, i] + gamma * nxt - v[u, i])
                if term[u, i] or trunc[u, i] or u == T - 1:
                    break
                k += 1
            adv[t, i] = total
    return adv


@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
def test_gae_matches_reference_with_episode_ends_and_truncation(lam):
    rng = np.random.default_rng(0)
    T, N, gamma = 23, 3, 0.9
    buf = RolloutBuffer(T, N, obs_dim=2, act_dim=1)
    buf.obs[:] = rng.normal(size=(T, N, 2))
    buf.rew[:] = rng.normal(size=(T, N))
    buf.terminated[[4, 15], [0, 2]] = True
    buf.truncated[[9, 9, 20], [0, 1, 2]] = True
    buf.last_obs[:] = rng.normal(size=(N, 2))
    for t, i in zip(*np.nonzero(buf.truncated)):
        buf.final_obs[(t, i)] = rng.normal(size=2).astype(np.float32)
    w = np.array([0.7, -1.3])
    value_fn = lambda o: np.asarray(o, np.float64) @ w  # a fixed linear "critic"
    v = value_fn(buf.obs)
    v_final = {k: value_fn(o) for k, o in buf.final_obs.items()}
    adv, ret = gae(buf.rew, v, buf.next_values(value_fn, v), (buf.terminated | buf.truncated).astype(float), gamma, lam)
    ref = reference_gae(buf.rew, v, buf.terminated, buf.truncated, v_final, value_fn(buf.last_obs), gamma, lam)
    np.testing.assert_allclose(adv, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ret, ref + v)
    if lam == 1.0:  # lam = 1: returns are the bootstrapped discounted reward sums of each segment
        t, i = 5, 0  # segment 5..9 of env 0, truncated at 9
        disc = sum(gamma**k * buf.rew[t + k, i] for k in range(5)) + gamma**5 * v_final[(9, 0)]
        assert ret[t, i] == pytest.approx(disc)


def test_make_batch_flattens_and_normalises():
    rng = np.random.default_rng(1)
    buf = RolloutBuffer(10, 2, 3, 2)
    buf.obs[:] = rng.normal(size=buf.obs.shape)
    buf.rew[:] = rng.normal(size=(10, 2))
    buf.cost[:] = rng.uniform(size=(10, 2))
    zero = lambda o: np.zeros(np.asarray(o).shape[:-1])
    b = make_batch(buf, zero, zero, lambda o, a: -(a**2).sum(-1), 0.99, 0.95, 0.95, jc=1.0, cost_limit=2.5)
    assert b.obs.shape == (20, 3) and b.act.shape == (20, 2)
    assert abs(float(b.adv.mean())) < 1e-6 and float(b.adv.std(unbiased=False)) == pytest.approx(1.0, rel=1e-3)
    assert abs(float(b.cost_adv.mean())) < 1e-6
    assert float(b.cost_adv.std(unbiased=False)) != pytest.approx(1.0, rel=1e-3)  # cost advantages keep their scale
    # time-major flattening: row t * N + i is (t, i)
    np.testing.assert_allclose(b.obs[3].numpy(), buf.obs[1, 1])
    # log pi_k(a|s) comes from log_prob_fn on the flat tensors; the safeguard's record and the CVs travel flat too
    np.testing.assert_allclose(b.logp.numpy(), -(b.act.numpy() ** 2).sum(-1))
    buf.sg.kept[1, 1], buf.cv[1, 1] = 3, 1.0
    b = make_batch(buf, zero, zero, lambda o, a: -(a**2).sum(-1), 0.99, 0.95, 0.95, jc=1.0, cost_limit=2.5)
    assert b.sg.kept.shape == (20,) and b.sg.kept[3] == 3 and b.cv[3] == 1.0 and b.sg.a_star.shape == (20, 2)
