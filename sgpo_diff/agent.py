"""A trained run as an agent you call from your own code.

    agent = sgpo_diff.load_agent("runs/sgpo_PointGoal_s0")       # str or Path; checkpoint="last" by default
    obs, info = env.reset(seed=0)
    action = agent.act(obs, info)                                 # what the run would execute in this state

``act`` normalises the observation with the run's frozen statistics, samples the policy (the actions it was
trained and scored with, as ``sgpo_diff.evaluate`` does by default; ``deterministic=True`` takes its mean) and
applies the run's correction step, as in training: SGPO's and SL's safeguard (Algorithm 1 on the trained
look-ahead rows; it needs ``info["c_step"]`` of the current state), RRL's recovery switch, or the clip to the action
box for the other algorithms. One observation (obs_dim,) gives one action (m,); a batch (B, obs_dim) gives (B, m)
(then ``info["c_step"]`` has shape (B,)). ``agent.act_record`` also returns what the correction step did (a
``sgpo_diff.safeguard.SafeguardRecord``). ``agent.safeguard`` is the trained safeguard (a
``sgpo_diff.safeguard.LookaheadSafeguard``) or None; put it on any env with ``sgpo_diff.SafeguardWrapper``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sgpo_diff import checkpoint as ckptmod
from sgpo_diff import config as cfgmod
from sgpo_diff.config import ConfigError, TrainConfig
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer
from sgpo_diff.rollout import ClipToBox
from sgpo_diff.safeguard.filter import LookaheadSafeguard, SafeguardRecord


@dataclass
class TrainedAgent:
    """A loaded run: config, policy, frozen normaliser and the update rule's correction step."""

    cfg: TrainConfig
    policy: GaussianPolicy
    normalizer: ObsNormalizer
    algo: Any                    # the update rule, restored from the checkpoint (for its ``corrector``)
    low: np.ndarray
    high: np.ndarray
    checkpoint: Path             # the file the weights came from
    total_steps: int             # env steps of training it holds
    generator: torch.Generator = field(default_factory=torch.Generator)  # act()'s samples; load_agent seeds it

    @property
    def safeguard(self):
        """The trained safeguard of an SGPO/SL run (LookaheadSafeguard), else None."""
        return getattr(self.algo, "safeguard", None)

    @property
    def obs_dim(self) -> int:
        return self.normalizer.mean.numel()

    def act_record(self, obs: Any, info: dict | None = None, deterministic: bool = False, safeguard: bool = True,
                   generator: torch.Generator | None = None, corrector=None) -> tuple[np.ndarray, SafeguardRecord]:
        """:meth:`act` with what the correction step did: ``(proposed, record)``, the policy's actions (B, m) before
        the correction and its :class:`~sgpo_diff.safeguard.SafeguardRecord` (executed actions, a*, k*, ...), batch
        shaped even for one observation. ``corrector`` replaces the run's correction step (e.g. its safeguard on
        another look-ahead model: ``agent.safeguard.replace(model=...)``)."""
        if np.iscomplexobj(obs):
            raise TypeError("obs must be real, got a complex array")
        x = np.asarray(obs, dtype=np.float64)
        x = x[None] if x.ndim == 1 else x
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.obs_dim},) or (B, {self.obs_dim}), got {np.shape(obs)}")
        bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
        if bad.size:
            where = "the observation" if np.ndim(obs) == 1 else f"row {bad[0]} of the batch ({bad.size} rows)"
            raise ValueError(f"obs must be finite: {where} holds NaN or inf ({x[bad[0]][~np.isfinite(x[bad[0]])][:3]})")
        o = self.normalizer.normalize(x)
        with torch.no_grad():
            a = (self.policy(o)[0] if deterministic else self.policy.sample(o, generator or self.generator)).numpy()
        if corrector is None:
            corrector = (self.algo.corrector if safeguard else None) or ClipToBox(self.low, self.high)
        c_step = np.zeros(len(x))
        if isinstance(corrector, LookaheadSafeguard):
            if info is None or "c_step" not in info:
                raise ValueError(f"a {self.cfg.algo} agent's safeguard needs info['c_step'] of the current state "
                                 "(the info of reset() or of the last step()); or pass safeguard=False")
            c_step = np.broadcast_to(np.asarray(info["c_step"], np.float64), (len(x),)).copy()
        return a, corrector(o, a, c_step)

    def act(self, obs: Any, info: dict | None = None, deterministic: bool = False, safeguard: bool = True,
            generator: torch.Generator | None = None) -> np.ndarray:
        """The action to execute for ``obs`` (one observation or a batch): a sample of the policy, drawn from
        ``generator`` (default: the agent's own, seeded with the run's seed by ``load_agent``, so the same calls
        give the same actions), or its mean with ``deterministic=True``; then the run's correction step
        (``safeguard=False`` skips it: the action clipped to the box). SGPO/SL need ``info["c_step"]`` (scalar,
        or (B,) for a batch)."""
        _, record = self.act_record(obs, info, deterministic, safeguard, generator)
        out = np.asarray(record.executed, dtype=np.float64)
        return out[0] if np.ndim(obs) == 1 else out


