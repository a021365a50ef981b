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


def per_call_distribution_us(fn, n: int = 20000) -> tuple[float, float, float]:
    """Median, p99 and mean of single calls ``fn(i)`` for i in range(n) (us), with the
    timer's own cost subtracted and the garbage collector paused. Unlike batches, this
    separates the common tick from the occasional one (e.g. the 100 Hz position loop)."""
    import gc

    clock = time.perf_counter_ns
    empty = []
    for _ in range(5000):
        a = clock()
        b = clock()
        empty.append(b - a)
    overhead = statistics.median(empty)
    samples = []
    gc.disable()
    try:
        for i in range(n):
            a = clock()
            fn(i)
            b = clock()
            samples.append((b - a - overhead) / 1000.0)
    finally:
        gc.enable()
    samples.sort()
    return samples[len(samples) // 2], samples[int(0.99 * (len(samples) - 1))], sum(samples) / len(samples)


def run_child(script: str, config: dict, cwd: str | None, timeout_s: float) -> dict:
    """Run ``script --child CONFIG`` in its own process, with ``cwd``'s flightctl and sim_bridge
    (``PYTHONPATH``, inherited by what it starts) when a baseline checkout is measured; its last
    JSON line, or ``{"error": ...}`` with the exception line rather than the last log line."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ)
    if cwd is not None:
        env["PYTHONPATH"] = cwd
    out = subprocess.run([sys.executable, script, "--child", json.dumps(config)], capture_output=True, text=True,
                         cwd=cwd or os.getcwd(), env=env, timeout=timeout_s)
    for line in reversed(out.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    lines = (out.stderr + out.stdout).strip().splitlines()
    errors = [line for line in lines if "Error" in line or "error:" in line]
    return {"error": (errors or lines or ["no output"])[-1][:200]}
