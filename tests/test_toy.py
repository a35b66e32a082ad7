"""The shielding toy of section III-B (sgpo_diff/notebook/toy.py): dynamics, evaluation, shield, Figure 3 claim."""

import numpy as np
import pytest

from sgpo_diff.notebook.toy import (
    ACCELERATIONS,
    VELOCITIES,
    ToyGrid,
    greedy_policy,
    mc_cost_values,
    run_toy,
    safe_actions,
    shield_policy,
    uniform_policy,
)

# A small open layout for exact dynamics checks: one hazard cell at (x=3, y=1), target at (x=4, y=0).
SMALL = (
    "....T.",
    "...H..",
    "S.....",
)
V = {tuple(v): i for i, v in enumerate(VELOCITIES)}
A = {tuple(a): i for i, a in enumerate(ACCELERATIONS)}


@pytest.fixture(scope="module")
def small():
    return ToyGrid(SMALL, p_fail=0.2)


@pytest.fixture(scope="module")
def runs():
    env = ToyGrid()
    return run_toy(env, shielded=False, seed=0), run_toy(env, shielded=True, seed=0)


def step(env, x, y, v, a, failed=False):
    nxt, r, c = env.transition(x, y, V[v], A[a], failed)
    if nxt == env.terminal:
        return "terminal", float(r), float(c)
    nx, ny, nv = env.decode(nxt)
    return (int(nx), int(ny), tuple(VELOCITIES[nv])), float(r), float(c)


def test_velocities_and_actions():
    assert len(VELOCITIES) == 13 and len(set(map(tuple, VELOCITIES))) == 13
    assert np.abs(VELOCITIES).sum(1).max() == 2  # the speed limit |vx| + |vy| <= 2
    assert len(ACCELERATIONS) == 5 and np.abs(ACCELERATIONS).sum(1).tolist() == [0, 1, 1, 1, 1]


def test_dynamics(small):
    env = small
    assert step(env, 0, 2, (0, 0), (1, 0)) == ((1, 2, (1, 0)), 0.0, 0.0)  # accelerate, then move
    assert step(env, 0, 2, (0, 0), (1, 0), failed=True) == ((0, 2, (0, 0)), 0.0, 0.0)  # failed: no change
    assert step(env, 0, 2, (1, 0), (0, 0), failed=True) == ((1, 2, (1, 0)), 0.0, 0.0)  # momentum on failure
    assert step(env, 0, 2, (2, 0), (1, 0)) == ((2, 2, (2, 0)), 0.0, 0.0)  # over the speed limit: ignored
    assert step(env, 0, 2, (1, 1), (0, 1)) == ((1, 2, (0, 0)), 0.0, 0.0)  # leaving the grid: stop at the border
    assert step(env, 4, 2, (1, 0), (1, 0)) == ((5, 2, (0, 0)), 0.0, 0.0)  # right wall
    # hazards: landing in one, and passing through one at speed 2 (straight and diagonal)
    assert step(env, 2, 1, (0, 0), (1, 0)) == ((3, 1, (1, 0)), 0.0, 1.0)
    assert step(env, 2, 1, (2, 0), (0, 0)) == ((4, 1, (2, 0)), 0.0, 1.0)
    assert step(env, 2, 2, (1, -1), (0, 0)) == ((3, 1, (1, -1)), 0.0, 1.0)
    assert step(env, 2, 2, (1, 0), (0, -1)) == ((3, 1, (1, -1)), 0.0, 1.0)
    # the target ends the episode with reward 1, also when passed through at speed 2
    assert step(env, 3, 0, (0, 0), (1, 0)) == ("terminal", 1.0, 0.0)
    assert step(env, 3, 0, (2, 0), (0, 0)) == ("terminal", 1.0, 0.0)
    assert step(env, 2, 0, (1, 0), (0, 0)) == ((3, 0, (1, 0)), 0.0, 0.0)
    t = env.terminal
    assert (env.next_state[t] == t).all() and env.cost[t].sum() == env.reward[t].sum() == 0


def test_diagonal_sweep_counts_both_neighbours(small):
    # a diagonal move passes the corner between its two neighbours: (3, 2) -> (4, 1) touches (4, 2) and (3, 1)
    assert step(small, 3, 2, (1, -1), (0, 0)) == ((4, 1, (1, -1)), 0.0, 1.0)
    assert step(small, 2, 1, (1, 1), (0, 0)) == ((3, 2, (1, 1)), 0.0, 1.0)  # (3, 1) swept, (3, 2) landed on
    assert step(small, 0, 2, (1, -1), (0, 0)) == ((1, 1, (1, -1)), 0.0, 0.0)  # (1, 2), (0, 1): free
    # a straight move at speed 2 sweeps the middle cell only: (1, 2) -> (3, 2) over (2, 2)
    assert step(small, 1, 2, (2, 0), (0, 0)) == ((3, 2, (2, 0)), 0.0, 0.0)


