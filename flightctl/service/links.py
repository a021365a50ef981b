"""The ground-station and API links: UDP, MAVLink 2, one socket and one parser each.

PX4 SITL's defaults: offboard API local 14580 -> 14540, ground station local 18570 -> 14550.
Each link sends and receives on its own socket and answers whoever spoke last; each keeps
its own telemetry streams. What arrives goes to the dispatcher
(:class:`flightctl.service.dispatch.Dispatcher`). We are system 1, component 1.
"""

from __future__ import annotations

import asyncio

from pymavlink.dialects.v20 import common as mavlink

from flightctl.mavlink import wire
from flightctl.service.clock import VehicleClock

SYSTEM_ID, COMPONENT_ID = 1, 1
DATAGRAM_BYTES = 1200  # frames packed per UDP datagram in a burst: below any path MTU (MAVProxy batches FTP to 1200)


def for_us(msg) -> bool:
    """A message addressed to us, or to everyone (target 0), or to no one in particular."""
    return getattr(msg, "target_system", 0) in (0, SYSTEM_ID) and getattr(msg, "target_component", 0) in (
        0,
        COMPONENT_ID,
    )


class Link(asyncio.DatagramProtocol):
    """One UDP MAVLink link: own socket, own parser, answers the peer that spoke last."""

    def __init__(self, name: str, remote: tuple[str, int], dispatcher, clock: VehicleClock,
                 streams: dict[int, float]) -> None:
        self.name = name
        self.remote = remote
        self.dispatcher = dispatcher
        self.clock = clock
        self.log = None  # the flight log while one is open (set by the daemon)
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self.transport: asyncio.DatagramTransport | None = None
        self.bad_frames = 0
        #: this link's telemetry: message id -> [interval s, last sent s]. SET_MESSAGE_INTERVAL
        #: changes the link it came on only (MAVLink's rule, as PX4 keeps a stream list per link)
        self.streams = {mid: [interval, 0.0] for mid, interval in streams.items()}

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.remote = (addr[0], addr[1])
        log = self.log
        if log is not None:
            log.datagram(self.clock.log_time_ns(), "in", self.name, f"{addr[0]}:{addr[1]}", data)
        try:
            messages = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - malformed input must never stop the loop
            self.bad_frames += 1
            return
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            try:
                self.dispatcher.on_message(self, msg)
            except Exception as exc:  # noqa: BLE001
                self.bad_frames += 1
                self.dispatcher.on_rejected(self, msg, exc)

    def send(self, msg) -> None:
        if self.transport is not None:
            self._send_bytes(self._frame(msg))

    def _frame(self, msg) -> bytes:
        """``msg`` packed with this link's next sequence number (pymavlink's ``pack`` does not
        advance it; a ground station counts lost frames by it)."""
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return data

    def send_many(self, msgs, frames: wire.FrameBatch | None = None, mask: int = 0) -> None:
        """Send a burst of messages packed several frames to a datagram (as PX4's UDP link does):
        first the messages of ``frames`` that ``mask`` selects, then ``msgs`` (pymavlink's).

        A ground station reads one datagram per turn of its loop (MAVProxy's turn is ~13 ms),
        so a parameter list sent a frame per datagram takes about a second to be read.
        """
        if self.transport is None:
            return
        batch = b""
        if mask:
            mav = self.mav
            batch = frames.pack(mask, mav.seq, mav.srcSystem, mav.srcComponent)  # type: ignore[union-attr]
            mav.seq = (mav.seq + mask.bit_count()) & 0xFF
        for msg in msgs:
            data = self._frame(msg)
            if batch and len(batch) + len(data) > DATAGRAM_BYTES:
                self._send_bytes(batch)
                batch = b""
            batch += data
        if batch:
            self._send_bytes(batch)

    def _send_bytes(self, data: bytes) -> None:
        self.transport.sendto(data, self.remote)
        log = self.log
        if log is not None:
            log.datagram(self.clock.log_time_ns(), "out", self.name, f"{self.remote[0]}:{self.remote[1]}", data)
