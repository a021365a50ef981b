"""Commands and the telemetry that shows their effect, on the wire: COMMAND_INT, the
COMMAND_ACK contract, forced arming and disarming, PING, SET_MESSAGE_INTERVAL, the
HEARTBEAT's mode and status, ATTITUDE_QUATERNION against ATTITUDE and SYS_STATUS's pre-arm
bit. Driven as tests/integration/test_service.py drives the service: the real daemon and the real plant
in lockstep over real sockets, the bundled pymavlink client on each link.

The expected values are PX4's (custom_mode = main << 16 | sub << 24, system_status 3 standby /
4 active, ACKs from 1/1; see docs/mavlink.md, "HEARTBEAT" and "Commands") and MAVLink's
(mavlink.io: SET_MESSAGE_INTERVAL -1 off, 0 default, and only on the link it came on).
"""

from __future__ import annotations

import base64
import itertools
import math
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightctl.client import NAN
from flightctl.launch import start_stack
from tests.helpers.service import ARM, HOLD, SET_MODE, TAKEOFF_CMD, take_off

NO_LOG = ("--no-log",)  # these tests read the wire only (but one): no log writer taking the other core

# HEARTBEAT.custom_mode = main << 16 | sub << 24, PX4's (written out here, not the daemon's Mode enum)
POSCTL_MODE = 3 << 16  # 196608
AUTO_TAKEOFF_MODE = (4 << 16) | (2 << 24)  # 33816576
AUTO_RTL_MODE = (4 << 16) | (5 << 24)  # 84148224
AUTO_LAND_MODE = (4 << 16) | (6 << 24)  # 100925440
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
FORCE = 21196  # COMPONENT_ARM_DISARM param2: force (arm past the checks, disarm in the air)
RTL_CMD, LAND_CMD, SET_MESSAGE_INTERVAL, REQUEST_MESSAGE = 20, 21, 511, 512
PREARM_CHECK = 0x10000000  # SYS_STATUS sensor bit MAVSDK's health.is_armable reads
DISARMED_PWM = 900  # SERVO_OUTPUT_RAW of a disarmed output (PX4's PWM_MAIN_DISARM default)
ACK_WALL_LIMIT_S = 0.5  # MAVSDK resends after 0.5 s


# -- helpers ---------------------------------------------------------------------------------------


@pytest.fixture()
def stack():
    """tests/integration/test_service.py's stack fixture, without the flight log."""
    s = start_stack(serve_args=NO_LOG)
    yield s
    s.stop()


def command_int(client, command: int, p1=NAN, p2=NAN, p3=NAN, p4=NAN, x: int = 0, y: int = 0, z=NAN,
                frame: int = 0, target=(1, 1), timeout_s: float = 5.0):
    """COMMAND_INT (75): params 1-4 floats, x/y integers (degE7 in global frames), z float; its COMMAND_ACK."""
    client.send(client.mav.command_int_encode(target[0], target[1], frame, command, 0, 0, p1, p2, p3, p4, x, y, z))
    return client.wait("COMMAND_ACK", timeout_s, lambda m: m.command == command)


def drain(client) -> None:
    """Drop what the client's socket holds (unparsed), so that what is read next is new."""
    client.sock.setblocking(False)
    try:
        while True:
            client.sock.recv(65536)
    except BlockingIOError:
        pass
    finally:
        client.sock.settimeout(0.05)  # (Client's own)


def timed_command(client, command: int, *params):
    """COMMAND_LONG ``command``: its ACK and the wall time from sending to the ACK's arrival
    (the socket drained first: the time is the daemon's, not that of parsing a backlog)."""
    drain(client)
    t0 = time.monotonic()
    ack = client.command(command, *params, timeout_s=2.0)  # MAVSDK gives up after 2 s
    return ack, time.monotonic() - t0


def next_heartbeat(client, timeout_s: float = 5.0):
    """The next HEARTBEAT from the autopilot (1/1)."""
    return client.wait("HEARTBEAT", timeout_s, lambda m: (m.get_srcSystem(), m.get_srcComponent()) == (1, 1))


