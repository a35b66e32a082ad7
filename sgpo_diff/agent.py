"""A trained agent is an actor: the policy, the observation normaliser, the correction step and the action space.

    agent = sgpo_diff.load_agent("runs/sgpo_PointGoal_s0")       # str or Path; checkpoint="last" by default
    obs, info = env.reset(seed=0)
    action = agent.act(obs, info)                                 # what the run would execute in this state

``act`` normalises the observation with the run's frozen statistics, samples the policy (the actions it was
trained and scored with, as ``sgpo_diff.evaluate`` does by default; ``deterministic=True`` takes its mean) and
applies the run's correction step (``sgpo_diff.correction``), as in training: SGPO's and SL's safeguard
(Algorithm 1 on the trained look-ahead rows; it needs ``info["c_step"]`` of the current state), RRL's recovery
switch, or the clip to the action box for the other algorithms (these two need no ``info``). One observation
(obs_dim,) gives one action (m,); a batch (B, obs_dim) gives (B, m) (then ``info["c_step"]`` has shape (B,)), in the
action space's dtype. ``agent.act_record`` also returns what the correction step did (a
``sgpo_diff.correction.CorrectionRecord``, shaped like the action). ``agent.safeguard`` is the trained safeguard
(a ``sgpo_diff.correction.LookaheadSafeguard``) or None; put it on any env with ``sgpo_diff.SafeguardWrapper``.

Training writes the actor apart from the learner's state: ``actor/last.pt`` (and ``actor/epoch_NNNN.pt`` beside
each kept checkpoint) holds only what acting needs, so loading one builds no update rule, makes no env and reads no
replay buffer; a process that loads an agent and acts imports none of pybullet, casadi, cvxpy, cvxpylayers, ray or
envs_bullet. Runs written before actor files existed load from their full checkpoint instead (the update rule is
built once to read it, and the env made once for its action space).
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
from sgpo_diff import envs
from sgpo_diff.config import ConfigError, TrainConfig
from sgpo_diff.correction import (
    ActionCorrector,
    ClipToBox,
    CorrectionRecord,
    LookaheadSafeguard,
    RecoverySwitch,
)
from sgpo_diff.lookahead import LookaheadNet
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer, mlp

ACTOR_DIR = "actor"  # beside checkpoints/ in a run directory
ACTOR_KEYS = ("policy", "normalizer", "action_space", "corrector", "counters")  # the mappings an actor file holds


@dataclass
class TrainedAgent:
    """A loaded run as an actor: config, policy, frozen normaliser, correction step and action box."""

    cfg: TrainConfig
    policy: GaussianPolicy
    normalizer: ObsNormalizer
    corrector: ActionCorrector   # the run's correction step: LookaheadSafeguard, RecoverySwitch or ClipToBox
    low: np.ndarray              # the action box, float64
    high: np.ndarray
    dtype: np.dtype              # the action space's dtype: act() returns actions in it
    checkpoint: Path             # the file the weights came from
    total_steps: int             # env steps of training it holds
    generator: torch.Generator = field(default_factory=torch.Generator)  # act()'s samples; load_agent seeds it

    @property
    def safeguard(self) -> LookaheadSafeguard | None:
        """The trained safeguard of an SGPO/SL run, else None."""
        return self.corrector if isinstance(self.corrector, LookaheadSafeguard) else None

    @property
    def obs_dim(self) -> int:
        return self.normalizer.mean.numel()

    def act_record(self, obs: Any, info: dict | None = None, deterministic: bool = False, safeguard: bool = True,
                   generator: torch.Generator | None = None,
                   corrector: ActionCorrector | None = None) -> tuple[np.ndarray, CorrectionRecord]:
        """:meth:`act` with what the correction step did: ``(proposed, record)``, the policy's actions before the
        correction and its :class:`~sgpo_diff.correction.CorrectionRecord` (executed actions, a*, k*, ...), shaped
        as :meth:`act`'s result: (m,) and a record of one call for one observation, (B, m) and (B, ...) for a
        batch. ``corrector`` replaces the run's correction step (e.g. its safeguard on another look-ahead model:
        ``agent.safeguard.replace(model=...)``)."""
        if np.iscomplexobj(obs):
            raise TypeError("obs must be real, got a complex array")
        x = np.asarray(obs, dtype=np.float64)
        single = x.ndim == 1
        x = x[None] if single else x
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.obs_dim},) or (B, {self.obs_dim}), got {np.shape(obs)}")
        bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
        if bad.size:
            where = "the observation" if single else f"row {bad[0]} of the batch ({bad.size} rows)"
            raise ValueError(f"obs must be finite: {where} holds NaN or inf ({x[bad[0]][~np.isfinite(x[bad[0]])][:3]})")
        if corrector is None:
            corrector = self.corrector if safeguard else ClipToBox(self.low, self.high)
        c_step = np.zeros(len(x))
        if corrector.needs_c_step:
            if info is None or "c_step" not in info:
                raise ValueError(f"a {self.cfg.algo} agent's safeguard needs info['c_step'] of the current state "
                                 "(the info of reset() or of the last step()); or pass safeguard=False")
            c_step = np.broadcast_to(np.asarray(info["c_step"], np.float64), (len(x),)).copy()
        o = self.normalizer.normalize(x)
        with torch.no_grad():
            a = (self.policy(o)[0] if deterministic else self.policy.sample(o, generator or self.generator)).numpy()
        record = corrector(o, a, c_step)
        return (a[0], record.reshape()) if single else (a, record)

    def act(self, obs: Any, info: dict | None = None, deterministic: bool = False, safeguard: bool = True,
            generator: torch.Generator | None = None) -> np.ndarray:
        """The action to execute for ``obs`` (one observation or a batch), in the action space's dtype: a sample of
        the policy, drawn from ``generator`` (default: the agent's own, seeded with the run's seed by
        ``load_agent``, so the same calls give the same actions), or its mean with ``deterministic=True``; then the
        run's correction step (``safeguard=False`` skips it: the action clipped to the box). SGPO/SL need
        ``info["c_step"]`` (scalar, or (B,) for a batch); the other algorithms need no ``info``."""
        _, record = self.act_record(obs, info, deterministic, safeguard, generator)
        return np.asarray(record.executed, dtype=self.dtype)


# ---------------------------------------------------------------- the actor file


def corrector_state(corrector: ActionCorrector) -> dict:
    """What rebuilds ``corrector`` without its update rule (:func:`corrector_from_state`)."""
    if isinstance(corrector, LookaheadSafeguard):
        net = corrector.model
        if not isinstance(net, LookaheadNet):
            raise TypeError(f"only a safeguard on look-ahead networks is saved, not on a {type(net).__name__}")
        return {"kind": "safeguard", "horizons": list(net.horizons), "activation": net.activation,
                "hidden": [layer.weight.shape[-1] for layer in net.hidden], "lookahead": net.state_dict(),
                "d_step": corrector.d_step, "fallback": corrector.fallback, "feasibility": corrector.feasibility,
                "executed": corrector.executed, "method": corrector.method, "margin": corrector.margin.copy()}
    if isinstance(corrector, RecoverySwitch):
        return {"kind": "recovery", "q_hidden": [layer.out_features for layer in corrector.q_nets[0][:-1:2]],
                "rec_hidden": [layer.out_features for layer in corrector.rec_net[:-1:2]],
                "qs": corrector.q_nets.state_dict(), "rec": corrector.rec_net.state_dict(),
                "eps_risk": corrector.eps_risk, "rec_noise": corrector.rec_noise, "fitted": corrector.fitted,
                "gen": corrector.gen.get_state()}
    if isinstance(corrector, ClipToBox):
        return {"kind": "clip"}
    raise TypeError(f"cannot save a correction step of type {type(corrector).__name__}")


def corrector_from_state(state: dict, obs_dim: int, low: np.ndarray, high: np.ndarray) -> ActionCorrector:
    act_dim = len(low)
    if state["kind"] == "safeguard":
        net = LookaheadNet(obs_dim, act_dim, state["horizons"], tuple(state["hidden"]), state["activation"])
        net.load_state_dict(state["lookahead"])
        return LookaheadSafeguard(net, state["d_step"], low, high, state["fallback"], state["feasibility"],
                                  state["executed"], state["method"], np.asarray(state["margin"], np.float64))
    if state["kind"] == "recovery":
        qs = torch.nn.ModuleList([mlp([obs_dim + act_dim, *state["q_hidden"], 1]) for _ in range(2)])
        rec = mlp([obs_dim, *state["rec_hidden"], act_dim])
        qs.load_state_dict(state["qs"])
        rec.load_state_dict(state["rec"])
        gen = torch.Generator()
        gen.set_state(state["gen"])
        return RecoverySwitch(qs, rec, low, high, state["eps_risk"], state["rec_noise"], gen, bool(state["fitted"]))
    if state["kind"] == "clip":
        return ClipToBox(low, high)
    raise ValueError(f"unknown correction step {state['kind']!r}")


def actor_state(cfg: TrainConfig, policy: GaussianPolicy, normalizer: ObsNormalizer, corrector: ActionCorrector,
                action_space, counters: dict) -> dict:
    """The actor of a training state: everything :func:`load_agent` needs, nothing of the learner."""
    return {"meta": {"algo": cfg.algo, "env": cfg.env}, "seed": cfg.seed,
            "hidden": list(cfg.hidden), "policy": policy.state_dict(), "normalizer": normalizer.state_dict(),
            "action_space": {"low": np.asarray(action_space.low), "high": np.asarray(action_space.high),
                             "dtype": str(np.dtype(action_space.dtype))},
            "corrector": corrector_state(corrector), "counters": dict(counters)}


def actor_path(checkpoint: Path) -> Path:
    """The actor file written with ``checkpoint`` (run/checkpoints/NAME.pt -> run/actor/NAME.pt)."""
    return checkpoint.parent.parent / ACTOR_DIR / checkpoint.name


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

    ``checkpoint``: ``"last"`` (default; falls back to the newest intact epoch if the last one is damaged, saying
    so through ``warn``, default: a line on stderr), an epoch number, an ``"epoch_NNNN"`` name or a path to a
    checkpoint (its actor file under ``actor/`` is read where it exists). Files are read the safe way (tensors
    and plain values only; sgpo_diff.checkpoint). ConfigError if the directory or the checkpoint cannot be used."""
    warn = warn or (lambda msg: print(msg, file=sys.stderr))
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").exists():
        raise ConfigError(f"{run_dir} has no config.yaml; give a run directory written by python -m sgpo_diff.train")
    cfg = cfgmod.load_run_config(run_dir / "config.yaml", check_env=False)
    envs.refuse_module_inside(cfg.env, run_dir)  # the env is not needed to act, but a run naming code in it is refused
    path = _checkpoint_path(run_dir, checkpoint)
    actor = actor_path(path)
    from_actor = actor.exists() or (checkpoint == "last" and actor.parent.is_dir())
    f, required = (actor, ACTOR_KEYS) if from_actor else (path, ckptmod.FULL_KEYS)
    try:
        state, used = (ckptmod.load_with_fallback(f, warn, required=required) if checkpoint == "last" else
                       (ckptmod.load(f, required=required), f))
        ckptmod.check_matches(state, cfg, used)
    except ckptmod.CheckpointError as e:
        raise ConfigError(str(e)) from None
    return _from_actor(cfg, state, used) if from_actor else _from_full_checkpoint(cfg, state, used, run_dir)


