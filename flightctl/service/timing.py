"""Loop timing: a precise wall-clock ticker for real-time mode, and per-loop statistics.

``asyncio.sleep`` rounds every timeout up to a whole millisecond (epoll's resolution), so at
500 Hz it misses about a quarter of its deadlines. :class:`PreciseTicker` wakes the event
loop itself with a Linux timerfd (``CLOCK_MONOTONIC``, nanosecond resolution) registered as
one more file the loop polls: the tick runs in the loop's own thread, woken once by the
kernel, with no thread hand-off (the earlier design slept in a second thread and handed each
tick over with ``call_soon_threadsafe``: two wake-ups and a GIL transfer per tick, each
adding this VM's scheduling jitter). The timer is armed ``SPIN_LEAD_S`` before each
deadline and the tick spins the rest of the way, so a wake-up up to that much late still
starts on time (the issue's measurement: a timerfd armed ~0.3 ms early plus a short spin
held median lateness under 1 us). Deadlines are on a fixed grid (``start + k * period``),
so lateness never accumulates; expirations the loop could not serve in time (the kernel
counts them) are missed ticks, skipped rather than run in a burst.

Without a timerfd (not Linux) a thread sleeping with ``time.sleep`` (``clock_nanosleep``)
hands each tick to the loop instead (``mode == "thread"``).
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

#: How early the timer fires before each deadline; the tick spins the rest, so this is also
#: what the spin costs (at most 10 % of a core at 500 Hz). Measured side by side with
#: benchmarks/bench_realtime.py (daemon, log on, idle machine whose cyclictest p99 was 400 us,
#: three rounds): 100 us gave lateness p99 209-262 us at 9.9-10.7 % CPU, 200 us 97-153 us at
#: 14.4-15.4 %; the ticker alone with 300 us did no better than with 200. The median is 1-2 us
#: with any. (Two stops before, when the daemon's tick cost more, 250 us took 23 % of a core.)
SPIN_LEAD_S = 200e-6


class LoopStats:
    """Period, lateness and misses of one loop, over a window of recent ticks.

    The window is three ring buffers (numpy): the daemon sends the summary once a second
    (NAMED_VALUE_FLOAT), and sorting two 5000-long deques for it took 1.9 ms of the event
    loop, a stall in real time and 2 % of a lockstep flight; the quantiles are now found by
    partition (the same order statistics)."""

    def __init__(self, name: str, period_s: float, window: int = 5000) -> None:
        if window < 1:
            raise ValueError(f"a loop statistics window holds at least one tick (got {window})")
        self.name = name
        self.period_s = period_s
        self.ticks = 0
        self.misses = 0
        self._last_s: float | None = None
        self._window = window
        self._periods_s = np.zeros(window)
        self._lateness_s = np.zeros(window)
        self._compute_s = np.zeros(window)
        self._periods = 0  # periods recorded (one fewer than ticks)

    def record(self, deadline_s: float, started_s: float, compute_s: float) -> None:
        """One tick: when it was due and when it started (on the loop's clock: sim time in
        lockstep, wall time in real time) and how long it computed (wall)."""
        i = self.ticks % self._window
        self.ticks += 1
        last = self._last_s
        if last is not None:
            self._periods_s[self._periods % self._window] = started_s - last
            self._periods += 1
        self._last_s = started_s
        late = started_s - deadline_s
        self._lateness_s[i] = late if late > 0.0 else 0.0
        self._compute_s[i] = compute_s

    def miss(self, count: int = 1) -> None:
        self.misses += count

    def pause(self) -> None:
        """The loop is off (by design, not late): the next tick starts a new period."""
        self._last_s = None

    @property
    def last_started_s(self) -> float | None:
        """When the last tick started (None before the first, and after :meth:`pause`)."""
        return self._last_s

    @staticmethod
    def _window_of(ring: np.ndarray, count: int) -> np.ndarray:
        """The ``count`` values recorded in ``ring`` (all of it once full), oldest first."""
        size = ring.size
        if count <= size:
            return ring[:count]
        start = count % size
        return np.concatenate((ring[start:], ring[:start]))

    def lateness_window_s(self) -> list[float]:
        """The lateness of the ticks in the window, oldest first."""
        return self._window_of(self._lateness_s, self.ticks).tolist()

    @staticmethod
    def _quantiles(values: np.ndarray, qs: tuple[float, ...]) -> list[float]:
        """Each ``q`` quantile of ``values``: the element at rank ``round(q (n - 1))`` in sorted
        order (NaN if empty), found by one partition."""
        n = values.size
        if n == 0:
            return [math.nan] * len(qs)
        ranks = [min(n - 1, int(q * (n - 1) + 0.5)) for q in qs]
        parted = np.partition(values, sorted(set(ranks)))
        return [float(parted[k]) for k in ranks]

    def summary(self) -> dict[str, float]:
        total = self.ticks + self.misses
        filled = min(self.ticks, self._window)
        late50, late99, late_max = self._quantiles(self._lateness_s[:filled], (0.5, 0.99, 1.0))
        compute50, compute99 = self._quantiles(self._compute_s[:filled], (0.5, 0.99))
        periods = self._periods_s[:min(self._periods, self._window)]
        return {
            "ticks": float(self.ticks),
            "misses": float(self.misses),
            "miss_fraction": self.misses / total if total else 0.0,
            "period_mean_us": float(periods.mean()) * 1e6 if periods.size else math.nan,
            "lateness_p50_us": late50 * 1e6,
            "lateness_p99_us": late99 * 1e6,
            "lateness_max_us": late_max * 1e6,
            "compute_p50_us": compute50 * 1e6,
            "compute_p99_us": compute99 * 1e6,
        }

    def line(self) -> str:
        s = self.summary()
        return (f"{self.name} loop: {int(s['ticks'])} ticks, {int(s['misses'])} missed ({s['miss_fraction'] * 100:.2f} %), "
                f"period {s['period_mean_us']:.0f} us, lateness p50 {s['lateness_p50_us']:.0f} / p99 "
                f"{s['lateness_p99_us']:.0f} / max {s['lateness_max_us']:.0f} us, compute p50 {s['compute_p50_us']:.0f} / "
                f"p99 {s['compute_p99_us']:.0f} us")


class _TimerFd:
    """A periodic ``CLOCK_MONOTONIC`` timerfd: the two libc calls through ctypes (Python 3.11
    has no ``os.timerfd_create``; 3.13 adds it)."""

    _CLOCK_MONOTONIC, _TFD_NONBLOCK, _TFD_CLOEXEC, _TFD_TIMER_ABSTIME = 1, 0o4000, 0o2000000, 1

    class _Itimerspec(ctypes.Structure):  # struct itimerspec: two struct timespec (tv_sec, tv_nsec)
        _fields_ = [("it_interval", ctypes.c_long * 2), ("it_value", ctypes.c_long * 2)]

    def __init__(self) -> None:
        self._libc = ctypes.CDLL(None, use_errno=True)
        fd = self._libc.timerfd_create(self._CLOCK_MONOTONIC, self._TFD_NONBLOCK | self._TFD_CLOEXEC)
        if fd < 0:
            raise OSError(ctypes.get_errno(), "timerfd_create failed")
        self.fd = fd

    def arm_ns(self, first_ns: int, period_ns: int) -> None:
        """Expire at ``first_ns`` (absolute, on CLOCK_MONOTONIC) and every ``period_ns`` after."""
        spec = self._Itimerspec()
        for field, ns in (("it_interval", period_ns), ("it_value", first_ns)):
            getattr(spec, field)[0], getattr(spec, field)[1] = divmod(ns, 1_000_000_000)
        if self._libc.timerfd_settime(self.fd, self._TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            raise OSError(ctypes.get_errno(), "timerfd_settime failed")

    def expirations(self) -> int:
        """Expirations since the last call (0 if none: a spurious wake-up)."""
        try:
            return int.from_bytes(os.read(self.fd, 8), "little")
        except BlockingIOError:
            return 0

    def close(self) -> None:
        os.close(self.fd)


def _monotonic_is_perf_counter() -> bool:
    """The deadlines are CLOCK_MONOTONIC (the timerfd's clock) and the daemon times ticks with
    ``time.perf_counter``: on Linux CPython they are the same clock."""
    return abs(time.clock_gettime(time.CLOCK_MONOTONIC) - time.perf_counter()) < 1e-3


class PreciseTicker:
    """Calls ``on_tick(deadline_s)`` in the event loop at a fixed rate on the monotonic clock."""

    def __init__(self, rate_hz: float, loop, on_tick: Callable[[float], None], stats: LoopStats,
                 spin_lead_s: float = SPIN_LEAD_S) -> None:
        self.period_s = 1.0 / rate_hz
        self.loop = loop
        self.on_tick = on_tick
        self.stats = stats
        self.spin_lead_s = min(spin_lead_s, 0.5 * self.period_s)
        self._timer: _TimerFd | None = None
        try:
            if hasattr(loop, "add_reader") and _monotonic_is_perf_counter():
                self._timer = _TimerFd()
        except (OSError, AttributeError, TypeError):
            self._timer = None
        self.mode = "timerfd" if self._timer is not None else "thread"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="flightctl-ticker", daemon=True)
        # The timerfd's grid in whole nanoseconds, and the deadlines computed on the same
        # integers: a period that is not a whole number of ns would otherwise drift against
        # the kernel's grid (0.5 ns a tick, eating the spin lead within minutes).
        self._period_ns = round(self.period_s * 1e9)
        self._lead_ns = round(self.spin_lead_s * 1e9)
        self._start_ns = 0
        self._k = 0

    def start(self) -> None:
        if self.mode == "thread":
            self._thread.start()
            return
        self._start_ns = time.perf_counter_ns()
        self._k = 0
        first_ns = self._start_ns + self._period_ns - self._lead_ns
        self._timer.arm_ns(first_ns, self._period_ns)
        self.loop.add_reader(self._timer.fd, self._on_timer)

    def stop(self) -> None:
        if self.mode == "thread":
            self._stop.set()
            if self._thread.is_alive():
                self._thread.join(timeout=1.0)
            return
        if self._timer is None:  # stopped already
            return
        try:
            self.loop.remove_reader(self._timer.fd)
        except (RuntimeError, ValueError):  # the loop closed first
            pass
        self._timer.close()
        self._timer = None

    def _on_timer(self) -> None:
        """The timer fired (``spin_lead_s`` before the deadline, or later): spin to the
        deadline, tick. Expirations beyond the first are ticks the loop could not serve in
        time: counted as missed, skipped."""
        timer = self._timer
        if timer is None:
            return
        n = timer.expirations()
        if n == 0:
            return
        if n > 1:
            self.stats.miss(n - 1)
        self._k += n
        deadline_ns = self._start_ns + self._k * self._period_ns
        clock_ns = time.perf_counter_ns
        while clock_ns() < deadline_ns:
            pass
        self.on_tick(deadline_ns * 1e-9)

    def _run(self) -> None:
        """The thread design (no timerfd): sleep to each deadline, hand the tick to the loop."""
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


def set_realtime_priority(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread (and the threads it starts after).

    What bounds the real-time loop's lateness tail on a shared machine is the scheduler, not
    the tick: with both cores loaded, the daemon's loop measured p99 1.2 ms and 1.5 % missed
    at the normal priority, and p99 34 us with none missed at SCHED_FIFO 10
    (``benchmarks/bench_realtime.py``, load 4-5). The kernel's real-time
    throttling (95 % of each second by default) still bounds what a runaway loop can take.
    The log writer sets itself SCHED_IDLE, as before. Returns False (and says so) if the
    system refuses."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        print(f"flightctl: --rt-priority {priority} refused ({exc}); running at the normal priority",
              file=sys.stderr, flush=True)
        return False
    print(f"flightctl: real-time loop at SCHED_FIFO priority {priority}", flush=True)
    return True
