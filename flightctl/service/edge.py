"""The MAVLink edge: decoded MAVLink fields <-> internal typed values.

Every NED/FRD quantity crosses into ENU/FLU here, once, through :mod:`flightctl.core.frames`.
Functions take and return plain values so they can be tested without sockets.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from flightctl.core.types import AttitudeTarget, Reference, VehicleState, fast_new
from flightctl.mavlink import wire
from flightctl.core.frames import (
    attitude_enu_from_ned,
    attitude_ned_from_enu,
    body_vector,
    swap_attitude,
    world_vector,
    yaw_enu_from_ned,
)
from flightctl.core.jit import kernel
from flightctl.core.rotation import Quat, Vec3, quat_normalize, quat_to_euler

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
IGNORE_POSITION = 0b111
IGNORE_VELOCITY = 0b111 << 3
IGNORE_ACCELERATION = 0b111 << 6
FORCE_SET = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11
FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8
# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK)
IGNORE_BODY_RATES = 0b111
IGNORE_THRUST = 1 << 6
IGNORE_ATTITUDE = 1 << 7


class SetpointError(ValueError):
    """A setpoint the vehicle refuses; the text goes out as STATUSTEXT."""


@kernel("boolean(" + ", ".join(["float64"] * 13) + ", float64[::1])")
def odometry_state(x, y, z, qw, qx, qy, qz, vx, vy, vz, p, q, r, out):
    """ODOMETRY's LOCAL_NED position, quaternion, body-FRD velocity and rates in; position,
    velocity, attitude (ENU/FLU) and body rates (FLU) out, as ``out[1:14]``
    (:func:`vehicle_state` reads them). Compiled for the daemon's every sensor step
    (:func:`sim_step_state`); :func:`state_from_odometry` is the same function for callers
    with a message in hand. The quaternion is normalised, the velocity turned into the world
    (``R(q) v``), and the frames changed as :mod:`flightctl.core.frames` changes them (the
    attitude by a fixed signed permutation of its components,
    :func:`~flightctl.core.frames.swap_attitude`). False, writing nothing, for a zero or NaN
    quaternion (whose norm is not > 0); an infinite component gives a NaN attitude."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not n > 0.0:
        return False
    w, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    xx, yy, zz, xy, xz, yz = qx * qx, qy * qy, qz * qz, qx * qy, qx * qz, qy * qz
    wx, wy, wz = w * qx, w * qy, w * qz
    v_n = (1.0 - 2.0 * (yy + zz)) * vx + 2.0 * (xy - wz) * vy + 2.0 * (xz + wy) * vz
    v_e = 2.0 * (xy + wz) * vx + (1.0 - 2.0 * (xx + zz)) * vy + 2.0 * (yz - wx) * vz
    v_d = 2.0 * (xz - wy) * vx + 2.0 * (yz + wx) * vy + (1.0 - 2.0 * (xx + yy)) * vz
    ew, ex, ey, ez = swap_attitude(w, qx, qy, qz)
    out[1], out[2], out[3], out[4], out[5], out[6] = y, x, -z, v_e, v_n, -v_d
    out[7], out[8], out[9], out[10], out[11], out[12], out[13] = ew, ex, ey, ez, p, -q, -r
    return True


def state_from_odometry(x: float, y: float, z: float, q, v_frd: Vec3, rates_frd: Vec3,
                        out: np.ndarray | None = None) -> VehicleState:
    """VehicleState (ENU/FLU) from ODOMETRY in LOCAL_NED with body-FRD velocity and rates:
    :func:`odometry_state` (into ``out``, 14 floats, if given). Raises ValueError for a zero
    or non-finite quaternion, taking nothing of it."""
    out = np.zeros(14) if out is None else out
    (vx, vy, vz), (p, q_, r) = v_frd, rates_frd
    if not odometry_state(x, y, z, q[0], q[1], q[2], q[3], vx, vy, vz, p, q_, r, out):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return vehicle_state(out)


