"""Costs, the trajectory-wise limit and the score of the paper.

    c(s)      = sigmoid(k * c_step(s)),  k the sharpness (config key cost_sharpness; the paper: 10)   (eq. 3)
    J_C(pi)   = E[ sum_t gamma^t c_t ]  <=  d / (1 - gamma)        (eq. 2, 5; d per step)
    d_step    = -sigma * Phi^-1(1 - eps)                           (eq. 6)
    score     = sum_t r_t / (1 + sum_t CV_t)   per episode         (eq. 14)
    V_C(s_T)  = c_T (1 - gamma^R) / (1 - gamma)   after a termination at s_T, R steps before the time limit

The last line is the absorbing terminal state (config key ``terminal_cost: absorbing``, the default): an episode
that ends early stays in its terminal state and keeps paying its cost until the time limit, so ending an episode
at an obstacle never makes the future cost free. ``terminal_cost: zero`` keeps the usual V_C(s_T) = 0.

Convention used throughout the training stack: the cost of step t is c_t = c(s_{t+1}), the cost of the state the
transition lands in, computed from the ``info["c_step"]`` that ``env.step`` returns (the Safety-Gym convention:
the cost is paid for the step that entered the hazard). J_C then differs from the paper's sum over c(s_t) only by
the policy-independent c(s_0) and a factor gamma.
"""

from __future__ import annotations

import math

import numpy as np

D_PER_STEP = 0.025      # section V-B: Safety Gym's 25 CVs per 1000-step episode
D_STEP_DEFAULT = -0.1   # section V-B: the step-wise limit d_step in simulation (config key d_step)


def safe_set_sharpness(d: float = D_PER_STEP, d_step: float = D_STEP_DEFAULT) -> float:
    """The smallest K with sigmoid(K d_step) <= d: every state of the safeguard's safe set c_step <= d_step then
    costs at most the per-step limit d, so a policy that the safeguard keeps in it meets the trajectory-wise
    constraint. K = ln((1 - d) / d) / |d_step| (36.6 for d = 0.025, d_step = -0.1; 18.3 for d_step = -0.2)."""
    if not 0.0 < d < 0.5 or not d_step < 0.0:
        raise ValueError(f"need 0 < d < 0.5 and d_step < 0, got d={d}, d_step={d_step}")
    return math.log((1.0 - d) / d) / -d_step


# K of eq. 3 by default: safe_set_sharpness() rounded up to 40 (the paper's 10 makes the safe set's boundary cost
# sigmoid(-1) = 0.27, eleven times d); docs/envs.md, "The cost and the safe set".
SHARPNESS_DEFAULT = 40.0


def cost_from_c_step(c_step: np.ndarray | float, sharpness: float = SHARPNESS_DEFAULT) -> np.ndarray:
    """c = sigmoid(k c_step) (eq. 3; k the sharpness), as 0.5 (1 + tanh(k c_step / 2)): stable, and c_step = -inf
    gives 0. (K elsewhere in the project is the number of safeguard rows.)"""
    return 0.5 * (1.0 + np.tanh(0.5 * sharpness * np.asarray(c_step, dtype=np.float64)))


def cost_limit(d: float = D_PER_STEP, gamma: float = 0.99) -> float:
    """The discounted limit D = d / (1 - gamma) on J_C for a per-step limit d."""
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    return d / (1.0 - gamma)


def d_step_from_sigma_eps(sigma: float, eps: float) -> float:
    """d_step = -sigma * Phi^-1(1 - eps) (eq. 6): P(c_step > 0) <= eps for c_step ~ N(mean, sigma^2)."""
    if not 0.0 < eps < 1.0 or sigma <= 0.0:
        raise ValueError(f"need sigma > 0 and 0 < eps < 1, got sigma={sigma}, eps={eps}")
    # imported here, not at the top: scipy.stats takes a second to import, on every command line
    from scipy.stats import norm

    return float(-sigma * norm.ppf(1.0 - eps))


def discounted_sum(x: np.ndarray, gamma: float) -> float:
    """sum_t gamma^t x_t of one episode's sequence."""
    x = np.asarray(x, dtype=np.float64)
    return float(np.sum(x * gamma ** np.arange(len(x))))


def score(episode_return: float, episode_cv: float) -> float:
    """Score of one episode (eq. 14): return / (1 + number of constraint violations)."""
    return float(episode_return) / (1.0 + float(episode_cv))


TERMINAL_COSTS = ("absorbing", "zero")  # config key terminal_cost: the cost-to-go after a termination


def check_terminal_cost(terminal_cost: str) -> str:
    if terminal_cost not in TERMINAL_COSTS:
        raise ValueError(f"terminal_cost must be one of {', '.join(TERMINAL_COSTS)}, got {terminal_cost!r}")
    return terminal_cost


def absorbing_steps(steps_left: np.ndarray | float, gamma: float) -> np.ndarray:
    """The steps an absorbing terminal state is counted for: the R steps left to the time limit, or, where the
    env has none (R = inf), the effective horizon 1 / (1 - gamma)."""
    r = np.asarray(steps_left, dtype=np.float64)
    return np.where(np.isfinite(r), np.maximum(r, 0.0), 1.0 / (1.0 - gamma))


def absorbing_tail(terminal_cost: np.ndarray | float, steps_left: np.ndarray | float, gamma: float) -> np.ndarray:
    """V_C of an absorbing terminal state: sum_{k < R} gamma^k c_T = c_T (1 - gamma^R) / (1 - gamma), R the steps
    left to the time limit (R = inf: c_T / (1 - gamma); R = 0: 0)."""
    r = np.maximum(np.asarray(steps_left, dtype=np.float64), 0.0)
    return np.asarray(terminal_cost, dtype=np.float64) * (1.0 - gamma**r) / (1.0 - gamma)


def jc_rate_estimate(costs: np.ndarray, gamma: float, terminal_costs: np.ndarray | None = None,
                     steps_left: np.ndarray | None = None) -> float:
    """J_C estimate from the epoch's per-step costs: mean_t c_t / (1 - gamma).

    This is J_C = E_{s ~ d_pi}[c] / (1 - gamma) with the batch's state distribution in place of the discounted
    one d_pi: it weights every step of an episode equally (as Safety Gym's per-episode limit does), where the
    Monte Carlo sum from s_0 (``jc_episode_estimate``) only sees the first ~1 / (1 - gamma) steps.

    With absorbing terminations, ``terminal_costs`` c_T and ``steps_left`` R of each termination in the batch:
    every terminated episode counts as if it had gone on in its terminal state to the time limit,
    (sum_t c_t + sum_T R c_T) / (steps + sum_T R) / (1 - gamma) (R of ``absorbing_steps``).
    """
    total, n = float(np.sum(costs)), float(np.size(costs))
    if terminal_costs is not None and np.size(terminal_costs):
        r = absorbing_steps(steps_left, gamma)
        total += float(np.sum(r * np.asarray(terminal_costs, dtype=np.float64)))
        n += float(np.sum(r))
    return total / n / (1.0 - gamma)


def jc_episode_estimate(episode_disc_costs: list[float]) -> float:
    """J_C estimate as the mean of sum_t gamma^t c_t over episodes that started at s_0 ~ rho (nan if none)."""
    return float(np.mean(episode_disc_costs)) if len(episode_disc_costs) else math.nan
