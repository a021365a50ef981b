"""How the commander reads a position setpoint's ``time_boot_ms`` (pure: fed times and
setpoints). The bundled client streams the helix on a grid of vehicle time, each sample
stamped with its time and sent ahead of it; any other stamp (PX4 ignores the field; MAVSDK
sends its own clock, MAVProxy 0) means "now", as on PX4."""

from __future__ import annotations

import math
import random

import pytest

from flightctl.service.commander import (
    ACCEPTED,
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_TAKEOFF,
    Commander,
    Mode,
    ServiceParams,
)
from flightctl.core.types import AttitudeTarget, Reference, VehicleState

NAN = math.nan
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)
STILL = (0.0, 0.0, 0.0)
HOVER = (0.0, 0.0, 1.0)
MOVING = Reference((0.0, 0.0, 1.0), (1.0, 0.0, 0.0))  # 1 m/s along x
STOPPED = Reference((0.5, 0.0, 1.0), STILL)  # a hold: zero velocity


def offboard(t0_s: float = 10.0) -> Commander:
    """Armed, hovering at 1 m, in OFFBOARD on a held setpoint, at vehicle time ``t0_s``."""
    c = Commander(ServiceParams(), max_collective_thrust_n=0.575)
    c.sim_connected = True
    c.on_state(t0_s, VehicleState((0.0, 0.0, 0.0), STILL, LEVEL_Q, STILL))
    assert c.command(CMD_COMPONENT_ARM_DISARM, (1.0,) + (NAN,) * 6) == (ACCEPTED, None)
    assert c.command(CMD_NAV_TAKEOFF, (NAN,) * 6 + (1.0,))[0] == ACCEPTED
    at(c, t0_s)
    c.offboard_reference(Reference(HOVER, STILL), t0_s)
    assert c.command(CMD_DO_SET_MODE, (1.0, 6.0, 0.0, NAN, NAN, NAN, NAN))[0] == ACCEPTED
    return c


def at(c: Commander, t_s: float):
    """A state (hovering) and a control tick at ``t_s``: the target flown."""
    c.on_state(t_s, VehicleState(HOVER, STILL, LEVEL_Q, STILL))
    return c.target(t_s)


def test_a_sample_stamped_ahead_is_held_until_its_time_then_flown_from_it():
    c = offboard(10.0)
    c.offboard_reference(MOVING, 10.060)  # 60 ms ahead, as the bundled client sends
    assert at(c, 10.058).position_m == HOVER  # the held setpoint is still in force
    assert at(c, 10.060).position_m == pytest.approx((0.0, 0.0, 1.0))  # exactly on time
    assert at(c, 10.070).position_m == pytest.approx((0.01, 0.0, 1.0))  # followed from its stamp


def test_the_daemon_is_told_when_a_setpoint_takes_force_not_when_it_arrives_early():
    """So that pd's decimated position loop runs when a sample comes due (on the grid of
    the trajectory's time, as in-process) rather than when its packet happened to land."""
    c = offboard(10.0)
    c.setpoint_changed = False
    c.offboard_reference(MOVING, 10.060)
    assert not c.setpoint_changed
    at(c, 10.058)
    assert not c.setpoint_changed
    at(c, 10.060)
    assert c.setpoint_changed
    c.setpoint_changed = False
    c.offboard_reference(STOPPED)  # for now: at once
    assert c.setpoint_changed


def test_a_velocity_step_takes_effect_at_its_stamp_however_late_within_the_lead_it_lands():
    """The helix's end: the moving sample before T is not followed past T."""
    c = offboard(10.0)
    c.offboard_reference(MOVING, 10.0)
    c.on_state(10.001, VehicleState(HOVER, STILL, LEVEL_Q, STILL))
    c.offboard_reference(STOPPED, 10.020)  # sent early: it arrives at 10.001
    assert at(c, 10.018).position_m == pytest.approx((0.018, 0.0, 1.0))
    assert at(c, 10.020) == STOPPED  # and not 20 ms further along MOVING
    assert at(c, 10.040) == STOPPED


def test_a_stamp_read_a_rounding_error_ahead_is_now():
    """time_boot_ms is whole ms and the vehicle clock a float sum: 10.070 s may be
    10.069999999999999 s. Such a sample is flown at once, not a tick later."""
    c = offboard(10.0)
    now = 10.069999999999999
    c.on_state(now, VehicleState(HOVER, STILL, LEVEL_Q, STILL))
    c.offboard_reference(STOPPED, 10070 * 1e-3)
    assert c.target(now) == STOPPED


def test_stamps_from_another_clock_are_flown_at_once_as_on_px4():
    c = offboard(10.0)
    c.offboard_reference(STOPPED, 10.3)  # beyond the 0.2 s lead window: not ours to hold
    assert at(c, 10.0) == STOPPED
    c.offboard_reference(MOVING, 0.0)  # MAVProxy's 0: arrival time
    assert at(c, 10.01).position_m == pytest.approx((0.01, 0.0, 1.0))
    c.offboard_reference(Reference(None, (0.0, 1.0, 0.0)), 10.05)  # velocity only: at once
    assert at(c, 10.02).velocity_m_s == (0.0, 1.0, 0.0)


def test_a_newer_setpoint_drops_the_samples_pending_at_or_after_its_time():
    c = offboard(10.0)
    c.offboard_reference(MOVING, 10.040)
    c.offboard_reference(STOPPED, 10.060)
    c.offboard_reference(Reference((9.0, 0.0, 1.0), STILL), 10.050)  # revises from 10.05 on
    assert at(c, 10.045).position_m == pytest.approx((0.005, 0.0, 1.0))
    assert at(c, 10.070).position_m == (9.0, 0.0, 1.0)  # the 10.06 sample was dropped
    c.offboard_reference(MOVING, 10.090)
    c.offboard_reference(STOPPED)  # unstamped: now, and nothing pending survives it
    assert at(c, 10.100) == STOPPED
    c.offboard_reference(MOVING, 10.150)
    c.offboard_attitude(AttitudeTarget(LEVEL_Q, 0.3))  # an attitude setpoint: likewise
    assert isinstance(at(c, 10.200), AttitudeTarget)


