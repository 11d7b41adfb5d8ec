"""The accuracy benchmark's paired bootstrap (benchmarks/bench_accuracy.py) against the exact
distribution over every resampling of a few frames."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_accuracy as B  # noqa: E402


def _errors(seeds: int, n: int) -> dict:
    g = torch.Generator().manual_seed(3)
    e = {f"exp{x}_s{s}": (torch.rand(n, generator=g, dtype=torch.float64) + 0.1 * x,
                          torch.rand(n, generator=g, dtype=torch.float64) * 5)
         for x in (1, 4) for s in range(seeds)}
    e["retrieval"] = (torch.rand(n, generator=g, dtype=torch.float64),
                      torch.rand(n, generator=g, dtype=torch.float64) * 4)
    return e


def test_paired_bootstrap_matches_every_resampling():
    seeds, n = 2, 4
    errors = _errors(seeds, n)
    res = B.paired_intervals(errors, seeds, draws=20000, seed=1)
    # Exact: all n^n resamplings (each equally likely), the same frames for every model; the
    # median of an even count is the mean of the two middle values, as pmrs.metrics reports.
    def median(v):
        v = sorted(v)
        return (v[(len(v) - 1) // 2] + v[len(v) // 2]) / 2

    def figure(names, k, rows):
        return sum(median([errors[m][k][i].item() for i in rows]) for m in names) / len(names)

    e1 = [f"exp1_s{s}" for s in range(seeds)]
    e4 = [f"exp4_s{s}" for s in range(seeds)]
    for k, what in ((0, "t"), (1, "r")):
        full = range(n)
        assert abs(res[f"{what}_vs_exp1"]["ratio"] - figure(e4, k, full) / figure(e1, k, full)) < 1e-12
        assert abs(res[f"{what}_vs_retrieval"]["ratio"]
                   - figure(e4, k, full) / figure(["retrieval"], k, full)) < 1e-12
        combos = list(itertools.product(range(n), repeat=n))
        r1 = [figure(e4, k, c) / figure(e1, k, c) for c in combos]
        rr = [figure(e4, k, c) / figure(["retrieval"], k, c) for c in combos]
        met1 = sum(x <= 0.8 for x in r1) / len(r1)
        metr = sum(x < 1.0 for x in rr) / len(rr)
        assert abs(res[f"{what}_vs_exp1"]["p_met"] - met1) < 0.02, (what, met1)
        assert abs(res[f"{what}_vs_retrieval"]["p_met"] - metr) < 0.02, (what, metr)
        lo, hi = res[f"{what}_vs_exp1"]["lo"], res[f"{what}_vs_exp1"]["hi"]
        assert min(r1) <= lo <= hi <= max(r1)
        # About 5 % of the exact distribution lies below the interval, 5 % above.
        assert sum(x < lo for x in r1) / len(r1) <= 0.07
        assert sum(x > hi for x in r1) / len(r1) <= 0.07
    assert res["frames"] == n and res["draws"] == 20000
