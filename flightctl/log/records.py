"""Turning what the daemon hands the logger into channel messages. Pure: no I/O, no threads.

The daemon's hot path only appends one tuple per event to the logger's queue (a control
tick, a MAVLink datagram, a STATUSTEXT); everything here runs in the logger's thread.
"""

from __future__ import annotations

import base64
import json
import math
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink

try:  # the writer's JSON: a tenth of json.dumps's time per record (see encode)
    import orjson
except ImportError:  # pragma: no cover - a dependency; json is the fallback
    orjson = None

from flightctl.log.schemas import BODY_FRAME, WORLD_FRAME, log_level
from flightctl.core.types import AttitudeTarget, Reference, VehicleState, Wrench
from flightctl.mavlink import wire
from flightctl.mavlink.framing import next_marker

from flightctl.mavlink.framing import MARKER_V1 as _MARKER_V1, MARKER_V2 as _MARKER_V2  # noqa: E402


class Tick(NamedTuple):
    """One attitude-loop tick as the daemon saw it."""

    t_ns: int
    state: VehicleState
    target: Reference | AttitudeTarget | None
    wrench: Wrench | None
    rotor_speed_rad_s: tuple[float, ...]
    normalized: tuple[float, ...]
    saturated: bool
    armed: bool
    mode: str
    custom_mode: int
    landed: bool
    compute_s: float
    lateness_s: float
    misses: int


_TARGET_KINDS = (type(None), Reference, AttitudeTarget)


def flat_tick(tick: Tick) -> tuple:
    """``tick`` as plain nested tuples, numbers and strings: what the daemon pickles for the
    writer process. Pickling the NamedTuples themselves costs a Python-level
    ``__getnewargs__`` call per tuple: a 10-tick batch (40 items) took 74 us to pickle with
    them and 36 us flat, here. (:mod:`marshal` would take 26 us, but it writes a numpy
    scalar, which a controller may hand back, as its raw bytes without a word.)"""
    return flat_tick_of(*tick)


def flat_tick_of(t_ns: int, state: VehicleState, target, wrench, *rest) -> tuple:
    """:func:`flat_tick` of the :class:`Tick` these fields would make, without making it
    (the daemon's every logged tick)."""
    return (
        t_ns, tuple(state), _TARGET_KINDS.index(type(target)), None if target is None else tuple(target),
        None if wrench is None else tuple(wrench), *rest,
    )


def tick_from_flat(flat: tuple) -> Tick:
    """The :class:`Tick` :func:`flat_tick` flattened (equal to it)."""
    t_ns, state, kind, target, wrench, *rest = flat
    return Tick(
        t_ns, VehicleState(*state), None if target is None else _TARGET_KINDS[kind](*target),
        None if wrench is None else Wrench(*wrench), *rest,
    )


def stamp(t_ns: int) -> dict[str, int]:
    t_ns = max(int(t_ns), 0)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _xyz(v) -> dict[str, float]:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _xyzw(q) -> dict[str, float]:
    return {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}  # ours is (w, x, y, z)


def _pose(ts: dict, position, q) -> dict:
    return {"timestamp": ts, "frame_id": WORLD_FRAME, "pose": {"position": _xyz(position), "orientation": _xyzw(q)}}


