"""Shared timing helper for the benchmark scripts (run them from anywhere: ``python benchmarks/X.py``)."""

from __future__ import annotations

import statistics
import time

BATCH = 50  # calls per timed batch: perf_counter's own cost (~50 ns) stays below 1 %


def per_call_us(fn, batches: int = 400) -> tuple[float, float]:
    """Median and p99 of the per-call time (us), timed in batches of BATCH calls."""
    clock = time.perf_counter
    samples = []
    for _ in range(batches):
        t0 = clock()
        for _ in range(BATCH):
            fn()
        samples.append((clock() - t0) / BATCH * 1e6)
    samples.sort()
    return statistics.median(samples), samples[int(0.99 * (len(samples) - 1))]