def heartbeats_until(client, cond, timeout_s: float = 30.0) -> list:
    """Every autopilot HEARTBEAT up to and including the first that meets ``cond``."""
    seen = []

    def record(m):
        if (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
            return False
        seen.append(m)
        return cond(m)

    client.wait("HEARTBEAT", timeout_s, record)
    return seen


def sys_status(client, timeout_s: float = 10.0):
    """A fresh SYS_STATUS (1 Hz of vehicle time), asked for at once with REQUEST_MESSAGE."""
    client.last.pop("SYS_STATUS", None)
    assert client.command(REQUEST_MESSAGE, 1).result == ACCEPTED
    return client.last.get("SYS_STATUS") or client.wait("SYS_STATUS", timeout_s)


def collect(client, sim_s: float, kinds: tuple[str, ...], since_ms: int = 0,
            timeout_s: float = 30.0) -> dict[str, list]:
    """Every message of ``kinds`` received while ``sim_s`` more seconds of vehicle time pass,
    from the first ATTITUDE stamped ``since_ms`` or later (what the socket held from before
    is passed over). Vehicle time is read from the 50 Hz ATTITUDE, never switched off here."""
    out: dict[str, list] = {k: [] for k in kinds}
    deadline = time.monotonic() + timeout_s
    start_ms = end_ms = None
    while True:
        assert time.monotonic() < deadline, f"vehicle time stuck at {client.sim_ms} ms"
        for msg in client.poll():
            kind = msg.get_type()
            if kind == "ATTITUDE":
                if start_ms is None:
                    if msg.time_boot_ms >= since_ms:
                        start_ms, end_ms = msg.time_boot_ms, msg.time_boot_ms + sim_s * 1000.0
                elif msg.time_boot_ms >= end_ms:
                    return out
            if kind in out and start_ms is not None:
                out[kind].append(msg)


def gaps_ms(msgs, stamp=lambda m: m.time_boot_ms) -> list[int]:
    stamps = [stamp(m) for m in msgs]
    return [b - a for a, b in itertools.pairwise(stamps)]


# -- 1: COMMAND_INT --------------------------------------------------------------------------------


def test_command_int_arms_and_sets_the_mode_as_command_long_does(stack):
    """COMMAND_INT carries the same commands as COMMAND_LONG (PX4 takes both, and the
    daemon says so: AUTOPILOT_VERSION has MAV_PROTOCOL_CAPABILITY_COMMAND_INT): acknowledged
    with the command's id and result, and the HEARTBEAT shows the effect."""
    api = stack.api
    hb = next_heartbeat(api)
    assert not hb.base_mode & 128 and hb.custom_mode == HOLD
    ack = command_int(api, ARM, 1)
    assert (ack.command, ack.result) == (ARM, ACCEPTED)
    assert (ack.get_srcSystem(), ack.get_srcComponent(), ack.target_system, ack.target_component) == (1, 1, 245, 190)
    hb = next_heartbeat(api)  # sent at once on arming
    assert hb.base_mode & 128 and hb.base_mode & 1 and hb.system_status == MAV_STATE_ACTIVE
    ack = command_int(api, SET_MODE, 1, 3, 0)  # POSCTL
    assert (ack.command, ack.result) == (SET_MODE, ACCEPTED)
    hb = next_heartbeat(api)
    assert hb.custom_mode == POSCTL_MODE and hb.base_mode & 128
    # refusals are the COMMAND_LONG ones too
    assert command_int(api, SET_MODE, 1, 6, 0).result == TEMPORARILY_REJECTED  # OFFBOARD, no setpoint
    assert command_int(api, 12345).result == UNSUPPORTED
    assert command_int(api, ARM, 7).result == DENIED  # param1 neither 0 nor 1 (as test_service's COMMAND_LONG)
    with pytest.raises(TimeoutError):  # another system's command is not answered
        command_int(api, ARM, 0, target=(42, 1), timeout_s=1.0)
    ack = command_int(api, ARM, 0)
    assert (ack.command, ack.result) == (ARM, ACCEPTED)
    hb = next_heartbeat(api)
    assert not hb.base_mode & 128 and hb.system_status == MAV_STATE_STANDBY
    # x, y, z are params 5, 6, 7: NAV_TAKEOFF's altitude is z (frame GLOBAL_RELATIVE_ALT: metres above home)
    assert command_int(api, ARM, 1).result == ACCEPTED
    ack = command_int(api, TAKEOFF_CMD, x=0, y=0, z=0.6, frame=3)
    assert (ack.command, ack.result) == (TAKEOFF_CMD, ACCEPTED)
    assert api.said("taking off to 0.60 m")
    api.wait("HEARTBEAT", 10.0, lambda m: m.custom_mode == HOLD)  # the climb done
    api.fly_for(1.0)
    assert api.local_position().z == pytest.approx(-0.6, abs=0.02)  # 0.6 m up, not MIS_TAKEOFF_ALT's 1 m


# -- 2: the COMMAND_ACK contract -------------------------------------------------------------------


def test_every_command_ack_comes_from_1_1_to_the_sender_within_half_a_second(stack):
    """MAVSDK treats only component 1 as the autopilot and resends a command after 0.5 s:
    each ACK (accepted, refused or unknown) comes from 1/1, is addressed to the sender and
    arrives within 0.5 s of wall time, on either link. A mode switch PX4 refuses is
    TEMPORARILY_REJECTED (PX4's Commander: a denied DO_SET_MODE transition), a command it
    does not know UNSUPPORTED (3); a takeoff while disarmed is DENIED here (the daemon's
    choice; MAVSDK reports DENIED and TEMPORARILY_REJECTED alike, as COMMAND_DENIED)."""
    cases = [
        (stack.api, (12345,), UNSUPPORTED),
        (stack.api, (SET_MODE, 1, 6, 0), TEMPORARILY_REJECTED),  # OFFBOARD with no setpoint
        (stack.api, (TAKEOFF_CMD,), DENIED),  # not armed
        (stack.gcs, (SET_MODE, 1, 6, 0), TEMPORARILY_REJECTED),
        (stack.api, (ARM, 1), ACCEPTED),
        (stack.gcs, (SET_MODE, 1, 4, 3), ACCEPTED),
        (stack.api, (REQUEST_MESSAGE, 148), ACCEPTED),
        (stack.gcs, (SET_MESSAGE_INTERVAL, 245, 1000000), ACCEPTED),  # as MAVSDK asks on connect
        (stack.gcs, (54321, 1, 2, 3), UNSUPPORTED),
        (stack.api, (ARM, 0), ACCEPTED),
    ]
    waits = []
    for client, (command, *params), result in cases:
        ack, wall_s = timed_command(client, command, *params)
        waits.append(wall_s)
        sender = (245, 190) if client is stack.api else (255, 230)
        assert (ack.command, ack.result) == (command, result), (command, params)
        assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
        assert (ack.target_system, ack.target_component) == sender
        assert wall_s < ACK_WALL_LIMIT_S, (command, wall_s)
    assert max(waits) < ACK_WALL_LIMIT_S, waits


# -- 3: forced arming and disarming ----------------------------------------------------------------


def test_force_arm_skips_a_failing_prearm_check():
    """COMPONENT_ARM_DISARM param2 = 21196 arms past a failing pre-arm check (MAVLink: "force
    arming ... override preflight checks"); a plain arm is refused with the reason. The
    failing check: a 250 Hz simulator cannot carry the 500 Hz attitude loop in lockstep.
    (The plain refusal is DENIED here; PX4 answers a denied arming TEMPORARILY_REJECTED;
    MAVSDK reports both as COMMAND_DENIED.)"""
    s = start_stack(sim_args=("--sensor-rate", "250"), serve_args=NO_LOG)
    try:
        api = s.api
        api.said("attitude rate 500 Hz does not divide the 250 Hz sensor rate")
        ack = api.command(ARM, 1)
        assert ack.result == DENIED
        api.said("arming refused: attitude rate 500 Hz does not divide")
        assert not next_heartbeat(api).base_mode & 128
        ack = api.command(ARM, 1, FORCE)
        assert (ack.command, ack.result) == (ARM, ACCEPTED)
        hb = next_heartbeat(api)  # at once
        assert hb.base_mode & 128 and hb.system_status == MAV_STATE_ACTIVE
        assert api.command(ARM, 0).result == ACCEPTED  # on the ground: a plain disarm will do
        hb = next_heartbeat(api)
        assert not hb.base_mode & 128 and hb.system_status == MAV_STATE_STANDBY
    finally:
        s.stop()


def test_disarm_in_the_air_is_refused_unless_forced_and_forced_it_stops_the_motors(tmp_path):
    """PX4 refuses a plain disarm in the air ("Disarming denied: not landed") and takes one
    with param2 = 21196 (the kill): the motors stop at once (SERVO_OUTPUT_RAW falls to the
    disarmed PWM, HIL_ACTUATOR_CONTROLS to zero and unarmed, the HEARTBEAT drops the armed
    bit) and the vehicle falls freely. (The refusal is DENIED here; PX4's is
    TEMPORARILY_REJECTED; MAVSDK reports both as COMMAND_DENIED.) The actuator messages to
    the simulator are read back from the flight log, stamped in vehicle time."""
    from flightctl.log.reader import read_log

    s = start_stack(serve_args=("--log-dir", str(tmp_path)))
    try:
        api = s.api
        take_off(api, 1.0)
        api.wait("HEARTBEAT", 5.0, lambda m: m.custom_mode == HOLD)
        ack = api.command(ARM, 0)
        assert (ack.command, ack.result) == (ARM, DENIED)
        api.said("disarm refused: in the air")
        api.fly_for(0.5)
        assert api.local_position().z == pytest.approx(-1.0, abs=0.02)  # still flying
        assert next_heartbeat(api).base_mode & 128
        servo = api.wait("SERVO_OUTPUT_RAW")
        hovering = [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw]
        assert all(1100 < pwm < 1900 for pwm in hovering), hovering

        ack = api.command(ARM, 0, FORCE)
        assert (ack.command, ack.result) == (ARM, ACCEPTED)
        t_kill_ms = api.sim_ms
        hb = next_heartbeat(api)  # sent at once
        assert not hb.base_mode & 128 and hb.system_status == MAV_STATE_STANDBY
        servo = api.wait("SERVO_OUTPUT_RAW")  # the first one after the kill
        assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == [DISARMED_PWM] * 4
        # free fall: from 1 m, sqrt(2 g h) = 4.4 m/s at the floor; a controlled descent is 0.3 m/s
        fastest = 0.0
        while api.sim_ms < t_kill_ms + 1000:
            fastest = max(fastest, api.wait("LOCAL_POSITION_NED").vz)
        assert fastest > 3.5, fastest
        assert abs(api.local_position().z) < 0.05  # down
        assert not next_heartbeat(api).base_mode & 128
    finally:
        s.stop()
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path, topics=("/mavlink", "/log"))
    (t_kill_ns,) = [t for t, m in log.messages["/log"] if m["message"] == "killed: motors off"]
    decoder = mavlink.MAVLink(None)  # (the log keeps the simulator link's frames raw)
    frames = []  # (vehicle time ns, mode, motor commands) of each HIL_ACTUATOR_CONTROLS sent
    for t_ns, m in log.messages["/mavlink"]:
        if m["direction"] == "out" and m["peer"] == "sim" and m["name"] == "HIL_ACTUATOR_CONTROLS":
            (msg,) = decoder.parse_buffer(base64.b64decode(m["raw_b64"]))
            frames.append((t_ns, msg.mode, list(msg.controls[:4])))
    before = [f for f in frames if f[0] <= t_kill_ns]
    after = [f for f in frames if f[0] > t_kill_ns]
    assert before[-1][1] == 129 and min(before[-1][2]) > 0.3, before[-1]  # armed, hovering until the kill
    assert 0 < after[0][0] - t_kill_ns <= 2_000_000, after[0][0] - t_kill_ns  # the next 500 Hz step's answer
    assert after and all(mode == 1 and controls == [0.0] * 4 for _, mode, controls in after)


