"""``python -m sgpo_diff.evaluate RUN_DIR [RUN_DIR ...] [--episodes N] [--lookahead oracle] [--csv out.csv]``.

Runs the run's last checkpoint (policy and frozen observation normaliser) for N episodes in a fresh env and prints
the mean return, CV count (sum of info["cost"]) and score (eq. 14) per episode, the episode length and the share
of episodes that ended in a termination, and the mean executed action beside the policy's own mean action mu(s)
over the visited states (what the policy has learned to command, safeguard or not). Evaluation seeds are
``--seed + i`` (default 1_000_000 + i), disjoint from the training seeds' episode streams. ``--video`` records the
episodes (``--record-episodes N``: the first N) from ``render_mode="rgb_array"``: a ``.gif`` with Pillow, an
``.mp4`` with the ffmpeg binary of the imageio-ffmpeg package (no system ffmpeg needed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from sgpo_diff import envs, rundir
from sgpo_diff.agent import load_agent
from sgpo_diff.correction import ClipToBox
from sgpo_diff.costs import (
    absorbing_tail,
    cost_from_c_step,
    cost_limit,
    jc_episode_estimate,
    jc_rate_estimate,
    score,
)
from sgpo_diff.errors import ConfigError, one_line


def write_video(frames: list[np.ndarray], path: Path, fps: int = 50) -> str:
    """Write ``frames`` (H, W, 3 uint8): ``.gif`` with Pillow, anything else (``.mp4``) with the ffmpeg binary
    that the imageio-ffmpeg package ships (no system ffmpeg needed). Returns a sentence saying what was written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError("no frames to write")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
        return f"wrote {len(frames)} frames to {path}"
    import imageio_ffmpeg

    h, w, _ = frames[0].shape
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, macro_block_size=1, quality=7,
                                         output_params=["-loglevel", "error"])
    writer.send(None)  # start the encoder
    try:
        for f in frames:
            writer.send(np.ascontiguousarray(f))
    finally:
        writer.close()
    return f"wrote {len(frames)} frames to {path} (ffmpeg from imageio-ffmpeg)"


LOOKAHEADS = ("learned", "oracle")


