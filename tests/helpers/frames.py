"""MAVLink frames as an autopilot sends them to sim_bridge (HIL_ACTUATOR_CONTROLS armed, a
frame of an unknown message id, a CRC-broken frame, garbage), for the stream-parser tests
and the simulator-process tests alike."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402


def mav_encoder(sysid=1, compid=1):
    """A pymavlink encoder for frames from ``sysid``/``compid`` (MAVLink 2)."""
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def actuator_frame(mav, controls=(0.5,) * 4) -> bytes:
    """HIL_ACTUATOR_CONTROLS as PX4 sends it armed: mode 1 | 128, flags 1 (lockstep)."""
    frame = mav.hil_actuator_controls_encode(0, list(controls) + [0.0] * (16 - len(controls)), 129, 1).pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


def unknown_id_frame(mav, msg_id=0x7FFF01):
    """A well-formed MAVLink 2 frame of a message id no dialect defines."""
    assert msg_id not in mavlink.mavlink_map
    frame = bytearray(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav))
    frame[7:10] = bytes((msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16))
    return bytes(frame)


def crc_broken(frame: bytes) -> bytes:
    """The frame with its last CRC byte flipped."""
    return frame[:-1] + bytes([frame[-1] ^ 0x5A])


# Garbage with stray start markers whose length bytes claim frames longer than what follows:
# pymavlink's own stream parser would swallow the next real frame.
GARBAGE = b"\x00\x01noise\xfd\xf0\x00\x00junk\xfe\xc8abc\xff"
