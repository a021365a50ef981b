"""Loop timing: a precise wall-clock ticker for real-time mode, and per-loop statistics.

``asyncio.sleep`` rounds every timeout up to a whole millisecond (epoll's resolution), so at
500 Hz it misses about a quarter of its deadlines. :class:`PreciseTicker` runs in its own
thread: it sleeps with ``time.sleep`` (``clock_nanosleep``, microsecond resolution) until
each deadline and hands the tick to the event loop with ``call_soon_threadsafe``. It does
not spin: a spinning thread holds the GIL, and the event loop thread then waits up to the
interpreter's switch interval for it. Deadlines are on a fixed grid (``start + k * period``), so
lateness never accumulates; a tick later than one whole period is counted as missed and
skipped rather than run in a burst.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable


class LoopStats:
    """Period, lateness and misses of one loop, over a window of recent ticks."""

    def __init__(self, name: str, period_s: float, window: int = 5000) -> None:
        self.name = name
        self.period_s = period_s
        self.ticks = 0
        self.misses = 0
        self._last_s: float | None = None
        self.periods_s: deque[float] = deque(maxlen=window)
        self.lateness_s: deque[float] = deque(maxlen=window)
        self.compute_s: deque[float] = deque(maxlen=window)

    def record(self, deadline_s: float, started_s: float, compute_s: float) -> None:
        """One tick: when it was due and when it started (on the loop's clock: sim time in
        lockstep, wall time in real time) and how long it computed (wall)."""
        self.ticks += 1
        if self._last_s is not None:
            self.periods_s.append(started_s - self._last_s)
        self._last_s = started_s
        self.lateness_s.append(max(started_s - deadline_s, 0.0))
        self.compute_s.append(compute_s)

    def miss(self, count: int = 1) -> None:
        self.misses += count

    @staticmethod
    def _percentile(ordered, q: float) -> float:
        """The ``q`` quantile of the already sorted ``ordered`` (NaN if empty)."""
        if not ordered:
            return math.nan
        return ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))]

    def summary(self) -> dict[str, float]:
        total = self.ticks + self.misses
        late, compute = sorted(self.lateness_s), sorted(self.compute_s)  # once each (the window is 5000 long)
        return {
            "ticks": float(self.ticks),
            "misses": float(self.misses),
            "miss_fraction": self.misses / total if total else 0.0,
            "period_mean_us": (sum(self.periods_s) / len(self.periods_s) * 1e6) if self.periods_s else math.nan,
            "lateness_p50_us": self._percentile(late, 0.5) * 1e6,
            "lateness_p99_us": self._percentile(late, 0.99) * 1e6,
            "lateness_max_us": (late[-1] * 1e6) if late else math.nan,
            "compute_p50_us": self._percentile(compute, 0.5) * 1e6,
            "compute_p99_us": self._percentile(compute, 0.99) * 1e6,
        }

    def line(self) -> str:
        s = self.summary()
        return (f"{self.name} loop: {int(s['ticks'])} ticks, {int(s['misses'])} missed ({s['miss_fraction'] * 100:.2f} %), "
                f"period {s['period_mean_us']:.0f} us, lateness p50 {s['lateness_p50_us']:.0f} / p99 "
                f"{s['lateness_p99_us']:.0f} / max {s['lateness_max_us']:.0f} us, compute p50 {s['compute_p50_us']:.0f} / "
                f"p99 {s['compute_p99_us']:.0f} us")


class PreciseTicker:
    """Calls ``on_tick(deadline_s)`` in the event loop at a fixed rate on the monotonic clock."""


    def __init__(self, rate_hz: float, loop, on_tick: Callable[[float], None], stats: LoopStats) -> None:
        self.period_s = 1.0 / rate_hz
        self.loop = loop
        self.on_tick = on_tick
        self.stats = stats
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flightctl-ticker", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    def _run(self) -> None:
        clock = time.perf_counter
        period = self.period_s
        start = clock()
        k = 1
        while not self._stop.is_set():
            deadline = start + k * period
            remaining = deadline - clock()
            if remaining > 0.0:
                time.sleep(remaining)
            late = clock() - deadline
            if late > period:  # the process was descheduled: skip, do not burst
                skipped = int(late / period)
                self.stats.miss(skipped)
                k += skipped
                continue
            try:
                self.loop.call_soon_threadsafe(self.on_tick, deadline)
            except RuntimeError:  # the loop closed
                return
            k += 1
