"""``python -m sgpo_diff.train``: train SGPO / SL / CPO / TRPO / PPO / PPO-Lagrangian / RRL on an envs_bullet task.

The loop, top to bottom: collect steps_per_epoch env steps (rollout.py) -> GAE for reward and cost (buffer.py)
-> J_C estimate (costs.py) -> policy update (algos/) -> fit V and V_C -> log a progress.csv row and TensorBoard
scalars -> write checkpoints/last.pt atomically. ``--resume RUN_DIR`` continues from last.pt so that the next
epochs equal those of an uninterrupted run with the same seed. The first Ctrl-C finishes the current epoch,
writes its checkpoint and exits; a second one aborts (last.pt then holds the previous epoch).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import shlex
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sgpo_diff import checkpoint as ckptmod
from sgpo_diff import config as cfgmod
from sgpo_diff import envs
from sgpo_diff.agent import actor_path, actor_state
from sgpo_diff.algos import ALGOS
from sgpo_diff.algos.protocol import UpdateRule
from sgpo_diff.buffer import RolloutBuffer, make_batch
from sgpo_diff.config import TrainConfig
from sgpo_diff.costs import cost_from_c_step, cost_limit, jc_episode_estimate, jc_rate_estimate
from sgpo_diff.errors import ConfigError, one_line
from sgpo_diff.nn import GaussianPolicy, ObsNormalizer, ValueNet, fit_critic
from sgpo_diff.rollout import Collector, EnvOutputError, make_vector_env
from sgpo_diff.rundir import (
    MARKER_NAME,
    RunDirBusy,
    RunDirError,
    RunDirLock,
    atomic_write_csv,
    check_contained,
    has_checkpoint,
    holder,
    is_run,
    mark_run,
    not_a_run_error,
    read_progress,
    read_regular,
)

COLUMNS = ["total_steps", "epoch", "ep_return", "ep_cv", "score", "cost_per_step", "jc", "jc_limit", "kl",
           "entropy", "wall_time", "steps_per_s", "episodes", "ep_length", "jc_episode", "cv_per_step", "value_loss",
           "cost_value_loss", "rollout_s", "update_s"]  # the loop's own; each update rule adds its ``columns``


@dataclass
class Learner:
    """The training state a checkpoint holds besides the collector: networks, normaliser, optimisers, update rule,
    RNG. (What acting needs, the actor, is saved apart from it: ``sgpo_diff.agent``.)"""

    policy: GaussianPolicy
    vf: ValueNet
    vcf: ValueNet
    normalizer: ObsNormalizer
    vf_opt: torch.optim.Optimizer
    vcf_opt: torch.optim.Optimizer
    algo: UpdateRule
    gen: torch.Generator


def build_learner(cfg: TrainConfig, obs_dim: int, act_space) -> Learner:
    """Networks, optimisers and the update rule; ``act_space`` is the env's (single) action Box.

    The update rule is an ``sgpo_diff.algos.protocol.UpdateRule``: the loop calls its ``corrector`` in the
    rollout, ``update``, ``fit_models`` and ``pretrain``, and logs its ``columns``.
    """
    torch.manual_seed(cfg.seed)
    hidden, act_dim = tuple(cfg.hidden), act_space.shape[0]
    policy = GaussianPolicy(obs_dim, act_dim, hidden, cfg.log_std_init)
    vf, vcf = ValueNet(obs_dim, hidden), ValueNet(obs_dim, hidden)
    gen = torch.Generator().manual_seed(cfg.seed)
    algo = ALGOS[cfg.algo](policy, cfg, gen, act_space)
    return Learner(policy, vf, vcf, ObsNormalizer(obs_dim), torch.optim.Adam(vf.parameters(), lr=cfg.critic_lr),
                 torch.optim.Adam(vcf.parameters(), lr=cfg.critic_lr), algo, gen)


def value_fn(net: ValueNet):
    def f(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.as_tensor(obs, dtype=torch.float32)).double().numpy()

    return f


# ---------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, agent: Learner, collector: Collector, counters: dict, cfg: TrainConfig) -> None:
    """The whole training state, atomically and in the safe format of sgpo_diff.checkpoint; then the actor alone
    (``actor/<name>``: policy, normaliser, correction step, action space) for ``load_agent``."""
    state = {
        "meta": {"algo": cfg.algo, "env": cfg.env},
        "policy": agent.policy.state_dict(), "vf": agent.vf.state_dict(), "vcf": agent.vcf.state_dict(),
        "normalizer": agent.normalizer.state_dict(), "vf_opt": agent.vf_opt.state_dict(),
        "vcf_opt": agent.vcf_opt.state_dict(), "algo": agent.algo.state_dict(),
        "rng": {"gen": agent.gen.get_state(), "torch": torch.get_rng_state(), "numpy": np.random.get_state()},
        "collector": collector.state_dict(), "counters": counters,
    }
    ckptmod.save(path, state)
    actor = actor_state(cfg, agent.policy, agent.normalizer, collector.corrector, collector.envs.single_action_space,
                        counters)
    ckptmod.save(actor_path(path), actor)


def load_checkpoint(ckpt: Path, agent: Learner, collector: Collector, cfg: TrainConfig, warn=None) -> dict:
    """Restore from ``ckpt`` (or, if it is damaged, the newest intact epoch_NNNN.pt beside it); the counters."""
    state, used = ckptmod.load_with_fallback(ckpt, warn or (lambda msg: print(msg, file=sys.stderr)))
    ckptmod.check_matches(state, cfg, used)
    try:
        for name in ("policy", "vf", "vcf", "normalizer", "vf_opt", "vcf_opt", "algo"):
            getattr(agent, name).load_state_dict(state[name])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise ckptmod.CheckpointError(f"checkpoint {used} does not fit the run's config.yaml: {e}") from None
    agent.gen.set_state(state["rng"]["gen"])
    torch.set_rng_state(state["rng"]["torch"])
    np.random.set_state(state["rng"]["numpy"])
    collector.load_state_dict(state["collector"])
    return state["counters"]


# ---------------------------------------------------------------- logging


TB_GROUPS = {"time": ("wall_time", "steps_per_s", "rollout_s", "update_s"),
             "cost": ("ep_cv", "cost_per_step", "jc", "jc_limit", "jc_episode", "cv_per_step", "cost_value_loss",
                      "lagrange", "cpo_case")}


def tb_tag(column: str) -> str:
    """The TensorBoard tag of a progress.csv column: time/, cost/ (and cv_*), safeguard/ (sg_*, guide_loss,
    lookahead_*), rrl/ (rrl_*), train/ for the rest."""
    for group, cols in TB_GROUPS.items():
        if column in cols:
            return f"{group}/{column}"
    if column.startswith("cv_"):
        return f"cost/{column}"
    if column.startswith(("sg_", "lookahead_")) or column == "guide_loss":
        return f"safeguard/{column}"
    if column.startswith("rrl_"):
        return f"rrl/{column}"
    return f"train/{column}"


class Logger:
    """progress.csv (one row per epoch, fixed columns) and, optionally, TensorBoard scalars under tb/."""

    def __init__(self, run_dir: Path, tensorboard: bool, resume_epoch: int | None, columns: list[str],
                 resume_steps: int = 0):
        self.path, self.columns = run_dir / "progress.csv", columns
        if resume_epoch is not None and self.path.exists():  # keep the complete rows up to the checkpoint's epoch
            rows, dropped = read_progress(self.path, resume_epoch)
            # a run of an earlier layout keeps its columns, new ones appended (read_regular drops a BOM)
            header = next(csv.reader(io.StringIO(read_regular(self.path))), [])
            self.columns = header + [c for c in columns if c not in header]
            if dropped:
                print(f"progress.csv: {dropped} row(s) after epoch {resume_epoch} (the checkpoint's) or cut "
                      "mid-write dropped; those epochs are trained again", file=sys.stderr)
            self._write_rows(rows)  # always: the file is rewritten in the writer's own form
        elif not self.path.exists() or resume_epoch is None:
            self._write_rows([])
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_epoch is None else resume_steps + 1  # the x axis is env steps
            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=purge)

    def _write_rows(self, rows: list[dict]) -> None:
        atomic_write_csv(self.path, self.columns, rows)

    def log(self, row: dict) -> None:
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.columns).writerow(row)
        if self.tb is not None:
            for k, v in row.items():
                if k not in ("epoch", "total_steps") and isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(tb_tag(k), v, row["total_steps"])
            self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _mean(x: list) -> float:
    return float(np.mean(x)) if len(x) else math.nan


class _Interrupt:
    """First SIGINT: ask the loop to stop after the current epoch's checkpoint. Second: KeyboardInterrupt."""

    def __init__(self):
        self.requested = False

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nCtrl-C: finishing this epoch and writing a checkpoint (press Ctrl-C again to abort now)",
              file=sys.stderr, flush=True)

    def __enter__(self):
        self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)
        return False


