"""Recovery RL (Thananjeyan et al. 2021, "Recovery RL: Safe Reinforcement Learning with Learned Recovery Zones";
the paper's baseline [14], section V-C), model-free recovery, online only.

Three pieces (Thananjeyan et al., section IV):

* the safety critic Q_risk(s, a) = sigmoid(f(s, a)), the discounted probability of a future constraint violation
  under the executed (composite) policy, fitted by Adam on the Bellman targets (their eq. 2)

      y = cv + (1 - cv) gamma_risk (1 - terminated) max_j Q'_j(s', a'),    a' ~ pi_exec(.|s'),

  with cv in {0, 1} the step's constraint violation (``info["cost"]``), twin critics and Polyak-averaged target
  critics Q'_j (pessimistic max over the twins), the loss sum_j (Q_j(s, a*) - y)^2 on the executed action a*;
* the recovery policy pi_rec(s) (deterministic, squashed into the action box) that minimises
  max_j Q_j(s, pi_rec(s)) by gradient descent (model-free recovery, their section IV-B);
* the switch (the rollout's correction step, their eq. 1): the task policy proposes a ~ pi_task(.|s) and

      a* = a             if Q_risk(s, clip(a)) <= eps_risk,
      a* = pi_rec(s) + n otherwise,    n ~ N(0, rec_noise^2) (exploration of the recovery policy).

The task policy is trained with the project's PPO (``algos/ppo.py``) on the proposed actions a and the rewards
of the executed transitions, as in Recovery RL, where the task policy learns from (s, a_task, r, s').

Deviations from the original (which used SAC for the task policy and DDPG-style recovery on every env step):

1. Online only: no offline pre-training of Q_risk and pi_rec on demonstrations of constraint violations (the
   paper's comparison is online; section V-C). Until the first fit (end of epoch 1) the switch is off.
2. The task policy is on-policy PPO (shared with the other baselines), not SAC; its updates are once per epoch.
3. Q_risk and pi_rec are updated ``rrl_updates`` times per epoch on minibatches of a FIFO replay of the last
   ``rrl_replay_size`` executed transitions, not once per env step.
4. Observations are the run's running-normalised ones (frozen within an epoch); replayed transitions of earlier
   epochs keep the normalisation they were collected with.
5. The next action a' of the target is drawn from the current composite policy (task sample, switched to the
   recovery action where the online critic flags it) at fit time.
6. Without offline pre-training an untrained critic would output about 0.5 everywhere and flag every action; the
   critics' output biases start at logit(0.01), so Q_risk starts near 0.01 and rises where violations are seen.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from sgpo_diff.algos.ppo import PPO
from sgpo_diff.buffer import Batch, RolloutBuffer
from sgpo_diff.nn import GaussianPolicy, mlp, numpy_mlp

Q_PRIOR_LOGIT = -4.6


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def next_observations(buf: RolloutBuffer) -> np.ndarray:
    """s_{t+1} of the same episode for every (t, i) of the buffer: obs[t + 1], last_obs at t = T - 1, the
    truncated episode's final observation where it was truncated (after a termination the value is unused)."""
    nxt = np.empty_like(buf.obs)
    nxt[:-1] = buf.obs[1:]
    nxt[-1] = buf.last_obs
    for (t, i), o in buf.final_obs.items():
        nxt[t, i] = o
    return nxt


def qrisk_targets(cv: torch.Tensor, terminated: torch.Tensor, q_next: torch.Tensor, gamma_risk: float) -> torch.Tensor:
    """Bellman targets y = cv + (1 - cv) gamma_risk (1 - terminated) Q'(s', a') (Thananjeyan et al., eq. 2)."""
    return cv + (1.0 - cv) * gamma_risk * (1.0 - terminated) * q_next


def switch(q_task: np.ndarray, a_task: np.ndarray, a_rec: np.ndarray, eps_risk: float) -> np.ndarray:
    """The Recovery RL switch: the recovery action where Q_risk(s, a_task) > eps_risk, else the task action."""
    return np.where((q_task > eps_risk)[:, None], a_rec, a_task)


