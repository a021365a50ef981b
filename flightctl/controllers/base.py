"""The controller interface and the math the controllers share.

Every controller is a plain object with ``update(t_s, state, reference) -> Wrench`` and
``reset()``, called at the attitude-loop rate. A cascaded controller runs its outer
(position) loop on an integer divider of that rate, Crazyflie style, keyed to ``t_s`` so a
run is deterministic; it may offer ``new_setpoint()``, which the MAVLink service calls when
an offboard setpoint arrives, to run that loop at the next tick. Nothing here does I/O.

:func:`desired_axes`, :func:`jerk_body_rates` and :func:`euler_angles_of_axes` are also the
source of their compiled forms (:mod:`flightctl.controllers.kernels`, for the LQR's compiled
tick), so they must stay within what numba compiles: floats, tuples, ``math``.
"""

from __future__ import annotations

import math

import numpy as np
from typing import Protocol

from flightctl.core.kernels import euler_angles_and_rates  # noqa: F401  (compiled: see its docstring)
from flightctl.core.types import AttitudeTarget, Reference, VehicleState, Wrench
from flightctl.core.rotation import Quat, Vec3, matrix_to_quat


class Controller(Protocol):
    """What the runner, the daemon and other simulators call."""

    name: str

    def update(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench: ...

    def reset(self) -> None: ...


class AttitudeController(Protocol):
    """An inner loop: attitude target to wrench (used directly for attitude setpoints)."""

    def update(self, t_s: float, state: VehicleState, target: AttitudeTarget) -> Wrench: ...

    def reset(self) -> None: ...


class RateDivider:
    """Fires every ``1/rate_hz`` seconds of controller time (with a half-tick tolerance)."""

    def __init__(self, rate_hz: float, tick_hz: float) -> None:
        if not (rate_hz > 0 and tick_hz > 0):
            raise ValueError(f"loop rates must be positive (got {rate_hz} Hz in {tick_hz} Hz)")
        ratio = tick_hz / rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"loop rate {rate_hz} Hz must divide the tick rate {tick_hz} Hz")
        self.period_s = 1.0 / rate_hz
        self._tolerance_s = 0.5 / tick_hz
        self._next_s = -math.inf
        self.fired = 0  # times it fired: an owner tells the ticks the slower loop ran on by it

    def due(self, t_s: float) -> bool:
        if t_s + self._tolerance_s >= self._next_s:
            self.fired += 1
            # Schedule on the grid so rounding never accumulates.
            if self._next_s == -math.inf:
                self._next_s = t_s + self.period_s
            else:
                self._next_s += self.period_s
                if self._next_s <= t_s:  # a jump in time (reset, pause): resynchronise
                    self._next_s = t_s + self.period_s
            return True
        return False

    def reset(self) -> None:
        self._next_s = -math.inf


def attitude_error(q: Quat, q_target: Quat) -> Vec3:
    """Small-rotation vector (rad, body frame) that rotates ``q`` onto ``q_target``.

    ``2 * vec(q^-1 * q_target)`` taking the short way round; equals the Euler-angle
    error of seed 001 for small angles and stays well defined at any attitude.
    """
    w, x, y, z = q
    tw, tx, ty, tz = q_target
    # q^-1 * q_target
    ew = w * tw + x * tx + y * ty + z * tz
    ex = w * tx - x * tw - y * tz + z * ty
    ey = w * ty + x * tz - y * tw - z * tx
    ez = w * tz - x * ty + y * tx - z * tw
    if ew < 0.0:
        ex, ey, ez = -ex, -ey, -ez
    return (2.0 * ex, 2.0 * ey, 2.0 * ez)


