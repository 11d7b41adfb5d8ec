"""Shared timing helper of the benchmark scripts."""

from __future__ import annotations

import random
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
    one's turns. Each turn runs them in a fresh (seeded) random order: in a fixed or rotated
    order each callable always follows the same one, and what that one leaves behind (freed
    memory the allocator reuses or hands back, caches) biased the next: the same kernel under
    two names, one always after the other, differed by 8 % in four runs of the compositing
    benchmark."""
    for fn in fns.values():
        fn()
    names = list(fns)
    order = random.Random(0)
    per: dict = {k: [] for k in fns}
    for _ in range(rounds):
        for k in order.sample(names, len(names)):
            per[k].append(timeit(fns[k], min_time / rounds, min_runs=1))
    return {k: sorted(v)[len(v) // 2] for k, v in per.items()}