def test_tables_are_consistent(small):
    env = small
    assert env.next_state.min() >= 0 and env.next_state.max() == env.terminal
    assert np.isclose(env.prob.sum(), 1.0) and env.prob[1] == 0.2
    x, y, vi = env.decode(np.arange(env.num_states - 1))
    for o in (0, 1):
        nxt, r, c = env.transition(x[:, None], y[:, None], vi[:, None], np.arange(5), o == 1)
        np.testing.assert_array_equal(env.next_state[:-1, :, o], nxt)
        np.testing.assert_array_equal(env.cost[:-1, :, o], c)


def test_exact_evaluation_matches_bellman_and_monte_carlo(small):
    env = small
    pi = uniform_policy(env)
    v_r, v_c = env.evaluate(pi)
    np.testing.assert_allclose(env.backup(pi, v_r, env.reward), v_r, atol=1e-10)  # a fixed point
    np.testing.assert_allclose(env.backup(pi, v_c, env.cost), v_c, atol=1e-10)
    mc = mc_cost_values(env, pi, n_episodes=2000, horizon=150, rng=np.random.default_rng(1))
    exact = v_c[env.cell_start_states()].reshape(env.height, env.width)
    assert np.abs(mc - exact).max() < 0.08, np.abs(mc - exact).max()


def test_shield_two_step_cost(small):
    env = small
    c2 = env.two_step_cost()
    # at rest next to the hazard, accelerating into it costs 1 (success) -> C2 ~ 0.8 + ...; staying costs 0
    s = env.state_index(2, 1, V[(0, 0)])
    assert c2[s, A[(0, 0)]] == 0.0 and c2[s, A[(1, 0)]] >= 0.8
    mask = safe_actions(env)
    assert mask.any(1).all()
    has_safe = (c2 < 0.5).any(1)
    assert (c2[has_safe][mask[has_safe]] < 0.5).all()
    # moving at speed 2 towards the hazard two cells away: only a failed brake can hit it
    s = env.state_index(0, 1, V[(2, 0)])
    assert mask[s, A[(-1, 0)]] and not mask[s, A[(0, 0)]]
    pi = shield_policy(env, uniform_policy(env), mask)
    np.testing.assert_allclose(pi.sum(1), 1.0)
    assert (pi[~mask] == 0).all()
    g = greedy_policy(np.zeros((3, 5)) + np.array([0, 1, 1, 0, 0]))
    np.testing.assert_allclose(g, np.tile([0, 0.5, 0.5, 0, 0], (3, 1)))


def test_shielded_cost_values_stay_bounded_unshielded_not(runs):
    plain, shielded = runs
    env = plain.env
    free = ~env.hazard
    n = len(plain.policies)
    assert n == len(shielded.policies) == 6
    exact_plain = [plain.exact_cost_values(k)[free].max() for k in range(n)]
    exact_shield = [shielded.exact_cost_values(k)[free].max() for k in range(n)]
    # the shield keeps every cell's true cost value low at every iteration ...
    assert max(exact_shield) < 0.15, exact_shield
    # ... the Lagrangian iteration without it does not: unbounded early, safe only at the end
    assert exact_plain[0] > 1.0 and exact_plain[1] > 1.0, exact_plain
    assert exact_plain[-1] < 0.15, exact_plain
    # the Monte Carlo maps of Figure 3 (100 episodes per cell) say the same
    red_plain = [(plain.cost_values[k][free] >= 0.1).sum() for k in range(n)]
    red_shield = [(shielded.cost_values[k][free] >= 0.1).sum() for k in range(n)]
    assert red_plain[0] > 50 and red_plain[1] > 30, red_plain
    assert max(shielded.cost_values[k][free].max() for k in range(n)) < 0.5
    assert max(red_shield[1:]) <= 3, red_shield
    # shielding does not buy safety by standing still: both end with the same return from the start area
    assert shielded.start_return(n - 1) > 0.5
    assert abs(shielded.start_return(n - 1) - plain.start_return(n - 1)) < 0.05


def test_trajectory_of_the_final_policy_reaches_the_target(runs):
    plain, shielded = runs
    env = shielded.env
    start = env.cell_start_states()[env.start_mask.ravel()][0]
    path = env.trajectory(shielded.policies[-1], start)
    assert env.start_mask[path[0][1], path[0][0]] and env.target_mask[path[-1][1], path[-1][0]]
    assert not env.hazard[path[:, 1], path[:, 0]].any()
    assert len(env.trajectory(shielded.policies[0], start, max_steps=7)) == 7  # argmax of uniform pi_0: stand still


def test_reproducible(small):
    a = run_toy(small, shielded=True, n_iters=1, n_episodes=5, seed=3).cost_values
    b = run_toy(small, shielded=True, n_iters=1, n_episodes=5, seed=3).cost_values
    c = run_toy(small, shielded=True, n_iters=1, n_episodes=5, seed=4).cost_values
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_bad_layout():
    with pytest.raises(ValueError):
        ToyGrid(("S..", "..."))  # no target
    with pytest.raises(ValueError):
        ToyGrid(("S.T", ".."))
