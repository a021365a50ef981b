"""MAVLink 2 frames of the simulator link's hot messages, packed and unpacked with one
``struct`` call each.

Every physics step crosses the simulator link (HIL_SENSOR, ODOMETRY, HIL_STATE_QUATERNION one
way, HIL_ACTUATOR_CONTROLS the other). pymavlink builds a message object per frame and, to
decode, walks its generic parser: 27 us to pack an ODOMETRY and 63 us to parse one here,
most of a lockstep step's budget. :class:`Codec` does the same wire format from pymavlink's
own tables (wire field order, ``struct`` layout, CRC extra, array lengths), so it is
byte-identical to pymavlink (``tests/compiled/test_wire.py`` checks it against pymavlink's encoder and
decoder) and uses pymavlink's CRC (``fastcrc`` underneath): no MAVLink definitions are
written out by hand here. The compiled paths (:func:`pack_frame`, :func:`lone_frame`) read the
same tables and compute the same CRC by a 256-entry table.

Frames are MAVLink 2, unsigned, with the payload's trailing zero bytes removed (MAVLink 2
payload truncation, at least one byte kept), as pymavlink writes them.
"""

from __future__ import annotations

import os
import re
import struct
from types import SimpleNamespace

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightctl.core.jit import kernel  # noqa: E402

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
MARKER_V2 = 0xFD
HEADER_LEN, CRC_LEN = 10, 2


_MCRF4XX = getattr(mavlink, "mcrf4xx", None)  # fastcrc's, as pymavlink imports it (a pymavlink dependency)


