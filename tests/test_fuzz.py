"""A short seeded run of the parser fuzzer (``tests/fuzz.py``; ``make fuzz`` runs the long one)
and checks that the harness itself sees exceptions, crashes and hangs."""

from __future__ import annotations

import fuzz

# A few thousand cases in all, under 2 minutes on 2 cores.
SHORT_CASES = 3000


def test_short_seeded_fuzz_run_finds_nothing():
    report = fuzz.fuzz(fuzz.DEFAULT_TARGETS, SHORT_CASES, seed=20261216, case_timeout=60.0,
                       log=lambda _: None)
    assert report["cases"] >= SHORT_CASES
    assert report["findings"] == [], "\n".join(
        f"{f['kind']} {f['target']}:{f['case']} {f.get('file', '')}: {f['error']}"
        for f in report["findings"])


def test_the_harness_reports_exceptions_crashes_and_hangs():
    report = fuzz.fuzz(["selftest_exception", "selftest_crash", "selftest_hang"], 6, seed=1,
                       case_timeout=3.0, log=lambda _: None)
    kinds = {(f["target"], f["kind"]) for f in report["findings"]}
    assert ("selftest_exception", "exception") in kinds
    assert ("selftest_crash", "crash") in kinds
    assert ("selftest_hang", "hang") in kinds
    # After a crash or a hang the run goes on with the next case.
    crashed = sorted(f["case"] for f in report["findings"] if f["kind"] == "crash")
    assert len(crashed) >= 2 and crashed == sorted(set(crashed))


def test_mutations_are_reproducible():
    import random

    a = fuzz.mutate(b'{"fl_x": 14.0, "w": 16}\n', random.Random("s:t:3"), True)
    b = fuzz.mutate(b'{"fl_x": 14.0, "w": 16}\n', random.Random("s:t:3"), True)
    assert a == b