# -- 4: PING ---------------------------------------------------------------------------------------


def test_ping_request_is_echoed_to_its_sender(stack):
    """A PING request (target 0/0) comes back from 1/1 with target_system/component set to
    the sender and the same seq and time_usec (PX4's MavlinkReceiver::handle_message_ping),
    on the link it came on; a PING addressed to us is a reply to a ping of ours, not a request,
    and is not echoed."""
    for client, sender, seq, t_us in ((stack.api, (245, 190), 4242, 1_234_567_890_123),
                                      (stack.gcs, (255, 230), 7, 98_765)):
        client.send(client.mav.ping_encode(t_us, seq, 0, 0))
        t0 = time.monotonic()
        reply = client.wait("PING", 5.0, lambda m: m.get_srcSystem() == 1)
        assert time.monotonic() - t0 < ACK_WALL_LIMIT_S
        assert (reply.get_srcSystem(), reply.get_srcComponent()) == (1, 1)
        assert (reply.target_system, reply.target_component) == sender
        assert (reply.seq, reply.time_usec) == (seq, t_us)
    api = stack.api
    api.send(api.mav.ping_encode(555, 9, 1, 1))  # "my answer to your ping"
    with pytest.raises(TimeoutError):
        api.wait("PING", 1.0, lambda m: m.get_srcSystem() == 1)


