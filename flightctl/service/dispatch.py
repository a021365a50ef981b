"""What the ground-station and API links receive, to whom it goes: one handler per message.

Commands go to the commander (SET_MESSAGE_INTERVAL and REQUEST_MESSAGE to telemetry) and
are acknowledged from 1/1 with the same command id; offboard setpoints are decoded at the
edge and handed to the commander; PARAM_* go to the parameter protocol; a ground station's
HEARTBEAT keeps the datalink failsafe quiet; PING is echoed; MAVLink FTP is refused at once
(no files here), so ground stations fall back to the parameter protocol. Everything runs
in the event loop, between control ticks.
"""

from __future__ import annotations

import math
import sys
import time

from pymavlink.dialects.v20 import common as mavlink

from flightctl.core.rotation import IDENTITY_Q, quat_to_euler
from flightctl.service import edge, ftp
from flightctl.service.clock import VehicleClock
from flightctl.service.commander import ACCEPTED, SEVERITY_WARNING, UNSUPPORTED, Commander
from flightctl.service.links import SYSTEM_ID, for_us
from flightctl.service.telemetry import Telemetry


class Dispatcher:
    """Messages from the links to the parts that handle them (by pymavlink's message ids)."""

    def __init__(self, clock: VehicleClock, commander: Commander, loop, telemetry: Telemetry, parameters,
                 lockstep: bool) -> None:
        self.clock = clock
        self.commander = commander
        self.loop = loop  # the vehicle's state, for setpoints relative to it
        self.telemetry = telemetry
        self.lockstep = lockstep
        self._gcs_beats: dict[int, tuple[float, float]] = {}  # lockstep: each GCS's last beat (vehicle s, wall s)
        self._warned_gcs_pacing = False
        self._handlers = {
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: parameters.handle,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: parameters.handle,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: parameters.handle,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self.on_command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self.on_command_int,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self.on_position_target,
            mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self.on_attitude_target,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.on_heartbeat,
            mavlink.MAVLINK_MSG_ID_PING: self.on_ping,
            mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self.on_ftp,
        }

    def on_message(self, link, msg) -> None:
        handler = self._handlers.get(msg.get_msgId())
        if handler is not None:
            handler(link, msg)

    def on_rejected(self, link, msg, exc: Exception) -> None:
        """A handler raised on ``msg``: say so on its link (the loop goes on)."""
        self.telemetry.statustext(SEVERITY_WARNING, f"rejected {msg.get_type()}: {exc}", link=link)

    # -- commands ---------------------------------------------------------------------------------

    def on_command_long(self, link, msg) -> None:
        if for_us(msg):
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self.on_command(link, msg, msg.command, params)

    def on_command_int(self, link, msg) -> None:
        if for_us(msg):
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            self.on_command(link, msg, msg.command, params)

    def on_command(self, link, msg, command: int, params: tuple[float, ...]) -> None:
        t = self.telemetry
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = t.set_message_interval(link, params[0], params[1])
            reason = None if result == ACCEPTED else f"message interval refused for id {params[0]}"
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = int(params[0]) if math.isfinite(params[0]) else -1
            result = ACCEPTED if t.send_message(mid, link) else UNSUPPORTED
            reason = None if result == ACCEPTED else f"cannot send message id {params[0]}"
        else:
            result, reason = self.commander.command(int(command), params)
        link.send(
            link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )
        if reason:
            t.statustext(SEVERITY_WARNING, reason, link=link)
        t.announce_changes()

    # -- offboard setpoints -----------------------------------------------------------------------

    def _vehicle_yaw(self) -> float:
        state = self.loop.state
        return quat_to_euler(state.attitude_q)[2] if state else 0.0

    def on_position_target(self, link, msg) -> None:
        if not for_us(msg):
            return
        p = self.commander.params
        try:
            sp = edge.position_setpoint_from_message(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate, self._vehicle_yaw(),
                (p.max_position_m, p.max_speed_m_s, p.max_acceleration_m_s2),
            )
        except edge.SetpointError as exc:
            self.telemetry.statustext(SEVERITY_WARNING, str(exc), link=link)
            return
        self.commander.offboard_reference(sp.reference, msg.time_boot_ms * 1e-3, yaw_set=sp.yaw_set,
                                          free_position=sp.free_position, free_velocity=sp.free_velocity)

    def on_attitude_target(self, link, msg) -> None:
        if not for_us(msg):
            return
        state = self.loop.state
        try:
            target = edge.attitude_target_from_message(
                msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
                state.attitude_q if state else IDENTITY_Q, self.commander.max_collective_thrust_n,
            )
        except edge.SetpointError as exc:
            self.telemetry.statustext(SEVERITY_WARNING, str(exc), link=link)
            return
        self.commander.offboard_attitude(target, rates_only=bool(msg.type_mask & edge.IGNORE_ATTITUDE))

    # -- the rest ----------------------------------------------------------------------------------

    def on_heartbeat(self, link, msg) -> None:
        """A ground station's (not our own echo) keeps the datalink failsafe quiet."""
        if msg.type == mavlink.MAV_TYPE_GCS and msg.get_srcSystem() != SYSTEM_ID:
            self.commander.on_gcs_heartbeat(self.clock.now_s)
            if self.lockstep:
                self._check_gcs_pacing(msg.get_srcSystem())

    def on_ping(self, link, msg) -> None:
        if msg.target_system == 0:
            link.send(link.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def on_ftp(self, link, msg) -> None:
        """No files here, so ground stations fall back at once."""
        answer = ftp.reply(bytes(msg.payload)) if for_us(msg) else None
        if answer is not None:
            link.send(link.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(), answer))

    def _check_gcs_pacing(self, sysid: int) -> None:
        """Lockstep: say once if a ground station beats on the wall clock while the vehicle
        clock runs much faster (QGroundControl, MAVProxy against a lockstep stack): every
        timeout here is in vehicle time, so its link and its setpoints look lost."""
        wall, now_s = time.monotonic(), self.clock.now_s
        previous = self._gcs_beats.get(sysid)
        self._gcs_beats[sysid] = (now_s, wall)
        if previous is None or self._warned_gcs_pacing:
            return
        sim_gap, wall_gap = now_s - previous[0], wall - previous[1]
        if wall_gap > 0.5 and sim_gap > 2.0 * wall_gap:  # sim-paced clients beat every ~1 s of vehicle time
            self._warned_gcs_pacing = True
            text = (f"system {sysid} beats every {wall_gap:.1f} s wall = {sim_gap:.0f} s vehicle time: lockstep runs "
                    f"{sim_gap / wall_gap:.0f}x; wall-clock ground stations need real time (flightctl sim)")
            print(f"flightctl: {text}", file=sys.stderr, flush=True)
            self.telemetry.statustext(SEVERITY_WARNING, text)