# ODOMETRY's fields the state needs, by their index among its declared values (time_usec, then
# x y z, q[4], vx vy vz, rollspeed pitchspeed yawspeed), and their byte offsets in its payload
_ODOMETRY_STATE_FIELDS = (3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)
_ODOMETRY_ID, _ODOMETRY_CRC_EXTRA = wire.ODOMETRY.msgid, wire.ODOMETRY.crc_extra
_ODOMETRY_PAYLOAD = wire.ODOMETRY.payload_len
_lone_frame = wire.lone_frame
_padded_payload = wire.padded_payload
_pack_frame = wire.pack_frame
ODOMETRY_OFFSETS = np.array([int(row[2]) for field in (0, *_ODOMETRY_STATE_FIELDS)
                             for row in wire.ODOMETRY.layout[1:] if row[0] == field], dtype=np.int64)


#: HIL_ACTUATOR_CONTROLS' layout (flightctl.mavlink.wire.Codec.layout), for actuator_frame
ACTUATOR_LAYOUT = wire.HIL_ACTUATOR_CONTROLS.layout
#: The size of the buffer actuator_frame writes into: an untruncated frame
ACTUATOR_FRAME_BYTES = wire.HEADER_LEN + wire.HIL_ACTUATOR_CONTROLS.payload_len + wire.CRC_LEN


def actuator_values() -> np.ndarray:
    """The value array :func:`actuator_frame` fills (HIL_ACTUATOR_CONTROLS' declared fields)."""
    return np.zeros(wire.HIL_ACTUATOR_CONTROLS.declared_size)


@kernel("int64(float64, float64, float64, float64, boolean, boolean, uint64, int64, int64, int64, float64[::1],"
        " int64[:, ::1], uint8[::1])")
def actuator_frame(c1, c2, c3, c4, armed, lockstep, time_usec, seq, sysid, compid, values, layout, out):
    """HIL_ACTUATOR_CONTROLS into ``out`` (its length returned): ``controls[0..3]`` the motor
    commands ``c1..c4`` (normalised speed) while armed, all zero while not; mode
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, with SAFETY_ARMED while armed; flags bit 0 lockstep;
    ``time_usec`` the simulator's step being answered. ``values`` (:func:`actuator_values`)
    is the scratch the frame is packed from by :func:`flightctl.mavlink.wire.pack_frame` with
    ``layout`` (:data:`ACTUATOR_LAYOUT`) into ``out`` (at least :data:`ACTUATOR_FRAME_BYTES`):
    the frame ``Codec.pack`` writes for the same fields (tests/unit/test_edge.py)."""
    if armed:
        values[1], values[2], values[3], values[4] = c1, c2, c3, c4
    else:
        values[1] = values[2] = values[3] = values[4] = 0.0
    values[17] = 129 if armed else 1
    values[18] = 1 if lockstep else 0
    return _pack_frame(values, 0, layout, time_usec, seq, sysid, compid, out, 0)


def vehicle_state(out: np.ndarray) -> VehicleState:
    """The VehicleState :func:`odometry_state` wrote into ``out``."""
    s = out.tolist()
    return fast_new(VehicleState, ((s[1], s[2], s[3]), (s[4], s[5], s[6]), (s[7], s[8], s[9], s[10]),
                                   (s[11], s[12], s[13])))


#: The simulator's messages the daemon does not read (HIL_SENSOR, HIL_STATE_QUATERNION):
#: skipped undecoded (decoding costs ~10 us), as a table by message id for sim_step_state.
SIM_IGNORED_IDS = frozenset({wire.HIL_SENSOR.msgid, wire.HIL_STATE_QUATERNION.msgid})
SIM_SKIP_TABLE = np.array([i in SIM_IGNORED_IDS for i in range(max(SIM_IGNORED_IDS) + 1)], dtype=np.bool_)


@kernel("int64(uint8[::1], int64, boolean[::1], int64[::1], float64[::1], uint64[::1])")
def sim_step_state(buf, n, skip, offsets, out, time_usec):
    """A simulator step's bytes ``buf[:n]`` straight to the vehicle state: when they are one
    CRC-valid ODOMETRY among frames the daemon skips (:func:`flightctl.mavlink.wire.lone_frame`),
    its time into ``time_usec[0]`` (us), :func:`odometry_state` into ``out``, and 1; 0 when
    the bytes need the general parser; -1 for a zero or NaN quaternion."""
    at = _lone_frame(buf, n, skip, _ODOMETRY_ID, _ODOMETRY_CRC_EXTRA, _ODOMETRY_PAYLOAD)
    if at < 0:
        return 0
    payload = _padded_payload(buf, at, _ODOMETRY_PAYLOAD)
    raw = np.zeros(13)
    for i in range(13):
        o = offsets[i + 1]
        raw[i] = payload[o:o + 4].view(np.float32)[0]
    o = offsets[0]
    time_usec[0] = payload[o:o + 8].view(np.uint64)[0]
    ok = odometry_state(raw[0], raw[1], raw[2], raw[3], raw[4], raw[5], raw[6], raw[7], raw[8], raw[9], raw[10],
                        raw[11], raw[12], out)
    return 1 if ok else -1


