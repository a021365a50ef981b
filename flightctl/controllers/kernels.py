"""Compiled pieces the controllers' numba kernels share (flightctl.core.jit): a kernel can call
only compiled functions, so these are flightctl.controllers.base's and flightctl.core.rotation's
helpers in compiled form, operation for operation (tests/test_core_speed.py holds them to
those, to the bit)."""

from __future__ import annotations

import math
from math import asin, atan2, cos, sin

from flightctl.core.jit import kernel

_PI = math.pi
_TWO_PI = 2.0 * math.pi  # as in wrap_pi


@kernel("float64(float64)")
def wrap_pi(angle_rad):
    """``angle_rad`` wrapped to [-pi, pi): flightctl.core.rotation.wrap_pi, compiled for the controllers' kernels."""
    return (angle_rad + _PI) % _TWO_PI - _PI


@kernel("UniTuple(float64, 3)(float64, float64, float64, float64, float64)")
def euler_rates(roll, pitch, p, q, r):
    """Body rates to Z-Y-X Euler angle rates, cos pitch floored at the singularity
    (flightctl.controllers.base.euler_rates, compiled for the controllers' kernels)."""
    sr, cr = sin(roll), cos(roll)
    cp = cos(pitch)
    if -1e-6 < cp < 1e-6:
        cp = 1e-6 if cp >= 0.0 else -1e-6
    tp = sin(pitch) / cp
    qs_rc = q * sr + r * cr
    return p + qs_rc * tp, q * cr - r * sr, qs_rc / cp


@kernel("UniTuple(float64, 3)(float64, float64, float64, float64)")
def euler_angles(qw, qx, qy, qz):
    """Z-Y-X Euler angles (roll, pitch, yaw) of a unit quaternion: the angles of
    flightctl.controllers.base.euler_angles_and_rates, compiled."""
    roll = atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    sin_pitch = 2.0 * (qw * qy - qz * qx)
    pitch = asin(-1.0 if sin_pitch < -1.0 else 1.0 if sin_pitch > 1.0 else sin_pitch)
    yaw = atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw
