"""LQR on the hover linearisation (seed 000 eq. 4; seed 001's tracking form).

The gain comes once, at construction, from python-control: ``lqr`` on the continuous
``A, B`` (seed 000, CARE), or ``dlqr`` on their zero-order-hold discretisation at the
loop rate (seed 001, DARE). On each tick::

    e = x - x_ref      (12 states in seed 000's order, yaw error wrapped)
    u = u_ref - K e    (u = [T - m g, tau_roll, tau_pitch, tau_yaw])

The reference state is flat: attitude from the reference acceleration and yaw, Euler rates
from the reference jerk, nominal thrust ``m |a_ref + g e_z|``. Seed 001 tracks the same way
("u = -K e + u_des"), with the hover gain.

The linear model is only valid near hover, so three guards keep the nonlinear vehicle where
the gain was designed:

* the position error fed to the gain is clamped (``max_position_error_m``), as PX4 clamps
  its position error: a far-away target becomes a bounded approach, not a flip;
* the translational part of the roll and pitch torques is an attitude offset; reference
  attitude plus offset is kept inside the tilt cone (``tilt_max_rad``);
* the thrust keeps its vertical part as the vehicle tilts and fades to zero past 90
  degrees, so an inverted vehicle rights itself before it climbs.
"""

from __future__ import annotations

import math

import numpy as np

from flightctl.controllers.base import (
    desired_axes,
    euler_angles_and_rates,
    euler_angles_of_axes,
    euler_rates,
    jerk_body_rates,
)
from flightctl.design import dlqr_gain, hover_linearization, lqr_gain
from flightctl.types import Reference, VehicleState, Wrench
from sim_bridge.airframe import Airframe
from sim_bridge.rotation import wrap_pi


class LQR:
    """Full-state LQR about hover; one loop at the attitude rate."""

    name = "lqr"

    def __init__(
        self,
        airframe: Airframe,
        q_diag: tuple[float, ...],
        r_diag: tuple[float, ...],
        *,
        discrete: bool = False,
        rate_hz: float = 500.0,
        max_position_error_m: float = 1.0,
        tilt_max_rad: float = math.radians(35.0),
    ) -> None:
        self.airframe = airframe
        a, b = hover_linearization(airframe)
        q, r = np.diag(q_diag), np.diag(r_diag)
        k = dlqr_gain(a, b, q, r, 1.0 / rate_hz) if discrete else lqr_gain(a, b, q, r)
        self.gain_matrix = k
        self._k = tuple(tuple(float(v) for v in row) for row in k)
        self.max_position_error_m = max_position_error_m
        self.tilt_max_rad = tilt_max_rad
        self._cos_tilt_max = math.cos(tilt_max_rad)
        self._blocks = _decoupled_blocks(k)
        self._roll_gain = float(k[1, 3])  # roll torque per rad of roll error
        self._pitch_gain = float(k[2, 4])
        self._cached_reference: Reference | None = None
        self._cached_nominal: tuple[float, float, tuple[float, ...]] = (0.0, 1.0, ())

    def reset(self) -> None:
        pass

    def _reference_state(self, reference: Reference) -> tuple[float, float, tuple[float, ...]]:
        """Nominal thrust, its vertical fraction and the (attitude, Euler rate) reference."""
        if reference is self._cached_reference:
            return self._cached_nominal
        m, g = self.airframe.mass_kg, self.airframe.gravity_m_s2
        ax, ay, az = reference.acceleration_m_s2
        fz = max(m * (az + g), 0.1 * m * g)
        b1, b2, b3, f_norm = desired_axes(m * ax, m * ay, fz, reference.yaw_rad)
        rates_ref = jerk_body_rates(reference.jerk_m_s3, reference.yaw_rate_rad_s, b1, b2, b3, f_norm, m)
        angles = euler_angles_of_axes(b1, b2, b3)
        euler_rate = euler_rates(angles[0], angles[1], rates_ref)
        self._cached_reference = reference
        self._cached_nominal = (f_norm, b3[2], (*angles, *euler_rate))
        return self._cached_nominal

    def update(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench:
        af = self.airframe
        f_norm, cos_tilt_ref, (roll_r, pitch_r, yaw_r, droll_r, dpitch_r, dyaw_r) = self._reference_state(reference)
        (roll, pitch, yaw), (droll, dpitch, dyaw) = euler_angles_and_rates(state.attitude_q, state.body_rate_rad_s)
        px, py, pz = state.position_m
        vx, vy, vz = state.velocity_m_s
        if reference.position_m is None:
            ex = ey = ez = 0.0
        else:
            rx, ry, rz = reference.position_m
            ex, ey, ez = px - rx, py - ry, pz - rz
            norm = math.sqrt(ex * ex + ey * ey + ez * ez)
            if norm > self.max_position_error_m:
                scale = self.max_position_error_m / norm
                ex, ey, ez = ex * scale, ey * scale, ez * scale
        if reference.velocity_m_s is None:
            evx, evy, evz = vx, vy, vz
        else:
            rvx, rvy, rvz = reference.velocity_m_s
            evx, evy, evz = vx - rvx, vy - rvy, vz - rvz
        e = (
            ex, ey, ez,
            wrap_pi(roll - roll_r), wrap_pi(pitch - pitch_r), wrap_pi(yaw - yaw_r),
            evx, evy, evz,
            droll - droll_r, dpitch - dpitch_r, dyaw - dyaw_r,
        )
        # Each input splits into a translational part (position and velocity errors) and
        # a rotational part (angle and rate errors).
        if self._blocks is not None:
            # Diagonal Q and R decouple the hover model into z, x-pitch, y-roll and yaw
            # chains, so K is block-sparse: 12 products instead of 48.
            kz, kvz, ky, kvy, kroll, kdroll, kx, kvx, kpitch, kdpitch, kyaw, kdyaw = self._blocks
            t0, r0 = kz * e[2] + kvz * e[8], 0.0
            t1, r1 = ky * e[1] + kvy * e[7], kroll * e[3] + kdroll * e[9]
            t2, r2 = kx * e[0] + kvx * e[6], kpitch * e[4] + kdpitch * e[10]
            t3, r3 = 0.0, kyaw * e[5] + kdyaw * e[11]
        else:
            t0, t1, t2, t3 = (k[0] * e[0] + k[1] * e[1] + k[2] * e[2] + k[6] * e[6] + k[7] * e[7] + k[8] * e[8]
                              for k in self._k)
            r0, r1, r2, r3 = (k[3] * e[3] + k[4] * e[4] + k[5] * e[5] + k[9] * e[9] + k[10] * e[10] + k[11] * e[11]
                              for k in self._k)
        if self._roll_gain > 0.0 and self._pitch_gain > 0.0:
            # Tilt limit: the translational part of the roll/pitch torque acts as an attitude
            # offset (t / K_angle); keep reference attitude plus offset inside the cone.
            roll_des = roll_r - t1 / self._roll_gain
            pitch_des = pitch_r - t2 / self._pitch_gain
            tilt_des = math.hypot(roll_des, pitch_des)
            if tilt_des > self.tilt_max_rad:
                scale = self.tilt_max_rad / tilt_des
                t1 = (roll_r - roll_des * scale) * self._roll_gain
                t2 = (pitch_r - pitch_des * scale) * self._pitch_gain
        u0, u1, u2, u3 = t0 + r0, t1 + r1, t2 + r2, t3 + r3
        p, q, r = state.body_rate_rad_s
        ixx, iyy, izz = af.inertia_kg_m2
        # The model's Euler accelerations equal body accelerations at hover; add the
        # gyroscopic term the linearisation dropped.
        # The linear model's thrust acts vertically. Keep its vertical part as the vehicle
        # tilts (T / cos tilt, as seed 000 eq. 1), fading to zero thrust past 90 degrees so an
        # inverted vehicle rights itself instead of driving itself down.
        qx, qy = state.attitude_q[1], state.attitude_q[2]
        cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
        tilt_gain = cos_tilt_ref * cos_tilt / max(cos_tilt * cos_tilt, self._cos_tilt_max**2) if cos_tilt > 0.0 else 0.0
        return Wrench(
            max((f_norm - u0) * tilt_gain, 0.0),
            (-u1 + (izz - iyy) * q * r, -u2 + (ixx - izz) * p * r, -u3 + (iyy - ixx) * p * q),
        )


_BLOCK_ENTRIES = ((0, 2), (0, 8), (1, 1), (1, 7), (1, 3), (1, 9), (2, 0), (2, 6), (2, 4), (2, 10), (3, 5), (3, 11))


def _decoupled_blocks(k: np.ndarray) -> tuple[float, ...] | None:
    """The 12 gains of a block-sparse hover K (z; y, roll; x, pitch; yaw), or ``None`` if any
    other entry is more than 1e-9 of the largest (then the full product is used)."""
    mask = np.zeros_like(k, dtype=bool)
    for i, j in _BLOCK_ENTRIES:
        mask[i, j] = True
    if np.max(np.abs(k[~mask])) > 1e-9 * np.max(np.abs(k)):
        return None
    return tuple(float(k[i, j]) for i, j in _BLOCK_ENTRIES)