# -- 5: SET_MESSAGE_INTERVAL -----------------------------------------------------------------------


def test_set_message_interval_sets_restores_and_stops_a_stream(stack):
    """MAV_CMD_SET_MESSAGE_INTERVAL: param2 > 0 is the interval in us, 0 the default rate, -1
    stops the stream (mavlink.io, Message Rates). Rates are read from the messages' own vehicle
    time stamps: LOCAL_POSITION_NED's time_boot_ms and HOME_POSITION's time_usec."""
    api = stack.api
    lpn = collect(api, 0.5, ("LOCAL_POSITION_NED",))["LOCAL_POSITION_NED"]
    assert gaps_ms(lpn) and all(g == 20 for g in gaps_ms(lpn)), gaps_ms(lpn)  # 50 Hz by default

    assert api.command(SET_MESSAGE_INTERVAL, 32, 100000).result == ACCEPTED  # 10 Hz
    lpn = collect(api, 2.0, ("LOCAL_POSITION_NED",))["LOCAL_POSITION_NED"][1:]  # (the first gap is a transition)
    gaps = gaps_ms(lpn)
    assert all(99 <= g <= 101 for g in gaps), gaps
    assert 18 <= len(lpn) <= 20, len(lpn)  # 10 a second

    assert api.command(SET_MESSAGE_INTERVAL, 32, 0).result == ACCEPTED  # default again
    lpn = collect(api, 1.0, ("LOCAL_POSITION_NED",))["LOCAL_POSITION_NED"][1:]
    assert all(19 <= g <= 21 for g in gaps_ms(lpn)) and len(lpn) >= 45, gaps_ms(lpn)

    assert api.command(SET_MESSAGE_INTERVAL, 32, -1).result == ACCEPTED  # off
    seen = collect(api, 2.0, ("LOCAL_POSITION_NED", "ATTITUDE"))
    assert seen["LOCAL_POSITION_NED"] == [], [m.time_boot_ms for m in seen["LOCAL_POSITION_NED"]]
    assert len(seen["ATTITUDE"]) >= 95  # the vehicle and the other streams carried on

    assert api.command(SET_MESSAGE_INTERVAL, 32, 0).result == ACCEPTED  # and back
    lpn = collect(api, 1.0, ("LOCAL_POSITION_NED",))["LOCAL_POSITION_NED"][1:]
    assert len(lpn) >= 45 and all(19 <= g <= 21 for g in gaps_ms(lpn)), gaps_ms(lpn)

    # a stream built per message, not in the 50 Hz batch: HOME_POSITION, 0.5 Hz by default
    assert api.command(SET_MESSAGE_INTERVAL, 242, 100000).result == ACCEPTED
    home = collect(api, 1.5, ("HOME_POSITION",))["HOME_POSITION"][1:]
    gaps = gaps_ms(home, stamp=lambda m: m.time_usec // 1000)
    assert len(home) >= 12 and all(99 <= g <= 101 for g in gaps), gaps
    assert api.command(SET_MESSAGE_INTERVAL, 242, -1).result == ACCEPTED
    assert collect(api, 3.0, ("HOME_POSITION",))["HOME_POSITION"] == []


def test_set_message_interval_applies_only_to_the_link_it_came_on(stack):
    """MAVLink: the interval "only applies to the link the command was received on" (PX4
    keeps a stream set per link). The daemon had one table for all links, so a ground
    station switching LOCAL_POSITION_NED off took it from the offboard API too."""
    api, gcs = stack.api, stack.gcs
    assert gcs.command(SET_MESSAGE_INTERVAL, 32, -1).result == ACCEPTED  # the ground station: off
    t_cmd_ms = gcs.sim_ms  # (the API's socket still holds what came before it)
    seen = collect(api, 1.0, ("LOCAL_POSITION_NED",), since_ms=t_cmd_ms + 20)["LOCAL_POSITION_NED"]
    assert not collect(gcs, 0.5, ("LOCAL_POSITION_NED",))["LOCAL_POSITION_NED"]  # off where it was asked
    assert len(seen) >= 45, len(seen)  # the offboard API's link keeps its 50 Hz


# -- 6: HEARTBEAT mode and status ------------------------------------------------------------------


def test_heartbeat_custom_mode_and_system_status_through_a_flight(stack):
    """The HEARTBEAT on the wire, sent at once on each change (the first one after the ACK
    already shows it): system_status STANDBY (3) disarmed and ACTIVE (4) armed, custom_mode
    POSCTL 3<<16, AUTO TAKEOFF 4<<16|2<<24, AUTO RTL 4<<16|5<<24, AUTO LAND 4<<16|6<<24."""
    api = stack.api
    hb = next_heartbeat(api)
    assert (hb.type, hb.autopilot) == (2, 12)
    assert hb.system_status == MAV_STATE_STANDBY and not hb.base_mode & 128 and hb.base_mode & 1
    assert api.command(ARM, 1).result == ACCEPTED
    hb = next_heartbeat(api)
    assert hb.system_status == MAV_STATE_ACTIVE and hb.base_mode & 128 and hb.custom_mode == HOLD
    assert api.command(SET_MODE, 1, 3, 0).result == ACCEPTED
    assert next_heartbeat(api).custom_mode == POSCTL_MODE
    assert api.command(TAKEOFF_CMD).result == ACCEPTED
    assert next_heartbeat(api).custom_mode == AUTO_TAKEOFF_MODE
    armed = heartbeats_until(api, lambda m: m.custom_mode == HOLD)  # the climb done
    assert api.command(SET_MODE, 1, 4, 5).result == ACCEPTED  # RTL by DO_SET_MODE
    assert next_heartbeat(api).custom_mode == AUTO_RTL_MODE
    armed += heartbeats_until(api, lambda m: m.custom_mode == AUTO_LAND_MODE)  # over home: lands
    assert api.command(SET_MODE, 1, 4, 3).result == ACCEPTED  # hold the descent
    assert next_heartbeat(api).custom_mode == HOLD
    assert api.command(RTL_CMD).result == ACCEPTED  # RTL by NAV_RETURN_TO_LAUNCH
    assert next_heartbeat(api).custom_mode == AUTO_RTL_MODE
    assert api.command(SET_MODE, 1, 4, 3).result == ACCEPTED
    assert next_heartbeat(api).custom_mode == HOLD
    assert api.command(LAND_CMD).result == ACCEPTED  # LAND by NAV_LAND
    assert next_heartbeat(api).custom_mode == AUTO_LAND_MODE
    armed += heartbeats_until(api, lambda m: not m.base_mode & 128, timeout_s=40.0)  # lands, auto-disarms
    disarmed = armed.pop()
    assert disarmed.system_status == MAV_STATE_STANDBY
    assert {m.system_status for m in armed} == {MAV_STATE_ACTIVE}
    assert all(m.base_mode & 129 == 129 for m in armed)
    assert {m.custom_mode for m in armed} <= {AUTO_TAKEOFF_MODE, HOLD, AUTO_RTL_MODE, AUTO_LAND_MODE}
    assert AUTO_LAND_MODE in {m.custom_mode for m in armed}


# -- 7: ATTITUDE_QUATERNION against ATTITUDE -------------------------------------------------------


def quat_to_euler_ned(q1: float, q2: float, q3: float, q4: float) -> tuple[float, float, float]:
    """MAVLink's quaternion (w, x, y, z; body FRD to NED) as Z-Y-X roll, pitch, yaw."""
    roll = math.atan2(2.0 * (q1 * q2 + q3 * q4), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (q1 * q3 - q4 * q2))))
    yaw = math.atan2(2.0 * (q1 * q4 + q2 * q3), 1.0 - 2.0 * (q3 * q3 + q4 * q4))
    return roll, pitch, yaw


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2.0 * math.pi) - math.pi)


