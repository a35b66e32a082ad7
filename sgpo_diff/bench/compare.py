"""``bench compare --other PATH``: the safeguard rows of ``bench safeguard`` timed alternately with this code and
with another checkout's (e.g. a ``git worktree`` of an older commit), for a before/after ratio on a shared machine.

Two persistent worker processes, one per code tree (``PYTHONPATH`` set to the tree), each build the same instances
and calls; every row is timed in one, then in the other (the order alternating between rounds), ``rounds`` times,
and the best of each is kept (other processes only ever add time). The worker needs only ``project()`` from the
tree it times, so any version of the package can be compared.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# runs in each worker: builds the rows, then answers one row name per line with the best µs per action
WORKER = r'''
import sys, time
import numpy as np, torch
from sgpo_diff.safeguard import project
torch.set_num_threads(int(sys.argv[1]))
budget = float(sys.argv[2])
largest = int(sys.argv[3])

def best(fn, seconds, repeats=3):
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds / repeats or n < 1:
        fn(); n += 1
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n)
    return min(out)

def instances(B, seed, kind, m=2, K=5):
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(B, K, m))
    if kind == "random":
        a, h = rng.normal(size=(B, m)) * 1.5, rng.normal(size=(B, K)) * 0.7
    else:
        a = rng.uniform(-1.0, 1.0, size=(B, m))
        h = np.einsum("bkm,bm->bk", G, a) + rng.normal(1.2, 0.6, size=(B, K))
    return a, G, h, -np.ones(m), np.ones(m)

def cycle(items):
    state = [0]
    def nxt():
        state[0] += 1
        return items[state[0] % len(items)]
    return nxt

rows = {}
for kind in ("random", "rollout"):
    a, G, h, lo, hi = instances(2000, 1, kind)
    one = cycle([(a[i:i + 1], G[i:i + 1], h[i:i + 1]) for i in range(len(a))])
    rows[f"exact numpy, batch 1, {kind}"] = (lambda one=one, lo=lo, hi=hi: project(*one(), lo, hi), 1)
    a, G, h, lo, hi = instances(8 * 500, 3, kind)
    for box, where in (((lo, hi), "box"), ((None, None), "no box")):
        eight = cycle([(a[i:i + 8], G[i:i + 8], h[i:i + 8]) for i in range(0, len(a), 8)])
        rows[f"exact numpy, batch 8, {kind}, {where}"] = (lambda eight=eight, box=box: project(*eight(), *box), 8)
a, G, h, lo, hi = instances(largest, 2, "random")
for B in (b for b in (64, 1024, 65536) if b <= largest):
    t = [torch.tensor(v[:B] if v.ndim > 1 else v, dtype=torch.float32) for v in (a, G, h, lo, hi)]
    rows[f"exact torch f32, B = {B}, forward"] = (lambda t=t: project(*t), B)
    g = [v.clone().requires_grad_(True) for v in t[:3]]
    rows[f"exact torch f32, B = {B}, forward+backward"] = (
        lambda g=g, t=t: project(*g, *t[3:]).action.sum().backward(), B)
for B in (1, 64):
    t = [torch.tensor(v[:B] if v.ndim > 1 else v, dtype=torch.float64) for v in (a, G, h, lo, hi)]
    rows[f"exact torch f64, B = {B}, forward"] = (lambda t=t: project(*t), B)
print("ready\t" + "\t".join(rows), flush=True)
for line in sys.stdin:
    fn, B = rows[line.rstrip("\n")]
    print(f"{best(fn, budget) / B * 1e6:.6f}", flush=True)
'''


def _check_tree(path: Path) -> Path:
    path = Path(path).resolve()
    if not (path / "sgpo_diff" / "safeguard").is_dir():
        raise ValueError(f"--other {path} is not a checkout of this project (it has no sgpo_diff/safeguard/); give "
                         "the root of one, e.g. made with `git worktree add ../before <commit>`")
    return path


def compare(other: Path, rounds: int = 5, threads: int = 1, quick: bool = False) -> str:
    """The Markdown table: every safeguard row, best µs per action with ``other``'s code and with this code
    (``quick``: 0.05 s per timing instead of 0.6, and no B = 65536 rows; for smoke runs)."""
    if rounds < 1 or threads < 1:
        raise ValueError(f"--rounds and --threads must be at least 1 (got {rounds} and {threads})")
    trees = {"other": _check_tree(other), "this": Path(__file__).resolve().parents[2]}
    budget, largest = ("0.05", "1024") if quick else ("0.6", "65536")
    procs = {}
    try:
        for name, root in trees.items():
            env = dict(os.environ, PYTHONPATH=str(root))
            procs[name] = subprocess.Popen([sys.executable, "-c", WORKER, str(threads), budget, largest], stdin=subprocess.PIPE,
                                           stdout=subprocess.PIPE, text=True, env=env, cwd=root)
        names = None
        for name, p in procs.items():
            first = p.stdout.readline().rstrip("\n").split("\t")
            if first[0] != "ready":
                raise RuntimeError(f"the timing worker for {trees[name]} did not start: its sgpo_diff does not import "
                                   "with this Python (run `python -c 'import sgpo_diff'` there to see why)")
            names = first[1:]
        best: dict[str, dict[str, float]] = {n: {} for n in names}
        for r in range(rounds):
            for row in names:
                for name in (("other", "this") if r % 2 == 0 else ("this", "other")):
                    procs[name].stdin.write(row + "\n")
                    procs[name].stdin.flush()
                    us = float(procs[name].stdout.readline())
                    best[row][name] = min(us, best[row].get(name, float("inf")))
    finally:
        for p in procs.values():
            p.stdin.close()
            p.wait()
    lines = [f"Safeguard rows, best of {rounds} alternating rounds, torch threads {threads}; other = {trees['other']}, "
             f"this = {trees['this']}.", "",
             "| row (µs per action) | other | this | other / this |", "|---|---:|---:|---:|"]
    for row in names:
        o, t = best[row]["other"], best[row]["this"]
        lines.append(f"| {row} | {o:,.2f} | {t:,.2f} | {o / t:.2f}x |")
    return "\n".join(lines)