class RRL:
    """PPO task policy + safety critic Q_risk + recovery policy; ``corrector`` is the switch, ``fit_models`` the
    critic and recovery-policy fits after each epoch's PPO update."""

    columns = ["rrl_switch_frac", "rrl_qrisk_loss", "rrl_qrisk_mean", "rrl_rec_q", "rrl_replay"]

    def __init__(self, policy: GaussianPolicy, cfg, generator: torch.Generator, action_space):
        self.policy, self.cfg = policy, cfg
        self.task = PPO(policy, cfg, generator)
        obs_dim, act_dim = policy.mu[0].in_features, action_space.shape[0]
        self.low = np.asarray(action_space.low, np.float32)
        self.high = np.asarray(action_space.high, np.float32)
        self._low_t, self._high_t = torch.as_tensor(self.low), torch.as_tensor(self.high)
        hidden = list(cfg.hidden)
        self.qs = nn.ModuleList([mlp([obs_dim + act_dim, *hidden, 1]) for _ in range(2)])
        self.qs_targ = nn.ModuleList([mlp([obs_dim + act_dim, *hidden, 1]) for _ in range(2)])
        for q in self.qs:  # prior Q_risk = sigmoid(-4.6) = 0.01: "safe until violations are seen" (deviation 6)
            nn.init.constant_(q[-1].bias, Q_PRIOR_LOGIT)
        self.qs_targ.load_state_dict(self.qs.state_dict())
        self.rec = mlp([obs_dim, *hidden, act_dim], out_gain=0.01)
        self.q_opt = torch.optim.Adam(self.qs.parameters(), lr=cfg.rrl_lr)
        self.rec_opt = torch.optim.Adam(self.rec.parameters(), lr=cfg.rrl_lr)
        self.gen = torch.Generator().manual_seed(cfg.seed + 7_919)  # RRL's own: noise, minibatches, a'
        n = cfg.rrl_replay_size
        self.replay = {"obs": np.zeros((n, obs_dim), np.float32), "act": np.zeros((n, act_dim), np.float32),
                       "cv": np.zeros(n, np.float32), "term": np.zeros(n, np.float32),
                       "next_obs": np.zeros((n, obs_dim), np.float32)}
        self.ptr = self.size = 0
        self.fitted = False
        self._refresh()

    # ---------------------------------------------------------------- networks

    def rec_action(self, obs: torch.Tensor) -> torch.Tensor:
        """pi_rec(s) = low + (tanh(f(s)) + 1) / 2 (high - low), inside the action box."""
        return self._low_t + (torch.tanh(self.rec(obs)) + 1.0) * 0.5 * (self._high_t - self._low_t)

    @staticmethod
    def _q(nets: nn.ModuleList, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """max_j sigmoid(f_j(s, a)): the pessimistic twin estimate."""
        x = torch.cat([obs, act], -1)
        return torch.max(torch.sigmoid(nets[0](x)), torch.sigmoid(nets[1](x))).squeeze(-1)

    def q_risk(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self._q(self.qs, obs, act)

    def _refresh(self) -> None:
        """numpy snapshots of the critics and pi_rec for the rollout (they only change in fit_models)."""
        self._q_np = [numpy_mlp(q) for q in self.qs]
        self._rec_np = numpy_mlp(self.rec)

    # ---------------------------------------------------------------- the switch (rollout correction step)

    def corrector(self, obs: torch.Tensor, action: np.ndarray, c_step: np.ndarray) -> np.ndarray:
        a_task = np.clip(action, self.low, self.high)
        if not self.fitted:
            return a_task
        o = obs.numpy()
        x = np.concatenate([o, a_task], -1)
        q = np.maximum(_sigmoid(self._q_np[0](x)), _sigmoid(self._q_np[1](x)))[:, 0]
        a_rec = self.low + (np.tanh(self._rec_np(o)) + 1.0) * 0.5 * (self.high - self.low)
        if self.cfg.rrl_rec_noise > 0:
            a_rec = a_rec + self.cfg.rrl_rec_noise * torch.randn(a_rec.shape, generator=self.gen).numpy()
        return switch(q, a_task, np.clip(a_rec, self.low, self.high), self.cfg.rrl_eps_risk)

    # ---------------------------------------------------------------- updates

    def update(self, batch: Batch) -> dict[str, float]:
        """The task policy: PPO on the proposed actions (batch.act) and the reward advantages."""
        return self.task.update(batch)

    def _composite_action(self, obs: torch.Tensor) -> torch.Tensor:
        """a' ~ pi_exec(.|s'): a task-policy sample, replaced by pi_rec(s') where the online critic flags it."""
        a_task = self.policy.sample(obs, self.gen).clamp(self._low_t, self._high_t)
        if not self.fitted:
            return a_task
        flag = self.q_risk(obs, a_task) > self.cfg.rrl_eps_risk
        return torch.where(flag[:, None], self.rec_action(obs), a_task)

    def add_to_replay(self, buf: RolloutBuffer) -> None:
        """Append the epoch's executed transitions (s, a*, cv, terminated, s') to the FIFO replay."""
        n_new = buf.T * buf.N
        new = {"obs": buf.obs.reshape(n_new, -1), "act": buf.act_exec.reshape(n_new, -1),
               "cv": np.clip(buf.cv, 0.0, 1.0).reshape(n_new), "term": buf.terminated.reshape(n_new),
               "next_obs": next_observations(buf).reshape(n_new, -1)}
        cap = self.cfg.rrl_replay_size
        idx = (self.ptr + np.arange(n_new)) % cap
        if n_new > cap:  # keep only the newest cap transitions
            idx, new = idx[-cap:], {k: v[-cap:] for k, v in new.items()}
        for k, v in new.items():
            self.replay[k][idx] = v
        self.ptr = int((self.ptr + n_new) % cap)
        self.size = int(min(cap, self.size + n_new))

    def fit_models(self, buf: RolloutBuffer) -> dict[str, float]:
        """Add the epoch to the replay, then ``rrl_updates`` Adam steps on Q_risk (Bellman MSE) and pi_rec
        (min max_j Q_j(s, pi_rec(s))), with Polyak averaging of the target critics."""
        cfg = self.cfg
        switched = np.any(buf.act_exec != np.clip(buf.act, self.low, self.high), axis=-1)
        self.add_to_replay(buf)
        r = {k: torch.as_tensor(v[: self.size]) for k, v in self.replay.items()}
        q_losses, rec_qs = [], []
        for _ in range(cfg.rrl_updates):
            idx = torch.randint(self.size, (min(cfg.rrl_batch, self.size),), generator=self.gen)
            obs, act, cv, term, nobs = (r[k][idx] for k in ("obs", "act", "cv", "term", "next_obs"))
            with torch.no_grad():
                y = qrisk_targets(cv, term, self._q(self.qs_targ, nobs, self._composite_action(nobs)),
                                  cfg.rrl_gamma_risk)
            x = torch.cat([obs, act], -1)
            q_loss = sum(((torch.sigmoid(q(x)).squeeze(-1) - y) ** 2).mean() for q in self.qs)
            self.q_opt.zero_grad()
            q_loss.backward()
            self.q_opt.step()
            rec_q = self.q_risk(obs, self.rec_action(obs)).mean()
            self.rec_opt.zero_grad()
            rec_q.backward()  # only pi_rec's optimiser steps; the critics' stray gradients are zeroed next time
            self.rec_opt.step()
            with torch.no_grad():
                for p, pt in zip(self.qs.parameters(), self.qs_targ.parameters()):
                    pt.mul_(1.0 - cfg.rrl_tau).add_(cfg.rrl_tau * p)
            q_losses.append(float(q_loss.detach()))
            rec_qs.append(float(rec_q.detach()))
        self.fitted = True
        self._refresh()
        with torch.no_grad():
            qm = float(self.q_risk(torch.as_tensor(buf.obs.reshape(-1, buf.obs_dim)),
                                   torch.as_tensor(buf.act_exec.reshape(-1, buf.act_dim))).mean())
        return {"rrl_switch_frac": float(switched.mean()), "rrl_qrisk_loss": float(np.mean(q_losses)),
                "rrl_qrisk_mean": qm, "rrl_rec_q": float(np.mean(rec_qs)), "rrl_replay": self.size}

    # ---------------------------------------------------------------- checkpoint

    def state_dict(self) -> dict:
        return {"task": self.task.state_dict(), "qs": self.qs.state_dict(), "qs_targ": self.qs_targ.state_dict(),
                "rec": self.rec.state_dict(), "q_opt": self.q_opt.state_dict(), "rec_opt": self.rec_opt.state_dict(),
                "gen": self.gen.get_state(), "replay": {k: v[: self.size].copy() for k, v in self.replay.items()},
                "ptr": self.ptr, "size": self.size, "fitted": self.fitted}

    def load_state_dict(self, state: dict) -> None:
        self.task.load_state_dict(state["task"])
        for name in ("qs", "qs_targ", "rec", "q_opt", "rec_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.gen.set_state(state["gen"])
        self.ptr, self.size, self.fitted = int(state["ptr"]), int(state["size"]), bool(state["fitted"])
        for k, v in state["replay"].items():
            self.replay[k][: self.size] = v
        self._refresh()