def test_attitude_quaternion_agrees_with_attitude_while_yawing(stack):
    """Both messages of one time_boot_ms describe one attitude: the quaternion's Euler angles
    are ATTITUDE's roll, pitch and yaw within float32 precision, and the body rates are the
    same floats. Flown offboard to a yaw of 2.5 rad (past 90 degrees: atan2's quadrants) while
    moving, so roll and pitch are not zero either."""
    api = stack.api
    take_off(api, 1.0)
    yaw_sp = 2.5
    pairs = []

    def setpoint():
        att, quat = api.last.get("ATTITUDE"), api.last.get("ATTITUDE_QUATERNION")
        if att is not None and quat is not None and att.time_boot_ms == quat.time_boot_ms:
            pairs.append((att, quat))
        api.position_ned(0.6, -0.4, -1.0, yaw=yaw_sp)

    setpoint()
    assert api.command(SET_MODE, 1, 6, 0).result == ACCEPTED
    api.fly_for(4.0, setpoint)
    assert len(pairs) >= 150, len(pairs)
    assert len({a.time_boot_ms for a, _ in pairs}) == len(pairs)  # one pair per stamp
    worst = 0.0
    for att, quat in pairs:
        q = (quat.q1, quat.q2, quat.q3, quat.q4)
        assert math.sqrt(sum(c * c for c in q)) == pytest.approx(1.0, abs=1e-6)
        roll, pitch, yaw = quat_to_euler_ned(*q)
        worst = max(worst, angle_diff(roll, att.roll), angle_diff(pitch, att.pitch), angle_diff(yaw, att.yaw))
        assert (quat.rollspeed, quat.pitchspeed, quat.yawspeed) == (att.rollspeed, att.pitchspeed, att.yawspeed)
    assert worst < 1e-6, worst  # float32 rounding: 1.5e-7 rad measured
    final = pairs[-1][0]
    assert angle_diff(final.yaw, yaw_sp) < 0.05, final.yaw  # it did yaw, in NED as the setpoint
    assert max(abs(a.roll) + abs(a.pitch) for a, _ in pairs) > 0.02  # and tilted on the way
    yaws = [a.yaw for a, _ in pairs]
    assert max(yaws) - min(yaws) > 0.5, (min(yaws), max(yaws))  # from the initial heading (east, pi/2)


