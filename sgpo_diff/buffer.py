"""Rollout storage (time x env arrays) and GAE(lambda) for reward and cost.

Per step t and env i the buffer holds s_t (normalised, as the policy saw it), the sampled action a_t ~ pi(.|s_t),
the executed action a*_t (the correction step's output; for SGPO the safeguard's, eq. 9) and the correction
step's whole record (``sg``: a*, k*, ..., see ``sgpo_diff.correction.CorrectionRecord``), r_t, the cost
c_t = c(s_{t+1}) (eq. 3), c_step(s_t), c_step(s_{t+1}), the CV indicator, the episode-end flags and, where an
episode terminated, the steps it had left to its time limit (for the absorbing terminal cost, costs.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from sgpo_diff.correction import CorrectionRecord
from sgpo_diff.costs import absorbing_tail, check_terminal_cost


def gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, ends: np.ndarray, gamma: float,
        lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(lambda) over a (T, N) batch; returns (advantages, returns = advantages + values).

    delta_t = r_t + gamma V(s_{t+1}) - V(s_t), A_t = delta_t + gamma lam (1 - end_t) A_{t+1}.
    ``next_values[t]`` is V(s_{t+1}) of the same episode: 0 after a termination, V(final obs) after a truncation
    (bootstrap), V(s_T) at the end of the batch. ``ends[t]`` (terminated or truncated) cuts the recursion.
    """
    T = rewards.shape[0]
    adv = np.zeros_like(rewards, dtype=np.float64)
    last = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in reversed(range(T)):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - ends[t]) * last
        adv[t] = last
    return adv, adv + values


@dataclass
class RolloutBuffer:
    """Fixed-size (T, N) storage filled by ``rollout.Collector``; ``T * N`` env steps per epoch."""

    T: int
    N: int
    obs_dim: int
    act_dim: int
    obs: np.ndarray = field(init=False)
    obs_renormalized: np.ndarray = field(init=False)
    act: np.ndarray = field(init=False)
    act_exec: np.ndarray = field(init=False)
    sg: CorrectionRecord = field(init=False)
    rew: np.ndarray = field(init=False)
    cost: np.ndarray = field(init=False)
    c_step: np.ndarray = field(init=False)
    next_c_step: np.ndarray = field(init=False)
    cv: np.ndarray = field(init=False)
    terminated: np.ndarray = field(init=False)
    truncated: np.ndarray = field(init=False)
    steps_left: np.ndarray = field(init=False)
    final_obs: dict[tuple[int, int], np.ndarray] = field(init=False)
    last_obs: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        T, N = self.T, self.N
        self.obs = np.zeros((T, N, self.obs_dim), np.float32)  # s_t as the rollout's policy saw it
        # s_t normalised again after the normaliser absorbed this epoch: what the next rollout will feed to
        # models fitted on this epoch (e.g. SGPO's look-ahead networks inside the safeguard)
        self.obs_renormalized = np.zeros((T, N, self.obs_dim), np.float32)
        self.act = np.zeros((T, N, self.act_dim), np.float32)
        self.act_exec = np.zeros((T, N, self.act_dim), np.float32)
        self.sg = CorrectionRecord.zeros((T, N), self.act_dim)  # what the correction step did at each step
        for name in ("rew", "cost", "c_step", "next_c_step", "cv"):
            setattr(self, name, np.zeros((T, N), np.float64))
        self.terminated = np.zeros((T, N), bool)
        self.truncated = np.zeros((T, N), bool)
        self.steps_left = np.zeros((T, N), np.float64)  # where terminated: steps to the time limit (inf: none)
        self.final_obs = {}  # (t, i) -> normalised s_{t+1} where the episode was truncated at step t
        self.last_obs = np.zeros((N, self.obs_dim), np.float32)  # normalised s_T, for the bootstrap

    def next_values(self, value_fn, values: np.ndarray, terminal_values: np.ndarray | None = None) -> np.ndarray:
        """V(s_{t+1}) per step for GAE: ``terminal_values`` (default 0) after termination, V(final obs) after
        truncation, V(s_T) at the end of the batch."""
        nxt = np.zeros_like(values)
        nxt[:-1] = values[1:]
        nxt[-1] = value_fn(self.last_obs)
        nxt[self.truncated] = 0.0
        if self.final_obs:
            keys = list(self.final_obs)
            v = value_fn(np.stack([self.final_obs[k] for k in keys]))
            for k, vk in zip(keys, v):
                nxt[k] = vk
        nxt[self.terminated] = 0.0 if terminal_values is None else terminal_values[self.terminated]
        return nxt

    def terminal_cost_values(self, gamma: float) -> np.ndarray:
        """V_C after each termination for an absorbing terminal state (costs.absorbing_tail): the terminal cost
        c_t = c(s_{t+1}) repeated for the steps left to the time limit; 0 where the episode did not terminate."""
        return np.where(self.terminated, absorbing_tail(self.cost, self.steps_left, gamma), 0.0)