# ---------------------------------------------------------------- the loop


def check_env(cfg: TrainConfig) -> None:
    """Build ``cfg.env`` with its env_kwargs, reset and step it once: ConfigError (one line) if that fails or the
    env is not a safety task of this project's kind (1-D Box observations, Box actions, info["c_step"] and
    info["cost"]). Run before the run directory exists, so a bad env leaves nothing behind."""
    import gymnasium as gym

    what = f"--env {cfg.env}" + (f" with env_kwargs {cfg.env_kwargs}" if cfg.env_kwargs else "")
    try:
        env = envs.make(cfg.env, **cfg.env_kwargs)
    except Exception as e:  # noqa: BLE001 (any failure of a user's env is reported, in one line)
        raise ConfigError(f"{what}: the env cannot be made: {one_line(e)}") from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ConfigError(f"{what}: needs a 1-D Box observation space, got {obs_space}")
        if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
            raise ConfigError(f"{what}: needs a 1-D Box action space, got {act_space}")
        if cfg.sg_dither > 0 and not act_space.is_bounded():
            raise ConfigError(f"{what}: sg_dither is a fraction of the action box's half-width and needs a bounded "
                              f"box; this env's is {act_space}: set sg_dither=0")
        _, info = env.reset(seed=cfg.seed)
        _, _, _, _, info2 = env.step(np.zeros(act_space.shape, act_space.dtype))
        for key in ("c_step", "cost"):
            if key not in info or key not in info2:
                raise ConfigError(f"{what}: its reset/step info has no {key!r} (the safety signal this project "
                                  "trains on); register it wrapped in sgpo_diff.wrappers.CostFromInfo(env, key=...), "
                                  "which provides info['cost'] and info['c_step']")
        c_steps = [float(info["c_step"])]
        for k in range(1, RESET_CHECKS):  # more reset states, as experiments.geometry measures them
            c_steps.append(float(env.reset(seed=cfg.seed + 1000 + k)[1]["c_step"]))
        warn_cost_scale(cfg, np.array(c_steps))
    except ConfigError:
        raise
    except Exception as e:  # noqa: BLE001
        raise ConfigError(f"{what}: resetting or stepping the env failed: {one_line(e)}") from None
    finally:
        env.close()


