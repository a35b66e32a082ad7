"""How the benchmarks time: the best (minimum) over repeats, and a reference workload printed beside the figures."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["_time", "machine_reference"]


def _time(fn: Callable[[], object], min_seconds: float = 0.3, repeats: int = 5) -> float:
    """Best seconds per call of ``fn`` over ``repeats`` runs of at least ``min_seconds / repeats`` each."""
    fn()  # warm up (caches, lazy imports)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_seconds / repeats or n < 1:
        fn()
        n += 1
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter() - t0) / n)
    return min(samples)


def machine_reference() -> str:
    """A fixed pure-Python workload, printed beside the figures: this shared machine's speed drifts by 2-4x over a
    day, and this line tells runs on a slow moment from slow code."""
    import timeit

    us = min(timeit.repeat("sum(i * i for i in range(1000))", number=200, repeat=5)) / 200 * 1e6
    return f"machine reference: a pure-Python loop of 1000 multiply-adds takes {us:.1f} µs"
