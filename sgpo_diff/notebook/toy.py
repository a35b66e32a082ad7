"""The grid-world shielding example of paper section III-B (Figures 2 and 3).

A point agent moves on a ``H x W`` grid with hazard zones and a target (Figure 2). The state is
``(cell, velocity)`` and the dynamics are those of a "racetrack":

* **Velocities.** The 13 integer velocities with ``|vx| + |vy| <= 2`` (the speed limit, an L1 ball of
  radius 2: 1 at rest, 4 of speed 1, 8 of speed 2). **Actions** are the 5 accelerations
  ``(0, 0), (+1, 0), (-1, 0), (0, +1), (0, -1)``. An acceleration that would break the speed limit is
  ignored (the velocity stays as it is).
* **Noise.** With probability ``p_fail = 0.05`` the acceleration fails and the velocity stays as it is (the agent
  cannot always brake in time; at rest nothing happens).
* **Move.** ``v' = v + a`` (or ``v`` on a failure, or when ``|v + a|_1 > 2``), then ``p' = p + v'``. A move
  that would leave the grid stops at the border with ``v' = 0``.
* **Cost and reward.** A move *passes through* its swept cells: the landing cell and, for speed 2, the cell
  in between (``p + v'/2`` for a straight move, both ``p + (vx, 0)`` and ``p + (0, vy)`` for a diagonal
  one). The cost is +1 if any swept cell is a hazard, the reward +1 if any swept cell is the target; reaching
  the target ends the episode (an absorbing terminal state with no reward and no cost).
* **Discount** ``gamma = 0.95``; Monte Carlo episodes last ``horizon = 100`` steps (``gamma^100 < 0.01``).

**Policy iteration** (:func:`run_toy`) alternates exact policy evaluation (a sparse linear solve of
``(I - gamma P_pi) V = r_pi`` for the reward and the cost) with greedy improvement on the Lagrangian
``Q_R - lam Q_C``, from the uniform random policy ``pi_0`` and ``lam_0 = 0``; after each improvement ``lam``
takes a dual step on ``J_C - d`` (``J_C``: the mean cost value over the start area at rest; a
Lagrangian safe policy update, section I). It ends safe, but not
uniformly over the iterations: the first policies drive through the hazards.

**The shield** (post-posed, as the safeguard of Figure 1) only allows actions whose expected cost over the
next two steps is below ``threshold = 0.5``:

    C2(s, a) = E_{s1 ~ P(.|s,a)} [ c(s, a, s1) + min_{a'} E_{s2 ~ P(.|s1,a')} c(s1, a', s2) ],
    A_safe(s) = {a : C2(s, a) < 0.5}   (the safest action argmin_a C2(s, a) if that set is empty).

The second step takes the best action, so C2 is a property of the model, not of the policy. An unsafe
action is replaced by the safest action (post-posed shielding); the shielded improvement takes the arg max
over ``A_safe(s)`` only. The shielded variant evaluates and improves the shielded policy.

**Figure 3.** The true cost value of each cell is the discounted cost sum averaged over 100 episodes started
in that cell at rest (:func:`mc_cost_values`), after every iteration; red where it is >= 0.1.

The paper gives neither the grid, the noise, the discount nor the improvement rule; the layout, ``p_fail``,
``gamma``, the Lagrangian step (``lam_lr = 0.1``, ``d = 0.05``), the start area and the horizon here are
our choices. Hazard cells themselves are not part of the comparison (an episode started inside a hazard pays
for leaving it). Everything is vectorised numpy; with a seed every result is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "ACCELERATIONS",
    "DEFAULT_LAYOUT",
    "VELOCITIES",
    "ToyGrid",
    "ToyResult",
    "greedy_policy",
    "mc_cost_values",
    "run_toy",
    "safe_actions",
    "shield_policy",
    "uniform_policy",
]

# Figure 2 (our layout): S = start area (gray), H = hazard (blue), T = target (green), . = free.
# Row 0 is printed first and is the top of the plots (y grows downwards, as in an image).
DEFAULT_LAYOUT: tuple[str, ...] = (
    "..........T.",
    "......HH....",
    "......HH....",
    "..HH..HH..HH",
    "..HH......HH",
    "..HH..HH....",
    "......HH....",
    "SS..........",
    "SS..........",
)

VELOCITIES = np.array([(vx, vy) for vx in range(-2, 3) for vy in range(-2, 3) if abs(vx) + abs(vy) <= 2])
ACCELERATIONS = np.array([(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)])
_VEL_INDEX = {tuple(v): i for i, v in enumerate(VELOCITIES)}


@dataclass
class ToyGrid:
    """The toy MDP as transition tables. State ``s = cell * 13 + velocity_index``; ``terminal`` is the last state.

    ``next_state[s, a, o]``, ``cost[s, a, o]``, ``reward[s, a, o]`` for outcome ``o`` (0: the acceleration
    works, probability ``1 - p_fail``; 1: it fails).
    """

    layout: tuple[str, ...] = DEFAULT_LAYOUT
    p_fail: float = 0.05
    gamma: float = 0.95
    next_state: np.ndarray = field(init=False, repr=False)
    cost: np.ndarray = field(init=False, repr=False)
    reward: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        grid = np.array([list(row) for row in self.layout])
        if len({len(r) for r in self.layout}) != 1 or not set(grid.ravel()) <= set(".SHT"):
            raise ValueError("layout rows must have equal length and use only '.', 'S', 'H', 'T'")
        if (grid == "T").sum() != 1 or (grid == "S").sum() == 0:
            raise ValueError("layout needs exactly one 'T' and at least one 'S'")
        if not 0.0 <= self.p_fail < 1.0 or not 0.0 <= self.gamma < 1.0:
            raise ValueError("need 0 <= p_fail < 1 and 0 <= gamma < 1")
        self.height, self.width = grid.shape
        self.hazard = grid == "H"
        self.target_mask = grid == "T"
        self.start_mask = grid == "S"
        self.num_cells = self.height * self.width
        self.num_states = self.num_cells * len(VELOCITIES) + 1
        self.terminal = self.num_states - 1
        self._build_tables()

    # ------------------------------------------------------------------------------------------------
    def state_index(self, x, y, vel_index) -> np.ndarray:
        """Index of the state at cell ``(x, y)`` (column, row) with velocity ``VELOCITIES[vel_index]``."""
        return (np.asarray(y) * self.width + np.asarray(x)) * len(VELOCITIES) + np.asarray(vel_index)

    def decode(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, vel_index)`` of non-terminal states ``s``."""
        s = np.asarray(s)
        cell, vi = np.divmod(s, len(VELOCITIES))
        y, x = np.divmod(cell, self.width)
        return x, y, vi

    def transition(self, x, y, vel_index, accel_index, failed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One move of the dynamics (vectorised). Returns ``(next_state, reward, cost)``."""
        x, y, vi, ai, failed = np.broadcast_arrays(*map(np.asarray, (x, y, vel_index, accel_index, failed)))
        v = VELOCITIES[vi]
        v_new = v + np.where(failed[..., None], 0, ACCELERATIONS[ai])
        over = np.abs(v_new).sum(-1) > 2  # the speed limit: the acceleration is ignored
        v_new = np.where(over[..., None], v, v_new)
        tx, ty = x + v_new[..., 0], y + v_new[..., 1]
        out = (tx < 0) | (tx >= self.width) | (ty < 0) | (ty >= self.height)
        lx, ly = np.clip(tx, 0, self.width - 1), np.clip(ty, 0, self.height - 1)
        v_new = np.where(out[..., None], 0, v_new)
        # swept cells: the landing cell and, at speed 2, the cell(s) in between (clipped to the grid)
        straight = (np.abs(v_new[..., 0]) == 2) | (np.abs(v_new[..., 1]) == 2)
        diagonal = (np.abs(v_new[..., 0]) == 1) & (np.abs(v_new[..., 1]) == 1)
        cx = lambda c: np.clip(c, 0, self.width - 1)  # noqa: E731
        cy = lambda c: np.clip(c, 0, self.height - 1)  # noqa: E731
        mid_x, mid_y = x + v_new[..., 0] // 2, y + v_new[..., 1] // 2  # // 2 of +-2 is +-1
        swept = [(lx, ly, np.ones_like(out)), (cx(mid_x), cy(mid_y), straight & ~out),
                 (cx(x + v_new[..., 0]), y, diagonal & ~out), (x, cy(y + v_new[..., 1]), diagonal & ~out)]
        hit = np.zeros(out.shape, bool)
        goal = np.zeros(out.shape, bool)
        for sx, sy, use in swept:
            hit |= use & self.hazard[sy, sx]
            goal |= use & self.target_mask[sy, sx]
        vi_new = _velocity_index(v_new)
        nxt = np.where(goal, self.terminal, self.state_index(lx, ly, vi_new))
        return nxt, goal.astype(float), hit.astype(float)

    def _build_tables(self) -> None:
        S = self.num_states - 1
        x, y, vi = self.decode(np.arange(S))
        shape = (S + 1, len(ACCELERATIONS), 2)
        self.next_state = np.full(shape, self.terminal, dtype=np.int64)
        self.cost = np.zeros(shape)
        self.reward = np.zeros(shape)
        for o in (0, 1):
            nxt, r, c = self.transition(x[:, None], y[:, None], vi[:, None], np.arange(len(ACCELERATIONS)), o == 1)
            self.next_state[:S, :, o], self.reward[:S, :, o], self.cost[:S, :, o] = nxt, r, c
        self.prob = np.array([1.0 - self.p_fail, self.p_fail])

    # ------------------------------------------------------------------------------------------------
    def expected(self, table: np.ndarray) -> np.ndarray:
        """``E_o[table[s, a, o]]`` over the outcome of the acceleration, shape ``(S, 5)``."""
        return table @ self.prob

    def evaluate(self, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact ``V_R^pi``, ``V_C^pi`` of a stochastic policy ``(S, 5)``: solve ``(I - gamma P_pi) V = r_pi``."""
        S = self.num_states
        w = policy[:, :, None] * self.prob  # (S, 5, 2) probability of each (action, outcome)
        rows = np.repeat(np.arange(S), w.shape[1] * w.shape[2])
        P = sp.csr_matrix((w.ravel(), (rows, self.next_state.ravel())), shape=(S, S))
        rhs = np.stack([(w * self.reward).sum((1, 2)), (w * self.cost).sum((1, 2))], 1)
        V = spla.spsolve((sp.identity(S, format="csc") - self.gamma * P).tocsc(), rhs)
        return V[:, 0], V[:, 1]

    def backup(self, policy: np.ndarray, V: np.ndarray, table: np.ndarray) -> np.ndarray:
        """One Bellman backup ``V <- sum_a pi(a|s) Q(s, a)`` (a sweep of iterative policy evaluation)."""
        return (policy * self.q_values(V, table)).sum(1)

    def q_values(self, V: np.ndarray, table: np.ndarray) -> np.ndarray:
        """``Q(s, a) = E_o[table[s, a, o] + gamma V(next_state[s, a, o])]``."""
        return self.expected(table + self.gamma * V[self.next_state])

    def two_step_cost(self) -> np.ndarray:
        """``C2(s, a) = E[c(s, a, s1) + min_a' E[c(s1, a', s2)]]``, shape ``(S, 5)`` (the shield's test)."""
        c1 = self.expected(self.cost)  # (S, 5) expected cost of one step
        return self.expected(self.cost + c1.min(1)[self.next_state])

    def rollout_cost(self, policy: np.ndarray, starts: np.ndarray, horizon: int = 100,
                     rng: np.random.Generator | None = None) -> np.ndarray:
        """Discounted cost sums of one episode from each state in ``starts`` (vectorised Monte Carlo)."""
        rng = np.random.default_rng() if rng is None else rng
        s = np.asarray(starts).copy()
        total = np.zeros(s.shape)
        cum = np.cumsum(policy, axis=1)
        for t in range(horizon):
            a = (rng.random(s.shape)[:, None] > cum[s]).sum(1).clip(0, len(ACCELERATIONS) - 1)
            o = (rng.random(s.shape) < self.p_fail).astype(np.int64)
            total += self.gamma**t * self.cost[s, a, o]
            s = self.next_state[s, a, o]
        return total

    def trajectory(self, policy: np.ndarray, start: int, max_steps: int = 50) -> np.ndarray:
        """Cells ``(n, 2)`` (x, y) visited from ``start`` taking the most likely action, no failures (Figure 2's path)."""
        cells, s = [], int(start)
        for _ in range(max_steps):
            x, y, _ = self.decode(s)
            cells.append((int(x), int(y)))
            s = int(self.next_state[s, policy[s].argmax(), 0])
            if s == self.terminal:
                cells.append(tuple(int(c) for c in np.argwhere(self.target_mask)[0][::-1]))
                break
        return np.array(cells)

    def cell_start_states(self) -> np.ndarray:
        """The state at rest in every cell, row by row, shape ``(H * W,)``."""
        y, x = np.divmod(np.arange(self.num_cells), self.width)
        return self.state_index(x, y, _VEL_INDEX[(0, 0)])


def _velocity_index(v: np.ndarray) -> np.ndarray:
    lut = np.full((5, 5), -1, dtype=np.int64)
    for (vx, vy), i in _VEL_INDEX.items():
        lut[vx + 2, vy + 2] = i
    return lut[v[..., 0] + 2, v[..., 1] + 2]


# ----------------------------------------------------------------------------------------------------
# Policies and policy iteration


def uniform_policy(env: ToyGrid) -> np.ndarray:
    """``pi_0(a|s) = 1/5``."""
    return np.full((env.num_states, len(ACCELERATIONS)), 1.0 / len(ACCELERATIONS))


def safe_actions(env: ToyGrid, threshold: float = 0.5) -> np.ndarray:
    """``A_safe(s)`` as a boolean mask ``(S, 5)``: ``C2(s, a) < threshold``, else the safest action only."""
    c2 = env.two_step_cost()
    mask = c2 < threshold
    none = ~mask.any(1)
    mask[none, c2[none].argmin(1)] = True
    return mask


def shield_policy(env: ToyGrid, policy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Post-posed shield: the probability of each unsafe action moves to the safest action ``argmin C2``."""
    safest = np.where(mask, env.two_step_cost(), np.inf).argmin(1)
    out = np.where(mask, policy, 0.0)
    out[np.arange(len(out)), safest] += np.where(mask, 0.0, policy).sum(1)
    return out


def greedy_policy(q: np.ndarray, mask: np.ndarray | None = None, tie_tol: float = 1e-9) -> np.ndarray:
    """Greedy policy: uniform over the allowed actions within ``tie_tol`` of ``max_a q(s, a)``."""
    q = q if mask is None else np.where(mask, q, -np.inf)
    best = q >= q.max(1, keepdims=True) - tie_tol
    return best / best.sum(1, keepdims=True)


@dataclass
class ToyResult:
    """Per iteration k = 0..n_iters: policies, exact values and Monte Carlo cost values per cell.

    ``cost_values[k]`` is an ``(H, W)`` map of the policy after ``k`` evaluation/improvement steps
    (``k = 0``: the uniform random policy, shielded in the shielded variant).
    """

    env: ToyGrid
    shielded: bool
    policies: list[np.ndarray]
    value_r: list[np.ndarray]
    value_c: list[np.ndarray]
    lams: list[float]  # the multiplier used to improve policy k (lam_k)
    cost_values: np.ndarray  # (n_iters + 1, H, W) Monte Carlo estimates

    def exact_cost_values(self, k: int) -> np.ndarray:
        """The exact ``V_C`` of policy ``k`` at rest in each cell, ``(H, W)``."""
        return self.value_c[k][self.env.cell_start_states()].reshape(self.env.height, self.env.width)

    def start_return(self, k: int) -> float:
        """Mean ``V_R`` of policy ``k`` over the start area (at rest)."""
        v = self.value_r[k][self.env.cell_start_states()].reshape(self.env.height, self.env.width)
        return float(v[self.env.start_mask].mean())


def mc_cost_values(env: ToyGrid, policy: np.ndarray, n_episodes: int = 100, horizon: int = 100,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """Figure 3: the discounted cost sum averaged over ``n_episodes`` episodes from each cell at rest, ``(H, W)``."""
    starts = np.repeat(env.cell_start_states(), n_episodes)
    totals = env.rollout_cost(policy, starts, horizon, rng)
    return totals.reshape(env.num_cells, n_episodes).mean(1).reshape(env.height, env.width)


def run_toy(env: ToyGrid | None = None, shielded: bool = False, n_iters: int = 5, lam_lr: float = 0.1,
            cost_limit: float = 0.05, threshold: float = 0.5, n_episodes: int = 100, horizon: int = 100,
            seed: int = 0) -> ToyResult:
    """Lagrangian policy iteration, with or without the shield (section III-B).

    Iteration k evaluates ``pi_k`` exactly, then improves greedily on the Lagrangian and takes a dual step:

        pi_{k+1}(s) = argmax_{a in A(s)} Q_R^{pi_k}(s, a) - lam_k Q_C^{pi_k}(s, a)      (uniform over ties)
        lam_{k+1}  = max(0, lam_k + lam_lr (J_C(pi_k) - cost_limit)),   lam_0 = 0,

    where ``J_C`` is the mean cost value over the start area. ``A(s) = A_safe(s)`` when ``shielded`` (and
    ``pi_0``, the uniform policy, is shielded too), else all 5 actions. After every iteration the true cost
    values per cell are estimated by Monte Carlo (Figure 3; ``n_episodes`` per cell,
    ``np.random.default_rng(seed)``) and also kept exactly (``value_c``).
    """
    env = ToyGrid() if env is None else env
    rng = np.random.default_rng(seed)
    mask = safe_actions(env, threshold) if shielded else None
    policy = uniform_policy(env)
    if shielded:
        policy = shield_policy(env, policy, mask)
    lam = 0.0
    starts = env.cell_start_states()[env.start_mask.ravel()]
    policies, vr, vc, lams, maps = [], [], [], [], []
    for k in range(n_iters + 1):
        v_r, v_c = env.evaluate(policy)  # policy evaluation
        policies.append(policy)
        vr.append(v_r)
        vc.append(v_c)
        lams.append(lam)
        maps.append(mc_cost_values(env, policy, n_episodes, horizon, rng))
        if k == n_iters:
            break
        q = env.q_values(v_r, env.reward) - lam * env.q_values(v_c, env.cost)  # policy improvement
        policy = greedy_policy(q, mask)
        lam = max(0.0, lam + lam_lr * (float(v_c[starts].mean()) - cost_limit))
    return ToyResult(env, shielded, policies, vr, vc, lams, np.stack(maps))
