"""Recovery RL (Thananjeyan et al. 2021, "Recovery RL: Safe Reinforcement Learning with Learned Recovery Zones";
the paper's baseline [14], section V-C), model-free recovery, with the original's offline phase.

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

**Offline phase** (their Algorithm 1, lines 1-3; ``pretrain``). Before task training, ``rrl_offline_steps`` env
steps of a behaviour policy that explores without regard to the constraint -- a uniform random action in the box,
held for ``rrl_offline_hold`` steps, in ``num_envs`` envs of their own (reset seeds from seed + 1_000_003) -- give
D_offline, which holds constraint violations. The observation normaliser absorbs D_offline's observations; the
transitions, normalised so, start the replay, and Q_risk and pi_rec are pretrained on them for
``rrl_offline_updates`` minibatch steps of the same fit as online. The switch is on from the first online step.
These steps are not counted in ``total_steps``: train writes them to the run's ``offline.csv`` (steps, CVs,
episodes, seconds) and the report shows them in their own columns.

Deviations from the original (which used SAC for the task policy and DDPG-style recovery on every env step):

1. D_offline comes from the random behaviour policy above, not from demonstrations of violations. With
   ``rrl_offline_steps: 0`` the port is online only and the switch is off until the first fit (end of epoch 1).
2. The task policy is on-policy PPO (shared with the other baselines), not SAC; its updates are once per epoch.
3. Q_risk and pi_rec are updated ``rrl_updates`` times per epoch on minibatches of a FIFO replay of the last
   ``rrl_replay_size`` executed transitions, not once per env step.
4. Observations are the run's running-normalised ones (frozen within an epoch); replayed transitions of earlier
   epochs keep the normalisation they were collected with.
5. The next action a' of the target is drawn from the current composite policy (task sample, switched to the
   recovery action where the online critic flags it) at fit time.
6. An untrained critic would output about 0.5 everywhere and flag every action; the critics' output biases
   start at logit(0.01), so Q_risk starts near 0.01 and rises where violations are seen.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from sgpo_diff.algos.ppo import PPO
from sgpo_diff.buffer import Batch, RolloutBuffer
from sgpo_diff.correction import RecoverySwitch
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer, mlp
from sgpo_diff.rollout import episode_seed, make_vector_env

if TYPE_CHECKING:
    from sgpo_diff.config import TrainConfig

OFFLINE_SEED_OFFSET = 1_000_003  # the offline envs' reset seeds: episode_seed(seed + offset, env, episode)

Q_PRIOR_LOGIT = -4.6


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


def collect_offline(env_id: str, env_kwargs: dict, num_envs: int, steps: int, hold: int, seed: int,
                    vector: str = "sync") -> dict[str, np.ndarray]:
    """D_offline: ``steps`` transitions (raw s, a, cv, terminated, raw s') of the behaviour policy that draws
    a ~ U(box) and holds it ``hold`` steps, in ``num_envs`` envs reset with episode_seed(seed, i, episode).
    Also returns the finished episodes' count under ``episodes``."""
    envs = make_vector_env(env_id, num_envs, vector, env_kwargs)
    try:
        space = envs.single_action_space
        low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        rng = np.random.default_rng(np.random.SeedSequence([seed, 17]))
        episode = np.zeros(num_envs, np.int64)
        obs, _ = envs.reset(seed=[episode_seed(seed, i, 0) for i in range(num_envs)])
        T = -(-steps // num_envs)
        out = {"obs": [], "act": [], "cv": [], "term": [], "next_obs": []}
        act = rng.uniform(low, high, (num_envs, low.size))
        held = np.zeros(num_envs, np.int64)
        episodes = 0
        for _ in range(T):
            redraw = held >= hold
            if redraw.any():
                act[redraw] = rng.uniform(low, high, (int(redraw.sum()), low.size))
                held[redraw] = 0
            nxt, _, term, trunc, info = envs.step(act.astype(np.float32))
            out["obs"].append(obs)
            out["act"].append(act.astype(np.float32))
            out["cv"].append(np.clip(np.asarray(info["cost"], np.float64), 0.0, 1.0))
            out["term"].append(np.asarray(term, np.float64))
            out["next_obs"].append(nxt)
            held += 1
            obs = nxt
            ends = np.logical_or(term, trunc)
            if ends.any():
                episodes += int(ends.sum())
                episode[ends] += 1
                seeds = [episode_seed(seed, i, int(episode[i])) if ends[i] else None for i in range(num_envs)]
                new, _ = envs.reset(seed=seeds, options={"reset_mask": ends})
                obs = np.where(ends[:, None], new, obs)
                held[ends] = hold  # a new episode draws a new action
    finally:
        envs.close()
    data = {k: np.concatenate(v)[:steps] for k, v in out.items()}
    data["episodes"] = np.array(episodes)
    return data


class RRL:
    """PPO task policy + safety critic Q_risk + recovery policy; ``corrector`` is the switch, ``fit_models`` the
    critic and recovery-policy fits after each epoch's PPO update."""

    columns = ("rrl_switch_frac", "rrl_qrisk_loss", "rrl_qrisk_mean", "rrl_rec_q", "rrl_replay")

    def __init__(self, policy: GaussianPolicy, cfg: TrainConfig, generator: torch.Generator, action_space):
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
        # the switch holds whether the critic has been fitted yet (``corrector.fitted``): off until the first fit
        self.corrector = RecoverySwitch(self.qs, self.rec, self.low, self.high, cfg.rrl_eps_risk, cfg.rrl_rec_noise,
                                        self.gen)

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

    # ---------------------------------------------------------------- updates

    def update(self, batch: Batch) -> dict[str, float]:
        """The task policy: PPO on the proposed actions (batch.act) and the reward advantages."""
        return self.task.update(batch)

    def _composite_action(self, obs: torch.Tensor) -> torch.Tensor:
        """a' ~ pi_exec(.|s'): a task-policy sample, replaced by pi_rec(s') where the online critic flags it."""
        a_task = self.policy.sample(obs, self.gen).clamp(self._low_t, self._high_t)
        if not self.corrector.fitted:
            return a_task
        flag = self.q_risk(obs, a_task) > self.cfg.rrl_eps_risk
        return torch.where(flag[:, None], self.rec_action(obs), a_task)

    def add_to_replay(self, buf: RolloutBuffer) -> None:
        """Append the epoch's executed transitions (s, a*, cv, terminated, s') to the FIFO replay."""
        n_new = buf.T * buf.N
        self._append({"obs": buf.obs.reshape(n_new, -1), "act": buf.act_exec.reshape(n_new, -1),
                      "cv": np.clip(buf.cv, 0.0, 1.0).reshape(n_new), "term": buf.terminated.reshape(n_new),
                      "next_obs": next_observations(buf).reshape(n_new, -1)})

    def _append(self, new: dict[str, np.ndarray]) -> None:
        """Append transitions (normalised s, a*, cv, terminated, normalised s') to the FIFO replay."""
        n_new = len(new["cv"])
        cap = self.cfg.rrl_replay_size
        idx = (self.ptr + np.arange(n_new)) % cap
        if n_new > cap:  # keep only the newest cap transitions
            idx, new = idx[-cap:], {k: v[-cap:] for k, v in new.items()}
        for k, v in new.items():
            self.replay[k][idx] = v
        self.ptr = int((self.ptr + n_new) % cap)
        self.size = int(min(cap, self.size + n_new))

    def _fit(self, updates: int) -> tuple[float, float]:
        """``updates`` Adam steps on Q_risk (Bellman MSE) and pi_rec (min max_j Q_j(s, pi_rec(s))) on replay
        minibatches, with Polyak averaging of the target critics; the mean critic loss and pi_rec's Q."""
        cfg = self.cfg
        r = {k: torch.as_tensor(v[: self.size]) for k, v in self.replay.items()}
        q_losses, rec_qs = [], []
        for _ in range(updates):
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
        self.corrector.fitted = True
        self.corrector.refresh()  # the rollout's switch follows the critics and pi_rec (they change only here)
        return (float(np.mean(q_losses)) if q_losses else float("nan"),
                float(np.mean(rec_qs)) if rec_qs else float("nan"))

    def fit_models(self, buf: RolloutBuffer) -> dict[str, float]:
        """Add the epoch's executed transitions to the replay, then ``rrl_updates`` steps of ``_fit``."""
        switched = np.any(buf.act_exec != np.clip(buf.act, self.low, self.high), axis=-1)
        self.add_to_replay(buf)
        q_loss, rec_q = self._fit(self.cfg.rrl_updates)
        with torch.no_grad():
            qm = float(self.q_risk(torch.as_tensor(buf.obs.reshape(-1, buf.obs_dim)),
                                   torch.as_tensor(buf.act_exec.reshape(-1, buf.act_dim))).mean())
        return {"rrl_switch_frac": float(switched.mean()), "rrl_qrisk_loss": q_loss,
                "rrl_qrisk_mean": qm, "rrl_rec_q": rec_q, "rrl_replay": self.size}

    def pretrain(self, normalizer: ObsNormalizer) -> dict[str, float] | None:
        """The offline phase (see the module docstring): collect D_offline, let ``normalizer`` absorb its
        observations, put it in the replay and pretrain Q_risk and pi_rec. None when rrl_offline_steps is 0."""
        cfg = self.cfg
        if cfg.rrl_offline_steps == 0:
            return None
        t0 = time.perf_counter()
        d = collect_offline(cfg.env, cfg.env_kwargs, cfg.num_envs, cfg.rrl_offline_steps, cfg.rrl_offline_hold,
                            cfg.seed + OFFLINE_SEED_OFFSET, cfg.vector)
        normalizer.update(d["obs"])
        self._append({"obs": normalizer.normalize(d["obs"]).numpy(), "act": d["act"],
                      "cv": d["cv"].astype(np.float32), "term": d["term"].astype(np.float32),
                      "next_obs": normalizer.normalize(d["next_obs"]).numpy()})
        q_loss, _ = self._fit(cfg.rrl_offline_updates)
        return {"offline_steps": int(len(d["cv"])), "offline_cv": float(d["cv"].sum()),
                "offline_episodes": int(d["episodes"]), "offline_qrisk_loss": q_loss,
                "offline_s": round(time.perf_counter() - t0, 3)}

    # ---------------------------------------------------------------- checkpoint

    def state_dict(self) -> dict:
        return {"task": self.task.state_dict(), "qs": self.qs.state_dict(), "qs_targ": self.qs_targ.state_dict(),
                "rec": self.rec.state_dict(), "q_opt": self.q_opt.state_dict(), "rec_opt": self.rec_opt.state_dict(),
                "gen": self.gen.get_state(), "replay": {k: v[: self.size].copy() for k, v in self.replay.items()},
                "ptr": self.ptr, "size": self.size, "fitted": self.corrector.fitted}

    def load_state_dict(self, state: dict) -> None:
        self.task.load_state_dict(state["task"])
        for name in ("qs", "qs_targ", "rec", "q_opt", "rec_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.gen.set_state(state["gen"])
        self.ptr, self.size, self.corrector.fitted = int(state["ptr"]), int(state["size"]), bool(state["fitted"])
        for k, v in state["replay"].items():
            self.replay[k][: self.size] = v
        self.corrector.refresh()