def _from_actor(cfg: TrainConfig, state: dict, used: Path) -> TrainedAgent:
    obs_dim, act_dim = state["normalizer"]["mean"].numel(), state["policy"]["log_std"].numel()
    space = state["action_space"]
    try:
        low, high = np.asarray(space["low"], np.float64), np.asarray(space["high"], np.float64)
        dtype = np.dtype(space["dtype"])
        if dtype.kind != "f" or low.shape != (act_dim,) or high.shape != (act_dim,):
            raise ValueError(f"its action space ({space['dtype']}, low {low.shape}, high {high.shape}) is not a "
                             f"float box of the policy's {act_dim} actions")
        widths = {"hidden": state["hidden"], **{k: v for k, v in state["corrector"].items() if k.endswith("hidden")}}
        for key, value in widths.items():  # a stranger's file: no network beyond what a config may ask for
            cfgmod.check_widths(key, list(value), f"actor file {used}")
        policy = GaussianPolicy(obs_dim, act_dim, tuple(state["hidden"]), cfg.log_std_init)
        norm = ObsNormalizer(obs_dim)
        policy.load_state_dict(state["policy"])
        norm.load_state_dict(state["normalizer"])
        corrector = corrector_from_state(state["corrector"], obs_dim, low, high)
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise ConfigError(f"actor file {used} is damaged or does not fit the run's config.yaml: {e}") from None
    policy.eval()
    return TrainedAgent(cfg, policy, norm, corrector, low, high, dtype, used,
                        int(state["counters"]["total_steps"]), torch.Generator().manual_seed(int(state["seed"])))


def _from_full_checkpoint(cfg: TrainConfig, state: dict, used: Path, run_dir: Path) -> TrainedAgent:
    """A run written before actor files: its update rule is built once to read the correction step, and its env
    made once for the action space."""
    from sgpo_diff.algos import ALGOS

    obs_dim, act_dim = state["normalizer"]["mean"].numel(), state["policy"]["log_std"].numel()
    envs.check_env_id(cfg.env, run_dir)
    try:  # the action space is the env's: a missing Safety-Gymnasium worker or a user's env error is one line
        env = envs.make(cfg.env, **cfg.env_kwargs)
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
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    return TrainedAgent(cfg, policy, norm, algo.corrector or ClipToBox(low, high), low, high, np.dtype(space.dtype),
                        used, int(state["counters"]["total_steps"]), torch.Generator().manual_seed(cfg.seed))