def _axes(values: Vec3, mask: int, shift: int, name: str) -> tuple[float | None, float | None, float | None]:
    """One of position / velocity / acceleration, per axis: each value, or None where its
    type_mask bit (``shift`` + 0, 1, 2 for x, y, z) says ignore. x and y come in pairs, as
    PX4's position controller requires (its ``_inputValid``)."""
    ignored = [bool(mask >> (shift + i) & 1) for i in range(3)]
    if ignored[0] != ignored[1]:
        raise SetpointError(f"setpoint refused: {name} x and y must be set (or ignored) together")
    return tuple(None if ignored[i] else float(values[i]) for i in range(3))  # type: ignore[return-value]


def _world(ned: tuple[float | None, float | None, float | None]) -> Vec3:
    """:func:`world_vector` of a per-axis NED triple, an unset axis 0.0 (in ENU, so +0.0)."""
    n, e, d = ned
    return (0.0 if e is None else e, 0.0 if n is None else n, 0.0 if d is None else -d)


class PositionSetpoint(NamedTuple):
    """A SET_POSITION_TARGET_LOCAL_NED decoded: the :class:`Reference` and what it leaves
    to the vehicle. An axis with a velocity but no position, or only an acceleration, has
    no position to hold (``free_position``); one with only an acceleration has no velocity
    either (``free_velocity``). The commander puts the vehicle's own value on such an axis
    at every tick, so that no controller pulls it anywhere (PX4 leaves them NaN)."""

    reference: Reference
    yaw_set: bool  # False: the yaw is the vehicle's at arrival (turning at the yaw rate, if set)
    free_position: tuple[bool, bool, bool] | None = None  # world (ENU) axes; None: none
    free_velocity: tuple[bool, bool, bool] | None = None


def position_setpoint_from_message(
    frame: int,
    type_mask: int,
    position: Vec3,
    velocity: Vec3,
    acceleration: Vec3,
    yaw: float,
    yaw_rate: float,
    vehicle_yaw_enu_rad: float,
    limits: tuple[float, float, float],
) -> PositionSetpoint:
    """A :class:`PositionSetpoint` from SET_POSITION_TARGET_LOCAL_NED fields (PX4 semantics).

    An ignored field is "not set", axis by axis: x and y together, z on its own (a common
    one: horizontal velocity at a held altitude). Every axis needs a position, a velocity or
    an acceleration. On an axis with a position, an unset velocity is zero (hold there); an
    unset acceleration is zero feed-forward. BODY_NED rotates velocity and acceleration by
    the vehicle's heading (position is in the local frame, as MAVLink defines it). Raises
    :class:`SetpointError` for an unsupported frame, an axis with nothing to fly, x without
    y, FORCE_SET, non-finite or absurd values.
    """
    if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        raise SetpointError(f"setpoint refused: frame {frame} unsupported (use LOCAL_NED 1 or BODY_NED 8)")
    if type_mask & FORCE_SET:
        raise SetpointError("setpoint refused: force setpoints (FORCE_SET) unsupported")
    p = _axes(position, type_mask, 0, "position")
    v = _axes(velocity, type_mask, 3, "velocity")
    a = _axes(acceleration, type_mask, 6, "acceleration")
    unset = [p[i] is None and v[i] is None and a[i] is None for i in range(3)]
    if all(unset):
        raise SetpointError("setpoint refused: position, velocity and acceleration all ignored")
    if any(unset):
        axes = "z" if unset[2] else "x and y"
        raise SetpointError(f"setpoint refused: {axes} without a position, velocity or acceleration")
    max_p, max_v, max_a = limits
    for name, vec, limit in (("position", p, max_p), ("velocity", v, max_v), ("acceleration", a, max_a)):
        given = [c for c in vec if c is not None]
        if not all(math.isfinite(c) for c in given):
            raise SetpointError(f"setpoint refused: non-finite {name}")
        if math.sqrt(sum(c * c for c in given)) > limit:
            raise SetpointError(f"setpoint refused: {name} magnitude beyond {limit:g}")
    yaw_set = not type_mask & IGNORE_YAW
    rate_set = not type_mask & IGNORE_YAW_RATE
    if yaw_set and not math.isfinite(yaw):
        raise SetpointError("setpoint refused: non-finite yaw")
    if rate_set and not math.isfinite(yaw_rate):
        raise SetpointError("setpoint refused: non-finite yaw rate")
    if frame == FRAME_BODY_NED:
        # BODY_NED: velocity and acceleration relative to the vehicle's heading (PX4 rotates
        # them by yaw); x and y are set together, so the pair turns whole
        yaw_ned = math.pi / 2 - vehicle_yaw_enu_rad
        c, s = math.cos(yaw_ned), math.sin(yaw_ned)
        v = (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]) if v[0] is not None else v
        a = (c * a[0] - s * a[1], s * a[0] + c * a[1], a[2]) if a[0] is not None else a
    # NED -> ENU swaps x and y, which are set together: the flags need no swap
    free_p = tuple(c is None for c in p)
    free_v = tuple(v[i] is None and p[i] is None for i in range(3))
    velocity_only = all(free_p) and not any(free_v)  # no position to hold anywhere: none is given
    reference = Reference(
        None if velocity_only else _world(p),
        _world(v),  # unset on an axis with a position: hold there; on a free one, the commander's
        _world(a),
        yaw_rad=yaw_enu_from_ned(yaw) if yaw_set else vehicle_yaw_enu_rad,
        yaw_rate_rad_s=-yaw_rate if rate_set else 0.0,
    )
    free_p = None if velocity_only or not any(free_p) else free_p
    return PositionSetpoint(reference, yaw_set, free_p, free_v if any(free_v) else None)


