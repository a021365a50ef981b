"""The event loop both processes run on: uvloop when it is installed, asyncio's own otherwise.

A lockstep exchange is one loopback TCP round trip between the simulator and the daemon,
so each side's event-loop turn is on the critical path twice per exchange. Measured here
(two processes ping-ponging 230/100-byte messages over TCP on loopback, 20000 exchanges):
asyncio's selector loop 100-160 us per round trip (streams) and 100-130 us (protocols);
uvloop 29-45 us; blocking sockets with no event loop 16-27 us. uvloop is libuv under
asyncio's API, so nothing else changes; ``FLIGHTCTL_EVENT_LOOP=asyncio`` forces the
standard loop (to compare, or to rule uvloop out).

uvloop's timers have millisecond resolution and round a delay to the *nearest*
millisecond, where asyncio's selector rounds its wait up: :func:`timer_delay_s` rounds up
so that a sub-millisecond sleep waits rather than spins on either loop.
"""

from __future__ import annotations

import asyncio
import math
import os
from collections.abc import Coroutine
from typing import Any

ENV_VAR = "FLIGHTCTL_EVENT_LOOP"


def loop_factory():
    """``uvloop.new_event_loop`` if uvloop is importable and not disabled, else None (asyncio's)."""
    if os.environ.get(ENV_VAR, "").lower() == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


def loop_name() -> str:
    return "asyncio" if loop_factory() is None else "uvloop"


def run(main: Coroutine[Any, Any, Any]) -> Any:
    """``asyncio.run(main)`` on the loop :func:`loop_factory` picks."""
    factory = loop_factory()
    if factory is None:
        return asyncio.run(main)
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive (the imported modules, numpy, scipy,
    pymavlink's tables, the controllers built at start-up) out of the cyclic garbage
    collector's reach (``gc.freeze``), so that a full collection during flight traverses
    only what the flight allocated. Measured in the daemon after start-up: 128 k objects,
    a full collection 112 ms (56 attitude periods lost in real time) before, under 1 ms
    after (tests/unit/test_eventloop.py). The objects are not freed by this; a flight stack
    keeps its start-up objects anyway. Returns how many were frozen."""
    import gc

    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def timer_delay_s(delay_s: float) -> float:
    """``delay_s`` rounded up to a whole millisecond (the resolution of both loops' timers)."""
    if delay_s <= 0.0:
        return 0.0
    return math.ceil(delay_s * 1000.0 - 1e-9) / 1000.0
