"""Vectorised rollouts: one batched policy call per step, an optional correction step, per-env episode statistics.

Per step (Algorithm 2, lines 6-8): a ~ pi(.|s) for all envs at once, record = correct(s, a, c_step(s)) (clipping
to the action box for the plain algorithms; SGPO plugs its safeguard in here), env.step(record.executed), store
(s, a, a*, the record, r, c, c_step, s'). The vector env runs with autoreset disabled: the collector resets finished envs
itself with a seed derived from (seed, env index, episode index), and every env records the actions it executed
since its episode began, so a checkpoint can rebuild each env mid-episode exactly (``state_dict``/``load_state_dict``).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import torch

from sgpo_diff import envs
from sgpo_diff.buffer import RolloutBuffer
from sgpo_diff.correction import ActionCorrector, ClipToBox
from sgpo_diff.costs import absorbing_tail, check_terminal_cost, cost_from_c_step, score
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer, numpy_mlp

# A resume's replayed observations may differ from the checkpoint's by this many units of their dtype's epsilon
# (relative, and absolute near 0): a few roundings, as a simulator can give; beyond, the env is not the checkpoint's.
REPLAY_ULPS = 64


def replay_tolerance(dtype) -> float:
    """How far (relative) a resume's replayed observations of this dtype may be from the checkpoint's: REPLAY_ULPS
    epsilons for floats, 0 (exact) for integers."""
    dtype = np.dtype(dtype)
    return REPLAY_ULPS * float(np.finfo(dtype).eps) if dtype.kind == "f" else 0.0


class EpisodeRecorder(gym.Wrapper):
    """Remembers the current episode's reset seed and the actions executed since; replays them when
    ``pending_replay = (seed, actions)`` is set before a reset (bit-identical: the envs are deterministic)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episode_seed: int | None = None
        self.episode_actions: list[np.ndarray] = []
        self.pending_replay: tuple[int, np.ndarray] | None = None

    def reset(self, *, seed=None, options=None):
        if self.pending_replay is not None:
            seed, actions = self.pending_replay
            self.pending_replay = None
            obs, info = self.env.reset(seed=seed)
            for a in actions:
                obs, _, _, _, info = self.env.step(a)
            self.episode_seed, self.episode_actions = seed, [np.array(a) for a in actions]
            return obs, info
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode_seed, self.episode_actions = seed, []
        return obs, info

    def step(self, action):
        self.episode_actions.append(np.array(action, copy=True))
        return self.env.step(action)

    @property
    def replay_log(self) -> tuple[int | None, list[np.ndarray]]:
        return self.episode_seed, list(self.episode_actions)


def make_vector_env(env_id: str, num_envs: int, vector: str = "sync", env_kwargs: dict | None = None) -> gym.vector.VectorEnv:
    """``num_envs`` copies of ``env_id`` (``sgpo_diff.envs.make_vector``), each with its episode recorder."""
    return envs.make_vector(env_id, num_envs, vector, env_kwargs, wrapper=EpisodeRecorder)


def episode_seed(seed: int, env_index: int, episode: int) -> int:
    """The reset seed of env ``env_index``'s ``episode``-th episode (independent streams per env and episode)."""
    return int(np.random.SeedSequence([seed, env_index, episode]).generate_state(1)[0])


@dataclass
class EpisodeStats:
    """Finished episodes of one epoch: return, CV count (sum of info["cost"]), eq.-14 score, sum_t gamma^t c_t
    (with an absorbing terminal state's tail after a termination, costs.absorbing_tail)."""

    returns: list[float] = field(default_factory=list)
    cvs: list[float] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    disc_costs: list[float] = field(default_factory=list)
    env_index: list[int] = field(default_factory=list)


class EnvOutputError(ValueError):
    """An env step returned a non-finite reward, ``info["c_step"]`` or ``info["cost"]``."""


def check_env_output(reward, c_step, cost) -> None:
    """EnvOutputError naming the first env whose step returned a non-finite reward, c_step or cost (a NaN there
    would train silently into NaN statistics, or into a NaN policy that gets checkpointed)."""
    for name, x in (("reward", reward), ('info["c_step"]', c_step), ('info["cost"]', cost)):
        x = np.asarray(x, np.float64)
        if not np.isfinite(x).all():
            i = int(np.flatnonzero(~np.isfinite(x).reshape(-1))[0])
            raise EnvOutputError(f"env {i} returned a non-finite {name} ({x.reshape(-1)[i]}) from step(); "
                                 f"nothing of this epoch is saved: fix the env (the checkpoint holds the last "
                                 f"finished epoch)")