def _checkpoint_path(run_dir: Path, checkpoint: str | int | Path) -> Path:
    """``last``, an epoch number, a file name in the run's checkpoints/ (``epoch_0001`` or ``epoch_0001.pt``), or
    a path (a Path, or a string with a ``/``)."""
    if isinstance(checkpoint, bool) or not isinstance(checkpoint, (str, int, Path)):
        raise ConfigError(f"checkpoint must be 'last', an epoch number, a checkpoint name or a path, got {checkpoint!r}")
    if isinstance(checkpoint, int):
        return run_dir / "checkpoints" / f"epoch_{checkpoint:04d}.pt"
    if isinstance(checkpoint, Path) or "/" in checkpoint:
        return Path(checkpoint)
    if checkpoint == "last":
        return run_dir / "checkpoints" / "last.pt"
    return run_dir / "checkpoints" / (checkpoint if checkpoint.endswith(".pt") else f"{checkpoint}.pt")


def load_agent(run_dir: str | Path, checkpoint: str | int | Path = "last", warn=None) -> TrainedAgent:
    """The run in ``run_dir`` (a directory written by ``sgpo_diff.train``) as a :class:`TrainedAgent`.

    ``checkpoint``: ``"last"`` (default; falls back to the newest intact ``epoch_NNNN.pt`` if ``last.pt`` is
    damaged, saying so through ``warn``, default: a line on stderr), an epoch number, an ``"epoch_NNNN"`` name or a path. The checkpoint is
    read the safe way (tensors and plain values only; sgpo_diff.checkpoint). ConfigError if the directory or the
    checkpoint cannot be used."""
    import gymnasium as gym

    import envs_bullet  # noqa: F401
    from sgpo_diff.algos import ALGOS

    warn = warn or (lambda msg: print(msg, file=sys.stderr))
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").exists():
        raise ConfigError(f"{run_dir} has no config.yaml; give a run directory written by python -m sgpo_diff.train")
    cfg = cfgmod.load_run_config(run_dir / "config.yaml")
    path = _checkpoint_path(run_dir, checkpoint)
    try:
        state, used = (ckptmod.load_with_fallback(path, warn) if checkpoint == "last" else
                       (ckptmod.load(path), path))
        ckptmod.check_matches(state, cfg, used)
    except ckptmod.CheckpointError as e:
        raise ConfigError(str(e)) from None
    obs_dim, act_dim = state["normalizer"]["mean"].numel(), state["policy"]["log_std"].numel()
    try:  # the action space is the env's: a missing Safety-Gymnasium worker or a user's env error is one line
        env = gym.make(cfg.env, **cfg.env_kwargs)
    except Exception as e:  # noqa: BLE001 (any failure of the env's constructor)
        raise ConfigError(f"cannot make the run's env {cfg.env} to read its action space: "
                          f"{' '.join(str(e).split())[:300]}") from None
    space = env.action_space
    env.close()
    policy = GaussianPolicy(obs_dim, act_dim, tuple(cfg.hidden), cfg.log_std_init)
    norm = ObsNormalizer(obs_dim)
    try:
        policy.load_state_dict(state["policy"])
        norm.load_state_dict(state["normalizer"])
        algo = ALGOS[cfg.algo](policy, cfg, torch.Generator().manual_seed(cfg.seed), space)
        algo.load_state_dict(state["algo"])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise ConfigError(f"checkpoint {used} does not fit the run's config.yaml: {e}") from None
    policy.eval()
    return TrainedAgent(cfg, policy, norm, algo, np.asarray(space.low, np.float64), np.asarray(space.high, np.float64),
                        used, int(state["counters"]["total_steps"]), torch.Generator().manual_seed(cfg.seed))