def crc16(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX, seeded 0xFFFF (pymavlink's ``x25crc``)."""
    if _MCRF4XX is not None:
        return _MCRF4XX(data, 0xFFFF)
    return mavlink.x25crc(data).crc


class Codec:
    """Pack and unpack one message type. ``declared`` order is the XML's (and pymavlink's
    ``*_encode`` arguments'); the wire order sorts fields by size, as MAVLink 2 does."""

    def __init__(self, message_class: type) -> None:
        self.msgid: int = message_class.id
        self.name: str = message_class.msgname
        self.crc_extra: int = message_class.crc_extra
        self._struct: struct.Struct = message_class.unpacker
        self.payload_len: int = self._struct.size
        self._wire_names: list[str] = list(message_class.ordered_fieldnames)
        self._wire_arrays: list[int] = list(message_class.array_lengths)  # per wire-ordered field
        # declared field i sits at wire position orders[i]
        self._wire_of_declared: list[int] = list(message_class.orders)
        self._declared_names: list[str] = list(message_class.fieldnames)
        self._has_arrays = any(self._wire_arrays)
        self._slices: list[tuple[str, int, int]] = []  # (name, start in the flat tuple, array length or 0)
        start = 0
        for name, count in zip(self._wire_names, self._wire_arrays):
            self._slices.append((name, start, count))
            start += count or 1
        self._crc_tail = bytes([self.crc_extra])
        self._pack_payload = self._build_payload_packer()
        self._fill = self._build_filler()
        self.layout = self._build_layout()
        self.declared_size = sum(n or 1 for n in self._wire_arrays)

    def _build_layout(self) -> np.ndarray:
        """:func:`pack_frame`'s table: a header row (msgid, CRC extra, payload length), then one
        row per scalar of the payload in wire order (arrays element by element): its index
        among the declared values flattened (time_usec first, arrays expanded in place), its
        ``struct`` type code and its byte offset. From pymavlink's tables, as the packer's."""
        declared_start, start = [0] * len(self._wire_arrays), 0
        wire_at_declared = self._wire_of_declared
        for position in wire_at_declared:
            declared_start[position] = start
            start += self._wire_arrays[position] or 1
        items = [(int(n or 1), code) for n, code in re.findall(r"(\d*)([a-zA-Z])", self._struct.format)]
        rows, offset = [(self.msgid, self.crc_extra, self.payload_len)], 0
        for position, (count, code) in enumerate(items):
            size = struct.calcsize("<" + code)
            for element in range(count):
                rows.append((declared_start[position] + element, _TYPE_CODES[code], offset))
                offset += size
        assert offset == self.payload_len, self.name
        return np.array(rows, dtype=np.int64)

    def _build_payload_packer(self):
        """``payload(*declared) -> bytes``: one ``struct.pack`` call with the declared
        arguments put in wire order and the arrays unpacked in place, compiled once from
        pymavlink's tables (as :func:`collections.namedtuple` compiles its class), since a
        Python loop over the fields cost most of a frame's packing time."""
        declared_at_wire = [0] * len(self._wire_of_declared)
        for declared, position in enumerate(self._wire_of_declared):
            declared_at_wire[position] = declared
        args = ", ".join(f"f{i}" for i in range(len(declared_at_wire)))
        wire_args = ", ".join(("*" if n else "") + f"f{i}" for i, n in zip(declared_at_wire, self._wire_arrays))
        namespace = {"_pack": self._struct.pack}
        exec(f"def payload({args}):\n    return _pack({wire_args})\n", namespace)  # noqa: S102 - our own text
        return namespace["payload"]

    def _build_filler(self):
        """``fill(attributes, values)``: the struct-order ``values`` into an attribute dict,
        by name, arrays as lists (compiled once, as :meth:`_build_payload_packer`)."""
        items = ", ".join(
            f"{name!r}: list(v[{start}:{start + count}])" if count else f"{name!r}: v[{start}]"
            for name, start, count in self._slices
        )
        namespace: dict = {}
        exec(f"def fill(d, v):\n    d.update({{{items}}})\n", namespace)  # noqa: S102 - our own text
        return namespace["fill"]

    # -- packing ----------------------------------------------------------------------------------

    def pack(self, seq: int, sysid: int, compid: int, *declared) -> bytes:
        """The frame of the message whose fields, in declared order, are ``declared``."""
        return self.frame(seq, sysid, compid, self._pack_payload(*declared))

    def frame(self, seq: int, sysid: int, compid: int, payload: bytes) -> bytes:
        body = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 truncation, one byte kept
        msgid = self.msgid
        buf = _HEADER.pack(MARKER_V2, len(body), 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFFFF, msgid >> 16) + body
        return buf + _CRC.pack(crc16(buf[1:] + self._crc_tail))

    # -- unpacking --------------------------------------------------------------------------------

    def unpack_flat(self, frame: bytes | bytearray | memoryview) -> tuple | None:
        """The payload values of a complete, unsigned MAVLink 2 ``frame`` of this type in wire
        order, arrays flattened (``struct`` order); ``None`` if its header or CRC is wrong."""
        if len(frame) < HEADER_LEN + CRC_LEN or frame[0] != MARKER_V2 or frame[2] != 0:  # signed: slow path
            return None
        n = frame[1]
        if len(frame) != HEADER_LEN + n + CRC_LEN or n > self.payload_len:
            return None
        if (frame[7] | frame[8] << 8 | frame[9] << 16) != self.msgid:
            return None
        body = bytes(frame[1:HEADER_LEN + n])
        if crc16(body + self._crc_tail) != (frame[HEADER_LEN + n] | frame[HEADER_LEN + n + 1] << 8):
            return None
        payload = body[HEADER_LEN - 1:]
        if n < self.payload_len:
            payload += bytes(self.payload_len - n)  # MAVLink 2 truncation: the rest is zeros
        return self._struct.unpack(payload)

    def unpack(self, frame: bytes | bytearray | memoryview) -> FastMessage | None:
        """The message in a complete, unsigned MAVLink 2 ``frame`` of this type, fields by name
        (arrays as lists); ``None`` if its header or CRC is wrong."""
        values = self.unpack_flat(frame)
        if values is None:
            return None
        out = FastMessage(self.msgid, self.name, frame[4], frame[5], frame[6])
        self._fill(out.__dict__, values)
        return out


    def fields(self, frame: bytes | bytearray | memoryview) -> dict | None:
        """The message's fields by name in declared order, arrays as lists: what pymavlink's
        ``to_dict()`` gives for a message with no text fields, less ``mavpackettype``;
        ``None`` if the frame's header or CRC is wrong."""
        values = self.unpack_flat(frame)
        if values is None:
            return None
        by_name: dict = {}
        self._fill(by_name, values)
        return {name: by_name[name] for name in self._declared_names}


def _crc_table() -> np.ndarray:
    """MCRF4XX by bytes: the CRC register's update for each byte value (X.25's bitwise
    accumulate, as pymavlink's ``x25crc``, run on 0..255 from a zero register)."""
    table = np.zeros(256, dtype=np.int64)
    for b in range(256):
        t = b
        t = (t ^ (t << 4)) & 0xFF
        table[b] = ((t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return table


_CRC_TABLE = _crc_table()

# pack_frame's type codes: struct's letters (MAVLink's field types; char arrays are not packed here)
_TYPE_CODES = {"f": 0, "d": 1, "Q": 2, "q": 3, "I": 4, "i": 5, "H": 6, "h": 7, "B": 8, "b": 9}


@kernel("int64(uint8[::1], int64, int64, int64)")
def frame_crc(buf, start, end, crc_extra):
    """MCRF4XX of the frame at ``buf[start]`` whose payload ends at ``end``: over the header
    after the marker and the payload, then the CRC extra (what :func:`crc16` computes)."""
    crc = 0xFFFF
    for i in range(start + 1, end):
        crc = (crc >> 8) ^ _CRC_TABLE[(crc ^ np.int64(buf[i])) & 0xFF]
    return (crc >> 8) ^ _CRC_TABLE[(crc ^ crc_extra) & 0xFF]


@kernel("uint8[::1](uint8[::1], int64, int64)")
def padded_payload(buf, at, payload_len):
    """The payload of the frame at ``buf[at]``, ``payload_len`` bytes: the bytes MAVLink 2
    truncation removed are zeros again, so every field reads as the sender wrote it."""
    body_len = np.int64(buf[at + 1])
    payload = np.zeros(payload_len, dtype=np.uint8)
    payload[:body_len] = buf[at + HEADER_LEN:at + HEADER_LEN + body_len]
    return payload


@kernel("int64(float64[::1], int64, int64[:, ::1], uint64, int64, int64, int64, uint8[::1], int64)")
def pack_frame(values, start, layout, time_usec, seq, sysid, compid, out, pos):
    """The MAVLink 2 frame of one message into ``out`` at ``pos``; returns the position after it.

    ``values[start:]`` are the message's fields in declared order, flattened (what
    :meth:`Codec.pack` takes after the ids, arrays expanded), integers as exact floats (so
    below 2^53), except a first field of type uint64 (the hot messages' ``time_usec``), which
    is ``time_usec``, exact; ``layout`` is the codec's :attr:`Codec.layout`. The payload's trailing zeros
    are truncated (one byte kept) and the CRC is MCRF4XX with the message's CRC extra: the
    bytes :meth:`Codec.pack` writes (tests/compiled/test_wire.py). Where ``Codec.pack`` (``struct``)
    raises, this saturates: a finite value beyond float32's range packs as an infinity, an
    integer outside its field's range wraps; the simulator's values stay far inside both
    (its safety limits stop the plant first)."""
    msgid, crc_extra, payload_len = layout[0, 0], layout[0, 1], layout[0, 2]
    body = pos + HEADER_LEN
    for row in range(1, layout.shape[0]):
        v, code, at = values[start + layout[row, 0]], layout[row, 1], body + layout[row, 2]
        if code == 0:  # the value's bytes, little-endian, as an integer of the field's size
            bits, size = np.int64(np.float32(v).view(np.uint32)), 4
        elif code == 1:
            bits, size = np.float64(v).view(np.int64), 8
        elif code == 2 and layout[row, 0] == 0:
            bits, size = np.uint64(time_usec).view(np.int64), 8  # time_usec: its bytes, whatever its size
        elif code == 2 or code == 3:
            bits, size = np.int64(v), 8
        elif code == 4 or code == 5:
            bits, size = np.int64(v), 4
        elif code == 6 or code == 7:
            bits, size = np.int64(v), 2
        else:
            bits, size = np.int64(v), 1
        for i in range(size):
            out[at + i] = (bits >> (8 * i)) & 0xFF
    n = payload_len
    while n > 1 and out[body + n - 1] == 0:  # MAVLink 2 truncation, one byte kept
        n -= 1
    out[pos], out[pos + 1], out[pos + 2], out[pos + 3] = MARKER_V2, n, 0, 0
    out[pos + 4], out[pos + 5], out[pos + 6] = seq & 0xFF, sysid, compid
    out[pos + 7], out[pos + 8], out[pos + 9] = msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16
    end = body + n
    crc = frame_crc(out, pos, end, crc_extra)
    out[end], out[end + 1] = crc & 0xFF, crc >> 8
    return end + CRC_LEN


@kernel("int64(uint8[::1], int64, boolean[::1], int64, int64, int64)")
def lone_frame(buf, n, skip, msgid, crc_extra, payload_len):
    """Where the one frame of ``msgid`` starts in ``buf[:n]``, when ``buf[:n]`` is exactly
    whole unsigned MAVLink 2 frames: that one CRC-valid and no longer than ``payload_len``,
    the others of ids marked in ``skip`` (taken by their length, as
    :class:`~flightctl.mavlink.framing.FrameReader` skips them while in sync). Otherwise -1, and the
    caller parses the bytes the general way: this is the fast path for a simulator's step."""
    i, found = 0, -1
    while i < n:
        if n - i < HEADER_LEN + CRC_LEN or buf[i] != MARKER_V2 or buf[i + 2] != 0:
            return -1
        body_len = np.int64(buf[i + 1])
        end = i + HEADER_LEN + body_len
        if end + CRC_LEN > n:
            return -1
        mid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
        if mid == msgid:
            if found >= 0 or body_len > payload_len:
                return -1
            if frame_crc(buf, i, end, crc_extra) != (np.int64(buf[end]) | (np.int64(buf[end + 1]) << 8)):
                return -1
            found = i
        elif mid >= skip.size or not skip[mid]:
            return -1
        i = end + CRC_LEN
    return found


# HIL_ACTUATOR_CONTROLS' id, CRC extra and payload length (for actuator_controls)
_ACTUATOR_ID, _ACTUATOR_CRC_EXTRA, _ACTUATOR_PAYLOAD = (mavlink.MAVLink_hil_actuator_controls_message.id,
                                                        mavlink.MAVLink_hil_actuator_controls_message.crc_extra,
                                                        mavlink.MAVLink_hil_actuator_controls_message.unpacker.size)


@kernel("int64(uint8[::1], int64, boolean[::1], int64[::1], float64[::1], uint64[::1])")
def actuator_controls(buf, n, skip, offsets, controls, mode_flags):
    """An autopilot's read ``buf[:n]`` when it is one CRC-valid HIL_ACTUATOR_CONTROLS and
    nothing else (:func:`lone_frame`; ``skip`` marks no id): its ``controls[0..3]`` into
    ``controls``, its mode and flags into ``mode_flags``, and 1; otherwise 0, and the caller
    parses the bytes the general way. Fields cut by MAVLink 2 truncation read as zero."""
    at = lone_frame(buf, n, skip, _ACTUATOR_ID, _ACTUATOR_CRC_EXTRA, _ACTUATOR_PAYLOAD)
    if at < 0:
        return 0
    payload = padded_payload(buf, at, _ACTUATOR_PAYLOAD)
    for i in range(4):
        o = offsets[i]
        controls[i] = payload[o:o + 4].view(np.float32)[0]
    mode_flags[0] = payload[offsets[4]]
    mode_flags[1] = payload[offsets[5]:offsets[5] + 8].view(np.uint64)[0]
    return 1


@kernel("int64(float64[::1], int64[:, ::1], int64[:, ::1], int64, uint64, int64, int64, int64, uint8[::1])")
def pack_frames(values, frames, layouts, mask, time_usec, seq, sysid, compid, out):
    """The frames of the messages ``mask`` selects (bit ``k`` for ``frames[k]``: its values'
    start, its layout's first and last row in ``layouts``), one after the other into ``out``
    by :func:`pack_frame`, with sequence numbers from ``seq`` on; returns their length."""
    pos = 0
    for k in range(frames.shape[0]):
        if (mask >> k) & 1:
            pos = pack_frame(values, frames[k, 0], layouts[frames[k, 1]:frames[k, 2]], time_usec, seq, sysid, compid,
                             out, pos)
            seq += 1
    return pos


class FrameBatch:
    """Several message types packed together by one compiled call (:func:`pack_frames`): a
    burst of telemetry, each message's fields set by :meth:`set`, the ones due selected by a
    bit mask. The bytes are :meth:`Codec.pack`'s for each selected message, in the batch's
    order, with consecutive sequence numbers (tests/compiled/test_wire.py)."""

    def __init__(self, codecs: tuple[Codec, ...]) -> None:
        if len(codecs) > 62:
            raise ValueError("a batch selects its messages by the bits of one int64")
        self.codecs = codecs
        rows, starts, frames = 0, 0, []
        for codec in codecs:
            frames.append((starts, rows, rows + codec.layout.shape[0]))
            starts += codec.declared_size
            rows += codec.layout.shape[0]
        self._frames = np.array(frames, dtype=np.int64)
        self._layouts = np.ascontiguousarray(np.concatenate([c.layout for c in codecs]))
        self._values = np.zeros(starts)
        self._out = np.zeros(sum(HEADER_LEN + c.payload_len + CRC_LEN for c in codecs), dtype=np.uint8)
        #: message id -> (its mask bit, the slice of the values array its fields fill)
        self.slots = {c.msgid: (1 << k, slice(int(f[0]), int(f[0]) + c.declared_size))
                      for k, (c, f) in enumerate(zip(codecs, frames))}

    def set(self, msgid: int, declared) -> int:
        """The fields of message ``msgid`` in declared order, arrays flattened and integers as
        exact floats; returns its mask bit."""
        bit, values = self.slots[msgid]
        self._values[values] = declared
        return bit

    def pack(self, mask: int, seq: int, sysid: int, compid: int, time_usec: int = 0) -> bytes:
        """The selected messages' frames, sequence numbers from ``seq`` (one each)."""
        n = pack_frames(self._values, self._frames, self._layouts, mask, time_usec, seq, sysid, compid, self._out)
        return self._out[:n].tobytes()


class FastMessage(SimpleNamespace):
    """A decoded hot message: its fields as attributes and the part of pymavlink's message
    interface the links use (``get_msgId``, ``get_type``, ``get_srcSystem``, ...)."""

    def __init__(self, msgid: int, name: str, seq: int, sysid: int, compid: int) -> None:
        self._msgid, self._name, self._seq, self._sysid, self._compid = msgid, name, seq, sysid, compid

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self._msgid

    def get_type(self) -> str:
        return self._name

    def get_seq(self) -> int:
        return self._seq

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._sysid

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._compid


HIL_SENSOR = Codec(mavlink.MAVLink_hil_sensor_message)
ODOMETRY = Codec(mavlink.MAVLink_odometry_message)
HIL_STATE_QUATERNION = Codec(mavlink.MAVLink_hil_state_quaternion_message)
HIL_ACTUATOR_CONTROLS = Codec(mavlink.MAVLink_hil_actuator_controls_message)
#: The daemon's 50 Hz and 10 Hz telemetry, packed (not decoded) the same way.
ATTITUDE = Codec(mavlink.MAVLink_attitude_message)
ATTITUDE_QUATERNION = Codec(mavlink.MAVLink_attitude_quaternion_message)
LOCAL_POSITION_NED = Codec(mavlink.MAVLink_local_position_ned_message)
GLOBAL_POSITION_INT = Codec(mavlink.MAVLink_global_position_int_message)
SERVO_OUTPUT_RAW = Codec(mavlink.MAVLink_servo_output_raw_message)
TELEMETRY = (ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW)
#: HIL_ACTUATOR_CONTROLS' controls[0..3], mode and flags: their byte offsets in its payload
ACTUATOR_OFFSETS = np.array([int(row[2]) for field in (1, 2, 3, 4, 17, 18) for row in HIL_ACTUATOR_CONTROLS.layout[1:]
                             if row[0] == field], dtype=np.int64)
#: The codecs by message id: what the simulator link decodes without pymavlink's parser.
BY_ID = {c.msgid: c for c in (HIL_SENSOR, ODOMETRY, HIL_STATE_QUATERNION, HIL_ACTUATOR_CONTROLS)}
