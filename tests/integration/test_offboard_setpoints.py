"""Offboard setpoints beyond position and velocity, through MAVLink against the real daemon
and plant in lockstep: a yaw rate, body rates, an acceleration, and axes set separately
(PX4's type_mask semantics; the flown rates and accelerations are measured from telemetry)."""

from __future__ import annotations

import math

import pytest

from flightctl.launch import start_stack
from tests.helpers.service import SET_MODE, take_off

HOVER_THRUST = 0.30 / 0.575  # weight / max collective thrust (normalised), as tests/integration/test_service.py
IGNORE_POSITION, IGNORE_VELOCITY, IGNORE_ACCELERATION = 0b111, 0b111 << 3, 0b111 << 6
IGNORE_YAW, IGNORE_YAW_RATE = 1 << 10, 1 << 11
IGNORE_ATTITUDE = 1 << 7


@pytest.fixture()
def stack():
    s = start_stack()
    yield s
    s.stop()


def target(api, mask, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0):
    api.send(api.mav.set_position_target_local_ned_encode(api.sim_ms, 1, 1, 1, mask, *p, *v, *a, yaw, yaw_rate))


def record(api, sim_s: float, send, kind: str = "ATTITUDE") -> list:
    """The ``kind`` messages received while flying ``send`` for ``sim_s`` of vehicle time."""
    seen = []
    end_ms = api.sim_ms + sim_s * 1000.0

    def send_and_keep():
        send()
        seen.append(api.last[kind])

    api.fly_for(sim_s, send_and_keep)
    return [m for m in seen if m.time_boot_ms <= end_ms]


def mean_yaw_rate(attitudes: list) -> float:
    """Unwrapped yaw over time (rad/s), from ATTITUDE's yaw and time_boot_ms."""
    yaw = [attitudes[0].yaw]
    for prev, m in zip(attitudes, attitudes[1:]):
        yaw.append(yaw[-1] + math.remainder(m.yaw - prev.yaw, math.tau))
    return (yaw[-1] - yaw[0]) / ((attitudes[-1].time_boot_ms - attitudes[0].time_boot_ms) * 1e-3)


def test_a_yaw_rate_setpoint_turns_at_that_rate_while_holding_position(stack):
    """Position held, yaw ignored, yaw rate 1 rad/s (NED: clockwise seen from above). The
    reference yaw turns at the rate between setpoints; before, it stayed at the heading the
    setpoint arrived at, and the yaw loop pulling back to it held 0.89 rad/s."""
    api = stack.api
    take_off(api, 1.0)
    mask = IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW

    def turn():
        target(api, mask, p=(0.0, 0.0, -1.0), yaw_rate=1.0)

    turn()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(0.5, turn)  # spin-up
    attitudes = record(api, 3.0, turn)
    assert mean_yaw_rate(attitudes) == pytest.approx(1.0, rel=0.02)
    pos = api.local_position()
    assert math.hypot(pos.x, pos.y) < 0.05 and abs(pos.z + 1.0) < 0.05


def test_a_body_rate_attitude_setpoint_turns_at_those_rates(stack):
    """SET_ATTITUDE_TARGET with the attitude ignored: body rates and thrust. The attitude
    reference turns at the rates from the vehicle's attitude at each arrival, so the
    attitude loop flies the rate instead of holding the attitude the setpoint found."""
    api = stack.api
    take_off(api, 1.0)

    def spin():
        api.send(api.mav.set_attitude_target_encode(api.sim_ms, 1, 1, IGNORE_ATTITUDE, [1.0, 0.0, 0.0, 0.0],
                                                    0.0, 0.0, -0.8, HOVER_THRUST))

    spin()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(0.5, spin)
    attitudes = record(api, 2.0, spin)
    assert mean_yaw_rate(attitudes) == pytest.approx(-0.8, rel=0.03)  # FRD yaw rate -0.8: anticlockwise
    assert max(max(abs(m.roll), abs(m.pitch)) for m in attitudes) < 0.05  # still level


def test_an_acceleration_setpoint_accelerates_the_vehicle_at_that_rate(stack):
    """Acceleration only (PX4 accepts it; it was refused): 0.5 m/s^2 north, none up. No
    position or velocity is held on any axis, so the horizontal speed grows at 0.5 m/s^2
    and the vertical speed stays where it was. Nothing holds the height, so what the z
    integral still carries from the take-off's climb (it is frozen, and applied, while no
    position is set, as PX4's velocity integrator is) shows as a vertical acceleration: the
    vehicle holds its position for 6 s first. Measured with the 0.072 s motor: 0.008 m/s^2
    after that; 0.1 m/s^2 after 2 s, 0.065 m/s^2 straight after the take-off."""
    api = stack.api
    take_off(api, 1.0)

    def hold():
        target(api, IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW_RATE, p=(0.0, 0.0, -1.0))

    hold()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(6.0, hold)
    mask = IGNORE_POSITION | IGNORE_VELOCITY | IGNORE_YAW | IGNORE_YAW_RATE

    def push():
        target(api, mask, a=(0.5, 0.0, 0.0))

    api.fly_for(0.5, push)  # tilt-up
    samples = record(api, 1.5, push, "LOCAL_POSITION_NED")
    first, last = samples[0], samples[-1]
    dt = (last.time_boot_ms - first.time_boot_ms) * 1e-3
    assert (last.vx - first.vx) / dt == pytest.approx(0.5, rel=0.05)
    assert abs(last.vz - first.vz) / dt < 0.05  # 0.5 % of g
    assert max(abs(m.vz) for m in samples) < 0.05 and max(abs(m.vy) for m in samples) < 0.05


def test_horizontal_velocity_at_a_held_altitude(stack):
    """x and y velocity with z position (z's velocity and every acceleration ignored): the
    vehicle flies 0.4 m/s east and holds its 1 m. This mix was refused ("partial mask")."""
    api = stack.api
    take_off(api, 1.0)
    mask = (0b011 | 0b100 << 3) | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE

    def survey():
        target(api, mask, p=(5.0, 5.0, -1.0), v=(0.0, 0.4, 0.0))  # x and y positions ignored

    survey()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(3.0, survey)
    samples = record(api, 1.0, survey, "LOCAL_POSITION_NED")
    assert all(abs(m.vy - 0.4) < 0.03 and abs(m.vx) < 0.03 for m in samples)
    assert all(abs(m.z + 1.0) < 0.01 for m in samples)
    assert samples[-1].x < 1.0  # the ignored x position (5 m) is not flown to
