"""The MAVLink service, driven the way a user drives it: a MAVLink client over real UDP
sockets against the real daemon (``flightctl serve``) and the real plant process
(``python -m sim_bridge``) in lockstep.
"""

from __future__ import annotations

import importlib.util
import math
import os
import random
import re
import subprocess
import sys

import pytest

from flightctl.client import NAN, Client, param_value
from flightctl.params import load_setup
from flightctl.launch import Ports, start_processes, start_stack

from tests.helpers.service import ARM, HOLD, LAND, LAND_CMD, OFFBOARD, SET_MODE, TAKEOFF_CMD, take_off, wait_armed

os.environ.setdefault("MAVLINK20", "1")

POSITION_TOL_M = 0.05  # a held setpoint settles to mm; 5 cm leaves room for the approach


@pytest.fixture()
def stack():
    s = start_stack()
    yield s
    s.stop()


def test_heartbeat_says_px4_quadrotor_in_hold(stack):
    hb = stack.api.wait("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == 2 and hb.autopilot == 12
    assert hb.base_mode & 1 and not hb.base_mode & 128
    assert hb.custom_mode == HOLD
    assert hb.system_status == 3  # standby
    status = stack.api.wait("SYS_STATUS")
    assert status.onboard_control_sensors_health & 0x10000000  # armable
    assert status.onboard_control_sensors_present & 0x80 and status.onboard_control_sensors_health & 0x80


def test_arm_takeoff_offboard_position_and_velocity_then_land_and_disarm(stack):
    api = stack.api
    take_off(api, 1.0)
    hb = api.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == HOLD)
    assert hb.base_mode & 128
    # Offboard as MAVSDK does it: first setpoint ~1 ms before the mode command.
    api.position_ned(1.0, 0.0, -1.0)
    ack = api.command(SET_MODE, 1, 6, 0)
    assert ack.result == 0
    api.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == OFFBOARD)
    api.fly_for(4.0, lambda: api.position_ned(1.0, 0.0, -1.0))
    pos = api.local_position()
    assert math.dist((pos.x, pos.y, pos.z), (1.0, 0.0, -1.0)) < POSITION_TOL_M
    # Velocity leg: 0.5 m/s east for 2 s.
    east0 = pos.y
    api.fly_for(2.0, lambda: api.velocity_ned(0.0, 0.5, 0.0))
    pos = api.local_position()
    assert pos.vy == pytest.approx(0.5, abs=0.05)
    assert pos.y - east0 == pytest.approx(1.0, abs=0.15)
    assert pos.z == pytest.approx(-1.0, abs=POSITION_TOL_M)
    # Land: descends, reports on ground, auto-disarms.
    assert api.command(LAND_CMD).result == 0
    api.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == LAND)
    api.wait("EXTENDED_SYS_STATE", 40.0, lambda m: m.landed_state == 1)
    wait_armed(api, False, timeout_s=30.0)
    assert abs(api.local_position().z) < 0.03
    if not any("auto-disarmed" in t for t in api.statustexts):
        api.wait("STATUSTEXT", 5.0, lambda m: "auto-disarmed" in m.text)


def test_the_10_hz_streams_report_the_hover(stack):
    """GLOBAL_POSITION_INT from PX4's default home (47.397742 N, 8.545594 E, 488 m) and
    SERVO_OUTPUT_RAW (the motor commands as PWM) agree with LOCAL_POSITION_NED and the hover
    speed, hovering after take-off."""
    api = stack.api
    take_off(api, 1.0)
    api.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == HOLD)
    glob, servo = api.wait("GLOBAL_POSITION_INT", 5.0), api.wait("SERVO_OUTPUT_RAW", 5.0)
    pos = api.local_position()
    assert math.dist((pos.x, pos.y, pos.z), (0.0, 0.0, -1.0)) < 0.02
    assert glob.lat == pytest.approx((47.397742 + math.degrees(pos.x / 6378137.0)) * 1e7, abs=200)  # 2 cm
    east_deg = math.degrees(pos.y / (6378137.0 * math.cos(math.radians(47.397742))))
    assert glob.lon == pytest.approx((8.545594 + east_deg) * 1e7, abs=300)
    assert glob.relative_alt == pytest.approx(-pos.z * 1000, abs=20) and glob.alt - glob.relative_alt == 488000
    assert (glob.vx, glob.vy, glob.vz) == (pytest.approx(0, abs=5),) * 3  # cm/s
    heading_cdeg = math.degrees(api.last["ATTITUDE"].yaw) % 360.0 * 100  # ENU yaw 0 (east): 9000
    assert abs((glob.hdg - heading_cdeg + 18000) % 36000 - 18000) < 50
    airframe = load_setup().airframe  # the daemon's default parameters
    hover_pwm = 1000 + 1000 * airframe.hover_rotor_speed_rad_s / airframe.max_rotor_speed_rad_s
    outputs = [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw]
    assert all(abs(pwm - hover_pwm) < 30 for pwm in outputs), (outputs, hover_pwm)
    assert servo.servo5_raw == 1000 and servo.servo9_raw == 0  # unused outputs; no outputs 9-16
    assert api.command(512, 33).result == 0  # REQUEST_MESSAGE of a streamed one: sent at once as well


