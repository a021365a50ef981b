"""MAVLink 2 framing of a byte stream: split it into frames that pass their CRC, and decode them.

Used on both ends of the simulator link (the daemon and ``sim_bridge``) and by the flight
log's reader; the hot messages of that link decode through :mod:`flightctl.mavlink.wire`'s
compiled codecs, everything else through pymavlink.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightctl.mavlink import wire  # noqa: E402

MARKER_V2, MARKER_V1 = 0xFD, 0xFE


class FrameReader:
    """Splits a TCP byte stream into MAVLink frames and decodes them with pymavlink.

    pymavlink's own stream parser trusts the length byte after any 0xFD/0xFE, so one stray
    marker in garbage swallows the next real frame, and in lockstep a lost
    HIL_ACTUATOR_CONTROLS stalls both sides for good. Here a frame that fails its CRC (or
    its header) costs one byte, and parsing resumes at the next marker. Until a CRC-checked
    frame has been decoded again, a frame with an unknown message id (whose CRC pymavlink
    cannot check) is not trusted either; and an incomplete frame is taken as garbage when a
    complete, CRC-valid frame starts after it within the data already received.
    """

    def __init__(self, skip_ids: frozenset[int] = frozenset()) -> None:
        self._mav = mavlink.MAVLink(None)
        self._skip = skip_ids  # message ids dropped undecoded while in sync (decoding costs ~10 us)
        self._buf = bytearray()
        self._in_sync = True  # a TCP stream starts at a frame boundary
        self.bad = 0  # rejected frames and runs of garbage bytes

    @property
    def idle(self) -> bool:
        """In sync, with no partial frame held: the next bytes start a frame."""
        return self._in_sync and not self._buf

    def feed(self, data: bytes) -> list:
        buf = self._buf
        buf += data
        n = len(buf)
        out = []
        i = 0
        while i < n:
            if buf[i] != MARKER_V2 and buf[i] != MARKER_V1:
                self.bad += 1
                self._in_sync = False
                i = next_marker(buf, i + 1)
                continue
            length = frame_length(buf, i, n)
            if length == 0:  # header not complete yet
                break
            if length < 0:
                self._reject()
                i += 1
                continue
            if i + length > n:
                later = self._later_frame(buf, i + 1, n)
                if later < 0:
                    break  # wait for the rest of the frame
                self._reject()
                i = later
                continue
            if self._skip and self._in_sync:
                msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16 if buf[i] == MARKER_V2 else buf[i + 5]
                if msgid in self._skip:
                    i += length
                    continue
            msg = self._decode(buf[i : i + length])
            if msg is None:
                self._reject()
                i += 1
                continue
            out.append(msg)
            i += length
        del buf[:i]
        return out

    def _reject(self) -> None:
        self.bad += 1
        self._in_sync = False

    def _decode(self, frame: bytearray, trusted_only: bool = False):
        codec = wire.BY_ID.get(frame[7] | frame[8] << 8 | frame[9] << 16) if frame[0] == MARKER_V2 else None
        if codec is not None and frame[2] == 0:  # a hot message: one struct call, CRC checked (flightctl.mavlink.wire)
            msg = codec.unpack(frame)
            if msg is not None:
                if not trusted_only:
                    self._in_sync = True
                return msg
        try:
            msg = self._mav.decode(frame)
        except Exception:  # noqa: BLE001 - any malformed frame is just a bad frame
            return None
        if isinstance(msg, mavlink.MAVLink_unknown):
            return msg if self._in_sync and not trusted_only else None
        if not trusted_only:
            self._in_sync = True
        return msg

    def _later_frame(self, buf: bytearray, start: int, n: int) -> int:
        """Index of the first complete, CRC-valid, known frame at or after ``start``, or -1."""
        j = next_marker(buf, start)
        while j < n:
            length = frame_length(buf, j, n)
            if length > 0 and j + length <= n and self._decode(buf[j : j + length], trusted_only=True) is not None:
                return j
            j = next_marker(buf, j + 1)
        return -1


def next_marker(buf: bytearray, start: int) -> int:
    """Index of the next 0xFD or 0xFE at or after ``start`` (``len(buf)`` if none)."""
    a = buf.find(MARKER_V2, start)
    b = buf.find(MARKER_V1, start)
    if a < 0:
        return len(buf) if b < 0 else b
    return a if b < 0 or a < b else b


def frame_length(buf: bytearray, i: int, n: int) -> int:
    """Whole frame length of the frame starting at ``i``; 0 if its header is incomplete, -1 if invalid."""
    if buf[i] == MARKER_V2:
        if n - i < 3:
            return 0
        flags = buf[i + 2]
        if flags & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return -1
        return 12 + buf[i + 1] + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags else 0)
    if n - i < 2:
        return 0
    return 8 + buf[i + 1]
