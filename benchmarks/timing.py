"""Shared timing helper of the benchmark scripts."""

from __future__ import annotations

import time


def timeit(fn, min_time: float, min_runs: int = 3) -> float:
    """Seconds per call of ``fn``: one warm-up call, then calls until both ``min_time`` seconds
    and ``min_runs`` calls have passed."""
    fn()
    n, start = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        el = time.perf_counter() - start
        if el >= min_time and n >= min_runs:
            return el / n