def test_each_link_numbers_its_frames(stack):
    """MAVLink's sequence number counts each link's frames, so a ground station can count
    lost ones (every frame used to carry 0: pymavlink's pack does not advance it)."""
    api = stack.api
    seqs = []
    while len(seqs) < 300:  # more than one wrap of the 8-bit counter
        seqs += [m.get_seq() for m in api.poll()]
    steps = {(b - a) % 256 for a, b in zip(seqs, seqs[1:])}
    assert steps == {1}, steps  # loopback loses nothing: one more each frame


def test_telemetry_due_at_one_instant_shares_one_datagram(stack):
    """The streams due at one sensor step go out as one datagram per link, as PX4 packs its
    UDP link: one send (and one read for the ground station) instead of one per message."""
    datagrams = []
    while len(datagrams) < 150:
        if types := [m.get_type() for m in stack.api.poll()]:
            datagrams.append(types)
    at_50_hz = [d for d in datagrams if "ATTITUDE" in d]
    assert len(at_50_hz) > 100  # nearly every datagram: the three 50 Hz streams, with whatever else is due
    assert all(d.count("ATTITUDE") == 1 and {"ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"} <= set(d) for d in at_50_hz)
    assert any("GLOBAL_POSITION_INT" in d for d in at_50_hz)  # the 10 Hz streams join them


def test_command_acks(stack):
    api = stack.api
    assert api.command(12345).result == 3  # UNSUPPORTED
    assert api.command(ARM, 7).result == 2  # DENIED: param1 must be 0 or 1
    assert api.command(TAKEOFF_CMD).result == 2  # DENIED: not armed
    assert api.command(SET_MODE, 1, 6, 0).result == 1  # TEMPORARILY_REJECTED: no setpoint
    assert api.command(SET_MODE, 1, 9, 9).result == 3  # unknown mode
    assert api.command(SET_MODE, 1, 4, 3).result == 0  # hold
    # REQUEST_MESSAGE: HOME_POSITION and AUTOPILOT_VERSION arrive
    api.last.pop("HOME_POSITION", None)
    assert api.command(512, 242).result == 0
    assert api.last.get("HOME_POSITION") or api.wait("HOME_POSITION", 5.0)
    assert api.command(512, 148).result == 0  # the reply comes before the ACK
    version = api.last.get("AUTOPILOT_VERSION") or api.wait("AUTOPILOT_VERSION", 5.0)
    # what is served, no more: bytewise INT32 params, MAVLink 2, COMMAND_INT, local and attitude
    # setpoints; no missions, no global setpoints, no FTP (it is only refused)
    assert version.capabilities == 0x2 | 0x8 | 0x10 | 0x40 | 0x80 | 0x2000
    assert api.command(512, 9999).result == 3
    # SET_MESSAGE_INTERVAL: ATTITUDE at 10 Hz of sim time
    assert api.command(511, 30, 100000).result == 0
    stamps = []
    while len(stamps) < 6:
        stamps.append(api.wait("ATTITUDE", 5.0).time_boot_ms)
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert all(95 <= g <= 105 for g in gaps), gaps
    assert api.command(511, 777, 1000).result == 2  # a message we do not stream
    # A command for another system gets no answer at all.
    with pytest.raises(TimeoutError):
        api.command(ARM, 1, target=(42, 1), timeout_s=1.0)
    assert "not armed" in " ".join(api.statustexts)


