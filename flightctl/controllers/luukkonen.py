"""Luukkonen's PD controllers (seed 000; Luukkonen 2011 sec. 4 and 5).

Hover (seed 000 eq. 1, Luukkonen eq. 23), altitude and attitude only::

    T        = (g + Kz_D (z'_d - z') + Kz_P (z_d - z)) m / (C_phi C_theta)
    tau_phi  = (K_phi,D (phi'_d - phi') + K_phi,P (phi_d - phi)) I_xx      (likewise theta, psi)

Tracking (seed 000 "PD Tracking", Luukkonen sec. 5)::

    d        = K_P (p_d - p) + K_D (v_d - v) + K_DD a_d
    T        = m (d_x (S_theta C_psi C_phi + S_psi S_phi)
                  + d_y (S_theta S_psi C_phi - C_psi S_phi) + (d_z + g) C_theta C_phi)
    phi_d    = arcsin((d_x S_psi - d_y C_psi) / |d + g e_z|)
    theta_d  = arctan((d_x C_psi + d_y S_psi) / (d_z + g))

Two departures from the printed equations, both forced by physics:

* the seed divides by ``d_x^2 + d_y^2 + (d_z+g)^2`` inside ``arcsin``; that is
  dimensionally wrong (1/acceleration) and we divide by its square root, the norm;
* ``K_DD (x''_d - x'')`` needs a measured acceleration the state does not carry, so the
  term is the acceleration feed-forward ``K_DD a_d`` (``x''`` taken as 0).

The ``psi`` in ``phi_d`` and ``theta_d`` is the vehicle's measured yaw, as in ``T`` (the seed
writes it without the subscript d), not the reference's ``psi_d``. Z-Y-X roll and pitch act about
the axes of the vehicle's own heading frame, so this ``phi_d, theta_d`` points the thrust axis
along ``d``. Computed with ``psi_d``, the tilt is turned by ``psi - psi_d`` while the yaw catches up.
Hovering 0.36 m from its target and told to turn 178 deg, the controller first flew away (the
offset grew to 0.53 m) because it pushed almost directly away from the target. With ``psi`` it
never leaves the starting offset (tests/unit/test_luukkonen.py).

Euler rates feed the derivative terms, as in the paper; the desired Euler rates are zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import asin, atan, cos, sin, sqrt

import numpy as np

from flightctl.core.kernels import euler_rates, quat_to_euler, quat_to_matrix, wrap_pi
from flightctl.core.types import ZERO3, Reference, VehicleState, Wrench, fast_new
from flightctl.core.airframe import Airframe
from flightctl.core.jit import kernel
from flightctl.core.rotation import Vec3
from flightctl.core.paramspec import REAL, RPY, XYZ, Param, SectionSpec, axes, closed


@dataclass(frozen=True)
class LuukkonenGains:
    position_kp: Vec3
    position_kd: Vec3
    position_kdd: Vec3
    attitude_kp: Vec3  # roll, pitch, yaw (1/s^2)
    attitude_kd: Vec3  # (1/s)


#: The ``luukkonen_pd:`` section of the gains file (the registry's ``luukkonen-pd`` row).
LUUKKONEN_SECTION = SectionSpec(
    "luukkonen_pd", "Seed 000's PD on Euler angles with tilt-compensated thrust (Luukkonen 2011, sections 4 and 5).",
    params=(
        Param("position_kp", REAL, "1/s^2", "Position P gain", closed(0.0, 100.0), 3, XYZ,
              mavlink=axes("LK_POS_KP", "X Y Z")),
        Param("position_kd", REAL, "1/s", "Position D gain", closed(0.0, 50.0), 3, XYZ,
              mavlink=axes("LK_POS_KD", "X Y Z")),
        Param("position_kdd", REAL, "", "Acceleration feed-forward weight (the seed's K_DD)", closed(0.0, 2.0), 3, XYZ,
              mavlink=axes("LK_POS_KDD", "X Y Z")),
        Param("attitude_kp", REAL, "1/s^2", "Euler-angle P gain", closed(0.0, 5000.0), 3, RPY,
              mavlink=axes("LK_ATT_KP", "R P Y")),
        Param("attitude_kd", REAL, "1/s", "Euler-angle D gain", closed(0.0, 500.0), 3, RPY,
              mavlink=axes("LK_ATT_KD", "R P Y")),
    ),
    targets={"luukkonen": LuukkonenGains},
)


class LuukkonenPD:
    """Seed 000 PD: ``mode="tracking"`` (sec. 5) or ``mode="hover"`` (eq. 1, no x/y control)."""

    name = "luukkonen-pd"

    def __init__(
        self,
        airframe: Airframe,
        gains: LuukkonenGains,
        *,
        mode: str = "tracking",
        tilt_max_rad: float = math.radians(35.0),
    ) -> None:
        if mode not in ("tracking", "hover"):
            raise ValueError(f"mode must be 'tracking' or 'hover' (got {mode!r})")
        self.airframe = airframe
        self._gains, self._mode = gains, mode
        self.tilt_max_rad = tilt_max_rad
        self._constants = np.array((
            airframe.mass_kg, airframe.gravity_m_s2, math.tan(tilt_max_rad), float(mode == "hover"),
            *gains.position_kp, *gains.position_kd, *gains.position_kdd, *gains.attitude_kp, *gains.attitude_kd,
            *airframe.inertia_kg_m2,
        ), dtype=float)
        assert self._constants.size == _CONSTANTS_SIZE

    @property
    def gains(self) -> LuukkonenGains:
        """The gains (fixed at construction: the compiled tick reads them from one array)."""
        return self._gains

    @property
    def mode(self) -> str:
        return self._mode

    def reset(self) -> None:
        pass

    def update(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench:
        ref_position, ref_velocity, acceleration, _, _, psi_d, yaw_rate, _ = reference
        (px, py, pz), (vx, vy, vz), (qw, qx, qy, qz), (p, q, r) = state
        rx, ry, rz = (px, py, pz) if ref_position is None else ref_position
        rvx, rvy, rvz = ZERO3 if ref_velocity is None else ref_velocity
        ax, ay, az = acceleration
        thrust_n, tx, ty, tz = luukkonen_wrench(
            px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r, rx, ry, rz, rvx, rvy, rvz, ax, ay, az, psi_d, yaw_rate,
            self._constants,
        )
        return fast_new(Wrench, (thrust_n, (tx, ty, tz)))


# luukkonen_wrench's constants, one float64 array
_MASS, _GRAVITY, _TAN_TILT_MAX, _HOVER = 0, 1, 2, 3
_KP, _KD, _KDD, _ATT_KP, _ATT_KD, _INERTIA = 4, 7, 10, 13, 16, 19  # three values each
_CONSTANTS_SIZE = 22


@kernel("UniTuple(float64, 4)(" + ", ".join(["float64"] * 24) + ", float64[::1])")
def luukkonen_wrench(px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r, rx, ry, rz, rvx, rvy, rvz, ax, ay, az, psi_d,
                     yaw_rate, k):
    """One tick of seed 000's law (module docstring): ``(thrust N, torque x, y, z N m)`` for
    the state (position, velocity, attitude quaternion w x y z, body rates; world z up,
    body FLU) and the reference (position, velocity, acceleration, yaw, yaw rate), with the
    gains :class:`LuukkonenPD` lays out in ``k``. Compiled (flightctl.core.jit): interpreted,
    the tick was 3-6 us, most of it bytecodes around two dozen float operations and math
    calls; tests/compiled/test_core_speed.py holds it to its source interpreted, to the bit."""
    m, g = k[_MASS], k[_GRAVITY]
    roll, pitch, yaw = quat_to_euler((qw, qx, qy, qz))
    droll, dpitch, dyaw = euler_rates(roll, pitch, (p, q, r))
    # The body z axis in the world frame, (S_theta C_psi C_phi + S_psi S_phi,
    # S_theta S_psi C_phi - C_psi S_phi, C_theta C_phi): the third column of R(q), read
    # from the quaternion rather than through six sines and cosines of the Euler angles.
    (_, _, b3x), (_, _, b3y), (_, _, b3z) = quat_to_matrix((qw, qx, qy, qz))
    kp, kd, kdd = _KP, _KD, _KDD
    if k[_HOVER] != 0.0:
        dz = k[kd + 2] * (rvz - vz) + k[kp + 2] * (rz - pz)
        tilt_cos = 0.2 if 0.2 > b3z else b3z  # max(C_phi C_theta, 0.2)
        thrust = (g + dz) * m / tilt_cos
        roll_d = pitch_d = 0.0
    else:
        dx = k[kp] * (rx - px) + k[kd] * (rvx - vx) + k[kdd] * ax
        dy = k[kp + 1] * (ry - py) + k[kd + 1] * (rvy - vy) + k[kdd + 1] * ay
        dz = k[kp + 2] * (rz - pz) + k[kd + 2] * (rvz - vz) + k[kdd + 2] * az
        dzg = dz + g
        dzg_min = 0.1 * g
        dzg = dzg_min if dzg_min > dzg else dzg  # max(dz + g, 0.1 g)
        # Tilt limit: scale the horizontal demand into the cone.
        horizontal = sqrt(dx * dx + dy * dy)
        max_horizontal = dzg * k[_TAN_TILT_MAX]
        if horizontal > max_horizontal:
            dx, dy = dx * max_horizontal / horizontal, dy * max_horizontal / horizontal
        thrust = m * (dx * b3x + dy * b3y + dzg * b3z)
        # d turned into the vehicle's heading frame (its measured yaw, not psi_d): Z-Y-X
        # roll and pitch tilt about that frame's axes, whatever the yaw setpoint is.
        cy, sy = cos(yaw), sin(yaw)
        norm = sqrt(dx * dx + dy * dy + dzg * dzg)
        sin_roll_d = (dx * sy - dy * cy) / norm
        sin_roll_d = sin_roll_d if sin_roll_d < 1.0 else 1.0  # max(-1, min(1, .)), NaN as the builtins
        roll_d = asin(sin_roll_d if sin_roll_d > -1.0 else -1.0)
        pitch_d = atan((dx * cy + dy * sy) / dzg)
    akp, akd, inertia = _ATT_KP, _ATT_KD, _INERTIA
    e_roll, e_pitch, e_yaw = wrap_pi(roll_d - roll), wrap_pi(pitch_d - pitch), wrap_pi(psi_d - yaw)
    return (
        0.0 if 0.0 > thrust else thrust,
        (k[akd] * (0.0 - droll) + k[akp] * e_roll) * k[inertia],
        (k[akd + 1] * (0.0 - dpitch) + k[akp + 1] * e_pitch) * k[inertia + 1],
        (k[akd + 2] * (yaw_rate - dyaw) + k[akp + 2] * e_yaw) * k[inertia + 2],
    )
