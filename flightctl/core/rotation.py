"""Quaternion and rotation helpers in plain Python floats.

The one convention used everywhere inside flightctl and sim_bridge:

* World frame ``W``: x and y horizontal, z **up** (the seeds' frame; ENU when x points east).
* Body frame ``B``: x forward, y left, z up along the collective thrust (FLU, the
  Crazyflie firmware's body frame).
* Attitude ``q = (w, x, y, z)``: Hamilton unit quaternion rotating body vectors into the
  world frame, ``v_W = q * v_B * q^-1``.
* Euler angles: roll ``phi``, pitch ``theta``, yaw ``psi`` in the Z-Y-X (yaw-pitch-roll)
  order, ``R = Rz(psi) Ry(theta) Rx(phi)`` as in seed 000 eq. 3.

MAVLink's NED/FRD appears only in :mod:`flightctl.frames` at the wire edge.

Plain tuples of floats are used instead of numpy: at these sizes (3-vectors, 3x3 matrices)
Python float arithmetic is an order of magnitude faster than numpy's per-call overhead.

These functions are also the source of their compiled forms: :mod:`flightctl.core.kernels`
compiles :func:`quat_multiply`, :func:`quat_to_matrix`, :func:`quat_to_euler`,
:func:`euler_rates` and :func:`wrap_pi` for the numba kernels (the plant's step, the
compiled controller ticks), so each formula is written once. Those must stay within what numba compiles (floats, tuples,
``math``), and this module imports no numba: a caller that needs only the math does not load
the compiler.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

IDENTITY_Q: Quat = (1.0, 0.0, 0.0, 0.0)


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conjugate(q: Quat) -> Quat:
    """Inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def quat_normalize(q: Quat) -> Quat:
    """Scale ``q`` to unit length (raises ``ValueError`` for a zero quaternion)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 0.0:
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_to_matrix(q: Quat) -> Mat3:
    """Rotation matrix ``R`` (body to world) of a unit quaternion, as rows."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)),
        (2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)),
        (2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)),
    )


def matrix_to_quat(r: Mat3) -> Quat:
    """Unit quaternion (w >= 0) of a rotation matrix given as rows (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return quat_normalize(q)


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """Quaternion of Z-Y-X Euler angles (``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q: Quat) -> Vec3:
    """Z-Y-X Euler angles ``(roll, pitch, yaw)`` in radians; pitch is clamped at +-90 deg
    (a NaN stays NaN)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sin_pitch = 2.0 * (w * y - z * x)
    pitch = math.asin(-1.0 if sin_pitch < -1.0 else 1.0 if sin_pitch > 1.0 else sin_pitch)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def euler_rates(roll: float, pitch: float, body_rate_rad_s: Vec3) -> Vec3:
    """Z-Y-X Euler-angle rates from body rates.

    ``phi' = p + (q sin phi + r cos phi) tan theta``, ``theta' = q cos phi - r sin phi``,
    ``psi' = (q sin phi + r cos phi) / cos theta`` (singular at pitch +-90 deg, where the
    cosine is floored to keep the result finite).
    """
    p, q, r = body_rate_rad_s
    sr, cr = math.sin(roll), math.cos(roll)
    cp = math.cos(pitch)
    if -1e-6 < cp < 1e-6:
        cp = 1e-6 if cp >= 0.0 else -1e-6
    tp = math.sin(pitch) / cp
    qs_rc = q * sr + r * cr
    return (p + qs_rc * tp, q * cr - r * sr, qs_rc / cp)


def rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate a body vector into the world frame: ``R(q) v``."""
    (r0, r1, r2) = quat_to_matrix(q)
    return (
        r0[0] * v[0] + r0[1] * v[1] + r0[2] * v[2],
        r1[0] * v[0] + r1[1] * v[1] + r1[2] * v[2],
        r2[0] * v[0] + r2[1] * v[1] + r2[2] * v[2],
    )


def tilt_rad(q: Quat) -> float:
    """Angle between the body z axis and the world z axis."""
    w, x, y, _ = q
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
