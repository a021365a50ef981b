"""Telemetry: the streams each link gets, what the vehicle says on its own, and on request.

* Streams (:data:`DEFAULT_STREAMS`, per link: SET_MESSAGE_INTERVAL changes the link it came
  on only, as PX4 keeps a stream list per link), sent after each sensor step when due; the
  due ones of a link go out in one datagram, as PX4 packs them. The 50 Hz and 10 Hz streams
  are packed together by one compiled call per link
  (:class:`flightctl.mavlink.wire.FrameBatch`: Codec.pack's bytes; pymavlink's encoders took
  ~50 us a burst); the others are built by pymavlink, once a step, and sent on each link.
* HEARTBEAT at once on every arming or mode change (MAVSDK reads both only from heartbeats),
  STATUSTEXT for the commander's events and refusals (chunked past 50 bytes), and any message
  we send, once, for REQUEST_MESSAGE.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from flightctl.core.frames import world_vector
from flightctl.mavlink import wire
from flightctl.service import edge
from flightctl.service.clock import VehicleClock
from flightctl.service.commander import ACCEPTED, DENIED, Commander

# SYS_STATUS sensor bits: 3D gyro, accel, mag, absolute pressure, vision position, motor outputs,
# AHRS, pre-arm check. The position source bit keeps MAVSDK's "local position ok" steady.
SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)
PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK
#: AUTOPILOT_VERSION.capabilities: what is served, no more (no missions, no global setpoints,
#: no MAVLink FTP: ftp.py only refuses). INT32 parameters travel bytewise, as PX4's do.
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
SERVO_OUTPUT_RAW = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
NAMED_VALUE_FLOAT = mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT

#: Default telemetry streams: message id -> interval (s). SET_MESSAGE_INTERVAL changes them.
DEFAULT_STREAMS = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 1.0,
    ATTITUDE: 0.02,
    ATTITUDE_QUATERNION: 0.02,
    LOCAL_POSITION_NED: 0.02,
    GLOBAL_POSITION_INT: 0.1,
    SERVO_OUTPUT_RAW: 0.1,
    HOME_POSITION: 2.0,
    EXTENDED_SYS_STATE: 1.0,
    NAMED_VALUE_FLOAT: 1.0,  # loop timing (att_late99 us, att_miss, att_cpu99 us)
}
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0  # PX4's default SITL home
EARTH_RADIUS_M = 6378137.0
STATUSTEXT_MAX_BYTES = 199  # longer texts go out in 50-byte chunks (MAVLink 2 id/chunk_seq): 4 at most


class Telemetry:
    """What goes out to the ground-station and API links (``links``) unasked.

    Reads the vehicle from the control loop (``loop``: its state, actuator outputs and
    timing), the modes and events from the commander, times from the clock."""

    def __init__(self, clock: VehicleClock, commander: Commander, loop) -> None:
        self.clock = clock
        self.commander = commander
        self.loop = loop
        self.links: list = []  # the links everything here goes out on (the daemon adds them)
        self.log = None  # the flight log while one is open (set by the daemon)
        self.frames = wire.FrameBatch(wire.TELEMETRY)  # the batched streams; their fields: fields()
        self._ned_of: tuple = (None, None)  # (state, its NED/FRD attitude and position): once per state
        self._due_s = -math.inf  # send_due(): no stream can be due before this (vehicle s)
        self._statustext_id = 0  # the last chunked STATUSTEXT's id

    # -- streams ------------------------------------------------------------------------------------

    def send_due(self) -> None:
        """Each link's streams that are due now (after every sensor step)."""
        now = self.clock.now_s
        if now < self._due_s or not self.links:  # no stream is due (9 sensor steps in 10 at 50 Hz)
            return
        builders = None
        frames = self.frames
        slots = frames.slots
        bits: dict[int, int] = {}  # the streams packed by self.frames this step: each once
        built: dict[int, list] = {}  # the others' messages: each built once (pymavlink), sent per link
        due = math.inf
        for link in self.links:  # each link its own streams; the due ones in one datagram (as PX4 packs them)
            mask = 0
            messages: list = []
            for mid, stream in link.streams.items():
                interval, last = stream
                if now - last >= interval - 1e-9:
                    stream[1] = last = now
                    if self._nothing_to_say(mid):
                        pass
                    elif mid in slots:
                        bit = bits.get(mid)
                        if bit is None:
                            bits[mid] = bit = frames.set(mid, self.fields(mid))
                        mask |= bit
                    else:
                        msgs = built.get(mid)
                        if msgs is None:
                            if builders is None:
                                builders = self._builders()
                            b = builders[mid](self.links[0].mav)
                            built[mid] = msgs = b if isinstance(b, list) else [b]
                        messages.extend(msgs)
                next_s = last + interval
                if next_s < due:
                    due = next_s
            if mask or messages:
                link.send_many(messages, frames, mask)
        # the earliest time a stream can be due, less a microsecond: the test above decides
        self._due_s = due - 1e-6

    def set_message_interval(self, link, msg_id: float, interval_us: float) -> int:
        """SET_MESSAGE_INTERVAL on ``link``: 0 the default rate, -1 off."""
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)) or int(msg_id) not in link.streams:
            return DENIED
        stream = link.streams[int(msg_id)]
        self._due_s = -math.inf  # the streams' schedule is looked at again at the next step
        if interval_us == 0:
            stream[0] = DEFAULT_STREAMS[int(msg_id)]
        elif interval_us < 0:
            stream[0] = math.inf
        else:
            stream[0] = max(interval_us * 1e-6, 0.001)
        return ACCEPTED

    def _nothing_to_say(self, mid: int) -> bool:
        """Before the first state, only HEARTBEAT and AUTOPILOT_VERSION have contents."""
        return mid != HEARTBEAT and mid != AUTOPILOT_VERSION and self.loop.state is None

    def send_message(self, mid: int, link=None, builders=None) -> bool:
        """Send message ``mid`` now (to one link or all); False if it is not one we send."""
        batched = mid in self.frames.slots
        build = None if batched else (builders or self._builders()).get(mid)
        if build is None and not batched:
            return False
        if self._nothing_to_say(mid):
            return True  # nothing to say yet; the request itself is fine
        if batched:
            mask = self.frames.set(mid, self.fields(mid))
            for target in self.links if link is None else (link,):
                target.send_many((), self.frames, mask)
        elif link is None:
            self.broadcast(build)
        else:
            built = build(link.mav)
            for msg in built if isinstance(built, list) else (built,):
                link.send(msg)
        return True

    def _builders(self):
        c = self.commander
        t_ms = self.clock.time_boot_ms()

        def sys_status(m):
            health = SENSORS_PRESENT | (PREARM_CHECK if c.prearm_failure() is None else 0)
            present = SENSORS_PRESENT | PREARM_CHECK
            return m.sys_status_encode(present, present, health, 0, 4200, -1, -1, 0, 0, 0, 0, 0, 0)

        def home(m):
            hx, hy, hz = world_vector(c.home_m)
            return m.home_position_encode(
                int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_M * 1000), hx, hy, hz,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.clock.boot_us,
            )

        def extended_sys_state(m):
            return m.extended_sys_state_encode(0, c.landed_state)

        def named_values(m):
            return [m.named_value_float_encode(t_ms, name.encode(), float(v) if math.isfinite(v) else -1.0)
                    for name, v in self.loop.timing_values()]

        def autopilot_version(m):
            return m.autopilot_version_encode(
                CAPABILITIES, 0x01000000, 0, 0, 0,
                [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18,
            )

        return {HEARTBEAT: self._heartbeat, SYS_STATUS: sys_status, HOME_POSITION: home,
                EXTENDED_SYS_STATE: extended_sys_state, AUTOPILOT_VERSION: autopilot_version,
                NAMED_VALUE_FLOAT: named_values}

    def fields(self, mid: int) -> tuple:
        """The fields of stream ``mid`` (one of ``frames``') in declared order, arrays
        flattened, integers as exact floats: what its codec packs."""
        s = self.loop.state
        ned_state, ned = self._ned_of
        if ned_state is not s:
            ned = (edge.attitude_ned(s), edge.local_position_ned(s))
            self._ned_of = (s, ned)
        (q, (roll, pitch, yaw), (p, qr, r)), ((x, y, z), (vx, vy, vz)) = ned
        t_ms = self.clock.time_boot_ms()
        if mid == ATTITUDE:
            return (t_ms, roll, pitch, yaw, p, qr, r)
        if mid == ATTITUDE_QUATERNION:  # (repr_offset_q: none)
            return (t_ms, q[0], q[1], q[2], q[3], p, qr, r, 0.0, 0.0, 0.0, 0.0)
        if mid == LOCAL_POSITION_NED:
            return (t_ms, x, y, z, vx, vy, vz)
        if mid == GLOBAL_POSITION_INT:  # from the configured home
            lat = HOME_LAT_DEG + math.degrees(x / EARTH_RADIUS_M)
            lon = HOME_LON_DEG + math.degrees(y / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
            hdg = int(math.degrees(yaw) % 360.0 * 100)
            return (t_ms, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT_M - z) * 1000), int(-z * 1000),
                    int(vx * 100), int(vy * 100), int(vz * 100), hdg)
        if mid == SERVO_OUTPUT_RAW:  # the eight first outputs in PWM us (900 disarmed)
            armed = self.commander.armed
            # (a NaN command is a stopped motor at the simulator: PWM 1000, not a ValueError here)
            pwm = [(int(1000 + 1000 * u) if u == u else 1000) if armed else 900 for u in self.loop.controls[:8]]
            return (self.clock.boot_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0, 0, 0, 0, 0)
        raise KeyError(mid)

    # -- said on its own --------------------------------------------------------------------------

    def broadcast(self, build) -> None:
        """Build the message(s) once and send them on every link (a message is packed with
        each link's own sequence and ids as it is sent)."""
        if not self.links:
            return
        built = build(self.links[0].mav)
        for link in self.links:
            for msg in built if isinstance(built, list) else (built,):
                link.send(msg)

    def statustext(self, severity: int, text: str, link=None, failsafe: bool = False) -> None:
        if self.log is not None:
            self.log.text(self.clock.log_time_ns(), severity, text, failsafe=failsafe,
                          name=f"statustext to {link.name}" if link is not None else "statustext")
        raw = text.encode("utf-8")[:STATUSTEXT_MAX_BYTES]
        if len(raw) <= 50:
            chunks, text_id = [raw], 0  # id 0: the only chunk
        else:
            # MAVLink 2 chunking: one id, chunk_seq from 0; a chunk with a null in it is the
            # last, so a text of exactly n*50 bytes gets an empty closing chunk
            self._statustext_id = self._statustext_id % 65535 + 1
            chunks, text_id = [raw[i:i + 50] for i in range(0, len(raw), 50)], self._statustext_id
            if len(raw) % 50 == 0:
                chunks.append(b"")
        targets = [link] if link is not None else self.links
        for target in targets:
            for seq, chunk in enumerate(chunks):
                target.send(target.mav.statustext_encode(severity, chunk, text_id, seq))

    def announce_changes(self) -> None:
        """What the commander changed since it was last asked: a HEARTBEAT at once for an
        arming or mode change, a STATUSTEXT for each of its events."""
        c = self.commander
        if c.changed:
            c.changed = False
            self.send_heartbeat()
        if c.events:
            self.flush_events()

    def flush_events(self) -> None:
        events, self.commander.events = self.commander.events, []
        for event in events:
            self.statustext(event.severity, event.text, failsafe=getattr(event, "kind", "") == "failsafe")

    def send_heartbeat(self) -> None:
        self.broadcast(self._heartbeat)

    def _heartbeat(self, m):
        """HEARTBEAT: system_status STANDBY disarmed, ACTIVE armed, CRITICAL armed in a failsafe
        (MAV_STATE_CRITICAL: "a non-normal flight mode (failsafe); it can still navigate")."""
        c = self.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        if not c.armed:
            status = mavlink.MAV_STATE_STANDBY
        elif c.failsafe_active or not c.sim_connected:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE
        return m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, c.mode.custom_mode,
                                  status)
