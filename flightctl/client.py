"""The bundled pymavlink client: a minimal ground station / offboard script.

It speaks MAVLink 2 over UDP as MAVSDK's offboard API does (system 245, component 190),
paced by the vehicle's sim time (``time_boot_ms`` of its telemetry): in lockstep the stack
runs faster than the wall clock, and every timeout the vehicle keeps is in sim seconds.
Used by ``flightctl demo`` and by the hardware-in-the-loop-style tests.
"""

from __future__ import annotations

import math
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

NAN = math.nan


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Client:
    """A UDP MAVLink peer bound to the port the daemon sends to."""

    def __init__(self, port: int, sysid: int = 245, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.last: dict[str, object] = {}
        self.sim_ms = 0
        self.statustexts: list[str] = []
        self.acks: list[object] = []

    def close(self) -> None:
        self.sock.close()

    # -- receiving --------------------------------------------------------------------------

    def poll(self) -> list:
        """The messages of the next datagram (waiting up to 50 ms for one)."""
        try:
            data, addr = self.sock.recvfrom(65536)
        except (TimeoutError, socket.timeout):
            return []
        self.peer = addr
        return self._parse(data)

    def _parse(self, data: bytes) -> list:
        out = []
        for msg in self.mav.parse_buffer(data) or []:
            kind = msg.get_type()
            self.last[kind] = msg
            if hasattr(msg, "time_boot_ms"):
                self.sim_ms = max(self.sim_ms, msg.time_boot_ms)
            if kind == "STATUSTEXT":
                self.statustexts.append(msg.text)
            if kind == "COMMAND_ACK":
                self.acks.append(msg)
            out.append(msg)
        return out

    def wait(self, kind: str, timeout_s: float = 10.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.poll():
                if msg.get_type() == kind and cond(msg):
                    return msg
        raise TimeoutError(f"no {kind} within {timeout_s} s")

    # -- sending ----------------------------------------------------------------------------

    def send(self, msg) -> None:
        assert self.peer is not None, "no packet from the vehicle yet"
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def send_raw(self, data: bytes) -> None:
        assert self.peer is not None
        self.sock.sendto(data, self.peer)

    def command(self, command: int, *params: float, target=(1, 1), timeout_s: float = 5.0):
        p = list(params) + [NAN] * (7 - len(params))
        self.send(self.mav.command_long_encode(target[0], target[1], command, 0, *p))
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == command)

    def position_ned(self, x: float, y: float, z: float, yaw: float = 0.0, target=(1, 1)) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            self.sim_ms, target[0], target[1], 1, 0x09F8, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0))

    def velocity_ned(self, vx: float, vy: float, vz: float, yaw: float = 0.0) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            self.sim_ms, 1, 1, 1, 0x09C7, 0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, 0))

    def fly_for(self, sim_s: float, send_setpoint=None, timeout_s: float = 60.0) -> None:
        """Run until ``sim_s`` more seconds of vehicle time pass, re-sending the setpoint on
        every telemetry message (50 Hz of sim time), as an offboard script does."""
        end_ms = self.sim_ms + sim_s * 1000.0
        deadline = time.monotonic() + timeout_s
        while self.sim_ms < end_ms:
            if time.monotonic() > deadline:
                raise TimeoutError(f"sim time stuck at {self.sim_ms} ms")
            msgs = self.poll()
            if send_setpoint is not None and any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                send_setpoint()  # once per batch: the newest time

    def local_position(self):
        return self.last.get("LOCAL_POSITION_NED")