def tick_messages(tick: Tick, with_pose: bool) -> list[tuple[str, dict]]:
    """The per-tick channels; ``with_pose`` adds the Foxglove pose and transform (decimated
    by the caller: Foxglove's 3-D view needs tens of Hz, not the loop's 500)."""
    ts = stamp(tick.t_ns)
    s = tick.state
    out: list[tuple[str, dict]] = [
        ("/vehicle/state", {
            "timestamp": ts,
            "position_m": list(s.position_m),
            "velocity_m_s": list(s.velocity_m_s),
            "attitude_q": list(s.attitude_q),
            "body_rate_rad_s": list(s.body_rate_rad_s),
        }),
    ]
    target = tick.target
    if isinstance(target, Reference):
        setpoint = {
            "timestamp": ts, "kind": "position",
            "position_m": None if target.position_m is None else list(target.position_m),
            "velocity_m_s": None if target.velocity_m_s is None else list(target.velocity_m_s),
            "acceleration_m_s2": list(target.acceleration_m_s2),
            "yaw_rad": target.yaw_rad, "attitude_q": None, "thrust_n": None,
        }
    elif isinstance(target, AttitudeTarget):
        setpoint = {
            "timestamp": ts, "kind": "attitude", "position_m": None, "velocity_m_s": None,
            "acceleration_m_s2": None, "yaw_rad": None,
            "attitude_q": list(target.attitude_q), "thrust_n": target.thrust_n,
        }
    else:
        setpoint = {
            "timestamp": ts, "kind": "off", "position_m": None, "velocity_m_s": None,
            "acceleration_m_s2": None, "yaw_rad": None, "attitude_q": None, "thrust_n": None,
        }
    out.append(("/setpoint", setpoint))
    if tick.wrench is not None:
        out.append(("/control", {"timestamp": ts, "thrust_n": tick.wrench.thrust_n,
                                 "torque_n_m": list(tick.wrench.torque_n_m)}))
    out.append(("/motors", {
        "timestamp": ts, "rotor_speed_rad_s": list(tick.rotor_speed_rad_s), "normalized": list(tick.normalized),
        "saturated": bool(tick.saturated), "armed": bool(tick.armed),
    }))
    if with_pose:
        out.append(("/vehicle/pose", _pose(ts, s.position_m, s.attitude_q)))
        out.append(("/tf", {
            "timestamp": ts, "parent_frame_id": WORLD_FRAME, "child_frame_id": BODY_FRAME,
            "translation": _xyz(s.position_m), "rotation": _xyzw(s.attitude_q),
        }))
        if isinstance(target, Reference) and target.position_m is not None:
            q = _yaw_quaternion(target.yaw_rad)
            out.append(("/setpoint/pose", _pose(ts, target.position_m, q)))
        elif isinstance(target, AttitudeTarget):
            out.append(("/setpoint/pose", _pose(ts, s.position_m, target.attitude_q)))
    return out


def _yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def mode_message(tick: Tick) -> dict:
    return {"timestamp": stamp(tick.t_ns), "armed": tick.armed, "mode": tick.mode,
            "custom_mode": tick.custom_mode, "landed": tick.landed}


def log_message(t_ns: int, severity: int, text: str, name: str) -> dict:
    return {"timestamp": stamp(t_ns), "level": log_level(severity), "message": text, "name": name,
            "file": "", "line": 0}


class TimingWindow:
    """Per-tick compute time and lateness, summarised once a second of log time."""

    def __init__(self, loop: str, window_s: float = 1.0) -> None:
        self.loop = loop
        self.window_ns = int(window_s * 1e9)
        self._start_ns: int | None = None
        self._last_ns: int | None = None
        self._periods: list[float] = []
        self._late: list[float] = []
        self._compute: list[float] = []
        self._misses = 0

    def add(self, tick: Tick) -> dict | None:
        """Record ``tick``; return a /timing message when it closes a window."""
        out = None
        if self._start_ns is None:
            self._start_ns = tick.t_ns
        elif tick.t_ns - self._start_ns >= self.window_ns:
            out = self.summary(tick.t_ns)
            self._start_ns = tick.t_ns
        if self._last_ns is not None:
            self._periods.append((tick.t_ns - self._last_ns) * 1e-9)
        self._last_ns = tick.t_ns
        self._late.append(tick.lateness_s)
        self._compute.append(tick.compute_s)
        self._misses = tick.misses
        return out

    def summary(self, t_ns: int) -> dict | None:
        if not self._compute:
            return None
        late, comp = sorted(self._late), sorted(self._compute)

        def pct(values: list[float], q: float) -> float:
            return values[min(len(values) - 1, int(q * (len(values) - 1) + 0.5))] * 1e6

        msg = {
            "timestamp": stamp(t_ns), "loop": self.loop, "ticks": len(comp),
            "period_mean_us": (sum(self._periods) / len(self._periods) * 1e6) if self._periods else 0.0,
            "lateness_p50_us": pct(late, 0.5), "lateness_p99_us": pct(late, 0.99), "lateness_max_us": late[-1] * 1e6,
            "compute_p50_us": pct(comp, 0.5), "compute_p99_us": pct(comp, 0.99), "misses_total": self._misses,
        }
        self._periods, self._late, self._compute = [], [], []
        return msg


