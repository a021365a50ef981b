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
never leaves the starting offset (tests/test_luukkonen.py).

Euler rates feed the derivative terms, as in the paper; the desired Euler rates are zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import asin as _asin
from math import atan as _atan
from math import cos as _cos
from math import hypot as _hypot
from math import sin as _sin
from math import sqrt as _sqrt

from flightctl.controllers.base import euler_angles_and_rates
from flightctl.types import Reference, VehicleState, Wrench, fast_new
from sim_bridge.airframe import Airframe
from sim_bridge.rotation import Vec3

_PI = math.pi
_TWO_PI = 2.0 * math.pi  # as in wrap_pi


@dataclass(frozen=True)
class LuukkonenGains:
    position_kp: Vec3
    position_kd: Vec3
    position_kdd: Vec3
    attitude_kp: Vec3  # roll, pitch, yaw (1/s^2)
    attitude_kd: Vec3  # (1/s)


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
        self.gains = gains
        self.mode = mode
        self.tilt_max_rad = tilt_max_rad
        self._tan_tilt_max = math.tan(tilt_max_rad)

    def reset(self) -> None:
        pass

    def update(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench:
        # Written for the tick's cost in CPython 3.11, operation for operation the seed's law
        # (tests/test_speed_equivalence.py holds it to the textbook form and to recorded
        # ticks): NamedTuples unpacked rather than read by field name, the gains read from
        # one tuple, min()/max() written as comparisons (same results, NaN included; a
        # builtin call costs ~0.3 us) and the result built by fast_new.
        af, gains = self.airframe, self.gains
        m, g = af.mass_kg, af.gravity_m_s2
        ref_position, ref_velocity, acceleration, _, _, psi_d, yaw_rate, _ = reference
        position, velocity, attitude_q, body_rate = state
        (roll, pitch, yaw), (droll, dpitch, dyaw) = euler_angles_and_rates(attitude_q, body_rate)
        px, py, pz = position
        vx, vy, vz = velocity
        rx, ry, rz = ref_position if ref_position is not None else position
        rvx, rvy, rvz = ref_velocity if ref_velocity is not None else (0.0, 0.0, 0.0)
        (kpx, kpy, kpz), (kdx, kdy, kdz) = gains.position_kp, gains.position_kd
        # The body z axis in the world frame, (S_theta C_psi C_phi + S_psi S_phi,
        # S_theta S_psi C_phi - C_psi S_phi, C_theta C_phi): the third column of R(q), read
        # from the quaternion rather than through six sines and cosines of the Euler angles.
        qw, qx, qy, qz = attitude_q
        b3x = 2.0 * (qx * qz + qw * qy)
        b3y = 2.0 * (qy * qz - qw * qx)
        b3z = 1.0 - 2.0 * (qx * qx + qy * qy)
        if self.mode == "hover":
            dz = kdz * (rvz - vz) + kpz * (rz - pz)
            tilt_cos = 0.2 if 0.2 > b3z else b3z  # max(C_phi C_theta, 0.2)
            thrust = (g + dz) * m / tilt_cos
            roll_d = pitch_d = 0.0
        else:
            kddx, kddy, kddz = gains.position_kdd
            ax, ay, az = acceleration
            dx = kpx * (rx - px) + kdx * (rvx - vx) + kddx * ax
            dy = kpy * (ry - py) + kdy * (rvy - vy) + kddy * ay
            dz = kpz * (rz - pz) + kdz * (rvz - vz) + kddz * az
            dzg = dz + g
            dzg_min = 0.1 * g
            dzg = dzg_min if dzg_min > dzg else dzg  # max(dz + g, 0.1 g)
            # Tilt limit: scale the horizontal demand into the cone.
            horizontal = _hypot(dx, dy)
            max_horizontal = dzg * self._tan_tilt_max
            if horizontal > max_horizontal:
                dx, dy = dx * max_horizontal / horizontal, dy * max_horizontal / horizontal
            thrust = m * (dx * b3x + dy * b3y + dzg * b3z)
            # d turned into the vehicle's heading frame (its measured yaw, not psi_d): Z-Y-X
            # roll and pitch tilt about that frame's axes, whatever the yaw setpoint is.
            cy, sy = _cos(yaw), _sin(yaw)
            norm = _sqrt(dx * dx + dy * dy + dzg * dzg)
            sin_roll_d = (dx * sy - dy * cy) / norm
            sin_roll_d = sin_roll_d if sin_roll_d < 1.0 else 1.0  # max(-1, min(1, .)), NaN as the builtins
            roll_d = _asin(sin_roll_d if sin_roll_d > -1.0 else -1.0)
            pitch_d = _atan((dx * cy + dy * sy) / dzg)
        (akp_roll, akp_pitch, akp_yaw), (akd_roll, akd_pitch, akd_yaw) = gains.attitude_kp, gains.attitude_kd
        ixx, iyy, izz = af.inertia_kg_m2
        # Angle errors wrapped to [-pi, pi) (sim_bridge.rotation.wrap_pi written out: three
        # calls cost more than the arithmetic).
        e_roll = (roll_d - roll + _PI) % _TWO_PI - _PI
        e_pitch = (pitch_d - pitch + _PI) % _TWO_PI - _PI
        e_yaw = (psi_d - yaw + _PI) % _TWO_PI - _PI
        return fast_new(Wrench, (
            0.0 if 0.0 > thrust else thrust,
            (
                (akd_roll * (0.0 - droll) + akp_roll * e_roll) * ixx,
                (akd_pitch * (0.0 - dpitch) + akp_pitch * e_pitch) * iyy,
                (akd_yaw * (yaw_rate - dyaw) + akp_yaw * e_yaw) * izz,
            ),
        ))
