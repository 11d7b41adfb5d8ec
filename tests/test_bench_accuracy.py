"""The accuracy benchmark's paired bootstrap (benchmarks/bench_accuracy.py) against the exact
distribution over every resampling of a few frames."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import pytest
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


def _fake_task(scene: str, quick: bool, out: str, run: tuple | None) -> tuple[str, dict]:
    """Stands in for bench_accuracy._task: records when it ran, in which process, with how
    many threads, and whether another task was running beside it (where ``out`` holds
    ``wait``, an APR run waits up to 10 s for one, through marker files in ``out``, so the
    check does not hang on how fast processes start)."""
    import os
    import time

    name = "nerf" if run is None else run[3]
    marks = Path(out)
    (marks / f"{scene}-{name}.start").touch()
    t0 = time.time()
    partner = False
    waits = (marks / "wait").exists() and run is not None and run[0] == "apr"
    while waits and time.time() - t0 < 10 and not partner:
        live = {m.stem for m in marks.glob("*.start")} - {m.stem for m in marks.glob("*.end")}
        partner = len(live) >= 2
        time.sleep(0.05)
    time.sleep(0.1)
    info = {"t0": t0, "t1": time.time(), "pid": os.getpid(), "threads": torch.get_num_threads(),
            "rayon": os.environ.get("RAYON_NUM_THREADS"), "partner": partner}
    (marks / f"{scene}-{name}.end").touch()
    if run is None:
        return "nerf", {"nerf": info}
    return name, info


def _fake_intervals(scene: str, quick: bool, out: Path, seeds: int) -> dict:
    return {"scene": scene, "seeds": seeds}


def _check_order(res: dict, seeds: int) -> list[dict]:
    """Every run of the scene ran once, after the NeRF-P part; fine-tuning after its Exp. 4."""
    names = [r[3] for r in B.scene_runs(seeds)]
    assert list(res["runs"]) == names  # listed in scene_runs' order, whatever finished first
    nerf_end = res["nerf"]["t1"]
    for kind, _, seed, name, _ in B.scene_runs(seeds):
        run = res["runs"][name]
        assert run["t0"] >= nerf_end, name
        if kind == "ud":
            assert run["t0"] >= res["runs"][f"exp4_s{seed}"]["t1"], name
    assert res["intervals"] == {"scene": res["scene"], "seeds": seeds}
    return [res["nerf"], *res["runs"].values()]


def test_section_runs_in_dependency_order_one_job(tmp_path):
    calls: list[list[str]] = []
    results = B.run_scenes(["lego", "fox"], True, 2, tmp_path, 1,
                           lambda part: calls.append([r["scene"] for r in part]),
                           task=_fake_task, intervals=_fake_intervals)
    assert [r["scene"] for r in results] == ["lego", "fox"]
    for r in results:
        runs = _check_order(r, 2)
        assert {x["pid"] for x in runs} == {__import__("os").getpid()}
    # Both NeRF-P parts first (they gate everything), fox's before lego's (the longer).
    order = sorted((x["t0"], sc, k) for r in results for sc in [r["scene"]]
                   for k, x in [("nerf", r["nerf"]), *r["runs"].items()])
    assert [(sc, k) for _, sc, k in order[:2]] == [("fox", "nerf"), ("lego", "nerf")]
    # `done` after each scene with the finished ones, in the order the scenes were given.
    assert calls[-1] == ["lego", "fox"] and len(calls) == 2


def test_section_runs_two_jobs_of_one_thread_each(tmp_path):
    import os

    before = torch.get_num_threads()
    (tmp_path / "wait").touch()
    results = B.run_scenes(["lego"], True, 1, tmp_path, 2, lambda part: None,
                           task=_fake_task, intervals=_fake_intervals)
    assert torch.get_num_threads() == before  # this process's threads restored
    runs = _check_order(results[0], 1)
    threads = max(1, (os.cpu_count() or 1) // 2)
    assert all(x["threads"] == threads and x["rayon"] == str(threads) for x in runs)
    # A fresh process per run, never more than two at a time, and two at a time at least once.
    assert len({x["pid"] for x in runs}) == len(runs)
    events = sorted([(x["t0"], 1) for x in runs] + [(x["t1"], -1) for x in runs])
    live = peak = 0
    for _, d in events:
        live += d
        peak = max(peak, live)
    assert peak <= 2
    assert sum(x["partner"] for x in runs) >= 2
    assert results[0]["jobs"] == 2 and results[0]["threads"] == threads


def _failing_task(scene: str, quick: bool, out: str, run: tuple | None) -> tuple[str, dict]:
    if run is not None and run[3] == "exp2_s0":
        raise ValueError("no such thing")
    return _fake_task(scene, quick, out, run)


def test_a_failed_run_is_named(tmp_path):
    with pytest.raises(RuntimeError, match="lego: exp2_s0 failed: no such thing"):
        B.run_scenes(["lego"], True, 1, tmp_path, 2, lambda part: None, task=_failing_task,
                     intervals=_fake_intervals)


def test_runs_whose_inputs_never_come_are_an_error(tmp_path):
    # With no seed, the seed-0 fine-tuning runs have no Exp. 4 to start from: named, not a hang.
    parts: list = []
    with pytest.raises(RuntimeError, match="lego: exp5_s0"):
        B.run_scenes(["lego"], True, 0, tmp_path, 1, parts.append, task=_fake_task,
                     intervals=_fake_intervals)
    assert parts and "nerf" in parts[-1][0]  # what finished was kept
