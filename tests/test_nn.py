import numpy as np
import torch

from sgpo_diff.nn import GaussianPolicy, ObsNormalizer, ValueNet, fit_critic, gaussian_kl


def test_log_prob_entropy_kl_match_torch_distributions():
    torch.manual_seed(0)
    pol = GaussianPolicy(4, 2)
    obs, act = torch.randn(7, 4), torch.randn(7, 2)
    mu, ls = pol(obs)
    ref = torch.distributions.Normal(mu, ls.exp())
    torch.testing.assert_close(pol.log_prob(obs, act), ref.log_prob(act).sum(-1))
    torch.testing.assert_close(pol.entropy(), ref.entropy().sum(-1)[0])
    mu2, ls2 = mu + 0.3, ls - 0.2
    other = torch.distributions.Normal(mu2, ls2.exp())
    torch.testing.assert_close(gaussian_kl(mu, ls, mu2, ls2), torch.distributions.kl_divergence(ref, other).sum(-1))


def test_sample_is_reproducible_with_a_generator():
    pol = GaussianPolicy(3, 2)
    obs = torch.randn(5, 3)
    a1 = pol.sample(obs, torch.Generator().manual_seed(4))
    a2 = pol.sample(obs, torch.Generator().manual_seed(4))
    torch.testing.assert_close(a1, a2)
    assert not torch.equal(a1, pol.sample(obs, torch.Generator().manual_seed(5)))


def test_normalizer_running_stats_equal_batch_stats_and_are_saved():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(300, 5))
    norm = ObsNormalizer(5)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-4)
    z = norm.normalize(data).numpy()
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-3)
    np.testing.assert_allclose(z.std(0), 1, atol=1e-3)
    other = ObsNormalizer(5)
    other.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(other.normalize(data).numpy(), z)
    assert norm.normalize(np.full((1, 5), 1e9)).max() == norm.clip


def test_fit_critic_reduces_loss():
    torch.manual_seed(0)
    net = ValueNet(3)
    obs = torch.randn(512, 3)
    target = obs[:, 0] * 2 - obs[:, 1]
    with torch.no_grad():
        before = float(0.5 * (net(obs) - target).pow(2).mean())
    after = fit_critic(net, torch.optim.Adam(net.parameters(), 1e-2), obs, target, 20, 8, torch.Generator().manual_seed(0))
    assert after < 0.1 * before
