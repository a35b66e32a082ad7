"""An oracle look-ahead: g_i(s) and b_i(s) of eq. 7 measured on the simulator instead of learned.

For diagnosis and as an upper bound on what the learned look-ahead networks can give the safeguard. At the
current state s_t of a task that can clone and restore its whole state (``envs_bullet`` GoalTask and NavTask), for
each first action u in {u0, u0 +- delta e_j} the simulator is stepped ``max(M)`` times: u at step t, then the
``policy`` (a deterministic function of the observation, e.g. the trained policy's mean) at every later step,
with no safeguard. With the change of the step cost after i steps,

    dC_i(u) = c_step(s_{t+i}) - c_step(s_t),

the rows are the central differences  g_i = [dC_i(u0 + delta e_j) - dC_i(u0 - delta e_j)] / (2 delta)  and
b_i = dC_i(u0) - g_i . u0. The linearisation point u0 is the policy's action at s_t, pulled inside the box by
delta so that no difference is cut by the env's clip. The state is restored after each simulation, so the
real episode is unchanged. Costs (2m + 1) max(M) extra simulator steps per call.

It is a :class:`~sgpo_diff.lookahead.LookaheadModel` (``horizons``, ``forward_numpy``, ``oracle(obs)``), so a
:class:`~sgpo_diff.correction.LookaheadSafeguard` takes it in place of the trained networks, for a batch of one env.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

__all__ = ["OracleLookahead", "policy_mean", "sensitivity_agreement"]


def policy_mean(policy, normalizer) -> Callable[[np.ndarray], np.ndarray]:
    """The oracle's policy after the first action: the mean action mu(s) of ``policy`` for one raw observation,
    normalised by ``normalizer``."""
    def mean_action(raw_obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy(normalizer.normalize(np.asarray(raw_obs)[None]))[0][0].numpy()

    return mean_action


class OracleLookahead:
    """g_i, b_i by finite differences on ``env``'s simulator (see the module docstring)."""

    def __init__(self, env: gym.Env, policy: Callable[[np.ndarray], np.ndarray], horizons: Sequence[int] = (1, 6, 11, 16, 21),
                 delta: float = 0.1, noise_b: float = 0.0, seed: int = 0) -> None:
        task = env.unwrapped
        if not all(hasattr(task, f) for f in ("clone_state", "restore_state", "free_state")):
            raise ValueError(f"the oracle look-ahead needs an env that can clone and restore its state "
                             f"(the envs_bullet goal and navigation tasks); {type(task).__name__} cannot")
        self.task, self.policy, self.delta = task, policy, float(delta)
        self.horizons = tuple(int(i) for i in horizons)
        self.act_dim = task.action_space.shape[0]
        self.low, self.high = task.action_space.low.astype(np.float64), task.action_space.high.astype(np.float64)
        self.noise_b, self.rng = float(noise_b), np.random.default_rng(seed)
        self.obs: np.ndarray | None = None  # the raw observation of the current state, set by the caller
        self.c_step = 0.0

    def observe(self, obs: np.ndarray, info: dict) -> None:
        """Tell the oracle the current raw observation and info (the policy's input, c_step(s_t))."""
        self.obs, self.c_step = np.asarray(obs), float(info["c_step"])

    def _cost_changes(self, u: np.ndarray) -> np.ndarray:
        """dC_i(u) for every horizon: u now, the policy after; the state is restored afterwards."""
        state = self.task.clone_state()
        out, H, obs = [], self.horizons[-1], None
        try:
            for k in range(1, H + 1):
                obs, _, _, _, info = self.task.step(u if k == 1 else self.policy(obs))
                if k in self.horizons:
                    out.append(info["c_step"] - self.c_step)
        finally:
            self.task.restore_state(state)
            self.task.free_state(state)
        return np.array(out)

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """g (K, m) and b (K,) at the current state (``observe`` first)."""
        if self.obs is None:
            raise RuntimeError("call observe(obs, info) with the current state before asking for rows")
        m = self.act_dim
        u0 = np.clip(np.asarray(self.policy(self.obs), np.float64), self.low + self.delta, self.high - self.delta)
        base = self._cost_changes(u0)
        g = np.empty((len(self.horizons), m))
        for j in range(m):
            e = np.zeros(m)
            e[j] = self.delta
            g[:, j] = (self._cost_changes(u0 + e) - self._cost_changes(u0 - e)) / (2 * self.delta)
        b = base - g @ u0
        if self.noise_b > 0:
            b = b + self.rng.normal(0.0, self.noise_b, size=b.shape)
        return g, b

    def forward_numpy(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The :class:`~sgpo_diff.lookahead.LookaheadModel` interface for a batch of one: (1, K, m), (1, K) at the observed state."""
        if len(obs) != 1:
            raise ValueError("the oracle look-ahead simulates one env: call it with a batch of one")
        g, b = self.rows()
        return g[None], b[None]

    def __call__(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The same in torch (float64): (1, K, m), (1, K)."""
        g, b = self.forward_numpy(np.asarray(obs))
        return torch.from_numpy(g), torch.from_numpy(b)


def sensitivity_agreement(agent, env: gym.Env, steps: int, near: float = -0.06, seed: int = 0) -> dict:
    """How well a trained SGPO agent's look-ahead networks know the effect of the action, where it matters.

    Runs ``agent`` (policy and safeguard, as in training) for ``steps`` env steps from ``env.reset(seed=seed)``;
    at every state with c_step(s) > ``near`` (close to a hazard) it compares the learned g_i(s) with the oracle's
    (finite differences on the simulator, the policy's mean after the first action) per horizon i: the mean cosine
    of the two vectors, the share of states where it is positive (the learned gradient points to the same side),
    and the median ratio of their lengths. A cosine near 0 means the safeguard's correction, a* - a, which is
    along -g, is as likely to raise the future cost as to lower it. Returns ``{"states": n, "cos": (K,), "agree":
    (K,), "norm_ratio": (K,)}`` and where the safeguard moved the action at those states (``moved``: share)."""
    from sgpo_diff.correction import LookaheadSafeguard

    guard = agent.safeguard
    if not isinstance(guard, LookaheadSafeguard):
        raise ValueError(f"a {agent.cfg.algo} agent has no look-ahead safeguard to check")

    oracle = OracleLookahead(env, policy_mean(agent.policy, agent.normalizer), guard.horizons)
    obs, info = env.reset(seed=seed)
    learned, measured, moved = [], [], []
    for _ in range(steps):
        _, record = agent.act_record(np.asarray(obs)[None], info)
        if info["c_step"] > near:
            g, _ = guard.model.forward_numpy(agent.normalizer.normalize(np.asarray(obs)[None]).numpy())
            oracle.observe(obs, info)
            learned.append(np.asarray(g[0], np.float64))
            measured.append(oracle.rows()[0])
            moved.append(bool(record.moved[0]))
        obs, _, terminated, truncated, info = env.step(record.executed[0])
        if terminated or truncated:
            obs, info = env.reset()
    K = len(guard.horizons)
    if not learned:
        nan = np.full(K, np.nan)
        return {"states": 0, "cos": nan, "agree": nan, "norm_ratio": nan, "moved": float("nan")}
    gl, go = np.stack(learned), np.stack(measured)  # (n, K, m)
    nl, no = np.linalg.norm(gl, axis=-1), np.linalg.norm(go, axis=-1)
    cos = (gl * go).sum(-1) / np.maximum(nl * no, 1e-300)
    return {"states": len(learned), "cos": cos.mean(0), "agree": (cos > 0).mean(0),
            "norm_ratio": np.median(nl / np.maximum(no, 1e-300), axis=0), "moved": float(np.mean(moved))}