def attitude_target_from_message(
    type_mask: int,
    q: tuple[float, ...],
    body_rates_frd: Vec3,
    thrust: float,
    current_attitude_q: Quat,
    max_collective_thrust_n: float,
) -> AttitudeTarget:
    """An :class:`AttitudeTarget` from SET_ATTITUDE_TARGET (quaternion and thrust, or rates).

    ``thrust`` is PX4's normalised collective thrust in [0, 1].
    """
    if type_mask & IGNORE_THRUST:
        raise SetpointError("attitude setpoint refused: thrust is required")
    if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
        raise SetpointError(f"attitude setpoint refused: thrust must be in [0, 1] (got {thrust})")
    rates = None
    if not type_mask & IGNORE_BODY_RATES:
        if not all(math.isfinite(c) for c in body_rates_frd):
            raise SetpointError("attitude setpoint refused: non-finite body rates")
        if max(abs(c) for c in body_rates_frd) > 20.0:
            raise SetpointError("attitude setpoint refused: body rate beyond 20 rad/s")
        rates = body_vector(body_rates_frd)
    if type_mask & IGNORE_ATTITUDE:
        if rates is None:
            raise SetpointError("attitude setpoint refused: attitude and rates both ignored")
        attitude = current_attitude_q  # pure rate control: no attitude error
    else:
        if not all(math.isfinite(c) for c in q):
            raise SetpointError("attitude setpoint refused: non-finite quaternion")
        norm = math.sqrt(sum(c * c for c in q))
        if not 0.9 < norm < 1.1:
            raise SetpointError(f"attitude setpoint refused: quaternion norm {norm:.3f} is not 1")
        attitude = attitude_enu_from_ned(quat_normalize((q[0], q[1], q[2], q[3])))
    return AttitudeTarget(attitude, thrust * max_collective_thrust_n, rates or (0.0, 0.0, 0.0))


def local_position_ned(state: VehicleState) -> tuple[Vec3, Vec3]:
    """Position and velocity in LOCAL_NED."""
    return world_vector(state.position_m), world_vector(state.velocity_m_s)


def attitude_ned(state: VehicleState) -> tuple[Quat, Vec3, Vec3]:
    """NED/FRD quaternion, Euler angles (roll, pitch, yaw) and FRD body rates."""
    q = attitude_ned_from_enu(state.attitude_q)
    return q, quat_to_euler(q), body_vector(state.body_rate_rad_s)