def test_offboard_loss_holds_then_lands(stack):
    api = stack.api
    take_off(api, 1.0)
    api.position_ned(0.0, 0.0, -1.0)
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(1.0, lambda: api.position_ned(0.0, 0.0, -1.0))
    t_last = api.sim_ms
    hb = api.wait("HEARTBEAT", 10.0, lambda m: m.custom_mode == HOLD)
    t_hold = api.sim_ms
    assert 950 <= t_hold - t_last <= 1300  # the 1 s timeout (client-side stamps are +-20 ms)
    api.wait("STATUSTEXT", 5.0, lambda m: "lost" in m.text)
    land = api.wait("HEARTBEAT", 20.0, lambda m: m.custom_mode == LAND)
    assert 4900 <= api.sim_ms - t_hold <= 5500
    assert hb.base_mode & 128
    # MAV_STATE_CRITICAL (5): armed in a failsafe; a pilot's command takes over (ACTIVE, 4)
    assert (hb.system_status, land.system_status) == (5, 5)
    api.position_ned(0.0, 0.0, -0.5)
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    assert api.wait("HEARTBEAT", 2.0, lambda m: m.custom_mode == OFFBOARD).system_status == 4


def test_bad_input_changes_nothing(stack):
    api = stack.api
    take_off(api, 1.0)
    rng = random.Random(7)
    good = api.mav.command_long_encode(1, 1, 12345, 0, 0, 0, 0, 0, 0, 0, 0).pack(api.mav)
    for _ in range(50):
        api.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    api.send_raw(good[: len(good) // 2])  # truncated
    broken = bytearray(good)
    broken[-1] ^= 0xFF  # CRC broken
    api.send_raw(bytes(broken))
    # NaN, infinite and absurd setpoints are refused with a STATUSTEXT
    for x in (NAN, math.inf, 1e9):
        api.position_ned(x, 0.0, -1.0)
        api.wait("STATUSTEXT", 5.0, lambda m: "refused" in m.text)
    # a setpoint addressed to another system is ignored
    api.position_ned(3.0, 0.0, -1.0, target=(42, 1))
    assert api.command(SET_MODE, 1, 6, 0).result == 1  # still no valid setpoint
    # the vehicle still holds and still answers
    api.fly_for(2.0)
    pos = api.local_position()
    assert math.dist((pos.x, pos.y, pos.z), (0.0, 0.0, -1.0)) < 0.02
    assert api.command(12345).result == 3


def test_attitude_setpoint_flies_attitude_and_thrust(stack):
    api = stack.api
    take_off(api, 1.0)
    hover = 0.30 / 0.575  # weight / max collective thrust, normalised
    q_level = [1.0, 0.0, 0.0, 0.0]

    def level():
        api.send(api.mav.set_attitude_target_encode(api.sim_ms, 1, 1, 0b111, q_level, 0, 0, 0, hover * 1.05))

    level()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    z0 = api.local_position().z
    api.fly_for(1.0, level)
    pos = api.local_position()
    assert pos.z < z0 - 0.05  # 5 % above hover thrust climbs
    att = api.wait("ATTITUDE")
    assert abs(att.roll) < 0.02 and abs(att.pitch) < 0.02


def test_arming_is_refused_when_the_attitude_rate_cannot_tick_on_the_sensor_steps():
    """A simulator sending sensors at 250 Hz (every 4 ms) cannot carry the 500 Hz attitude
    loop in lockstep (it would tick every 4 ms while the controllers assume 2 ms): said at
    once, and arming is refused with the reason until the rates agree."""
    s = start_stack(sim_args=("--sensor-rate", "250"))
    try:
        api = s.api
        api.said("attitude rate 500 Hz does not divide the 250 Hz sensor rate")
        assert api.command(ARM, 1).result == 2  # DENIED, with the reason
        api.said("arming refused: attitude rate 500 Hz does not divide")
        assert api.param_set("RATE_POS_HZ", 50) and param_value(api.param_set("RATE_ATT_HZ", 250)) == 250
        take_off(api, 1.0)  # now it may arm and fly
    finally:
        s.stop()


@pytest.mark.parametrize("controller", ["lqr"])
def test_mavlink_flight_agrees_with_in_process_flight(controller):
    """The same controllers, unchanged: the circle helix flown through MAVLink (the bundled
    client streams it on a 50 Hz grid of sim time, each sample stamped with the vehicle time
    it describes and sent 100 ms ahead; the daemon holds a sample until its time; state from
    ODOMETRY) is the in-process flight: lqr 15.905 mm against 15.860 mm (+0.3 %), or 15.966
    mm (+0.7 %) when helix time 0 falls on an odd millisecond, between 500 Hz ticks (the
    daemon's time_boot_ms reads 1 ms low for about 3 ms in 10, int() of a float clock, and
    the client may start its grid from such a stamp). 30 of 30 runs were one or the other, at
    load averages 0.8-2.9, two stacks flying at once in 20 of them (26 and 4).

    It was bimodal, 16.1-16.5 mm and 17.4-17.5 mm one run in four, while each sample went out
    at the time it describes and the daemon flew the one before until it landed: across the
    velocity steps (t = 0, T = 10 s) that was wrong for as long as a sample took, 0-4 ms
    usually, up to 29 ms (18 ms at t = 0: +9 %); and when the telemetry at T read 1 ms low,
    the client sent a moving sample for t = 9.999 s, which was followed 20 ms past the end
    (+10 %)."""
    from flightctl.demo import fly_helix
    from flightctl.sim.flight import fly

    in_process = fly(controller, "circle").metrics()["rmse_m"]
    s = start_stack(controller, sim_args=("--max-speed", "2"), serve_args=("--no-log",))
    try:
        result = fly_helix(s.api, controller)
    finally:
        s.stop()
    assert result.rmse_m == pytest.approx(in_process, rel=0.10)  # issue 3
    # The same flight: +0.3 % or +0.7 % measured; any sample flown late or past a velocity
    # step (the old modes: +1.6 % to +10 %) breaks 1.5 %.
    assert result.rmse_m == pytest.approx(in_process, rel=0.015)


@pytest.mark.parametrize("controller", ["pd", "lqr"])
def test_a_setpoint_reaches_the_motor_commands_within_one_attitude_period(controller, tmp_path):
    """Issue 3's target, read from the flight log (lockstep: log time is vehicle time): from
    a step setpoint's arrival to the actuator message of the first tick that flew it and
    answered it with a torque jump. pd's position loop runs at 100 Hz, so without re-running
    it on a new setpoint 4 steps in 5 would wait 2-8 ms; lqr runs whole every tick."""
    from flightctl.log.reader import read_log, setpoint_responses

    s = start_stack(controller, serve_args=("--log-dir", str(tmp_path)))
    try:
        api = s.api
        take_off(api, 1.0)
        api.position_ned(0.0, 0.0, -1.0)
        assert api.command(SET_MODE, 1, 6, 0).result == 0
        for k in range(8):
            x = 0.3 * (k % 2 == 0)
            api.fly_for(0.3 + 0.0007 * k, lambda x=x: api.position_ned(x, 0.0, -1.0))  # phases vary
    finally:
        s.stop()
    (path,) = tmp_path.glob("*.mcap")
    responses = setpoint_responses(read_log(path, topics=("/mavlink", "/setpoint", "/control")))
    assert len(responses) == 8
    latencies = [r.latency_s for r in responses]
    assert max(latencies) < 0.002 + 1e-5, latencies  # one 500 Hz attitude period (log stamps are whole us)
    assert [r.ticks_passed for r in responses] == [0] * 8  # each answered by the first tick after it


@pytest.mark.parametrize("controller", [
    "tvlqr", "mpc",
    pytest.param("nmpc", marks=pytest.mark.skipif(importlib.util.find_spec("casadi") is None,
                                                  reason="CasADi (the nmpc extra) is not installed")),
    "feedback-linearization",
])
def test_the_advanced_controllers_fly_offboard_setpoints_through_mavlink(controller):
    """`flightctl serve --controller tvlqr | mpc | nmpc | feedback-linearization`: they fly
    plain setpoints (tvlqr, mpc and nmpc hold the setpoint as their reference; nmpc in
    lockstep only), so the service offers them."""
    s = start_stack(controller)
    try:
        api = s.api
        take_off(api, 1.0)
        api.position_ned(0.5, 0.0, -1.0)
        assert api.command(SET_MODE, 1, 6, 0).result == 0
        api.fly_for(4.0, lambda: api.position_ned(0.5, 0.0, -1.0))
        pos = api.local_position()
        # in-process both settle a 0.5 m offset to 2 cm within 0.9 s (flightctl compare, hover-0.5m);
        # after 4 s they sit within a millimetre or two of it, so 1 cm leaves room
        assert math.dist((pos.x, pos.y, pos.z), (0.5, 0.0, -1.0)) < 0.01
    finally:
        s.stop()


def test_ctrl_sel_refuses_nmpc_in_real_time_and_says_why():
    """Its 8-22 ms solves would stall a 2 ms real-time loop: CTRL_SEL 7 is refused, the
    value echoed unchanged and a STATUSTEXT says why; at start-up `serve --no-lockstep
    --controller nmpc` exits 2 with the same reason."""
    from flightctl.service.parameters import CONTROLLER_CHOICES

    ports = Ports.free()
    gcs = Client(ports.gcs_remote, sysid=255, compid=230)
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep",))
    try:
        gcs.wait("HEARTBEAT", 20.0)
        echo = gcs.param_set("CTRL_SEL", CONTROLLER_CHOICES.index("nmpc"), 6)  # INT32
        assert CONTROLLER_CHOICES[param_value(echo)] == "pd"
        assert "lockstep only" in gcs.said("param refused")
        echo = gcs.param_set("CTRL_SEL", CONTROLLER_CHOICES.index("tvlqr"), 6)
        assert CONTROLLER_CHOICES[param_value(echo)] == "tvlqr"
    finally:
        procs.stop()
        gcs.close()
    done = subprocess.run([sys.executable, "-m", "flightctl.cli", "serve", "--no-lockstep", "--controller", "nmpc",
                           "--no-log"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "lockstep only" in done.stderr and "Traceback" not in done.stderr


def test_ctrl_sel_switches_to_mpc_off_the_tick_and_it_flies():
    from flightctl.service.parameters import CONTROLLER_CHOICES

    s = start_stack()
    try:
        gcs, api = s.gcs, s.api
        echo = gcs.param_set("CTRL_SEL", CONTROLLER_CHOICES.index("mpc"), 6)  # INT32
        assert echo.param_value != 0.0
        gcs.said("mpc ready")  # designed in the executor, swapped in whole
        take_off(api, 1.0)
        api.position_ned(0.0, 0.5, -1.0)
        assert api.command(SET_MODE, 1, 6, 0).result == 0
        api.fly_for(4.0, lambda: api.position_ned(0.0, 0.5, -1.0))
        pos = api.local_position()
        assert math.dist((pos.x, pos.y, pos.z), (0.0, 0.5, -1.0)) < 0.01
    finally:
        s.stop()


@pytest.mark.parametrize("controller", ["pd", "lqr", "mpc"])
def test_each_loop_reports_its_timing(controller):
    """Issue 3: per-loop timing (period, lateness, misses), exposed. Once a second
    NAMED_VALUE_FLOAT carries the attitude loop's (att_*) and, where the controller has a
    position loop slower than the tick (pd: 100 Hz), the position loop's (pos_*); the
    daemon's exit line gives both loops whole. In lockstep nothing is late or missed: not
    across a landing, a disarm and a new flight either (the loop is off meanwhile), and mpc's
    replans count at their own 50 Hz (at the position loop's 100 Hz every replan was a
    miss)."""
    s = start_stack(controller, serve_args=("--no-log",))
    try:
        api = s.api
        take_off(api, 1.0)
        assert api.command(LAND_CMD).result == 0
        wait_armed(api, False, timeout_s=30.0)
        api.fly_for(3.0)  # on the ground, disarmed
        take_off(api, 1.0)
        api.position_ned(0.2, 0.0, -1.0)
        assert api.command(SET_MODE, 1, 6, 0).result == 0
        values: dict[str, float] = {}

        def keep():
            api.position_ned(0.2, 0.0, -1.0)

        end_ms = api.sim_ms + 2500
        while api.sim_ms < end_ms:
            for m in api.poll():
                if m.get_type() == "NAMED_VALUE_FLOAT":
                    values[m.name.rstrip("\x00")] = m.value
                elif m.get_type() == "LOCAL_POSITION_NED":
                    keep()
    finally:
        s.stop()
    assert values["att_miss"] == 0 and values["att_late99"] == 0 and values["att_cpu99"] > 0
    exit_lines = "\n".join(s.processes.output["flightctl"])
    assert "attitude loop: " in exit_lines and "period 2000 us" in exit_lines
    assert re.search(r"attitude loop: \d+ ticks, 0 missed", exit_lines)
    if controller == "mpc":  # replans at 50 Hz
        assert 16000 <= values["pos_period"] <= 20000 and values["pos_miss"] == 0
        assert re.search(r"position loop: \d+ ticks, 0 missed \(0.00 %\), period (1\d{4}|20000) us", exit_lines)
    elif controller == "pd":
        # every 10 ms, and at once on a new setpoint (50 Hz here): some periods are shorter
        assert 8000 <= values["pos_period"] <= 10000 and values["pos_miss"] == 0
        assert re.search(r"position loop: \d+ ticks, 0 missed \(0.00 %\), period (8|9)\d\d\d us", exit_lines)
    else:  # lqr closes position and attitude in one 500 Hz loop
        assert not any(name.startswith("pos_") for name in values) and "position loop" not in exit_lines
