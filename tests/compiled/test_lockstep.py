"""sim_bridge.lockstep: a lockstep exchange in one compiled call is the stages run one by one
(decode, apply the controls, step the plant, pack the sensor step), byte for byte and state
for state, through the server's own read path."""

from __future__ import annotations

import asyncio
import math
import random

import pytest

from flightctl.mavlink import wire
from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe
from sim_bridge.plant import SafetyLimits, Wind
from sim_bridge.server import SimConfig, SimServer, _Link

AIRFRAME = load_airframe(DEFAULT_AIRFRAME_PATH)


class _Transport:
    def __init__(self) -> None:
        self.written: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.written.append(bytes(data))

    def get_write_buffer_size(self) -> int:
        return 0

    def get_extra_info(self, key, default=None):
        return ("127.0.0.1", 1) if key == "peername" else default

    def abort(self) -> None:
        pass

    close = abort


def _server(compiled: bool, cfg: SimConfig, limits: SafetyLimits | None):
    server = SimServer(cfg, log=lambda *args, **kwargs: None)
    server.compiled_exchange = compiled
    if limits is not None:
        server.sim.plant.limits = limits
    link, transport = _Link(server), _Transport()
    link.connection_made(transport)
    return server, link, transport


def _reads(rng: random.Random, count: int):
    """Autopilot reads: mostly lone HIL_ACTUATOR_CONTROLS (hover, climb, cut, out of range,
    non-finite), now and then two frames in one read, a garbled frame or a split frame."""
    seq = 0
    for i in range(count):
        seq = (seq + 1) & 0xFF
        kind = rng.random()
        if i < 400:
            u = [0.75 + 0.05 * math.sin(i / 7.0 + r) for r in range(4)]  # off the floor
        else:
            u = [rng.choice((rng.uniform(0.3, 0.95), 1.0, 1.7, -0.2, 0.0, math.nan, math.inf, -math.inf))
                 for _ in range(4)]
        frame = wire.HIL_ACTUATOR_CONTROLS.pack(seq, 1, 1, i * 2000, u + [0.0] * 12, 129, 1)
        if kind < 0.03:
            yield frame + wire.HIL_ACTUATOR_CONTROLS.pack((seq + 1) & 0xFF, 1, 1, i, u + [0.0] * 12, 129, 1)
        elif kind < 0.05:
            broken = bytearray(frame)
            broken[12] ^= 0x10
            yield bytes(broken)
            yield frame
        elif kind < 0.07:
            yield frame[:9]
            yield frame[9:]
        else:
            yield frame


@pytest.mark.parametrize("case", ["defaults", "1 kHz sensors", "250 Hz sensors", "low limits", "drag in still air",
                                  "gusts with drag", "noise"])
def test_the_compiled_exchange_is_the_stages_one_by_one(case):
    cfg = SimConfig(AIRFRAME, initial_position_m=(0.0, 0.0, 1.0))
    limits = None
    if case == "1 kHz sensors":
        cfg = SimConfig(AIRFRAME, sensor_rate_hz=1000.0)
    elif case == "250 Hz sensors":
        cfg = SimConfig(AIRFRAME, sensor_rate_hz=250.0, initial_position_m=(0.0, 0.0, 1.0))
    elif case == "low limits":  # plant exits part-way through an interval: put back, stepped on
        limits = SafetyLimits(fly_away_distance_m=1.3, fly_away_speed_m_s=1.5, over_spin_rad_s=4.0)
        # 5 ms motors follow the random commands closely enough to trip the limits several times
        # in 1500 reads (the published 0.072 s smooths them into 2 exits)
        cfg = SimConfig(AIRFRAME.replace(motor_time_constant_s=0.005), sensor_rate_hz=250.0,
                        initial_position_m=(0.0, 0.0, 1.0))
    elif case == "drag in still air":
        cfg = SimConfig(AIRFRAME.replace(drag_coefficient_n_s_m=0.005), initial_position_m=(0.0, 0.0, 1.0))
    elif case == "gusts with drag":  # the air moves: the stages (no compiled exchange)
        gust = Wind(steady_m_s=(1.0, -0.5, 0.2), gust_peak_m_s=(2.0, 1.0, 0.0), gust_start_s=0.0, gust_duration_s=0.5)
        cfg = SimConfig(AIRFRAME.replace(drag_coefficient_n_s_m=0.005), wind=gust)
    elif case == "noise":  # draws in Python first: the stages
        cfg = SimConfig(AIRFRAME, gyro_noise_rad_s=0.01, accel_noise_m_s2=0.1, seed=4)
    asyncio.set_event_loop(asyncio.new_event_loop())
    (fast, fast_link, fast_out), (slow, slow_link, slow_out) = _server(True, cfg, limits), _server(False, cfg, limits)
    fused: list[bool] = []  # each call of the compiled exchange: did it run?
    compiled = fast.sim.lockstep_exchange
    fast.sim.lockstep_exchange = lambda *args: fused.append((r := compiled(*args)) is not None) or r
    for read in _reads(random.Random(case), 1500):
        fast.on_data(fast_link, read)
        slow.on_data(slow_link, read)
    assert fast_out.written == slow_out.written
    assert len(fast_out.written) > 1000  # one step per answer (a broken frame is not one)
    a, b = fast.sim, slow.sim
    assert a.plant.state_vector() == b.plant.state_vector() and a.plant.t_s == b.plant.t_s
    assert (a.step_index, a.commands, a.plant_exits, a.plant.on_ground) == (
        b.step_index, b.commands, b.plant_exits, b.plant.on_ground)
    assert a.plant.start_wrench == b.plant.start_wrench
    assert (fast.sent, fast.answered) == (slow.sent, slow.answered)
    counts = lambda link: (link.actuator_messages, link.nonfinite_controls, link.ignored_messages,  # noqa: E731
                           link.reader.bad)
    assert counts(fast_link) == counts(slow_link)
    assert fast_link.nonfinite_controls > 100
    if case == "low limits":
        assert a.plant_exits >= 4
    if case in ("gusts with drag", "noise"):
        assert fused and not any(fused)  # Python runs first: always the stages
    else:
        assert 1000 < sum(fused) < len(fused)  # mostly compiled; a read of two frames: the stages
    asyncio.get_event_loop().close()


def test_rotor_commands_clip_and_count_the_non_finite():
    """HIL_ACTUATOR_CONTROLS' normalised speeds -> rad/s: clipped to [0, 1] of the maximum,
    a NaN or infinite control commands 0 and is counted (both paths use this one function)."""
    import numpy as np

    from sim_bridge.lockstep import rotor_commands

    commands = np.full(4, 7.0)
    assert rotor_commands(np.array([-0.2, 0.5, 1.7, math.nan]), 2500.0, commands) == 1
    assert commands.tolist() == [0.0, 1250.0, 2500.0, 0.0]
    assert rotor_commands(np.array([math.inf, -math.inf, 1.0, 0.0]), 2500.0, commands) == 2
    assert commands.tolist() == [0.0, 0.0, 2500.0, 0.0]