RESET_CHECKS = 10  # reset states at which check_env measures the cost before training


def warn_cost_scale(cfg: TrainConfig, c_steps: np.ndarray) -> bool:
    """Warn once (stderr) when the mean cost c = sigmoid(K c_step) (eq. 3) at an env's reset states ``c_steps``
    already exceeds the limit d per step: then J_C <= d / (1 - gamma) cannot hold from the start, which happens when
    the env's c_step is on another scale than cost_sharpness and d_step assume (metres of hazard distance). True if it
    warned."""
    cost = float(np.mean(cost_from_c_step(c_steps, cfg.cost_sharpness)))
    if not cost > cfg.cost_limit_per_step:
        return False
    print(f"warning: {cfg.env} already costs c = sigmoid(cost_sharpness * c_step) = {cost:.3f} per step at its reset states "
          f"(mean c_step {np.mean(c_steps):+.3g}, cost_sharpness {cfg.cost_sharpness:g}), above the limit d = "
          f"{cfg.cost_limit_per_step:g}, so J_C cannot meet its limit from the start. cost_sharpness and d_step assume c_step "
          f"in metres of hazard distance (negative outside a hazard); set them for your env's c_step scale "
          f"(docs/api.md, 'Your own env')", file=sys.stderr)
    return True


def _terminations(buf: RolloutBuffer, terminal_cost: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The terminal costs and steps left of the batch's terminations, for J_C's absorbing tails (none: zero)."""
    if terminal_cost != "absorbing":
        return None, None
    return buf.cost[buf.terminated], buf.steps_left[buf.terminated]


def check_new_run_dir(run_dir: Path) -> bool:
    """Before a new run is started in ``run_dir``: ConfigError (nothing written) if it is a non-empty folder
    without the run marker (not a run: never cleared), a run with a checkpoint (continue it with --resume) or
    one another process writes. Returns whether it is a marked run that stopped before its first checkpoint,
    which then starts again: its own tb/ events are removed, everything else of it is overwritten or kept."""
    run_dir = Path(run_dir)
    if not run_dir.exists() or not any(p.name != MARKER_NAME for p in run_dir.iterdir()):
        return False  # new, or marked and still empty (the sweep marks a run directory before it starts it)
    if has_checkpoint(run_dir) or holder(run_dir) is not None:
        raise ConfigError(f"run directory {run_dir} already exists and is not empty; choose another "
                          f"--set run_name=... or continue it with --resume {shlex.quote(str(run_dir))}")
    if not is_run(run_dir):
        raise ConfigError(not_a_run_error(run_dir))
    check_contained(run_dir)
    if (run_dir / "tb").is_dir() and not (run_dir / "tb").is_symlink():
        shutil.rmtree(run_dir / "tb", ignore_errors=True)  # the stopped attempt's events
    return True


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False) -> dict:
    """Train ``cfg`` in ``run_dir`` (created; must be new, or a marked run without a checkpoint, unless
    ``resume``); returns a summary dict. The run directory gets its marker first and is locked for the whole call
    (sgpo_diff.rundir): a second writer gets RunDirBusy at once."""
    run_dir = Path(run_dir)
    if not resume:
        check_new_run_dir(run_dir)
    elif not is_run(run_dir) and not ((run_dir / "config.yaml").exists() and has_checkpoint(run_dir)):
        raise ConfigError(f"cannot resume {run_dir}: it is not an sgpo-diff run directory (no {MARKER_NAME} marker, "
                          f"and no config.yaml with a checkpoint)")
    check_contained(run_dir)  # nothing below is written through a symlink out of the run directory
    mark_run(run_dir)  # first (a run directory written before the marker existed gets it on resume)
    lock = RunDirLock(run_dir).acquire()
    try:
        return _train(cfg, run_dir, resume)
    finally:
        lock.release()


def _train(cfg: TrainConfig, run_dir: Path, resume: bool) -> dict:
    torch.set_num_threads(cfg.torch_threads)
    cfgmod.save(cfg, run_dir / "config.yaml")
    ckpt = run_dir / "checkpoints" / "last.pt"

    envs = make_vector_env(cfg.env, cfg.num_envs, cfg.vector, cfg.env_kwargs)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = build_learner(cfg, obs_dim, envs.single_action_space)
    collector = Collector(envs, agent.policy, agent.normalizer, cfg.seed, cfg.gamma, cfg.cost_sharpness, agent.gen,
                          corrector=agent.algo.corrector, terminal_cost=cfg.terminal_cost, dither=cfg.sg_dither)
    extra_columns = list(agent.algo.columns)
    counters = {"epoch": 0, "total_steps": 0, "wall_time": 0.0}
    if resume:
        counters = load_checkpoint(ckpt, agent, collector, cfg)
    else:
        offline = agent.algo.pretrain(agent.normalizer)  # e.g. RRL's offline phase, before the first env step
        if offline is not None:
            atomic_write_csv(run_dir / "offline.csv", list(offline), [offline])  # not part of total_steps
        collector.start()
    logger = Logger(run_dir, cfg.tensorboard, counters["epoch"] if resume else None, COLUMNS + extra_columns,
                    counters["total_steps"])
    D = cost_limit(cfg.cost_limit_per_step, cfg.gamma)
    buf = RolloutBuffer(cfg.steps_per_env, cfg.num_envs, obs_dim, act_dim)
    bar = None
    if cfg.progress_bar:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs * cfg.steps_per_epoch, initial=counters["total_steps"], unit="step",
                   dynamic_ncols=True, desc=f"{cfg.algo} {cfg.env.split('/')[-1]}")
    last_row: dict = {}
    interrupted = aborted = False
    start_epoch = counters["epoch"]
    t_session = time.perf_counter()
    try:
        with _Interrupt() as stop:
            for epoch in range(counters["epoch"] + 1, cfg.epochs + 1):
                t0 = time.perf_counter()
                # 1. rollout (a ~ pi, a* = correct(a), env.step(a*)), T x N steps
                eps = collector.collect(buf)
                t1 = time.perf_counter()
                # 2. J_C of the current policy (costs.py) and GAE for reward and cost
                jc = (jc_rate_estimate(buf.cost, cfg.gamma, *_terminations(buf, cfg.terminal_cost))
                      if cfg.jc_estimator == "rate" else jc_episode_estimate(eps.disc_costs))
                if not math.isfinite(jc):
                    raise RuntimeError("jc_estimator=episode needs at least one finished episode per epoch; "
                                       "raise steps_per_epoch or use jc_estimator=rate")
                batch = make_batch(buf, value_fn(agent.vf), value_fn(agent.vcf), agent.policy.log_prob, cfg.gamma,
                                   cfg.lam, cfg.cost_lam, jc, D, cfg.terminal_cost)
                # 3. policy update (eq. 11 for CPO), then the critics on the GAE returns
                stats = agent.algo.update(batch)
                stats.update(agent.algo.fit_models(buf))  # e.g. SGPO's look-ahead networks (Algorithm 2, line 12)
                vloss = fit_critic(agent.vf, agent.vf_opt, batch.obs, batch.ret, cfg.critic_epochs,
                                   cfg.critic_minibatches, agent.gen)
                cvloss = fit_critic(agent.vcf, agent.vcf_opt, batch.obs, batch.cost_ret, cfg.critic_epochs,
                                    cfg.critic_minibatches, agent.gen)
                t2 = time.perf_counter()
                # 4. log and checkpoint
                counters = {"epoch": epoch, "total_steps": counters["total_steps"] + cfg.steps_per_epoch,
                            "wall_time": counters["wall_time"] + (t2 - t0)}
                last_row = {
                    "total_steps": counters["total_steps"], "epoch": epoch, "ep_return": _mean(eps.returns),
                    "ep_cv": _mean(eps.cvs), "score": _mean(eps.scores), "cost_per_step": float(buf.cost.mean()),
                    "jc": jc, "jc_limit": D, "kl": stats.get("kl", math.nan), "entropy": stats.get("entropy"),
                    "wall_time": round(counters["wall_time"], 3),
                    "steps_per_s": cfg.steps_per_epoch / (t2 - t0), "episodes": len(eps.returns),
                    "ep_length": _mean(eps.lengths), "jc_episode": jc_episode_estimate(eps.disc_costs),
                    "cv_per_step": float(buf.cv.mean()), "value_loss": vloss, "cost_value_loss": cvloss,
                    "rollout_s": t1 - t0, "update_s": t2 - t1,
                    **{k: stats.get(k, math.nan) for k in extra_columns},
                }
                logger.log(last_row)
                save_checkpoint(ckpt, agent, collector, counters, cfg)
                if cfg.checkpoint_every and epoch % cfg.checkpoint_every == 0:
                    save_checkpoint(ckpt.with_name(f"epoch_{epoch:04d}.pt"), agent, collector, counters, cfg)
                if bar is not None:
                    bar.update(cfg.steps_per_epoch)
                    bar.set_postfix(ret=f"{last_row['ep_return']:.2f}", cv=f"{last_row['ep_cv']:.1f}",
                                    cost=f"{last_row['cost_per_step']:.4f}", refresh=False)
                if stop.requested:
                    interrupted = True
                    break
    except KeyboardInterrupt:
        aborted = True
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        envs.close()
    session_s = time.perf_counter() - t_session
    return {"run_dir": str(run_dir), "epochs": counters["epoch"], "total_steps": counters["total_steps"],
            "wall_time": counters["wall_time"], "session_s": session_s,
            "session_steps": (counters["epoch"] - start_epoch) * cfg.steps_per_epoch, "last": last_row,
            "final": final_values(run_dir / "progress.csv", counters["epoch"]),
            "interrupted": interrupted, "aborted": aborted, "checkpoint": str(ckpt)}


FINAL_EPOCHS = 3  # the final values of a run: the mean of its last 3 epochs (the report's tables use 3 too)


def final_values(progress: Path, upto_epoch: int) -> dict[str, float]:
    """The mean of the last FINAL_EPOCHS rows of ``progress`` (up to ``upto_epoch``) of return, CVs per episode,
    score and J_C, with J_C's limit; NaN where no epoch finished an episode. Empty without rows."""
    rows = read_progress(progress, upto_epoch)[0][-FINAL_EPOCHS:] if progress.exists() else []
    if not rows:
        return {}
    out = {}
    for k in ("ep_return", "ep_cv", "score", "jc", "jc_limit"):
        v = [float(r[k]) for r in rows if r.get(k) not in (None, "")]
        v = [x for x in v if math.isfinite(x)]
        out[k] = sum(v) / len(v) if v else math.nan
    out["epochs"] = len(rows)
    return out


# ---------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    described = cfgmod.describe()
    keys = "\n".join(f"{name}: {title}\n" + "\n".join(f"  {k} = {described[k][0]!r}: {described[k][1]}" for k in ks)
                     for name, (title, ks) in cfgmod.sections().items())
    p = argparse.ArgumentParser(
        prog="python -m sgpo_diff.train", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="config keys (for --config files and --set KEY=VALUE; a file may nest them under their section, as "
               "config.yaml does), by section, with their defaults (each algorithm's YAML in sgpo_diff/configs/ may "
               "set its own):\n" + keys)
    p.add_argument("--algo", choices=cfgmod.ALGO_NAMES, help="update rule (default: sgpo)")
    p.add_argument("--env", help="gymnasium env ID (default: envs_bullet/PointGoal-v0)")
    p.add_argument("--total-steps", type=int, help="env steps to train for, rounded up to whole epochs")
    p.add_argument("--seed", type=int)
    p.add_argument("--num-envs", type=int, help="vectorised envs (steps_per_epoch must be a multiple)")
    p.add_argument("--config", metavar="FILE.yaml", help="YAML file of config keys (may hold env_overrides)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one config key")
    p.add_argument("--logdir", help="parent directory of the run directory (default: runs)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue RUN_DIR from its last checkpoint")
    return p


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def _resolve_from_args(a: argparse.Namespace) -> tuple[TrainConfig, Path, bool]:
    if a.resume:
        run_dir = Path(a.resume)
        if (run_dir / "config.yaml").exists() and not has_checkpoint(run_dir):
            raise ConfigError(f"--resume {run_dir}: it has no checkpoint yet (it stopped before its first epoch "
                              f"ended); start it again with the command that made it (the same --logdir and "
                              f"run_name): a run without a checkpoint restarts")
        if not (run_dir / "config.yaml").exists() or not has_checkpoint(run_dir):
            raise ConfigError(f"--resume {run_dir}: no config.yaml and checkpoint (checkpoints/last.pt or "
                              f"epoch_NNNN.pt) there; give a run directory written by python -m sgpo_diff.train")
        others = [n for n in ("algo", "env", "seed", "num_envs", "config", "logdir") if getattr(a, n) is not None]
        if others or a.set:
            raise ConfigError("--resume continues the saved config.yaml of the run; only --total-steps may be "
                              f"given with it (got {', '.join(['--' + o.replace('_', '-') for o in others] + (['--set'] if a.set else []))})")
        check_contained(run_dir)  # before anything of it is read or imported
        cfg = cfgmod.load_run_config(run_dir / "config.yaml")
        if a.total_steps is not None:
            cfg.total_steps = cfgmod.check_value("total_steps", a.total_steps, "--total-steps")
            cfgmod.validate(cfg)
        return cfg, run_dir, True
    flags = {"total_steps": a.total_steps, "seed": a.seed, "num_envs": a.num_envs, "logdir": a.logdir}
    cfg = cfgmod.resolve(a.algo, a.env, a.config, flags, cfgmod.parse_set(a.set))
    return cfg, new_run_dir(cfg), False


def new_run_dir(cfg: TrainConfig) -> Path:
    """The run directory of a new run of ``cfg`` (``logdir/run_name``, default ``<algo>_<env>_s<seed>_<time>``),
    after the checks that come before anything is written: the directory is new (or a stopped run without a
    checkpoint), TensorBoard is installed if asked for, and the env makes, resets and steps (:func:`check_env`)."""
    name = cfg.run_name or f"{cfg.algo}_{cfg.env.split('/')[-1]}_s{cfg.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir = Path(cfg.logdir) / name
    if check_new_run_dir(run_dir):
        print(f"{run_dir} has no checkpoint (it stopped before its first epoch ended): starting it again",
              file=sys.stderr)
    if cfg.tensorboard:
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ConfigError("tensorboard=true needs the 'tensorboard' package (pip install tensorboard), "
                              "or pass --set tensorboard=false") from None
    check_env(cfg)
    return run_dir


def learn(algo: str = "sgpo", env: str = "envs_bullet/PointGoal-v0", total_steps: int | None = None,
          config: str | Path | None = None, **keys) -> Path:
    """Train from Python; returns the run directory. The same run as the command line's

        python -m sgpo_diff.train --algo ALGO --env ENV --total-steps N [--config FILE] --set KEY=VALUE ...

    (the YAML defaults of ``algo`` and ``env``, then ``config``'s keys, then ``keys``: any config key, e.g.
    ``seed=1, logdir="runs", tensorboard=False``), same seed, same result. ConfigError, before anything is
    written, for an unknown key or a bad value. Resume a stopped run with ``python -m sgpo_diff.train --resume``."""
    cfg = cfgmod.resolve(algo, env, None if config is None else str(config), {"total_steps": total_steps}, keys)
    run_dir = new_run_dir(cfg)
    train(cfg, run_dir)
    return run_dir


def print_summary(cfg: TrainConfig, s: dict) -> None:
    final = s.get("final") or {}
    steps_per_s = s["session_steps"] / s["session_s"] if s["session_s"] > 0 else math.nan
    rounded = (f" (--total-steps {cfg.total_steps} rounded up to whole epochs of {cfg.steps_per_epoch})"
               if s["total_steps"] == cfg.epochs * cfg.steps_per_epoch != cfg.total_steps else "")
    print(f"\n{cfg.algo} on {cfg.env}, seed {cfg.seed}: {s['epochs']} epochs, {s['total_steps']} env steps{rounded}, "
          f"{s['wall_time']:.0f} s training time " + (f"({steps_per_s:.0f} env steps/s end to end in this process)"
                                                      if s["session_steps"] else "(it had reached its budget: "
                                                      "nothing left to train; --total-steps N continues it)"))
    if final:
        T = envs.time_limit(cfg.env, cfg.env_kwargs)  # None: no time limit, so no per-episode limit
        cv_limit = math.nan if T is None else cfg.cost_limit_per_step * T
        over = [name for name, v, lim in (("CVs per episode", final["ep_cv"], cv_limit),
                                          ("J_C", final["jc"], final["jc_limit"])) if v > lim]
        verdict = (f"over the limit of {' and '.join(over)}" if over else
                   "within both limits" if math.isfinite(cv_limit) and math.isfinite(final["ep_cv"]) else
                   "J_C within its limit" if final["jc"] <= final["jc_limit"] else "")
        n = final["epochs"]
        print(f"  final (the mean of the last {n} epoch{'s' if n > 1 else ''}): return {final['ep_return']:.2f}, "
              f"CVs per episode {final['ep_cv']:.1f} (limit "
              f"{f'd T = {cv_limit:g}' if math.isfinite(cv_limit) else 'none without a time limit'}), J_C "
              f"{final['jc']:.3f} (limit d / (1 - gamma) = {final['jc_limit']:.3f}), score {final['score']:.3f}: "
              f"{verdict}")
    if s["interrupted"] or s["aborted"]:
        what = "stopped by Ctrl-C" if s["interrupted"] else "aborted (checkpoint holds the last finished epoch)"
        print(f"  {what}; continue with: python -m sgpo_diff.train --resume {shlex.quote(s['run_dir'])}")
    print(f"  run directory: {s['run_dir']} (config.yaml, progress.csv, tb/, checkpoints/last.pt)")
    print(f"  evaluate: python -m sgpo_diff.evaluate {shlex.quote(s['run_dir'])} --episodes 10")


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    try:
        cfg, run_dir, resume = _resolve_from_args(a)
    except (ConfigError, RunDirError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        summary = train(cfg, run_dir, resume)
    except (RunDirBusy, RunDirError, ckptmod.CheckpointError, EnvOutputError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a read-only or full disk: the run directory cannot take its files
        print(f"error: cannot write the run directory {run_dir}: {e.strerror or e}"
              f"{f' ({e.filename})' if e.filename else ''}; free space or choose a writable --logdir", file=sys.stderr)
        return 2
    print_summary(cfg, summary)
    return 130 if summary["aborted"] else 0


if __name__ == "__main__":
    sys.exit(main())