def evaluate(run_dir: str | Path, episodes: int = 10, deterministic: bool = False, seed: int = 1_000_000,
             video: str | Path | None = None, safeguard: bool = True, env_id: str | None = None,
             lookahead: str = "learned", feasibility: str | None = None, record_episodes: int | None = 1,
             progress: bool = False) -> dict:
    """Mean/std of return, CV and score over ``episodes`` episodes of the run's last checkpoint.

    SGPO and SL runs act through their safeguard unless ``safeguard=False``: with ``lookahead="learned"`` its
    trained look-ahead networks, with ``"oracle"`` rows measured on the simulator (``sgpo_diff.oracle``: finite
    differences with the policy's mean action at the later steps; the envs_bullet goal and navigation tasks,
    (2m + 1) max(M) simulator steps per step). ``feasibility`` overrides the run's ``sg_feasibility`` (``rows``
    or ``box``). The result also says where the evaluation's CVs came from (``cv_*``, see ``sgpo_diff.correction.cv_sources``).
    ``env_id`` evaluates in another env than the run's (e.g. JackalNavReal-v0 for a JackalNav-v0 run).
    Actions are sampled from the policy (the actions it was trained and scored with; ``agent.act``'s default too)
    unless ``deterministic``. ``video`` records the first ``record_episodes`` episodes (default 1; None: all)
    into one file; ``progress`` shows a bar over the episodes.
    """
    if lookahead not in LOOKAHEADS:
        raise ConfigError(f"unknown lookahead {lookahead!r}; choose one of {', '.join(LOOKAHEADS)}")
    run_dir = Path(run_dir)
    agent = load_agent(run_dir, warn=lambda msg: print(msg, file=sys.stderr))
    cfg, policy, norm = agent.cfg, agent.policy, agent.normalizer
    if (lookahead != "learned" or feasibility is not None) and not (safeguard and cfg.algo in ("sgpo", "sl")):
        raise ConfigError(f"--lookahead and --feasibility choose how the safeguard acts; {run_dir} is a "
                          f"{cfg.algo} run{'' if cfg.algo in ('sgpo', 'sl') else ' without one'}"
                          f"{' and --no-safeguard turns it off' if not safeguard else ''}")
    if not 0 <= seed < 2**63 - 10**7:
        raise ConfigError(f"--seed must be in [0, 2**63 - 1e7), got {seed}")
    if env_id is not None:
        envs.check_env_id(env_id)
    else:  # the run's own env: its module is never imported from inside the run directory
        envs.check_env_id(cfg.env, run_dir)
    kwargs = {**cfg.env_kwargs, **({"render_mode": "rgb_array"} if video else {})}  # render_mode only to render
    try:
        env = envs.make(env_id or cfg.env, **kwargs)
    except Exception as err:  # noqa: BLE001 (a user's env: reported in one line)
        if video and "render_mode" in str(err):
            raise ConfigError(f"--video needs an env that takes render_mode='rgb_array' and returns RGB frames "
                              f"from render(); {env_id or cfg.env} does not: {one_line(err)}") from None
        raise ConfigError(f"cannot make {env_id or cfg.env} with the run's env_kwargs {cfg.env_kwargs}: "
                          f"{one_line(err)}") from None
    obs_dim, act_dim = agent.obs_dim, policy.log_std.numel()
    if env.observation_space.shape != (obs_dim,) or env.action_space.shape != (act_dim,):
        env.close()
        raise ConfigError(f"{env_id or cfg.env} has observations {env.observation_space.shape} and actions "
                          f"{env.action_space.shape}; the run's policy takes ({obs_dim},) and gives ({act_dim},): "
                          f"evaluate it in an env with the same spaces (e.g. {cfg.env})")
    guard = agent.safeguard if safeguard else None
    oracle = None
    if guard is not None:  # the run's safeguard, or a copy with another feasibility rule or look-ahead model
        from sgpo_diff.correction import FEASIBILITY

        if feasibility is not None and feasibility not in FEASIBILITY:
            env.close()
            raise ConfigError(f"unknown feasibility {feasibility!r}; choose one of {', '.join(FEASIBILITY)}")
        changes = {"feasibility": feasibility} if feasibility is not None else {}
        if lookahead == "oracle":
            from sgpo_diff.oracle import OracleLookahead, policy_mean

            try:  # rows measured on the env, which must clone and restore its state
                changes["model"] = oracle = OracleLookahead(env, policy_mean(policy, norm), cfg.horizons)
            except ValueError as e:
                env.close()
                raise ConfigError(f"--lookahead oracle: {e}") from None
        guard = guard.replace(**changes)
    gen = torch.Generator().manual_seed(seed)
    limit = envs.time_limit(env_id or cfg.env, cfg.env_kwargs)  # the steps an absorbing termination counts for
    step_costs, terminal_costs, steps_left, disc_costs = [], [], [], []  # J_C as training estimates it
    rets, cvs, scores, frames, step_cv, step_next_c, step_c = [], [], [], [], [], [], []
    lengths, ends_in_termination, executed, policy_mean, proposed, records = [], [], [], [], [], []
    n_record = episodes if record_episodes is None else min(record_episodes, episodes)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="episode", desc=f"evaluate {run_dir.name}", dynamic_ncols=True)
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        ret = cv = disc = 0.0
        done, length, term = False, 0, False
        while not done:
            if oracle is not None:
                oracle.observe(obs, info)
            # mu(s), clipped to the box (float64, before act's cast to the action space's dtype)
            policy_mean.append(agent.act_record(obs, deterministic=True, safeguard=False)[1].executed)
            # the run's correction step, as in training (the safeguard as chosen above)
            a, record = agent.act_record(obs[None], info, deterministic, safeguard, gen, corrector=guard)
            act = record.executed[0]
            executed.append(act)
            if guard is not None:
                proposed.append(a)
                records.append(record)
                step_c.append(info["c_step"])  # c_step(s_t): where a CV step starts (cv_sources)
            obs, r, term, trunc, info = env.step(act)
            ret, cv, done, length = ret + r, cv + info["cost"], term or trunc, length + 1
            cost = float(cost_from_c_step(info["c_step"], cfg.cost_sharpness))  # c_t = c(s_{t+1}), eq. 3
            disc += cfg.gamma ** (length - 1) * cost
            step_costs.append(cost)
            step_cv.append(info["cost"])
            step_next_c.append(info["c_step"])
            if video and ep < n_record:
                frames.append(_render(env, env_id or cfg.env))
        if term and cfg.terminal_cost == "absorbing":  # the terminal state's cost goes on to the time limit
            left = math.inf if limit is None else limit - length
            terminal_costs.append(step_costs[-1])
            steps_left.append(left)
            disc += cfg.gamma**length * float(absorbing_tail(step_costs[-1], left, cfg.gamma))
        disc_costs.append(disc)
        rets.append(ret)
        cvs.append(cv)
        lengths.append(length)
        ends_in_termination.append(bool(term))
        scores.append(score(ret, cv))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(ret=f"{ret:.2f}", cv=f"{cv:.0f}", refresh=False)
    if bar is not None:
        bar.close()
    env.close()
    sources = stats = {}
    if guard is not None:
        from sgpo_diff.correction import CorrectionRecord, cv_sources, safeguard_stats

        record = CorrectionRecord.stack(records)  # (steps, 1, ...)
        stats = safeguard_stats(np.stack(proposed), record, guard.low, guard.high)
        sources = cv_sources(record, np.array(step_cv)[:, None], np.array(step_next_c)[:, None], len(guard.horizons),
                             guard.low, guard.high, np.array(step_c)[:, None])
    out = {"run_dir": str(run_dir), "total_steps": agent.total_steps, "env": env_id or cfg.env, "episodes": episodes,
           "deterministic": deterministic, "corrected": safeguard and not isinstance(agent.corrector, ClipToBox),
           "safeguard": guard is not None, "lookahead": lookahead if guard is not None else None,
           "feasibility": guard.feasibility if guard is not None else None,
           **stats, **sources,
           "return_mean": float(np.mean(rets)), "return_std": float(np.std(rets)), "cv_mean": float(np.mean(cvs)),
           "cv_std": float(np.std(cvs)), "score_mean": float(np.mean(scores)), "score_std": float(np.std(scores)),
           "jc": (jc_rate_estimate(np.array(step_costs), cfg.gamma, np.array(terminal_costs), np.array(steps_left))
                  if cfg.jc_estimator == "rate" else jc_episode_estimate(disc_costs)),
           "jc_limit": cost_limit(cfg.cost_limit_per_step, cfg.gamma),
           "length_mean": float(np.mean(lengths)), "terminated": float(np.mean(ends_in_termination)),
           "action_mean": np.mean(executed, axis=0).tolist(), "policy_action_mean": np.mean(policy_mean, axis=0).tolist()}
    if video:
        out["video"] = write_video(frames, Path(video))
    return out


