"""flightctl.mavlink.eventloop: uvloop when installed (the lockstep round trip's event-loop turns),
asyncio's own loop on request, and timer delays rounded up to a whole millisecond."""

from __future__ import annotations

import asyncio

import pytest

from flightctl.mavlink import eventloop


async def _loop_module() -> str:
    return type(asyncio.get_running_loop()).__module__


def test_runs_on_uvloop_when_it_is_installed(monkeypatch):
    pytest.importorskip("uvloop")
    monkeypatch.delenv(eventloop.ENV_VAR, raising=False)
    assert eventloop.run(_loop_module()).startswith("uvloop")
    assert eventloop.loop_name() == "uvloop"


def test_the_standard_loop_on_request(monkeypatch):
    monkeypatch.setenv(eventloop.ENV_VAR, "asyncio")
    assert eventloop.run(_loop_module()).startswith("asyncio")
    assert eventloop.loop_name() == "asyncio"


@pytest.mark.parametrize(
    ("delay_s", "expected_s"),
    [(-1.0, 0.0), (0.0, 0.0), (0.0001, 0.001), (0.0004, 0.001), (0.001, 0.001), (0.0010001, 0.002), (0.25, 0.25)],
)
def test_timer_delays_round_up_to_a_millisecond(delay_s, expected_s):
    # uvloop rounds a delay to the nearest millisecond: 0.4 ms would fire at once, and the
    # real-time simulator's clock would spin instead of sleeping.
    assert eventloop.timer_delay_s(delay_s) == pytest.approx(expected_s, abs=1e-12)


@pytest.mark.integration  # a child interpreter, for a heap and sys.modules of its own
def test_freezing_the_startup_heap_makes_a_full_collection_cheap():
    """Both processes freeze what start-up built before they serve: in a daemon-sized heap
    (its modules and pipelines imported and built) a full collection took ~0.1 s, 50
    attitude periods of a real-time loop; frozen it takes well under a millisecond. Run in
    a child process so that pytest's own heap is left alone."""
    import json
    import subprocess
    import sys

    code = (
        "import gc, json, time\n"
        "from flightctl.controllers.pipeline import build_pipeline\n"
        "from flightctl.params import load_setup\n"
        "import flightctl.service.daemon, flightctl.log.process\n"
        "from flightctl.mavlink import eventloop\n"
        "s = load_setup(); p = build_pipeline('lqr', s.airframe, s.params)\n"
        "gc.collect(); t = time.perf_counter(); gc.collect(); before = time.perf_counter() - t\n"
        "frozen = eventloop.freeze_startup_heap()\n"
        "t = time.perf_counter(); gc.collect(); after = time.perf_counter() - t\n"
        "print(json.dumps({'before': before, 'after': after, 'frozen': frozen}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["frozen"] > 50_000  # measured 128 k
    assert r["before"] > 0.01  # measured 0.11 s here: the stall being removed is real
    assert r["after"] < 0.1 * r["before"] and r["after"] < 0.005
