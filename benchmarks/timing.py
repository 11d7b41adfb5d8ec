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
    all of them meet the same stretches of a machine whose speed drifts; the order rotates by
    one each turn (no callable always runs after the same one); the median of each one's
    turns."""
    for fn in fns.values():
        fn()
    names = list(fns)
    per: dict = {k: [] for k in fns}
    for i in range(rounds):
        for k in names[i % len(names):] + names[:i % len(names)]:
            per[k].append(timeit(fns[k], min_time / rounds, min_runs=1))
    return {k: sorted(v)[len(v) // 2] for k, v in per.items()}


def paired_ratios(fns: dict, calls: int, warmup: int = 1) -> dict:
    """Per-call seconds of each of ``fns``, the callables run one call each in turn (the order
    rotating each turn) ``calls`` times, so that every call of one meets the machine in the
    same state as the neighbouring calls of the others: the ratio of two of them, taken call
    by call, cancels the drift that separate timings of seconds each do not (their medians of
    turns still differed by 5-9 % between two names for the same code on the 2-core machine).
    Returns ``{name: [seconds of each call]}``, the calls aligned by turn."""
    names = list(fns)
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    per: dict = {k: [] for k in names}
    for i in range(calls):
        for k in names[i % len(names):] + names[:i % len(names)]:
            t0 = time.perf_counter()
            fns[k]()
            per[k].append(time.perf_counter() - t0)
    return per


def median_ratio(num: list, den: list) -> float:
    """The median over aligned calls of ``num[i] / den[i]``."""
    r = sorted(a / b for a, b in zip(num, den))
    return r[len(r) // 2]