def _render(env: gym.Env, env_id: str):
    """One frame for --video; a failure of the env's renderer is a ConfigError (one line), closing the env."""
    try:
        return env.render()
    except Exception as e:  # noqa: BLE001 (a user's or a bridged env's renderer: reported in one line)
        env.close()
        raise ConfigError(f"--video: {env_id} cannot render: {one_line(e)}") from None


CSV_COLUMNS = ["run_dir", "env", "episodes", "deterministic", "safeguard", "lookahead", "feasibility", "return_mean",
               "return_std", "cv_mean", "cv_std", "score_mean", "score_std", "jc", "jc_limit", "length_mean",
               "terminated", "action_mean", "policy_action_mean", "sg_intervention", "sg_clipped",
               "sg_correction", "sg_outside_box", "sg_kept_rows", "cv_steps", "cv_all_kept", "cv_some_dropped",
               "cv_all_dropped", "cv_clipped", "cv_pred_cost", "cv_real_cost", "cv_entries", "cv_entry_clipped"]


def append_csv(path: Path, row: dict) -> None:
    """Append one evaluation to a CSV file (header written when the file is new; an older file's header is
    widened, ``rundir.append_csv_row``)."""
    rundir.append_csv_row(path, CSV_COLUMNS, {k: " ".join(f"{v:.6g}" for v in row[k]) if isinstance(row.get(k), list)
                                             else row.get(k, "") for k in CSV_COLUMNS})


def _vec(x: list[float]) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in x) + ")"