def desired_axes(force_x: float, force_y: float, force_z: float, yaw_rad: float) -> tuple[Vec3, Vec3, Vec3, float]:
    """Body axes ``(b1, b2, b3, |F|)`` of the attitude whose z axis points along a desired
    force, with the given yaw: ``b3 = F/|F|``, ``b2 = b3 x (cos yaw, sin yaw, 0)`` normalised,
    ``b1 = b2 x b3`` (the heading projected perpendicular to ``b3``; Mellinger and Kumar 2011).
    """
    norm = math.sqrt(force_x * force_x + force_y * force_y + force_z * force_z)
    b3x, b3y, b3z = force_x / norm, force_y / norm, force_z / norm
    # cos 0 and sin 0 are 1 and 0 exactly: skipped at yaw 0 (most references), which also
    # takes a yaw of -0.0 as +0.0
    cx, cy = (math.cos(yaw_rad), math.sin(yaw_rad)) if yaw_rad else (1.0, 0.0)
    b2x, b2y, b2z = -b3z * cy, b3z * cx, b3x * cy - b3y * cx
    n2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    b2x, b2y, b2z = b2x / n2, b2y / n2, b2z / n2
    b1x = b2y * b3z - b2z * b3y
    b1y = b2z * b3x - b2x * b3z
    b1z = b2x * b3y - b2y * b3x
    return (b1x, b1y, b1z), (b2x, b2y, b2z), (b3x, b3y, b3z), norm


def thrust_vector_attitude(
    force_x: float, force_y: float, force_z: float, yaw_rad: float
) -> tuple[Quat, Vec3, Vec3, Vec3, float]:
    """:func:`desired_axes` plus the attitude quaternion: ``(q, b1, b2, b3, |F|)``."""
    b1, b2, b3, norm = desired_axes(force_x, force_y, force_z, yaw_rad)
    q = matrix_to_quat(((b1[0], b2[0], b3[0]), (b1[1], b2[1], b3[1]), (b1[2], b2[2], b3[2])))
    return q, b1, b2, b3, norm


def limit_tilt(force_x: float, force_y: float, force_z: float, tilt_max_rad: float, min_force_z: float) -> tuple[float, float, float, bool]:
    """Keep a desired force inside a cone of half-angle ``tilt_max_rad`` about +z.

    The vertical part is kept (at least ``min_force_z``) and the horizontal part scaled
    down, so altitude holds while horizontal demand gives way. Returns the limited force
    and whether it was limited.
    """
    limited = False
    if force_z < min_force_z:
        force_z = min_force_z
        limited = True
    horizontal = math.sqrt(force_x * force_x + force_y * force_y)
    max_horizontal = force_z * math.tan(tilt_max_rad)
    if horizontal > max_horizontal:
        scale = max_horizontal / horizontal
        force_x *= scale
        force_y *= scale
        limited = True
    return force_x, force_y, force_z, limited


def euler_angles_of_axes(b1: Vec3, b2: Vec3, b3: Vec3) -> Vec3:
    """Z-Y-X Euler angles of the rotation whose columns are the body axes ``b1, b2, b3``."""
    sin_pitch = -b1[2]
    pitch = math.asin(-1.0 if sin_pitch < -1.0 else 1.0 if sin_pitch > 1.0 else sin_pitch)
    return (math.atan2(b2[2], b3[2]), pitch, math.atan2(b1[1], b1[0]))


def jerk_body_rates(
    jerk_m_s3: Vec3, yaw_rate_rad_s: float, b1: Vec3, b2: Vec3, b3: Vec3, force_n: float, mass_kg: float
) -> Vec3:
    """Body rates that turn the thrust axis as a reference jerk demands.

    From ``d(b3)/dt = w x b3`` with ``d(F)/dt = m j``: ``h = m/|F| (j - (b3.j) b3)``,
    ``p = -h.b2``, ``q = h.b1``, ``r = yaw_rate b3_z`` (Mellinger and Kumar 2011).
    """
    jx, jy, jz = jerk_m_s3
    scale = mass_kg / force_n
    dot = jx * b3[0] + jy * b3[1] + jz * b3[2]
    hx, hy, hz = scale * (jx - dot * b3[0]), scale * (jy - dot * b3[1]), scale * (jz - dot * b3[2])
    return (
        -(hx * b2[0] + hy * b2[1] + hz * b2[2]),
        hx * b1[0] + hy * b1[1] + hz * b1[2],
        yaw_rate_rad_s * b3[2],
    )


def percentile_ms(values: list[float], q: float) -> float:
    """The ``q``-th percentile of durations in seconds, in milliseconds (NaN for none): the
    solve-time statistics the optimising controllers report."""
    if not values:
        return math.nan
    return float(np.percentile(values, q) * 1e3)