@dataclass
class Batch:
    """Flattened epoch data for an update (first dimension T * N, time-major): torch tensors, and for the
    safeguard's diagnostics the correction step's record and the CV outcomes as float64 numpy arrays."""

    obs: torch.Tensor
    act: torch.Tensor
    act_exec: torch.Tensor
    logp: torch.Tensor
    adv: torch.Tensor
    cost_adv: torch.Tensor
    ret: torch.Tensor
    cost_ret: torch.Tensor
    c_step: torch.Tensor  # c_step(s_t), for SGPO's safeguard rows
    jc: float          # J_C estimate of the current policy (see costs.py and docs/training.md)
    cost_limit: float  # D = d / (1 - gamma)
    gamma: float
    sg: CorrectionRecord | None = None      # the correction step's record of each step (buffer.sg, flattened)
    cv: np.ndarray | None = None           # the CV indicator of each step
    next_c_step: np.ndarray | None = None  # c_step(s_{t+1})


def make_batch(buf: RolloutBuffer, value_fn, cost_value_fn, log_prob_fn, gamma: float, lam: float, cost_lam: float,
               jc: float, cost_limit: float, terminal_cost: str = "absorbing") -> Batch:
    """GAE for reward and cost, flattened; reward advantages standardised, cost advantages only centred
    (their scale enters the CPO constraint). ``log_prob_fn(obs, act)``: log pi_k(a|s) of the policy that collected
    the rollout, computed here in torch (so that the ratios are exactly 1 at theta_k). ``terminal_cost``: the
    cost-to-go after a termination, ``absorbing`` (the terminal state's cost goes on to the time limit) or ``zero``;
    the reward's is always 0."""
    check_terminal_cost(terminal_cost)
    v = value_fn(buf.obs.reshape(-1, buf.obs_dim)).reshape(buf.T, buf.N)
    vc = cost_value_fn(buf.obs.reshape(-1, buf.obs_dim)).reshape(buf.T, buf.N)
    ends = (buf.terminated | buf.truncated).astype(np.float64)
    adv, ret = gae(buf.rew, v, buf.next_values(value_fn, v), ends, gamma, lam)
    tail = buf.terminal_cost_values(gamma) if terminal_cost == "absorbing" else None
    cadv, cret = gae(buf.cost, vc, buf.next_values(cost_value_fn, vc, tail), ends, gamma, cost_lam)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    cadv = cadv - cadv.mean()

    def t(x: np.ndarray, *shape: int) -> torch.Tensor:
        return torch.as_tensor(x.reshape(buf.T * buf.N, *shape), dtype=torch.float32)

    obs, act = t(buf.obs, buf.obs_dim), t(buf.act, buf.act_dim)
    with torch.no_grad():
        logp = log_prob_fn(obs, act)
    n = buf.T * buf.N
    return Batch(obs=obs, act=act, act_exec=t(buf.act_exec, buf.act_dim), logp=logp, adv=t(adv), cost_adv=t(cadv),
                 ret=t(ret), cost_ret=t(cret), c_step=t(buf.c_step), jc=jc, cost_limit=cost_limit, gamma=gamma,
                 sg=buf.sg.reshape(n), cv=buf.cv.reshape(n), next_c_step=buf.next_c_step.reshape(n))