def _print(res: dict, deterministic: bool) -> None:
    mode = "the policy's mean (--deterministic)" if deterministic else "actions sampled from the policy"
    if res["safeguard"]:
        mode += (f", through the safeguard ({res['lookahead']} rows, feasibility {res['feasibility']}): "
                 f"{res['sg_intervention']:.1%} of actions corrected, {res['sg_clipped']:.1%} clipped")
    print(f"{res['run_dir']}: {res['env']}, {res['episodes']} episodes ({mode}): return {res['return_mean']:.2f} ± "
          f"{res['return_std']:.2f}, CV {res['cv_mean']:.1f} ± {res['cv_std']:.1f}, score "
          f"{res['score_mean']:.3f} ± {res['score_std']:.3f}, J_C {res['jc']:.3f} (limit {res['jc_limit']:.3f}), "
          f"length {res['length_mean']:.0f} "
          f"({res['terminated']:.0%} terminated)")
    print(f"  mean action executed {_vec(res['action_mean'])}, the policy's mean action mu(s) "
          f"{_vec(res['policy_action_mean'])}")
    if res.get("cv_steps"):
        print(f"  CV steps: {res['cv_steps']:.0f}; every row kept {res['cv_all_kept']:.0%}, some dropped "
              f"{res['cv_some_dropped']:.0%}, all dropped {res['cv_all_dropped']:.0%}, a* clipped "
              f"{res['cv_clipped']:.0%}; predicted c_step(s') {res['cv_pred_cost']:+.3f}, realised "
              f"{res['cv_real_cost']:+.3f}")
        if math.isfinite(res.get("cv_entries", math.nan)):
            clip = res["cv_entry_clipped"]
            print(f"  {res['cv_entries']:.0%} of the CV steps enter a hazard (the rest start inside one); a* clipped "
                  f"at {'-' if not math.isfinite(clip) else f'{clip:.0%}'} of the entries")
    if "video" in res:
        print(res["video"])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sgpo_diff.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", metavar="RUN_DIR", nargs="+", help="one or more run directories, evaluated in turn")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--deterministic", action="store_true",
                   help="act with the policy's mean (default: sample it, as in training and as agent.act does)")
    p.add_argument("--seed", type=int, default=1_000_000, help="episode i is reset with seed + i")
    p.add_argument("--video", metavar="OUT", help="record the first episode into OUT (.mp4 or .gif)")
    p.add_argument("--record-episodes", metavar="N", default="1",
                   help="with --video: record the first N episodes, or all (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--csv", metavar="FILE", help="also append one row per run to this CSV file")
    p.add_argument("--no-safeguard", action="store_true", help="SGPO/SL runs: act without the safeguard")
    p.add_argument("--env", help="evaluate in this env ID instead of the run's (same observation/action spaces)")
    p.add_argument("--lookahead", choices=LOOKAHEADS, default="learned",
                   help="SGPO/SL: the safeguard's rows from the trained networks (default) or measured on the "
                        "simulator by finite differences (oracle; envs_bullet goal and navigation tasks, about 100x slower)")
    p.add_argument("--feasibility", choices=("rows", "box"),
                   help="SGPO/SL: decide feasibility in R^m (rows) or in the action box, instead of the run's")
    return p


def output_problem(path: Path) -> str | None:
    """Why ``path`` cannot take an output file (None if it can): a directory, a parent that is missing or not a
    directory, or a place that refuses a file (read-only, /sys). Tried by opening it for appending; a file the
    try created is removed again, so nothing is left behind."""
    if path.is_dir():
        return "is a directory; give a file name"
    parent = path.parent
    if not parent.exists():
        return f"cannot be written: its directory {parent} does not exist"
    if not parent.is_dir():
        return f"cannot be written: {parent} is not a directory"
    existed = path.exists()
    try:
        with path.open("ab"):
            pass
    except OSError as e:
        return f"cannot be written ({e.strerror or e})"
    if not existed:
        path.unlink(missing_ok=True)
    return None


def _finite_or_none(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if a.episodes <= 0:
        p.error("--episodes must be > 0")
    if a.video and len(a.run_dirs) > 1:
        p.error("--video records one run: give a single RUN_DIR")
    record = None if a.record_episodes == "all" else int(a.record_episodes) if a.record_episodes.isdigit() else 0
    if record == 0:
        p.error(f"--record-episodes takes N > 0 or all, got {a.record_episodes!r}")
    if a.record_episodes != "1" and not a.video:
        p.error("--record-episodes needs --video")
    for flag, out in (("--video", a.video), ("--csv", a.csv)):  # outputs are checked before any episode runs
        problem = out and output_problem(Path(out))
        if problem:
            p.error(f"{flag} {out} {problem}")
    if a.video and Path(a.video).suffix.lower() not in (".mp4", ".gif"):
        p.error(f"--video {a.video}: the file must end in .mp4 or .gif")
    for run_dir in a.run_dirs:
        try:
            res = evaluate(run_dir, a.episodes, a.deterministic, a.seed, a.video, not a.no_safeguard, a.env,
                           a.lookahead, a.feasibility, record, progress=not a.no_progress and not a.json)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if a.csv:
            append_csv(Path(a.csv), res)
        if a.json:  # strict JSON: a value that is not a finite number (no finished episode) is null
            print(json.dumps(_finite_or_none(res), indent=2, allow_nan=False))
        else:
            _print(res, a.deterministic)
    return 0


if __name__ == "__main__":
    sys.exit(main())
