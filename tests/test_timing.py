"""flightctl.service.timing.PreciseTicker: the real-time loop's clock. Checked for what it
guarantees (never early, deadlines on a fixed grid, every period accounted for as a tick
or a miss), not for how late it is: lateness depends on the machine's load and is
measured by benchmarks/bench_realtime.py."""

from __future__ import annotations

import asyncio
import sys
import time

import pytest

from flightctl.service import timing
from flightctl.service.timing import LoopStats, PreciseTicker
from sim_bridge import eventloop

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
