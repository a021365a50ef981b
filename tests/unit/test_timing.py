"""flightctl.service.timing.PreciseTicker: the real-time loop's clock. Checked for what it
guarantees (never early, deadlines on a fixed grid, every period accounted for as a tick
or a miss), not for how late it is: lateness depends on the machine's load and is
measured by benchmarks/bench_realtime.py."""

from __future__ import annotations

import asyncio
import math
import sys
import time

import pytest

from flightctl.service import timing
from flightctl.service.timing import LoopStats, PreciseTicker
from flightctl.mavlink import eventloop

PERIOD_S = 0.002


def _run_ticker(seconds: float, force_thread: bool = False):
    async def run():
        loop = asyncio.get_running_loop()
        stats = LoopStats("test", PERIOD_S, window=10_000)
        calls: list[tuple[float, float]] = []
        done = loop.create_future()

        def tick(deadline_s: float) -> None:
            calls.append((deadline_s, time.perf_counter()))
            if calls[-1][0] - calls[0][0] >= seconds and not done.done():
                done.set_result(None)

        ticker = PreciseTicker(1.0 / PERIOD_S, loop, tick, stats)
        ticker.start()
        await asyncio.wait_for(done, 30.0)
        ticker.stop()
        await asyncio.sleep(0.01)  # nothing more comes once stopped
        return ticker.mode, calls, stats

    if force_thread:
        saved, timing._TimerFd = timing._TimerFd, None
        try:
            return eventloop.run(run())
        finally:
            timing._TimerFd = saved
    return eventloop.run(run())


@pytest.mark.parametrize("force_thread", [False, True], ids=["timerfd", "thread"])
def test_ticks_are_never_early_and_every_period_is_a_tick_or_a_miss(force_thread):
    mode, calls, stats = _run_ticker(0.4, force_thread)
    assert mode == ("thread" if force_thread or not sys.platform.startswith("linux") else "timerfd")
    deadlines = [d for d, _ in calls]
    steps = [round((b - a) / PERIOD_S) for a, b in zip(deadlines, deadlines[1:])]
    assert all(k >= 1 for k in steps)  # on the grid, strictly increasing
    assert all(abs((b - a) - k * PERIOD_S) < 1e-9 for (a, b), k in zip(zip(deadlines, deadlines[1:]), steps))
    if mode == "timerfd":
        # spun to the deadline, never started before it; the grid's gaps are the misses counted
        assert all(started >= deadline for deadline, started in calls)
        assert sum(k - 1 for k in steps) <= stats.misses <= sum(k - 1 for k in steps) + 1
    assert len(calls) + stats.misses >= 0.4 / PERIOD_S - 1


def test_loop_stats_summary_is_the_sorted_windows_order_statistics():
    """The window wraps (ring buffers); the quantiles are nearest-rank over the last
    ``window`` ticks, as sorting them gives."""
    import random

    rng = random.Random(7)
    window = 50
    stats = LoopStats("test", PERIOD_S, window=window)
    assert math.isnan(stats.summary()["lateness_p99_us"])
    started, late, compute = [], [], []
    for k in range(173):
        deadline = k * PERIOD_S
        lateness = rng.choice((0.0, rng.random() * 3e-4, -1e-5))  # early counts as on time
        started.append(deadline + lateness)
        late.append(max(started[-1] - deadline, 0.0))
        compute.append(rng.random() * 1e-4)
        stats.record(deadline, started[-1], compute[-1])
    stats.miss(3)

    def pct(values, q):
        ordered = sorted(values[-window:])
        return ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))] * 1e6

    s = stats.summary()
    periods = [b - a for a, b in zip(started, started[1:])][-window:]
    assert s["ticks"] == 173 and s["misses"] == 3 and s["miss_fraction"] == 3 / 176
    assert s["lateness_p50_us"] == pct(late, 0.5) and s["lateness_p99_us"] == pct(late, 0.99)
    assert s["lateness_max_us"] == max(late[-window:]) * 1e6
    assert s["compute_p50_us"] == pct(compute, 0.5) and s["compute_p99_us"] == pct(compute, 0.99)
    assert s["period_mean_us"] == pytest.approx(sum(periods) / window * 1e6, rel=1e-12)
    assert stats.lateness_window_s() == late[-window:]
