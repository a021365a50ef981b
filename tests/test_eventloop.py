"""sim_bridge.eventloop: uvloop when installed (the lockstep round trip's event-loop turns),
asyncio's own loop on request, and timer delays rounded up to a whole millisecond."""

from __future__ import annotations

import asyncio

import pytest

from sim_bridge import eventloop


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
