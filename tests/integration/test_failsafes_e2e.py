"""The failsafes end to end, with the real daemon and plant in lockstep, timed in sim time
from the heartbeat mode sequence the client sees (the commander's logic alone:
tests/unit/test_failsafes.py)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import time

import pytest

from flightctl.client import NAN, param_value
from flightctl.launch import _wait_line, start_stack

os.environ.setdefault("MAVLINK20", "1")


HOLD_MODE = (4 << 16) | (3 << 24)
OFFBOARD_MODE = 6 << 16
LAND_MODE = (4 << 16) | (6 << 24)
ARM, TAKEOFF_CMD, SET_MODE = 400, 22, 176
# The client reads sim time from telemetry stamps (50 Hz) and may lag the daemon by what sits in
# its socket buffer; a failsafe seen on the client's clock is therefore up to one telemetry period
# early, and late by that lag (measured below 0.1 s here; the bound allows a loaded machine).
EARLY_S, LATE_S = 0.03, 0.3


@pytest.fixture()
def stack():
    s = start_stack()
    yield s
    s.stop()


def gcs_beat(gcs) -> None:
    gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, as MAVProxy


def fly_until(api, stop, each=None, wall_timeout_s: float = 60.0):
    """Poll the vehicle until ``stop(msg)``; call ``each()`` once per telemetry batch (50 Hz of
    sim time). Returns the stopping message, with the client's sim time when it arrived, and
    the positions seen on the way as (sim ms, LOCAL_POSITION_NED)."""
    positions = []
    deadline = time.monotonic() + wall_timeout_s
    while time.monotonic() < deadline:
        msgs = api.poll()
        for msg in msgs:
            if msg.get_type() == "LOCAL_POSITION_NED":
                positions.append((api.sim_ms, msg))
            if stop(msg):
                return msg, api.sim_ms, positions
        if each is not None and any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
            each()
    raise TimeoutError(f"stop condition not met; sim time {api.sim_ms} ms")


def heartbeat(cond):
    return lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and cond(m)


def take_off(api, each=None) -> None:
    assert api.command(ARM, 1).result == 0
    assert api.command(TAKEOFF_CMD).result == 0
    fly_until(api, lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z + 1.0) < 0.02 and abs(m.vz) < 0.05,
              each)


def test_e2e_ground_station_loss_lands_at_the_timeout_and_regain_is_announced(stack):
    api, gcs = stack.api, stack.gcs
    assert param_value(api.param_set("NAV_DLL_ACT", 3)) == 3  # land
    assert param_value(api.param_set("COM_DL_LOSS_T", 5)) == 5
    last_beat = [-1e9]

    def beat_every_second():
        if api.sim_ms - last_beat[0] >= 1000:
            gcs_beat(gcs)
            last_beat[0] = api.sim_ms

    def setpoint():
        api.position_ned(0.0, 0.0, -1.0)

    beat_every_second()
    take_off(api, beat_every_second)
    setpoint()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(2.0, lambda: (setpoint(), beat_every_second()))
    t_last_beat = last_beat[0]
    # no more ground-station heartbeats; the offboard stream goes on
    hb, t_land, _ = fly_until(api, heartbeat(lambda m: m.custom_mode != OFFBOARD_MODE), setpoint)
    assert hb.custom_mode == LAND_MODE and hb.base_mode & 128
    assert 5.0 - EARLY_S <= (t_land - t_last_beat) / 1000.0 <= 5.0 + LATE_S
    api.said("ground station lost for 5 s: landing")
    fly_until(api, heartbeat(lambda m: not m.base_mode & 128), setpoint)  # landed, auto-disarmed
    pos = api.local_position()
    assert abs(pos.z) < 0.03 and math.hypot(pos.x, pos.y) < 0.05
    gcs_beat(gcs)
    api.said("ground station link regained")


def test_e2e_simulator_loss_disarms_and_a_restarted_simulator_flies_again(stack):
    api, procs = stack.api, stack.processes
    take_off(api)
    t_before_ms = api.sim_ms
    killed = time.monotonic()
    procs.sim.kill()  # kill -9: the TCP link drops mid-flight
    procs.sim.wait()
    api.wait("HEARTBEAT", 5.0, lambda m: m.get_srcSystem() == 1 and not m.base_mode & 128)
    assert time.monotonic() - killed < 1.0  # the disarm is sent at once, not with the next 1 Hz beat
    api.said("simulator link lost: motors off, disarmed")
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
    procs.sim = subprocess.Popen(procs.sim.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 env=env)
    _wait_line(procs.sim, procs.output["sim_bridge"], "listening", 20.0, False)
    api.said("simulator link regained")
    first = api.wait("LOCAL_POSITION_NED", 10.0)
    assert first.time_boot_ms > t_before_ms  # the vehicle clock carries on across the reconnect
    assert abs(first.z) < 0.05  # the new plant starts on the ground
    servo = api.wait("SERVO_OUTPUT_RAW", 5.0)
    assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == [900] * 4  # motors off
    take_off(api)  # the same daemon arms and flies on the new simulator
    assert abs(api.local_position().z + 1.0) < 0.02
    assert "simulator link lost; reconnecting" in "".join(procs.output["flightctl"])


def test_e2e_a_wall_clock_ground_station_on_a_lockstep_stack_is_told_why_it_will_look_lost(stack):
    """Lockstep runs many times faster than the wall clock, and its timeouts count vehicle
    time, so a ground station beating at 1 Hz of wall time (QGroundControl, MAVProxy) looks
    lost between beats. The daemon says so once, with the way out."""
    gcs = stack.gcs
    gcs_beat(gcs)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:  # 1 s of wall time: many seconds of vehicle time
        gcs.poll()
    gcs_beat(gcs)
    text = gcs.said("wall-clock ground stations need real time (flightctl sim)")
    assert text.startswith("system 255 beats every 1.0 s wall")


def test_e2e_a_hung_simulator_is_dropped_after_its_timeout_and_a_new_one_flies(stack):
    """A simulator that keeps its socket open but sends nothing (SIGSTOP: hung) stops sim time
    too, so the daemon times it on the wall clock (--sim-timeout, 1 s): after it, the link is
    dropped and the simulator-loss failsafe runs; not before."""
    api, procs = stack.api, stack.processes
    take_off(api)
    os.kill(procs.sim.pid, signal.SIGSTOP)
    stopped = time.monotonic()
    try:
        api.wait("HEARTBEAT", 5.0, lambda m: m.get_srcSystem() == 1 and not m.base_mode & 128)
        noticed_s = time.monotonic() - stopped
        api.said("simulator link lost: motors off, disarmed")
    finally:
        procs.sim.kill()  # a stopped process still dies of SIGKILL
        procs.sim.wait()
    assert 1.0 <= noticed_s < 2.0  # the 1 s limit, checked every 0.1 s; the disarm goes out at once
    assert "simulator silent for" in "".join(procs.output["flightctl"])
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
    procs.sim = subprocess.Popen(procs.sim.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 env=env)
    _wait_line(procs.sim, procs.output["sim_bridge"], "listening", 20.0, False)
    api.said("simulator link regained")
    assert abs(api.wait("LOCAL_POSITION_NED", 10.0).z) < 0.05  # the new plant, on the ground
    take_off(api)
    assert abs(api.local_position().z + 1.0) < 0.02


def test_e2e_geofence_clamps_setpoints_holds_at_the_boundary_then_lands(stack):
    api = stack.api
    radius_m, ceiling_m, margin_m = 1.0, 1.5, 0.1
    assert param_value(api.param_set("GF_MAX_HOR_DIST", radius_m)) == radius_m
    assert param_value(api.param_set("GF_MAX_VER_DIST", ceiling_m)) == ceiling_m
    assert param_value(api.param_set("GF_LAND_T", 2.0)) == 2.0
    assert api.command(ARM, 1).result == 0
    assert api.command(TAKEOFF_CMD, *([NAN] * 6), 1.45).result == 2  # above the fence less its margin
    api.said("above the 1.5 m geofence")
    take_off(api)
    home = api.wait("HOME_POSITION", 5.0)

    def distance(m):
        return math.hypot(m.x - home.x, m.y - home.y)

    def height(m):
        return -(m.z - home.z)

    # A position setpoint 3 m out is clamped to the fence less the margin: no breach.
    far = lambda: api.position_ned(3.0, 0.0, -1.0)  # noqa: E731
    far()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(4.0, far)
    api.said("setpoint beyond the geofence: clamped")
    pos = api.local_position()
    assert distance(pos) == pytest.approx(radius_m - margin_m, abs=0.02)
    assert api.last["HEARTBEAT"].custom_mode == OFFBOARD_MODE
    # Climbing at 0.5 m/s: the ceiling breach holds the moment it is crossed.
    up = lambda: api.velocity_ned(0.0, 0.0, -0.5)  # noqa: E731
    hb, _, climb = fly_until(api, heartbeat(lambda m: m.custom_mode != OFFBOARD_MODE), up)
    assert hb.custom_mode == HOLD_MODE
    # Telemetry is sent after each tick, so the last sample before the HOLD heartbeat is from
    # before the breach (inside), at most one 20 ms sample period earlier (0.5 m/s: 1 cm).
    assert ceiling_m - 0.015 <= height(climb[-1][1]) <= ceiling_m
    api.said("geofence 1.5 m height breached: holding")
    t_breach = climb[-1][0]
    _, _, held = fly_until(api, lambda m: api.sim_ms >= t_breach + 1500)
    # Measured: it brakes 3 cm above the ceiling, is back inside within 0.4 s, and dips to 16 cm
    # below it (the z integral wound up on the climb) on its way to the hold point 10 cm below.
    assert max(height(m) for _, m in held) < ceiling_m + 0.05
    assert all(ceiling_m - 0.2 < height(m) < ceiling_m for t, m in held if t >= t_breach + 500)
    # The pilot takes over (offboard again) and flies out horizontally: held, then landed.
    out = lambda: api.velocity_ned(0.5, 0.0, 0.0)  # noqa: E731
    out()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    hb, t_hold, leg = fly_until(api, heartbeat(lambda m: m.custom_mode == HOLD_MODE), out)
    assert radius_m - 0.015 <= distance(leg[-1][1]) <= radius_m
    api.said("geofence 1 m radius breached: holding")
    hb, t_land, held = fly_until(api, heartbeat(lambda m: m.custom_mode != HOLD_MODE), out)
    assert hb.custom_mode == LAND_MODE
    assert 2.0 - EARLY_S <= (t_land - t_hold) / 1000.0 <= 2.0 + EARLY_S  # both on the client's clock
    assert max(distance(m) for _, m in held) < radius_m + 0.1
    fly_until(api, heartbeat(lambda m: not m.base_mode & 128))  # landed and auto-disarmed
    pos = api.local_position()
    assert abs(height(pos)) < 0.03 and distance(pos) <= radius_m  # down inside the fence


def test_e2e_no_takeoff_after_arming_disarms_at_ten_seconds(stack):
    api = stack.api
    ack = api.command(ARM, 1)
    assert ack.result == 0
    t_armed = api.sim_ms
    hb, t_disarmed, _ = fly_until(api, heartbeat(lambda m: not m.base_mode & 128))
    assert 10.0 - EARLY_S <= (t_disarmed - t_armed) / 1000.0 <= 10.0 + LATE_S  # COM_DISARM_PRFLT default
    api.said("no takeoff 10 s after arming: disarmed")
