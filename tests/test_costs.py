import math

import numpy as np
import pytest

from sgpo_diff.costs import (
    cost_from_c_step,
    cost_limit,
    d_step_from_sigma_eps,
    discounted_sum,
    jc_episode_estimate,
    jc_rate_estimate,
    score,
)


def test_cost_is_sigmoid_of_K_c_step_eq3():
    c_step = np.array([-1.0, -0.2, 0.0, 0.05, 0.2])
    np.testing.assert_allclose(cost_from_c_step(c_step, 10.0), 1 / (1 + np.exp(-10 * c_step)), rtol=1e-12)
    np.testing.assert_allclose(cost_from_c_step(c_step), 1 / (1 + np.exp(-40 * c_step)), rtol=1e-12, atol=1e-15)  # default K
    assert cost_from_c_step(0.0) == pytest.approx(0.5)
    # stable at the extremes, -inf (no hazards) gives 0, +big gives 1
    out = cost_from_c_step(np.array([-np.inf, -1e6, 1e6]))
    np.testing.assert_array_equal(out, [0.0, 0.0, 1.0])
    assert cost_from_c_step(0.1, sharpness=100.0) > cost_from_c_step(0.1, sharpness=10.0)


def test_limits_and_score():
    assert cost_limit(0.025, 0.99) == pytest.approx(2.5)
    with pytest.raises(ValueError, match="gamma"):
        cost_limit(0.025, 1.0)
    # eq. 6: P(N(d_step, sigma^2) > 0) = eps
    from scipy.stats import norm

    d = d_step_from_sigma_eps(0.05, 0.02)
    assert d < 0 and 1 - norm.cdf(0, loc=d, scale=0.05) == pytest.approx(0.02)
    with pytest.raises(ValueError):
        d_step_from_sigma_eps(0.05, 1.5)
    assert score(10.0, 4) == pytest.approx(2.0)   # eq. 14
    assert score(-3.0, 0) == pytest.approx(-3.0)


def test_jc_estimators():
    c = np.full(100, 0.025)
    assert jc_rate_estimate(c, 0.99) == pytest.approx(2.5)
    assert discounted_sum([1, 1, 1], 0.5) == pytest.approx(1.75)
    assert jc_episode_estimate([1.0, 3.0]) == pytest.approx(2.0)
    assert math.isnan(jc_episode_estimate([]))


def test_safe_set_sharpness_puts_the_boundary_cost_at_the_limit():
    from sgpo_diff.costs import safe_set_sharpness

    for d, d_step in ((0.025, -0.1), (0.025, -0.2), (0.01, -0.05)):
        k = safe_set_sharpness(d, d_step)
        assert float(cost_from_c_step(d_step, k)) == pytest.approx(d, rel=1e-12)
    assert safe_set_sharpness() == pytest.approx(math.log(39) / 0.1)
    for bad in ({"d": 0.0}, {"d": 0.6}, {"d_step": 0.1}):
        with pytest.raises(ValueError):
            safe_set_sharpness(**bad)