def test_a_pending_sample_counts_as_a_fresh_setpoint_from_its_arrival():
    c = offboard(10.0)
    c.set_mode(Mode.HOLD)
    hold = at(c, 10.0)
    c.offboard_reference(MOVING, 10.06)  # the stream's first sample, 60 ms ahead
    assert c.command(CMD_DO_SET_MODE, (1.0, 6.0, 0.0, NAN, NAN, NAN, NAN))[0] == ACCEPTED
    assert at(c, 10.059) == hold  # nothing due yet: the hold the vehicle was in
    assert at(c, 10.06).position_m == MOVING.position_m
    at(c, 10.999)  # the stream stops: COM_OF_LOSS_T counts from arrival, not from the stamp
    assert c.mode is Mode.OFFBOARD
    at(c, 11.001)
    assert c.mode is Mode.HOLD


def test_no_pending_sample_survives_a_disarm():
    c = offboard(10.0)
    c.offboard_reference(MOVING, 10.05)
    c.disarm("test")
    assert c._pending == [] and not c._setpoint_fresh()


def test_extrapolated_sample_equals_the_generic_form_to_the_bit():
    # Commander._extrapolated is written out (it runs every offboard tick); the generic form it
    # replaced, with NamedTuple._replace and generator expressions, must give the same floats.
    c = Commander(ServiceParams(), max_collective_thrust_n=0.575)
    horizon = c.params.setpoint_extrapolation_s
    rnd = random.Random(5)
    for _ in range(3000):
        p, v, a, j = (tuple(rnd.uniform(-5.0, 5.0) for _ in range(3)) for _ in range(4))
        ref = Reference(p, v, a, j, (0.1, 0.2, 0.3), rnd.uniform(-3, 3), rnd.uniform(-1, 1), 0.5)
        age = rnd.choice((-0.01, 0.0, rnd.uniform(0.0, horizon), rnd.uniform(horizon, 3 * horizon)))
        dt = min(age, horizon)
        h2, h3 = 0.5 * dt * dt, dt * dt * dt / 6.0
        expected = ref if age <= 0.0 else ref._replace(
            position_m=tuple(p[i] + v[i] * dt + a[i] * h2 + j[i] * h3 for i in range(3)),
            velocity_m_s=tuple(v[i] + a[i] * dt + j[i] * h2 for i in range(3)),
            acceleration_m_s2=tuple(a[i] + j[i] * dt for i in range(3)),
        )
        got = c._extrapolated(ref, age)
        assert type(got) is Reference and got == expected
    assert c._extrapolated(Reference(p, None), 0.1) == Reference(p, None)  # no velocity: held as given


def test_a_yaw_rate_command_stamped_ahead_turns_from_its_arrival():
    """A yaw rate with no yaw starts from the heading at arrival, so it turns from then, not
    from its stamp: stamped 100 ms ahead (the bundled client's lead), it came due a tenth of
    a radian behind the heading it should have reached."""
    c = offboard()
    yaw_rate = 1.0
    ref = Reference(HOVER, STILL, yaw_rad=0.3, yaw_rate_rad_s=yaw_rate)  # 0.3: the heading at arrival
    c.offboard_reference(ref, 10.100, yaw_set=False)  # arrives at 10.000, due at 10.100
    target = at(c, 10.100)
    assert target.yaw_rad == pytest.approx(0.3 + 0.100 * yaw_rate, abs=1e-9)
    target = at(c, 10.150)
    assert target.yaw_rad == pytest.approx(0.3 + 0.150 * yaw_rate, abs=1e-9)


def test_free_axes_are_not_clamped_by_the_fence_on_their_placeholders():
    """A horizontal velocity with z held leaves x and y free: at arrival they hold
    placeholders (0, 0), which lie 5 m from a home at x = 5 m; the fence clamped the whole
    setpoint to a hold there (a warning, no velocity). Only the per-tick reference, with
    the vehicle's own x and y, is clamped."""
    c = Commander(ServiceParams(geofence_max_hor_dist_m=3.0), max_collective_thrust_n=0.575)
    c.sim_connected = True
    c.on_state(10.0, VehicleState((5.0, 0.0, 0.0), STILL, LEVEL_Q, STILL))  # home at x = 5
    assert c.command(CMD_COMPONENT_ARM_DISARM, (1.0,) + (NAN,) * 6) == (ACCEPTED, None)
    assert c.command(CMD_NAV_TAKEOFF, (NAN,) * 6 + (1.0,))[0] == ACCEPTED
    c.on_state(10.01, VehicleState((5.0, 0.0, 1.0), STILL, LEVEL_Q, STILL))
    c.offboard_reference(Reference((0.0, 0.0, 1.0), (0.5, 0.0, 0.0)), free_position=(True, True, False))
    assert c.command(CMD_DO_SET_MODE, (1.0, 6.0, 0.0) + (NAN,) * 4)[0] == ACCEPTED
    c.events.clear()
    c.on_state(10.02, VehicleState((5.2, 0.1, 1.0), (0.5, 0.0, 0.0), LEVEL_Q, STILL))
    target = c.target(10.02)
    assert target.position_m[:2] == (5.2, 0.1) and target.velocity_m_s[0] == 0.5
    assert not [e for e in c.events if "geofence" in e.text]