# -- 8: SYS_STATUS pre-arm bit ---------------------------------------------------------------------


def test_sys_status_prearm_bit_follows_the_loop_rate_check():
    """PREARM_CHECK (0x10000000) in onboard_control_sensors_health is MAVSDK's is_armable:
    clear while a pre-arm check fails (a 250 Hz simulator under the 500 Hz attitude loop)
    and arming is refused, set once the rates agree and arming is accepted. The bit stays
    in present and enabled either way (the check exists; it is the health that changes)."""
    s = start_stack(sim_args=("--sensor-rate", "250"), serve_args=NO_LOG)
    try:
        api = s.api
        api.said("does not divide the 250 Hz sensor rate")
        status = sys_status(api)
        assert status.onboard_control_sensors_present & PREARM_CHECK
        assert status.onboard_control_sensors_enabled & PREARM_CHECK
        assert not status.onboard_control_sensors_health & PREARM_CHECK
        assert api.command(ARM, 1).result == DENIED  # consistent with the bit
        assert api.param_set("RATE_POS_HZ", 50) and api.param_set("RATE_ATT_HZ", 250)
        status = sys_status(api)
        assert status.onboard_control_sensors_health & PREARM_CHECK
        assert api.command(ARM, 1).result == ACCEPTED
    finally:
        s.stop()


def test_sys_status_prearm_bit_clears_while_the_ground_station_link_is_lost(stack):
    """A second pre-arm check: once a ground station has been heard, its heartbeats missing
    for COM_DL_LOSS_T (10 s of vehicle time) fail it (NAV_DLL_ACT is 2), and a new heartbeat
    passes it again; the bit follows each way."""
    gcs = stack.gcs
    assert sys_status(gcs).onboard_control_sensors_health & PREARM_CHECK

    def gcs_heartbeat():
        gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID

    gcs_heartbeat()
    gcs.fly_for(5.0)
    assert sys_status(gcs).onboard_control_sensors_health & PREARM_CHECK  # 5 s: not lost yet
    gcs.fly_for(6.0)
    status = sys_status(gcs)
    assert not status.onboard_control_sensors_health & PREARM_CHECK
    ack = gcs.command(ARM, 1)
    assert ack.result == DENIED
    gcs.said("ground station link lost")
    gcs_heartbeat()
    gcs.fly_for(0.1)
    assert sys_status(gcs).onboard_control_sensors_health & PREARM_CHECK
    assert gcs.command(ARM, 1).result == ACCEPTED
