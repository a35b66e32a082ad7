"""The config keys: one dataclass, grouped by concern into sections, with their types, choices and checks."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sgpo_diff.costs import D_STEP_DEFAULT, SHARPNESS_DEFAULT, TERMINAL_COSTS
from sgpo_diff.envs import VECTOR_KINDS, check_env_id
from sgpo_diff.errors import ConfigError

ALGO_NAMES = ("sgpo", "sl", "cpo", "trpo", "ppo", "ppo-lag", "rrl")


CHOICES = {"algo": ALGO_NAMES, "vector": VECTOR_KINDS, "jc_estimator": ("rate", "episode"),
           "terminal_cost": TERMINAL_COSTS,
           "cpo_dual": ("casadi", "closed_form"), "guide_grad": ("detach", "through"),
           "lookahead_activation": ("relu", "tanh"), "sg_fallback": ("none", "descend"),
           "sg_feasibility": ("rows", "box"), "guide_target": ("executed", "projection"),
           "sg_executed": ("clip", "nearest_in_box"),
           "lookahead_g_fit": ("all", "uncorrected"), "safeguard_method": ("exact", "cvxpylayers")}


@dataclass
class TrainConfig:
    # [run] the run: algorithm, env, seed, budget, vector envs
    algo: str = "sgpo"             # update rule: sgpo, sl, cpo, trpo, ppo, ppo-lag, rrl
    env: str = "envs_bullet/PointGoal-v0"  # gymnasium ID, a short name (PointGoal) or module:EnvId
    env_kwargs: dict = field(default_factory=dict)  # passed to gymnasium.make (e.g. {max_episode_steps: 250})
    seed: int = 0                  # fixes every generator; in [0, 2**63)
    total_steps: int = 300_000     # env steps to train for, rounded up to whole epochs
    num_envs: int = 8              # vectorised envs; steps_per_epoch must be a multiple
    vector: str = "sync"           # sync (SyncVectorEnv), async (one process per env) or threads (one thread per env)
    steps_per_epoch: int = 8000    # env steps per update (steps_per_epoch / num_envs per env)
    torch_threads: int = 1         # torch.set_num_threads (small nets: 1 is fastest)
    # [output] the run directory and what is written into it
    logdir: str = "runs"           # parent directory of the run directory
    run_name: str = ""             # the run directory's name (default <algo>_<env>_s<seed>_<time>)
    tensorboard: bool = True       # TensorBoard events under tb/
    progress_bar: bool = True      # tqdm bar (steps, return, CV, cost)
    checkpoint_every: int = 0      # also keep checkpoints/epoch_XXXX.pt every k epochs (0: only last.pt)
    # [cost] the cost and the constraint (eq. 2, 3)
    cost_sharpness: float = SHARPNESS_DEFAULT  # K of eq. 3: 40, every state with c_step <= d_step costs <= d (paper: 10)
    cost_limit_per_step: float = 0.025  # d; the constraint is J_C <= d / (1 - gamma)
    jc_estimator: str = "rate"     # how J_C of the policy is estimated: rate or episode
    terminal_cost: str = "absorbing"  # cost-to-go after a termination: absorbing (its cost goes on) or zero
    # [critics] the policy network, advantages and the critics V and V_C
    gamma: float = 0.99            # discount
    lam: float = 0.95              # GAE lambda of the reward
    cost_lam: float = 0.95         # GAE lambda of the cost
    hidden: list = field(default_factory=lambda: [64, 64])  # tanh MLP sizes of the policy and the critics
    log_std_init: float = -0.5     # initial log-std of the Gaussian policy, in [-20, 2]
    critic_lr: float = 1e-3        # Adam learning rate of V and V_C
    critic_epochs: int = 5         # epochs of the V and V_C fits on the GAE returns
    critic_minibatches: int = 8    # minibatches per critic epoch
    # [ppo] PPO and PPO-Lagrangian
    pi_lr: float = 3e-4            # PPO, PPO-Lag: Adam learning rate of the policy
    ppo_epochs: int = 10           # PPO, PPO-Lag: epochs per update
    ppo_minibatches: int = 8       # PPO, PPO-Lag: minibatches per epoch
    clip_ratio: float = 0.2        # PPO, PPO-Lag: ratio clip
    target_kl: float = 0.02        # PPO, PPO-Lag: early stop when KL > target_kl (0 disables)
    entropy_coef: float = 0.0      # PPO, PPO-Lag: entropy bonus
    max_grad_norm: float = 0.5     # PPO, PPO-Lag: gradient norm clip
    lambda_init: float = 0.0       # PPO-Lag: initial multiplier
    lambda_lr: float = 0.05        # PPO-Lag: lambda <- max(0, lambda + lambda_lr (J_C - D))
    # [trust_region] TRPO, CPO and SGPO's CPO step
    delta: float = 0.01            # TRPO, CPO, SGPO: KL trust region
    damping: float = 0.1           # TRPO, CPO, SGPO: Fisher damping
    cg_iters: int = 10             # TRPO, CPO, SGPO: conjugate-gradient iterations
    backtrack_coef: float = 0.8    # TRPO, CPO, SGPO: line-search step coefficient
    max_backtracks: int = 15       # TRPO, CPO, SGPO: line-search steps before giving up the update
    cpo_dual: str = "casadi"       # CPO's dual: casadi (IPOPT via nlpsol) or closed_form
    # [safeguard] SGPO's and SL's safeguard: the horizons M, d_step (eq. 6) and Algorithm 1 (eq. 8)
    horizons: list = field(default_factory=lambda: [1, 6, 11, 16, 21])  # M, nearest first
    d_step: float = D_STEP_DEFAULT  # step-wise limit (section V-B: -0.1 in simulation, -0.2 for the Jackal)
    d_step_sigma: float = 0.0      # > 0: d_step = -d_step_sigma * Phi^-1(1 - d_step_eps) instead (eq. 6)
    d_step_eps: float = 0.05       # eps of the d_step_sigma rule (eq. 6)
    sg_feasibility: str = "rows"   # rows: Algorithm 1 on the rows in R^m, a* then clipped (the paper); box: in the box
    sg_executed: str = "clip"      # rows: execute clip(a*) (the paper) or nearest_in_box (beyond it)
    sg_fallback: str = "none"      # where every row is dropped: none (the paper) or descend (beyond it)
    sg_margin_lr: float = 0.0      # > 0: adaptive margin mu_i on d_step (beyond the paper), mu_i += lr (breach_i - target) per epoch
    sg_margin_target: float = 0.01  # adaptive margin: target share of steps whose executed action is predicted to breach d_step at horizon i
    sg_margin_max: float = 0.5     # adaptive margin: upper bound of mu_i, in c_step units (metres for the bundled tasks)
    sg_dither: float = 0.0         # > 0: where a row moved a, execute clip(a_exec + N(0, (dither * half-width)^2)) (beyond the paper)
    safeguard_method: str = "exact"  # project()'s solver: exact (active sets) or cvxpylayers (the conic reference)
    # [lookahead] SGPO's and SL's look-ahead networks (eq. 7) and their fit (eq. 12)
    lookahead_hidden: list = field(default_factory=lambda: [64, 64])  # MLP sizes of the look-ahead networks
    lookahead_activation: str = "relu"  # hidden activation of the look-ahead MLPs (relu: lower L1 error, faster)
    lookahead_g_fit: str = "all"   # which steps g_i learns from: all (eq. 12) or uncorrected (those the safeguard left alone; b_i: all)
    lookahead_hold: int = 1        # the row of horizon i models the action held min(i, hold) steps (1: a_t alone, eq. 7)
    lookahead_lr: float = 1e-3     # Adam learning rate of the look-ahead networks
    lookahead_iters: int = 64      # Adam minibatch steps per epoch (warm-started across epochs)
    lookahead_batch: int = 512     # minibatch size of the look-ahead fit
    lookahead_holdout: float = 0.1  # fraction of the epoch held out for the logged L1 error per horizon
    # [guide] SGPO's guide loss (eq. 10) and its weight (eq. 11)
    eta: float = 0.1               # guide-loss weight (eq. 11)
    guide_grad: str = "detach"     # detach: a* a fixed target; through: gradient through the projection
    guide_target: str = "executed"  # what the guide loss imitates: executed = clip(a*), projection = a*
    # [rrl] RRL: Recovery RL (Thananjeyan et al. 2021), model-free recovery; see algos/rrl.py
    rrl_gamma_risk: float = 0.9    # discount of the safety critic Q_risk
    rrl_eps_risk: float = 0.3      # switch to the recovery policy when Q_risk(s, a_task) > eps_risk
    rrl_lr: float = 3e-4           # Adam, Q_risk and pi_rec
    rrl_updates: int = 100         # minibatch steps per epoch
    rrl_batch: int = 512           # RRL: minibatch size of the Q_risk and pi_rec fits
    rrl_replay_size: int = 100_000  # FIFO replay of executed transitions
    rrl_tau: float = 0.02          # Polyak averaging of the target critics
    rrl_rec_noise: float = 0.1     # std of the Gaussian exploration noise on recovery actions
    rrl_offline_steps: int = 150_000  # env steps of the offline phase before training (0: online only)
    rrl_offline_hold: int = 20     # the offline behaviour policy holds each uniform random action this many steps
    rrl_offline_updates: int = 3_000  # minibatch steps pretraining Q_risk and pi_rec on the offline data

    @property
    def steps_per_env(self) -> int:
        return self.steps_per_epoch // self.num_envs

    @property
    def epochs(self) -> int:
        return -(-self.total_steps // self.steps_per_epoch)


FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}


_TYPES = {f.name: type(f.default) if f.default is not dataclasses.MISSING else type(f.default_factory())
          for f in FIELDS.values()}


def _unknown_key(key: str, where: str) -> ConfigError:
    if key in RENAMED:
        return ConfigError(f"config key {key!r} in {where} is now called {RENAMED[key]!r} (saved runs and config "
                           f"files are read under the new name): use {RENAMED[key]}")
    close = difflib.get_close_matches(key, FIELDS, n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    return ConfigError(f"unknown config key {key!r} in {where}.{hint} Valid keys: {', '.join(FIELDS)}")


MAX_WIDTH, MAX_LAYERS, MAX_ENVS = 4096, 16, 1024  # what a config may ask for (a stranger's run included)


def check_widths(key: str, value: Any, where: str) -> None:
    """``hidden`` / ``lookahead_hidden``: 1 to MAX_LAYERS layer widths, each an int from 1 to MAX_WIDTH."""
    ok = isinstance(value, (list, tuple)) and 1 <= len(value) <= MAX_LAYERS and all(
        isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= MAX_WIDTH for h in value)
    if not ok:
        raise ConfigError(f"config key {key!r} in {where} must be a list of 1 to {MAX_LAYERS} layer widths, each an "
                          f"int from 1 to {MAX_WIDTH}, got {value!r}")


def check_value(key: str, value: Any, where: str) -> Any:
    """Type-check (and lightly coerce: int -> float) one value; return it."""
    if key not in FIELDS:
        raise _unknown_key(key, where)
    want = _TYPES[key]
    if want in (int, float) and isinstance(value, str):  # PyYAML (YAML 1.1) reads 3e-4 as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if want is int and isinstance(value, float) and value.is_integer():
        value = int(value)  # 3e5
    ok = isinstance(value, want) and not (want in (int, float) and isinstance(value, bool))
    if not ok:
        raise ConfigError(f"config key {key!r} in {where} must be {want.__name__}, got {value!r} "
                          f"({type(value).__name__})")
    if key in CHOICES and value not in CHOICES[key]:
        raise ConfigError(f"config key {key!r} in {where} must be one of {', '.join(CHOICES[key])}, got {value!r}")
    if key in ("hidden", "lookahead_hidden"):
        check_widths(key, value, where)
    if key == "horizons" and not (value and all(isinstance(i, int) and not isinstance(i, bool) and i >= 1 for i in value)
                                  and list(value) == sorted(set(value))):
        raise ConfigError(f"config key 'horizons' in {where} must be a non-empty increasing list of ints >= 1 "
                          f"(the look-ahead set M, nearest first, e.g. [1, 6, 11, 16, 21]), got {value!r}")
    return value


def validate(cfg: TrainConfig, run_dir: Path | None = None, check_env: bool = True) -> TrainConfig:
    """Cross-field checks; raises ConfigError. ``run_dir``: the run whose config.yaml this is (its env's module
    is never imported from inside it, ``envs.env_spec``). ``check_env=False`` leaves the env ID unresolved (an
    actor loads without its env)."""
    positive = ("total_steps", "num_envs", "steps_per_epoch", "torch_threads", "critic_epochs",
                "critic_minibatches", "ppo_epochs", "ppo_minibatches", "cg_iters", "max_backtracks")
    for k in positive:
        if getattr(cfg, k) <= 0:
            raise ConfigError(f"config key {k!r} must be > 0, got {getattr(cfg, k)}")
    for k in ("delta", "cost_sharpness", "pi_lr", "critic_lr", "clip_ratio"):
        if getattr(cfg, k) <= 0:
            raise ConfigError(f"config key {k!r} must be > 0, got {getattr(cfg, k)}")
    if not 0 <= cfg.gamma < 1 or not 0 <= cfg.lam <= 1 or not 0 <= cfg.cost_lam <= 1:
        raise ConfigError(f"need 0 <= gamma < 1 and lam, cost_lam in [0, 1]; got gamma={cfg.gamma}, "
                          f"lam={cfg.lam}, cost_lam={cfg.cost_lam}")
    if cfg.lookahead_hold < 1:
        raise ConfigError(f"lookahead_hold must be an int >= 1 (1: the action now alone, eq. 7), got {cfg.lookahead_hold}")
    if cfg.lookahead_iters <= 0 or cfg.lookahead_batch <= 0 or cfg.lookahead_lr <= 0 or cfg.eta < 0:
        raise ConfigError("need lookahead_iters, lookahead_batch, lookahead_lr > 0 and eta >= 0; got "
                          f"{cfg.lookahead_iters}, {cfg.lookahead_batch}, {cfg.lookahead_lr}, {cfg.eta}")
    if not 0 <= cfg.lookahead_holdout < 1 or cfg.d_step_sigma < 0 or not 0 < cfg.d_step_eps < 1:
        raise ConfigError("need 0 <= lookahead_holdout < 1, d_step_sigma >= 0 and 0 < d_step_eps < 1; got "
                          f"{cfg.lookahead_holdout}, {cfg.d_step_sigma}, {cfg.d_step_eps}")
    if not 0 < cfg.backtrack_coef < 1:
        raise ConfigError(f"config key 'backtrack_coef' must be in (0, 1), got {cfg.backtrack_coef}")
    if cfg.steps_per_epoch % cfg.num_envs:
        raise ConfigError(f"steps_per_epoch={cfg.steps_per_epoch} must be a multiple of num_envs={cfg.num_envs} "
                          f"(each env runs steps_per_epoch / num_envs steps per epoch)")
    for k in ("rrl_updates", "rrl_batch", "rrl_replay_size", "rrl_lr"):  # RRL
        if getattr(cfg, k) <= 0:
            raise ConfigError(f"config key {k!r} must be > 0, got {getattr(cfg, k)}")
    for k in ("rrl_offline_steps", "rrl_offline_updates"):
        if getattr(cfg, k) < 0:
            raise ConfigError(f"config key {k!r} must be >= 0, got {getattr(cfg, k)}")
    if cfg.rrl_offline_hold <= 0:
        raise ConfigError(f"config key 'rrl_offline_hold' must be > 0, got {cfg.rrl_offline_hold}")
    if not (0 <= cfg.rrl_gamma_risk < 1 and 0 < cfg.rrl_eps_risk < 1 and 0 < cfg.rrl_tau <= 1
            and cfg.rrl_rec_noise >= 0):
        raise ConfigError("need 0 <= rrl_gamma_risk < 1, 0 < rrl_eps_risk < 1, 0 < rrl_tau <= 1 and "
                          f"rrl_rec_noise >= 0; got {cfg.rrl_gamma_risk}, {cfg.rrl_eps_risk}, {cfg.rrl_tau}, "
                          f"{cfg.rrl_rec_noise}")
    if not 0 <= cfg.seed < 2**63:
        raise ConfigError(f"seed must be an integer in [0, 2**63), got {cfg.seed}")
    if cfg.checkpoint_every < 0:
        raise ConfigError(f"config key 'checkpoint_every' must be >= 0 (0: only last.pt), got {cfg.checkpoint_every}")
    for k in ("damping", "lambda_lr", "lambda_init", "entropy_coef", "target_kl", "max_grad_norm"):
        if getattr(cfg, k) < 0:
            raise ConfigError(f"config key {k!r} must be >= 0, got {getattr(cfg, k)}")
    if not -20.0 <= cfg.log_std_init <= 2.0:
        raise ConfigError(f"log_std_init must be in [-20, 2] (an initial action std of e^-20 to e^2 = 7.4), got "
                          f"{cfg.log_std_init}")
    for key in ("hidden", "lookahead_hidden"):
        check_widths(key, getattr(cfg, key), "the config")
    name = cfg.run_name
    if name and (name in (".", "..") or "/" in name or "\\" in name or name != name.strip()
                 or any(ord(c) < 32 or ord(c) == 127 for c in name)):
        raise ConfigError(f"run_name must be a plain directory name (no '/', '..', control characters or surrounding spaces), got "
                          f"{name!r}; choose the parent directory with --logdir")
    if cfg.algo in ("sgpo", "sl") and (cfg.sg_fallback != "none" or cfg.sg_executed != "clip") and (
            cfg.guide_grad == "through" or cfg.guide_target == "projection"):
        raise ConfigError("sg_fallback=descend and sg_executed=nearest_in_box change the executed action outside the "
                          "projection; use them with guide_grad=detach and guide_target=executed")
    if not 0 <= cfg.sg_dither <= 1:
        raise ConfigError(f"sg_dither must be in [0, 1] (a fraction of the action box's half-width), got {cfg.sg_dither}")
    if cfg.sg_margin_lr < 0 or not 0 <= cfg.sg_margin_target < 1 or cfg.sg_margin_max < 0:
        raise ConfigError("need sg_margin_lr >= 0, 0 <= sg_margin_target < 1 and sg_margin_max >= 0; got "
                          f"{cfg.sg_margin_lr}, {cfg.sg_margin_target}, {cfg.sg_margin_max}")
    if cfg.algo in ("sgpo", "sl") and max(cfg.horizons) > cfg.steps_per_epoch // cfg.num_envs:
        raise ConfigError(f"the farthest look-ahead horizon ({max(cfg.horizons)}) is longer than a rollout "
                          f"(steps_per_epoch / num_envs = {cfg.steps_per_epoch // cfg.num_envs} steps per env), so "
                          f"its network would have no target: shorten horizons or lengthen the rollout")
    if "max_episode_steps" in cfg.env_kwargs and not (isinstance(cfg.env_kwargs["max_episode_steps"], int)
                                                      and cfg.env_kwargs["max_episode_steps"] >= 1):
        raise ConfigError(f"env_kwargs max_episode_steps must be an int >= 1, got {cfg.env_kwargs['max_episode_steps']!r}")
    if "envs_per_worker" in cfg.env_kwargs:  # the Safety-Gymnasium bridge's: envs that share a worker process
        from sgpo_diff.safety_gymnasium import TASKS, check_envs_per_worker

        if cfg.env not in {f"sgpo_diff/{task}" for task in TASKS}:
            raise ConfigError(f"env_kwargs envs_per_worker is an option of the Safety-Gymnasium tasks "
                              f"(sgpo_diff/Safety...), not of {cfg.env}; leave it out")
        try:
            check_envs_per_worker(cfg.env_kwargs["envs_per_worker"])
        except ValueError as e:
            raise ConfigError(f"env_kwargs {e}") from None
    if cfg.num_envs > MAX_ENVS:
        raise ConfigError(f"num_envs must be at most {MAX_ENVS}, got {cfg.num_envs}")
    if check_env:
        check_env_id(cfg.env, run_dir)
    return cfg


def describe() -> dict[str, tuple[object, str]]:
    """{key: (default, meaning)} for every TrainConfig field, read from the comments of its definition above (the
    one source of ``train --help``, ``python -m sgpo_diff.config --markdown`` and docs/training.md's table)."""
    import inspect
    import re

    out, defaults = {}, to_dict(TrainConfig())
    for line in inspect.getsource(TrainConfig).splitlines():
        m = re.match(r"    (\w+): [^=]+= .+?  # (.+)$", line)
        if m and m.group(1) in defaults:
            out[m.group(1)] = (defaults[m.group(1)], m.group(2).strip())
    return {k: out.get(k, (defaults[k], "")) for k in defaults}


@functools.cache
def sections() -> dict[str, tuple[str, tuple[str, ...]]]:
    """{section: (title, its keys)}, in the order of TrainConfig, read from its ``# [section] title`` lines: the
    keys grouped by concern. A config file may nest a section's keys under its name (``safeguard: {horizons:
    ...}``) or give them flat; ``config.yaml`` is written nested."""
    import inspect
    import re

    out: dict[str, tuple[str, list[str]]] = {}
    current = None
    for line in inspect.getsource(TrainConfig).splitlines():
        head = re.match(r"    # \[(\w+)\] (.+)$", line)
        if head:
            current = head.group(1)
            out[current] = (head.group(2).strip(), [])
        elif (m := re.match(r"    (\w+): ", line)) and m.group(1) in FIELDS:
            out[current][1].append(m.group(1))
    return {k: (title, tuple(keys)) for k, (title, keys) in out.items()}


def section_of(key: str) -> str:
    return next(name for name, (_, keys) in sections().items() if key in keys)


RENAMED = {"cost_K": "cost_sharpness"}  # earlier name -> key: K is also the number of look-ahead rows


def keys_table() -> str:
    """The config keys as Markdown tables, one per section (key, default, meaning)."""
    described, parts = describe(), []
    for name, (title, keys) in sections().items():
        rows = [f"**`{name}`**: {title}", "", "| key | default | meaning |", "|---|---|---|"]
        for k in keys:
            default, meaning = described[k]
            shown = "(empty)" if default == "" else yaml.safe_dump(default, default_flow_style=True).strip()
            shown = shown.removesuffix("\n...").removesuffix(" ...").strip()
            rows.append(f"| `{k}` | `{shown}` | {meaning.replace('|', '/')} |")
        parts.append("\n".join(rows))
    return "\n\n".join(parts)


def check_threads(cfg: TrainConfig) -> TrainConfig:
    """torch_threads <= the CPUs of this machine (checked where a user sets it, not on a saved run's config)."""
    cpus = os.cpu_count() or 1
    if cfg.torch_threads > cpus:
        raise ConfigError(f"torch_threads={cfg.torch_threads} exceeds the {cpus} CPUs of this machine")
    return cfg


def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)