class FrameSplitter:
    """Cuts a MAVLink byte stream (one direction of one link) into frames by their length
    fields. TCP reads end anywhere, so a partial frame waits for the next read; bytes that
    do not start a frame are skipped to the next start marker. CRCs are checked later, by
    the decoder, for the links whose fields are logged."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        frames: list[bytes] = []
        i, n = 0, len(buf)
        while i < n:
            marker = buf[i]
            if marker == _MARKER_V2:
                if i + 3 > n:
                    break
                length = 12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0)
            elif marker == _MARKER_V1:
                if i + 2 > n:
                    break
                length = 8 + buf[i + 1]
            else:
                nxt = next_marker(buf, i + 1)
                frames.append(bytes(buf[i:nxt]))  # garbage, logged as BAD_DATA
                i = nxt
                continue
            if i + length > n:
                break
            frames.append(bytes(buf[i:i + length]))
            i += length
        del buf[:i]
        return frames


def split_datagram(data: bytes) -> tuple[list[bytes], bytes]:
    """One UDP datagram's whole frames, and the bytes of a frame it cut short (b"" if none).

    A datagram stands alone: unlike a TCP stream, its tail never continues in the next one,
    so a malformed datagram must not swallow the frames that follow it."""
    splitter = FrameSplitter()
    frames = splitter.feed(data)
    return frames, bytes(splitter._buf)


def frame_header(frame: bytes) -> tuple[int, int, int]:
    """``(msgid, sysid, compid)`` from a frame's header; msgid -1 if it is not a frame."""
    if len(frame) >= 12 and frame[0] == _MARKER_V2:
        return frame[7] | frame[8] << 8 | frame[9] << 16, frame[5], frame[6]
    if len(frame) >= 8 and frame[0] == _MARKER_V1:
        return frame[5], frame[3], frame[4]
    return -1, 0, 0


def message_name(msgid: int) -> str:
    cls = mavlink.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else ("BAD_DATA" if msgid < 0 else f"UNKNOWN_{msgid}")


#: The daemon's 50 Hz telemetry: decoded by flightctl.mavlink.wire's codecs (one struct call, CRC
#: checked, the same dict as pymavlink's: tests/compiled/test_wire.py) rather than pymavlink's parser,
#: which took a tenth of the writer's time for these frames alone.
_FIELD_CODECS = {codec.msgid: codec for codec in wire.TELEMETRY}


def decoded_fields(decoder, frame: bytes) -> dict | None:
    """The frame's fields by pymavlink (CRC-checked), or None if it does not decode."""
    if len(frame) > 12 and frame[0] == _MARKER_V2 and frame[2] == 0:
        codec = _FIELD_CODECS.get(frame[7] | frame[8] << 8 | frame[9] << 16)
        if codec is not None:
            fields = codec.fields(frame)
            if fields is not None:
                return fields
    try:
        msgs = decoder.parse_buffer(frame) or []
    except Exception:  # noqa: BLE001 - the log records bad bytes, it never fails on them
        return None
    for msg in msgs:
        if msg.get_type() != "BAD_DATA":
            fields = msg.to_dict()
            fields.pop("mavpackettype", None)
            return {k: (v.hex() if isinstance(v, (bytes, bytearray)) else v) for k, v in fields.items()}
    return None


def mavlink_message(t_ns: int, direction: str, peer: str, frame: bytes, fields: dict | None,
                    truncated: bool = False) -> dict:
    """One frame as logged; a ``truncated`` one (a datagram's cut-short tail) is BAD_DATA."""
    msgid, sysid, compid = (-1, 0, 0) if truncated else frame_header(frame)
    name = message_name(msgid)  # an id this dialect does not know is logged as UNKNOWN_<id>
    return {
        "timestamp": stamp(t_ns), "direction": direction, "peer": peer, "msgid": msgid, "name": name,
        "sysid": sysid, "compid": compid, "raw_b64": base64.b64encode(frame).decode("ascii"), "fields": fields,
    }


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def encode(message: dict) -> bytes:
    """Strict JSON (Foxglove parses with JSON.parse, which has no NaN): a non-finite number
    is written as null.

    orjson writes exactly that (compact, NaN and infinities as null) in 4.6 us where
    ``json.dumps`` took 47 for a tick's state record here, and the writer process writes
    about 4000 records per second of lockstep flight, so JSON was a quarter of its time;
    ``json`` stays the fallback (and handles what orjson refuses, such as integers beyond 64 bits)."""
    if orjson is not None:
        try:
            return orjson.dumps(message)
        except TypeError:  # orjson.JSONEncodeError is one
            pass
    try:
        return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
    except ValueError:
        return json.dumps(_finite(message), allow_nan=False, separators=(",", ":")).encode()
