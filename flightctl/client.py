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
import struct
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

NAN = math.nan


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def param_name(msg) -> str:
    """PARAM_VALUE's name as text (pymavlink gives str or bytes depending on the dialect)."""
    raw = msg.param_id
    return (raw if isinstance(raw, str) else raw.decode("ascii", "replace")).split("\x00", 1)[0]


def param_value(msg) -> float | int:
    """PARAM_VALUE's value: INT32 decoded bytewise, as PX4 sends it."""
    from flightctl.mavlink.param_values import decode_value

    return decode_value(msg.param_type, msg.param_value)


class Client:
    """A UDP MAVLink peer bound to the port the daemon sends to."""

    def __init__(self, port: int, sysid: int = 245, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Room for about a second of lockstep telemetry at 20x real time (~3500 datagrams a
        # second): with the default ~200 KiB a client that stops reading for a tenth of a
        # second (a loaded machine) fills it, and the kernel then drops what comes next,
        # such as the COMMAND_ACK it is about to wait for. (The kernel caps it at rmem_max.)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.last: dict[str, object] = {}
        self.sim_ms = 0
        self.statustexts: list[str] = []
        self.acks: list[object] = []
        self._unread: list = []  # parsed, not yet returned by poll()
        self._chunks: dict[int, dict[int, str]] = {}  # long STATUSTEXTs being reassembled, by id

    def close(self) -> None:
        self.sock.close()

    # -- receiving --------------------------------------------------------------------------

    def poll(self) -> list:
        """The messages of the next datagram (waiting up to 50 ms for one).

        Messages a :meth:`wait` left unread in its datagram come first: the daemon packs
        bursts (a parameter list) several frames to a datagram.
        """
        if self._unread:
            out, self._unread = self._unread, []
            return out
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
                self._statustext(msg)
            if kind == "COMMAND_ACK":
                self.acks.append(msg)
            out.append(msg)
        return out

    def _statustext(self, msg) -> None:
        """Collect a STATUSTEXT; chunks of a long one (MAVLink 2 ``id`` != 0) are joined, and
        the text is complete at the chunk that is not full (the last one)."""
        text_id = getattr(msg, "id", 0)
        if not text_id:
            self.statustexts.append(msg.text)
            return
        parts = self._chunks.setdefault(text_id, {})
        parts[msg.chunk_seq] = msg.text
        if len(msg.text.encode("utf-8")) < 50:
            del self._chunks[text_id]
            self.statustexts.append("".join(parts[k] for k in sorted(parts)))

    def wait(self, kind: str, timeout_s: float = 10.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msgs = self.poll()
            for i, msg in enumerate(msgs):
                if msg.get_type() == kind and cond(msg):
                    self._unread = msgs[i + 1:]
                    return msg
        raise TimeoutError(f"no {kind} within {timeout_s} s")

    def said(self, needle: str, timeout_s: float = 10.0) -> str:
        """Wait for a STATUSTEXT containing ``needle`` (it may have come already, ahead of
        what was waited for before) and consume it; its text."""
        deadline = time.monotonic() + timeout_s
        while True:
            for i, text in enumerate(self.statustexts):
                if needle in text:
                    return self.statustexts.pop(i)
            if time.monotonic() > deadline:
                raise TimeoutError(f"no STATUSTEXT saying {needle!r} within {timeout_s} s; heard {self.statustexts[-5:]}")
            self.poll()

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

    # -- parameters -------------------------------------------------------------------------

    def param_set(self, name: str, value, param_type: int | None = None, target=(1, 1)):
        """PARAM_SET, resent as a ground station does until the PARAM_VALUE echo comes (the
        echo carries the value in force: the old one if the set was refused). ``param_type``
        defaults to the parameter's own; INT32 values travel bytewise, as PX4's do."""
        from flightctl.service.parameters import MAV_PARAM_TYPE_INT32, TYPE_CODES, ParameterStore

        if param_type is None:
            param_type = TYPE_CODES[ParameterStore.spec(name).type]
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if param_type == MAV_PARAM_TYPE_INT32 else float(value)
        return self._ask(self.mav.param_set_encode(target[0], target[1], name.encode(), raw, param_type),
                         lambda m: param_name(m) == name)

    def param_read(self, name: str = "", index: int = -1):
        """PARAM_REQUEST_READ by name (or by ``index`` if >= 0); the PARAM_VALUE answer."""
        return self._ask(self.mav.param_request_read_encode(1, 1, name.encode(), index),
                         lambda m: param_name(m) == name if index < 0 else m.param_index == index)

    def _ask(self, msg, cond, attempts: int = 3):
        for _ in range(attempts):  # UDP may drop a datagram on a loaded machine
            self.send(msg)
            try:
                return self.wait("PARAM_VALUE", 2.0, cond)
            except TimeoutError:
                continue
        raise TimeoutError(f"no PARAM_VALUE answered {msg.get_type()}")

    def position_ned(self, x: float, y: float, z: float, yaw: float = 0.0, target=(1, 1)) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            self.sim_ms, target[0], target[1], 1, 0x09F8, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0))

    def velocity_ned(self, vx: float, vy: float, vz: float, yaw: float = 0.0) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            self.sim_ms, 1, 1, 1, 0x09C7, 0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, 0))

    def fly_for(self, sim_s: float, send_setpoint=None, timeout_s: float = 60.0) -> None:
        """Run until ``sim_s`` more seconds of vehicle time pass, re-sending the setpoint on
        every telemetry message (50 Hz of sim time), as an offboard script does."""
        deadline = time.monotonic() + timeout_s
        while self.sim_ms == 0:  # the vehicle's time is not known yet: count from when it is
            if time.monotonic() > deadline:
                raise TimeoutError("no telemetry from the vehicle")
            self.poll()
        end_ms = self.sim_ms + sim_s * 1000.0
        while self.sim_ms < end_ms:
            if time.monotonic() > deadline:
                raise TimeoutError(f"sim time stuck at {self.sim_ms} ms")
            msgs = self.poll()
            if send_setpoint is not None and any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
                send_setpoint()  # once per batch: the newest time

    def local_position(self):
        return self.last.get("LOCAL_POSITION_NED")


