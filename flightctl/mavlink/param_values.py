"""Parameter values on the wire: the float that PARAM_VALUE and PARAM_SET carry.

A REAL32 parameter travels as itself. An INT32 one travels bytewise in the float's four
bytes (PX4's MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE; MAVProxy decodes it that way for
autopilot PX4, as MAVSDK does), so every 32-bit integer arrives exactly, which a float's
24-bit mantissa could not carry by value.
"""

from __future__ import annotations

import struct

MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32 = 6, 9
#: The table's type names and their MAV_PARAM_TYPE codes.
TYPE_CODES = {"INT32": MAV_PARAM_TYPE_INT32, "REAL32": MAV_PARAM_TYPE_REAL32}
TYPE_NAMES = {code: name for name, code in TYPE_CODES.items()}
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


def _type_name(param_type) -> str:
    param_type = getattr(param_type, "type", param_type)
    return TYPE_NAMES.get(param_type, param_type) if isinstance(param_type, int) else param_type


def encode_value(param_type, value: float | int) -> float:
    """The PARAM_VALUE/PARAM_SET float of ``value``: REAL32 as is, INT32 bytewise.

    ``param_type`` is ``"INT32"`` or ``"REAL32"``, a MAV_PARAM_TYPE code, or a parameter
    table row (anything whose ``type`` is one of those)."""
    if _type_name(param_type) == "INT32":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(param_type: int, raw: float) -> float | int:
    """A PARAM_VALUE's or PARAM_SET's value as its ``param_type`` (MAV_PARAM_TYPE) says:
    INT32 bytewise, anything else as the float it is."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", raw))[0]
    return raw
