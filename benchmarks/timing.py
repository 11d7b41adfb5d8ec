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


def timeit_interleaved(fns: dict, min_time: float, rounds: int = 5) -> dict:
    """Seconds per call of each of ``fns`` (name -> callable), measured in ``rounds`` turns in
    which every callable runs for ``min_time / rounds`` seconds (at least one call), so that
    all of them meet the same stretches of a machine whose speed drifts; the median of each
    one's turns."""
    for fn in fns.values():
        fn()
    per: dict = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            per[k].append(timeit(fn, min_time / rounds, min_runs=1))
    return {k: sorted(v)[len(v) // 2] for k, v in per.items()}