class Collector:
    """Steps ``envs`` with ``policy`` and fills a RolloutBuffer; keeps each env's running episode statistics."""

    def __init__(self, envs: gym.vector.VectorEnv, policy: GaussianPolicy, normalizer: ObsNormalizer, seed: int,
                 gamma: float, cost_sharpness: float, generator: torch.Generator,
                 corrector: ActionCorrector | None = None, terminal_cost: str = "absorbing", dither: float = 0.0):
        self.envs, self.policy, self.normalizer = envs, policy, normalizer
        self.terminal_cost = check_terminal_cost(terminal_cost)  # absorbing: a terminated episode's disc_cost has its terminal tail
        self.N, self.seed, self.gamma, self.gen = envs.num_envs, seed, gamma, generator
        self.cost_sharpness = cost_sharpness  # k of eq. 3
        space = envs.single_action_space
        self.corrector = corrector or ClipToBox(space.low, space.high)
        self.low, self.high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        if dither > 0 and not (np.isfinite(self.low).all() and np.isfinite(self.high).all()):
            raise ValueError(f"sg_dither is a fraction of the action box's half-width and needs a bounded box; this "
                             f"env's is [{space.low}, {space.high}]: set sg_dither=0")
        self.dither = float(dither) * (self.high - self.low) / 2  # std per coordinate (sg_dither)
        self.episode = np.zeros(self.N, np.int64)  # index of each env's current episode
        self.ep_ret = np.zeros(self.N)
        self.ep_cv = np.zeros(self.N)
        self.ep_len = np.zeros(self.N, np.int64)
        self.ep_disc_cost = np.zeros(self.N)
        limits = [getattr(spec, "max_episode_steps", None) for spec in envs.get_attr("spec")]
        self.time_limit = np.array([np.inf if lim is None else float(lim) for lim in limits])  # per env
        self.obs: np.ndarray | None = None
        self.c_step: np.ndarray | None = None

    def start(self) -> None:
        """Reset every env with its episode-0 seed."""
        seeds = [episode_seed(self.seed, i, 0) for i in range(self.N)]
        self.obs, info = self.envs.reset(seed=seeds)
        self.c_step = np.asarray(info["c_step"], np.float64).copy()

    def collect(self, buf: RolloutBuffer) -> EpisodeStats:
        """Fill ``buf`` with T steps of all N envs (T * N env steps) and return the episodes that finished.

        The policy and the observation normaliser are frozen during the rollout (so every stored s_t is normalised
        the same way); the normaliser then absorbs the epoch's raw observations.
        """
        stats = EpisodeStats()
        buf.final_obs.clear()  # the buffer is reused every epoch; every other array is overwritten below
        mean_fn = numpy_mlp(self.policy.mu)  # float32 numpy snapshot of mu(s): no torch overhead per step
        std = np.exp(self.policy.log_std.detach().numpy().astype(np.float64)).astype(np.float32)
        raw = np.empty((buf.T, self.N, buf.obs_dim), np.float64)
        for t in range(buf.T):
            raw[t] = self.obs
            obs_n = self.normalizer.normalize(self.obs)
            eps = torch.randn((self.N, buf.act_dim), generator=self.gen).numpy()
            a_np = mean_fn(obs_n.numpy()) + std * eps           # one batched policy call per step
            record = self.corrector(obs_n, a_np, self.c_step)  # the correction step (SGPO: the safeguard)
            if self.dither.any():
                self._dither(record)
            a_exec = np.asarray(record.executed, dtype=np.float32)
            next_obs, rew, term, trunc, info = self.envs.step(a_exec)
            next_c_step = np.asarray(info["c_step"], np.float64)
            cv = np.asarray(info["cost"], np.float64)
            check_env_output(rew, next_c_step, cv)
            cost = cost_from_c_step(next_c_step, self.cost_sharpness)   # c_t = c(s_{t+1}), eq. 3

            buf.obs[t], buf.act[t], buf.act_exec[t], buf.sg[t] = obs_n.numpy(), a_np, a_exec, record
            buf.rew[t], buf.cost[t], buf.cv[t] = rew, cost, cv
            buf.c_step[t], buf.next_c_step[t] = self.c_step, next_c_step
            buf.terminated[t], buf.truncated[t] = term, trunc

            self.ep_disc_cost += self.gamma**self.ep_len * cost
            self.ep_ret += rew
            self.ep_cv += cv
            self.ep_len += 1
            buf.steps_left[t] = np.where(term, self.time_limit - self.ep_len, 0.0)  # to the time limit
            if self.terminal_cost == "absorbing" and term.any():  # the terminal state's cost goes on
                self.ep_disc_cost += np.where(
                    term, self.gamma**self.ep_len * absorbing_tail(cost, buf.steps_left[t], self.gamma), 0.0)
            self.obs, self.c_step = next_obs, next_c_step.copy()
            ends = np.logical_or(term, trunc)
            if ends.any():
                for i in np.flatnonzero(ends):
                    if trunc[i] and not term[i]:
                        buf.final_obs[(t, i)] = self.normalizer.normalize(next_obs[i]).numpy()
                    stats.returns.append(float(self.ep_ret[i]))
                    stats.cvs.append(float(self.ep_cv[i]))
                    stats.scores.append(score(self.ep_ret[i], self.ep_cv[i]))
                    stats.lengths.append(int(self.ep_len[i]))
                    stats.disc_costs.append(float(self.ep_disc_cost[i]))
                    stats.env_index.append(int(i))
                self._reset_envs(ends)
        buf.last_obs[:] = self.normalizer.normalize(self.obs).numpy()
        self.normalizer.update(raw)
        buf.obs_renormalized[:] = self.normalizer.normalize(raw).numpy()
        return stats

    def _dither(self, record) -> None:
        """Beyond the paper (``sg_dither``): where a kept row moved the action, execute clip(a_exec + xi), xi ~
        N(0, diag(dither^2)), drawn from the training generator (one draw per env and step, so same seed, same
        run). The projection onto a row removes the executed action's variation along that row's g, the very
        direction eq. 12 must learn g from; the noise puts some of it back where the safeguard acts."""
        xi = torch.randn((self.N, len(self.dither)), generator=self.gen, dtype=torch.float64).numpy() * self.dither
        moved = np.asarray(record.moved, bool)
        record.executed = np.where(moved[:, None], np.clip(record.executed + xi, self.low, self.high),
                                   record.executed)

    def _reset_envs(self, mask: np.ndarray) -> None:
        self.episode[mask] += 1
        seeds = [episode_seed(self.seed, i, int(self.episode[i])) if mask[i] else None for i in range(self.N)]
        obs, info = self.envs.reset(seed=seeds, options={"reset_mask": mask})
        self.obs = np.where(mask[:, None], obs, self.obs)
        self.c_step = np.where(mask, np.asarray(info["c_step"], np.float64), self.c_step)
        for arr in (self.ep_ret, self.ep_cv, self.ep_disc_cost):
            arr[mask] = 0.0
        self.ep_len[mask] = 0

    # ---------------------------------------------------------------- checkpointing

    def state_dict(self) -> dict:
        return {"episode": self.episode.copy(), "ep_ret": self.ep_ret.copy(), "ep_cv": self.ep_cv.copy(),
                "ep_len": self.ep_len.copy(), "ep_disc_cost": self.ep_disc_cost.copy(), "obs": self.obs.copy(),
                "c_step": self.c_step.copy(), "replay": list(self.envs.get_attr("replay_log"))}

    def load_state_dict(self, state: dict) -> None:
        """Rebuild every env mid-episode by replaying its recorded actions from its episode seed.

        An env whose replay misses the saved observations is replayed once more. Some envs' first reset differs
        from their later ones with the same seed: Safety-Gymnasium's SafetyCarGoal1 builds its first world
        otherwise than it rebuilds later ones, and its accelerometer reads a few units in the last place apart. A
        checkpoint taken in a later episode then needs a later reset. Observations still within
        :func:`replay_tolerance` go on with a warning; beyond it the env is not the checkpoint's and resuming
        stops."""
        for name in ("episode", "ep_ret", "ep_cv", "ep_len", "ep_disc_cost"):
            getattr(self, name)[:] = state[name]
        replays = [(s, np.asarray(a)) for s, a in state["replay"]]
        saved = np.asarray(state["obs"])
        self.envs.set_attr("pending_replay", replays)
        obs, info = self.envs.reset()
        off = _rows_differ(obs, saved)
        if off.any() and obs.shape == saved.shape:  # once more, the envs' second reset
            self.envs.set_attr("pending_replay", [r if o else None for r, o in zip(replays, off)])
            again, _ = self.envs.reset(options={"reset_mask": off})
            obs = np.where(off.reshape(-1, *[1] * (obs.ndim - 1)), again, obs)
            off = _rows_differ(obs, saved)
        if off.any():
            tol = replay_tolerance(obs.dtype)
            if obs.shape != saved.shape or not np.allclose(obs, saved, rtol=tol, atol=tol):
                raise RuntimeError("replaying the checkpoint's actions did not reproduce the saved observations; "
                                   "the environment is not deterministic or has changed since the checkpoint")
            warnings.warn(f"the replayed observations of envs {np.flatnonzero(off).tolist()} differ from the "
                          f"checkpoint's by up to {np.abs(obs - saved).max():.3g} (float rounding in the simulator); "
                          "the run goes on from the replayed state, so from here on it may differ from an "
                          "uninterrupted run", RuntimeWarning, stacklevel=2)
        self.obs = obs
        self.c_step = np.asarray(state["c_step"], np.float64).copy()


def _rows_differ(obs: np.ndarray, saved: np.ndarray) -> np.ndarray:
    """(N,) bool: the envs whose observation is not the saved one bit for bit (all of them if the shapes differ)."""
    if obs.shape != saved.shape:
        return np.ones(len(obs), dtype=bool)
    return (obs != saved).reshape(len(obs), -1).any(axis=1)


def timed_collect(collector: Collector, buf: RolloutBuffer) -> tuple[EpisodeStats, float]:
    t0 = time.perf_counter()
    stats = collector.collect(buf)
    return stats, time.perf_counter() - t0
