"""The daemon timing benchmark's lateness figures: arrivals measured against the right 8 ms grid."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_daemon_timing import lateness_against_grid

PERIOD = 0.008


def arrivals(seed: int, phase: float, late_ticks: int, missed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Ten minutes of servo targets on the grid `phase + k * PERIOD`: 0.2 ms latency plus jitter, `late_ticks`
    of them 2-7 ms late (arrivals at every phase), `missed` ticks later than a period (their slot empty)."""
    rng = np.random.default_rng(seed)
    k = np.arange(75_000)
    latency = 0.0002 + rng.exponential(0.0001, len(k))
    late = rng.choice(len(k), late_ticks, replace=False)
    latency[late] += rng.uniform(0.002, 0.007, late_ticks)
    kept = np.setdiff1d(k, rng.choice(len(k), missed, replace=False))
    return 1000.0 + phase + kept * PERIOD + latency[kept], latency[kept], len(k) - len(kept)


def test_the_grid_is_that_of_the_on_time_arrivals_even_when_late_ones_fill_every_phase():
    for seed, phase in ((1, 0.0011), (2, 0.0043), (3, 0.0079)):
        t, latency, missed = arrivals(seed, phase, late_ticks=2000, missed=40)
        lateness, skipped = lateness_against_grid(t, PERIOD)
        minimal = np.percentile(latency, 1.0)  # the grid's phase is that of the earliest on-time arrivals
        assert abs(np.median(lateness) - (np.median(latency) - minimal)) < 5e-5
        assert abs(np.percentile(lateness, 99) - (np.percentile(latency, 99) - minimal)) < 2e-4
        assert missed <= skipped <= missed + 5  # plus the few ticks whose latency passed a whole period


def test_a_stream_without_late_ticks_has_none_and_no_empty_slot():
    t, _, _ = arrivals(4, 0.002, late_ticks=0, missed=0)
    lateness, skipped = lateness_against_grid(t, PERIOD)
    assert skipped == 0
    assert lateness.max() < 0.002
