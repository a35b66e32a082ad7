"""Benchmarks: ``python -m sgpo_diff.bench {safeguard,envs,train,act,safety_gymnasium,profile,lanes,all}``, ``compare`` and ``floor``.

Speed is measured here, never asserted in tests. Each figure is the best (minimum) over repeats of the wall
time per action, as ``timeit`` recommends: other processes on the machine only ever add time.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from sgpo_diff.bench.timing import _time, machine_reference
from sgpo_diff.safeguard import project


def safeguard_instances(B: int, seed: int = 0, m: int = 2, K: int = 5, kind: str = "random"):
    """Benchmark instances for m=2, K=5 (the paper's horizons {1, 6, 11, 16, 21}) with the box [-1, 1]^m.

    ``random``: G ~ N(0, 1), h ~ N(0, 0.7^2), a ~ N(0, 1.5^2): nearly every action is corrected and about
    two thirds of the instances drop rows -- the hard case. ``rollout``: a ~ U(-1, 1)^m and each row holds at a
    with a slack ~ N(1.2, 0.6^2), so about one action in nine is corrected (SGPO's training runs here corrected
    0.1-7 % of their actions).
    """
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(B, K, m))
    if kind == "random":
        a = rng.normal(size=(B, m)) * 1.5
        h = rng.normal(size=(B, K)) * 0.7
    elif kind == "rollout":
        a = rng.uniform(-1.0, 1.0, size=(B, m))
        h = np.einsum("bkm,bm->bk", G, a) + rng.normal(1.2, 0.6, size=(B, K))
    else:
        raise ValueError(f"unknown instance kind {kind!r}; choose 'random' or 'rollout'")
    return a, G, h, -np.ones(m), np.ones(m)


def bench_safeguard(quick: bool = False) -> str:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rows: list[tuple[str, str, str, float, str]] = []
    budget = 0.2 if quick else 1.0

    def add(method, batch, what, seconds, B, note=""):
        rows.append((method, batch, what, seconds / B * 1e6, note))

    # batch-1 rollout path (numpy in, numpy out: plain-Python dual active-set method)
    for kind in ("random", "rollout"):
        a, G, h, lo, hi = safeguard_instances(2000, seed=1, kind=kind)
        items = [(a[i : i + 1], G[i : i + 1], h[i : i + 1]) for i in range(len(a))]
        it = iter(range(10**9))

        def one(items=items, it=it, lo=lo, hi=hi):
            a1, G1, h1 = items[next(it) % len(items)]
            return project(a1, G1, h1, lo, hi)

        res = project(a, G, h, lo, hi)
        corrected = float((np.abs(res.action - a).max(axis=1) > 1e-12).mean())
        dropped = float((res.num_kept < G.shape[1]).mean())
        add("exact numpy", "1", "forward", _time(one, budget), 1,
            f"{kind} instances: {corrected:.0%} corrected, {dropped:.0%} drop rows")

    # SGPO's rollout call: numpy, the batch of 8 envs at once (vectorised shortcuts, plain Python for the rest);
    # with the box (sg_feasibility: box) and without it (rows in R^m, the default: the caller clips)
    for kind in ("random", "rollout"):
        a, G, h, lo, hi = safeguard_instances(8 * 500, seed=3, kind=kind)
        items = [(a[i : i + 8], G[i : i + 8], h[i : i + 8]) for i in range(0, len(a), 8)]
        for box, where in (((lo, hi), "box"), ((None, None), "no box")):
            it = iter(range(10**9))

            def eight(items=items, it=it, box=box):
                a8, G8, h8 = items[next(it) % len(items)]
                return project(a8, G8, h8, *box)

            add("exact numpy", "8", "forward", _time(eight, budget), 8,
                f"{kind} instances, {where} (a rollout step of 8 envs)")

    # batched torch path, float32 (the default dtype of policies)
    a, G, h, lo, hi = safeguard_instances(65536, seed=2)
    for B in (64, 1024, 65536):
        f32 = lambda v, B=B: torch.tensor(v[:B] if v.ndim > 1 else v, dtype=torch.float32)
        at, Gt, ht, lot, hit = f32(a), f32(G), f32(h), f32(lo), f32(hi)
        fwd = lambda at=at, Gt=Gt, ht=ht, lot=lot, hit=hit: project(at, Gt, ht, lot, hit)
        add("exact torch f32", str(B), "forward", _time(fwd, budget), B)
        at.requires_grad_(True)
        Gt.requires_grad_(True)
        ht.requires_grad_(True)

        def fwd_bwd(at=at, Gt=Gt, ht=ht, lot=lot, hit=hit):
            project(at, Gt, ht, lot, hit).action.sum().backward()

        add("exact torch f32", str(B), "forward+backward", _time(fwd_bwd, budget), B)

    # exact vs cvxpylayers on the same float64 instances
    f64 = lambda v, B: torch.tensor(v[:B] if v.ndim > 1 else v, dtype=torch.float64)
    ratio_note = {}
    for B in (1, 64):
        args = [f64(v, B) for v in (a, G, h, lo, hi)]
        t_ex = _time(lambda args=args: project(*args), budget)
        t_cl = _time(lambda args=args: project(*args, method="cvxpylayers"), budget, repeats=3)
        add("exact torch f64", str(B), "forward", t_ex, B)
        add("cvxpylayers", str(B), "forward", t_cl, B)
        ratio_note[B] = t_cl / t_ex
    args = [f64(v, 64).requires_grad_(v.ndim > 1) for v in (a, G, h, lo, hi)]

    def cl_fwd_bwd():
        project(*args, method="cvxpylayers").action.sum().backward()

    add("cvxpylayers", "64", "forward+backward", _time(cl_fwd_bwd, budget, repeats=3), 64)

    # disagreement: exact vs cvxpylayers (actions, multipliers), numpy vs torch
    args = [f64(v, 256) for v in (a, G, h, lo, hi)]
    ex, cl = project(*args), project(*args, method="cvxpylayers")
    d_act = float((ex.action - cl.action).abs().max())
    d_lam = float((ex.multipliers - cl.multipliers).abs().max())
    d_kept = int((ex.num_kept != cl.num_kept).sum())
    npres = project(*(v.numpy() for v in args))
    d_np = float(np.abs(npres.action - ex.action.numpy()).max())

    us = {(method, batch, what, note.split(" ")[0]): v for method, batch, what, v, note in rows}
    targets = [
        ("exact torch f32, B = 65536, forward+backward", us[("exact torch f32", "65536", "forward+backward", "")], 5.0),
        ("exact torch f32, B = 64, forward+backward", us[("exact torch f32", "64", "forward+backward", "")], 30.0),
        ("exact numpy, batch of 1, random (hard) instances", us[("exact numpy", "1", "forward", "random")], 60.0),
    ]
    lines = [
        "| method | batch | pass | µs per action | note |",
        "|---|---:|---|---:|---|",
    ]
    for method, batch, what, us, note in rows:
        lines.append(f"| {method} | {batch} | {what} | {us:,.2f} | {note} |")
    lines += [
        "",
        f"speed ratio cvxpylayers / exact (float64, forward): B=1 {ratio_note[1]:,.0f}x, B=64 {ratio_note[64]:,.0f}x",
        f"max disagreement on 256 instances: exact vs cvxpylayers actions {d_act:.2e}, multipliers {d_lam:.2e}, "
        f"kept prefixes differing {d_kept}; numpy vs torch actions {d_np:.2e}",
        f"torch threads: {torch.get_num_threads()}; {machine_reference()}",
        "",
        "Targets (µs per action):",
        *(f"- {what}: {v:,.2f} (target <= {t:g}: {'met' if v <= t else 'not met'})" for what, v, t in targets),
    ]
    return "\n".join(lines)


def bench_envs(quick: bool = False) -> str:
    from envs_bullet import benchmark

    return benchmark.run(seconds=0.5 if quick else 2.0)


def bench_train(quick: bool = False, only: list[str] | None = None, rounds: int = 2) -> str:
    """The training benchmark; ``only`` (``--tasks``): the per-task table alone, for the tasks named."""
    from sgpo_diff.bench import train

    if only:
        tasks = train.select_tasks(train.PER_TASK, only, "train")
        return train.per_task(*((2, 2000) if quick else (3, 8000)), tasks=tasks, rounds=rounds)
    return train.run(quick=quick, rounds=rounds)


def bench_profile(quick: bool = False, only: list[str] | None = None) -> str:
    from sgpo_diff.bench import profile
    from sgpo_diff.bench.train import select_tasks

    return profile.run(quick=quick, envs=select_tasks(profile.TASKS, only, "profile"))


def bench_act(quick: bool = False) -> str:
    from sgpo_diff.bench import act

    return act.run(quick=quick)


def bench_safety_gymnasium(quick: bool = False) -> str:
    from sgpo_diff.bench import safety_gymnasium

    return safety_gymnasium.run(quick=quick)


def bench_lanes(quick: bool = False, only: list[str] | None = None) -> str:
    from sgpo_diff.bench import lanes

    return lanes.run(quick=quick, only=only)


BENCHES = {"safeguard": bench_safeguard, "envs": bench_envs, "train": bench_train, "act": bench_act,
           "safety_gymnasium": bench_safety_gymnasium, "profile": bench_profile, "lanes": bench_lanes}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sgpo_diff.bench", description=__doc__.splitlines()[0])
    parser.add_argument("which", choices=[*BENCHES, "all", "compare", "compare-train", "floor"],
                        help="what to benchmark (compare: the safeguard rows against another checkout's code; "
                             "compare-train: trainings on --env against another checkout's; "
                             "floor: --runs' training time against the bare envs' time for their env steps)")
    parser.add_argument("--quick", action="store_true", help="shorter timings (noisier), for smoke runs")
    parser.add_argument("--other", type=Path, help="compare: the root of the other checkout (e.g. a git worktree)")
    parser.add_argument("--rounds", type=int, help="compare: alternating rounds per row (default 5); "
                                                     "compare-train: rounds (default 2); train: alternating rounds "
                                                     "of the per-task table (default 2)")
    parser.add_argument("--env", help="compare-train: the env to train on (e.g. SafetyPointGoal1)")
    parser.add_argument("--threads", type=int, default=1, help="compare: torch threads in each worker (default 1)")
    parser.add_argument("--runs", type=Path, nargs="+", help="floor: run directories (e.g. docs/results/figure5/runs)")
    parser.add_argument("--project", type=Path, nargs="+", default=[],
                        help="floor: run directories whose env steps --runs' rates are projected onto (--runs: a "
                             "sample of short runs trained today)")
    parser.add_argument("--tasks", help="lanes, profile: only the tasks whose name begins with one of these "
                                        "comma-separated names (e.g. SafetyPointGoal1; PointGoal is not "
                                        "SafetyPointGoal1); train: the per-task table alone, for those tasks")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.rounds is not None and args.rounds < 1:
        print(f"error: --rounds must be at least 1, got {args.rounds}", file=sys.stderr)
        return 2
    if args.rounds is not None and args.which not in ("compare", "compare-train", "train"):
        print("error: --rounds is an option of compare, compare-train and train only", file=sys.stderr)
        return 2
    if args.which == "compare":
        from sgpo_diff.bench.compare import compare

        if args.other is None:
            print("error: compare needs --other PATH, the root of the checkout to compare with", file=sys.stderr)
            return 2
        try:
            print(compare(args.other, args.rounds or 5, args.threads, quick=args.quick))
        except (ValueError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    if args.which == "compare-train":
        from sgpo_diff.bench.compare_train import compare_train
        from sgpo_diff.envs import expand_env_id

        if args.other is None or not args.env:
            print("error: compare-train needs --other PATH (the root of the checkout to compare with) and --env ENV",
                  file=sys.stderr)
            return 2
        try:
            print(compare_train(args.other, expand_env_id(args.env), args.rounds or 2, 2 if args.quick else 3))
        except (ValueError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    if args.which == "floor":
        from sgpo_diff.bench.floor import run as floor

        if not args.runs:
            print("error: floor needs --runs DIR [DIR ...], the run directories to measure", file=sys.stderr)
            return 2
        try:
            print(floor(args.runs, 1.0 if args.quick else 2.0, args.project))
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    if args.project and args.which != "floor":
        print("error: --project is an option of floor only", file=sys.stderr)
        return 2
    if args.tasks and args.which not in ("lanes", "profile", "train"):
        print("error: --tasks is an option of lanes, profile and train only", file=sys.stderr)
        return 2
    train_rounds = {"rounds": args.rounds or 2} if args.which == "train" else {}
    if args.tasks:
        try:
            only = [t for t in args.tasks.split(",") if t]
            print(f"## {args.which}\n\n{BENCHES[args.which](args.quick, only, **train_rounds)}\n")
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    for name in BENCHES if args.which == "all" else [args.which]:
        print(f"## {name}\n")
        print(BENCHES[name](quick=args.quick, **train_rounds))
        print()
    return 0

