"""The quadrotor plant: full nonlinear rigid-body dynamics, pure math, no I/O.

State (world frame z up, body frame FLU, see :mod:`sim_bridge.rotation`):
position, velocity, attitude quaternion (body to world), body rates, and the four rotor
speeds behind a first-order motor lag. Forces: per-rotor thrust ``k_f w^2`` along body z,
gravity, optional linear drag against the air (wind). Torques: rotor thrust moments and
yaw reaction torques from :meth:`Airframe.allocation_matrix`, minus the gyroscopic
coupling ``w x I w``. Integrated by fixed-step classical RK4 (1 kHz by default);
deterministic for a given command sequence.

Rather than produce garbage, :meth:`Quadrotor.step` stops with a named
:class:`ExitStatus` when the state becomes non-finite, flies away or over-spins.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

from sim_bridge.airframe import Airframe
from sim_bridge.rotation import IDENTITY_Q, Quat, Vec3, quat_to_matrix

ZERO3: Vec3 = (0.0, 0.0, 0.0)


class ExitStatus(enum.Enum):
    """Why a simulation stopped (``RUNNING`` while it has not)."""

    RUNNING = "running"
    COMPLETE = "complete"
    NONFINITE = "non-finite state"
    FLY_AWAY = "fly-away"
    OVER_SPIN = "over-spin"


class PlantState(NamedTuple):
    """Ground-truth state of the plant (SI units, world z up, body FLU)."""

    position_m: Vec3
    velocity_m_s: Vec3
    attitude_q: Quat
    body_rate_rad_s: Vec3
    rotor_speed_rad_s: tuple[float, float, float, float]


@dataclass(frozen=True)
class Wind:
    """Air velocity in the world frame: a steady part plus an optional 1-cosine gust."""

    steady_m_s: Vec3 = ZERO3
    gust_peak_m_s: Vec3 = ZERO3
    gust_start_s: float = 0.0
    gust_duration_s: float = 0.0

    def velocity_m_s(self, t_s: float) -> Vec3:
        sx, sy, sz = self.steady_m_s
        if self.gust_duration_s > 0.0 and self.gust_start_s <= t_s <= self.gust_start_s + self.gust_duration_s:
            shape = 0.5 * (1.0 - math.cos(2.0 * math.pi * (t_s - self.gust_start_s) / self.gust_duration_s))
            gx, gy, gz = self.gust_peak_m_s
            return (sx + shape * gx, sy + shape * gy, sz + shape * gz)
        return (sx, sy, sz)


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds beyond which the simulation stops instead of continuing."""

    fly_away_distance_m: float = 100.0
    fly_away_speed_m_s: float = 50.0
    over_spin_rad_s: float = 100.0  # ~5700 deg/s; the Crazyflie gyro saturates at 2000 deg/s


class Quadrotor:
    """Rigid-body quadrotor integrated with fixed-step RK4.

    >>> from sim_bridge.airframe import load_airframe, DEFAULT_AIRFRAME_PATH
    >>> quad = Quadrotor(load_airframe(DEFAULT_AIRFRAME_PATH))
    >>> quad.step((quad.airframe.hover_rotor_speed_rad_s,) * 4)
    <ExitStatus.RUNNING: 'running'>
    """

    def __init__(
        self,
        airframe: Airframe,
        *,
        dt_s: float = 0.001,
        wind: Wind | None = None,
        ground_z_m: float | None = 0.0,
        limits: SafetyLimits = SafetyLimits(),
    ) -> None:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0 (got {dt_s})")
        self.airframe = airframe
        self.dt_s = dt_s
        self.wind = wind or Wind()
        self.ground_z_m = ground_z_m
        self.limits = limits
        alloc = airframe.allocation_matrix()
        self._alloc = tuple(tuple(float(v) for v in row) for row in alloc)
        self.t_s = 0.0
        self.status = ExitStatus.RUNNING
        self._s: list[float] = []
        self.reset()

    # -- state -----------------------------------------------------------------------------

    def reset(
        self,
        position_m: Vec3 = ZERO3,
        velocity_m_s: Vec3 = ZERO3,
        attitude_q: Quat = IDENTITY_Q,
        body_rate_rad_s: Vec3 = ZERO3,
        rotor_speed_rad_s: tuple[float, float, float, float] | None = None,
        t_s: float = 0.0,
    ) -> None:
        """Place the vehicle; rotors default to the hover speed so it does not drop at t = 0."""
        w = rotor_speed_rad_s or (self.airframe.hover_rotor_speed_rad_s,) * 4
        n = math.sqrt(sum(c * c for c in attitude_q))
        q = tuple(c / n for c in attitude_q)
        self._s = [*map(float, position_m), *map(float, velocity_m_s), *q, *map(float, body_rate_rad_s), *map(float, w)]
        self.t_s = self._t0_s = float(t_s)
        self._steps = 0
        self.status = ExitStatus.RUNNING
        self._thrust_n = self.airframe.thrust_coefficient_n_s2 * sum(x * x for x in w)
        self._on_ground = self.ground_z_m is not None and self._s[2] <= self.ground_z_m

    @property
    def state(self) -> PlantState:
        s = self._s
        return PlantState(
            (s[0], s[1], s[2]), (s[3], s[4], s[5]), (s[6], s[7], s[8], s[9]), (s[10], s[11], s[12]),
            (s[13], s[14], s[15], s[16]),
        )

    @property
    def on_ground(self) -> bool:
        """True while the vehicle rests on the floor (ground contact active)."""
        return self._on_ground

    def specific_force_body_m_s2(self) -> Vec3:
        """What an ideal accelerometer reads: non-gravitational force per mass, body frame."""
        s = self._s
        r = quat_to_matrix((s[6], s[7], s[8], s[9]))
        if self._on_ground:  # the floor pushes up with exactly the weight
            g = self.airframe.gravity_m_s2
            return (r[2][0] * g, r[2][1] * g, r[2][2] * g)
        m = self.airframe.mass_kg
        c = self.airframe.drag_coefficient_n_s_m
        wx, wy, wz = self.wind.velocity_m_s(self.t_s)
        dx, dy, dz = -c * (s[3] - wx) / m, -c * (s[4] - wy) / m, -c * (s[5] - wz) / m
        # R^T d (world to body) plus thrust along body z
        return (
            r[0][0] * dx + r[1][0] * dy + r[2][0] * dz,
            r[0][1] * dx + r[1][1] * dy + r[2][1] * dz,
            r[0][2] * dx + r[1][2] * dy + r[2][2] * dz + self._thrust_n / m,
        )

    # -- dynamics --------------------------------------------------------------------------

    def derivative(self, s: list[float] | tuple[float, ...], cmd: tuple[float, ...], wind: Vec3) -> tuple[float, ...]:
        """Time derivative of the 17-element state for motor speed commands ``cmd``."""
        af = self.airframe
        kf = af.thrust_coefficient_n_s2
        m = af.mass_kg
        ixx, iyy, izz = af.inertia_kg_m2
        inv_tau = 1.0 / af.motor_time_constant_s
        (_, _, _, _), (ax, ay, ay2, ay3), (bx, by, bz, bw), (cx, cy, cz, cw) = self._alloc
        qw, qx, qy, qz = s[6], s[7], s[8], s[9]
        p, q, r = s[10], s[11], s[12]
        w1, w2, w3, w4 = s[13], s[14], s[15], s[16]
        f1, f2, f3, f4 = kf * w1 * w1, kf * w2 * w2, kf * w3 * w3, kf * w4 * w4
        thrust = f1 + f2 + f3 + f4
        tau_x = ax * f1 + ay * f2 + ay2 * f3 + ay3 * f4
        tau_y = bx * f1 + by * f2 + bz * f3 + bw * f4
        tau_z = cx * f1 + cy * f2 + cz * f3 + cw * f4
        # body z axis in the world frame: third column of R(q)
        b3x = 2.0 * (qx * qz + qw * qy)
        b3y = 2.0 * (qy * qz - qw * qx)
        b3z = 1.0 - 2.0 * (qx * qx + qy * qy)
        c = af.drag_coefficient_n_s_m
        vx, vy, vz = s[3], s[4], s[5]
        acc_x = (thrust * b3x - c * (vx - wind[0])) / m
        acc_y = (thrust * b3y - c * (vy - wind[1])) / m
        acc_z = (thrust * b3z - c * (vz - wind[2])) / m - af.gravity_m_s2
        return (
            vx, vy, vz,
            acc_x, acc_y, acc_z,
            0.5 * (-qx * p - qy * q - qz * r),
            0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q - qx * r + qz * p),
            0.5 * (qw * r + qx * q - qy * p),
            (tau_x - (izz - iyy) * q * r) / ixx,
            (tau_y - (ixx - izz) * p * r) / iyy,
            (tau_z - (iyy - ixx) * p * q) / izz,
            (cmd[0] - w1) * inv_tau,
            (cmd[1] - w2) * inv_tau,
            (cmd[2] - w3) * inv_tau,
            (cmd[3] - w4) * inv_tau,
        )

    def step(self, rotor_speed_cmd_rad_s: tuple[float, float, float, float] | list[float]) -> ExitStatus:
        """Advance one fixed step ``dt_s`` holding the motor speed commands (rad/s).

        Commands are clipped to ``[0, max_rotor_speed_rad_s]`` (the motor's speed limit);
        a non-finite command is treated as zero. Returns the exit status, which stays
        non-``RUNNING`` once set (further steps do nothing).
        """
        if self.status is not ExitStatus.RUNNING:
            return self.status
        w_max = self.airframe.max_rotor_speed_rad_s
        cmd = tuple(min(max(c, 0.0), w_max) if c == c else 0.0 for c in rotor_speed_cmd_rad_s)
        h = self.dt_s
        t = self.t_s
        wind = self.wind.velocity_m_s(t)
        wind_mid = self.wind.velocity_m_s(t + 0.5 * h)
        wind_end = self.wind.velocity_m_s(t + h)
        s = self._s
        f = self.derivative
        k1 = f(s, cmd, wind)
        k2 = f([a + 0.5 * h * b for a, b in zip(s, k1)], cmd, wind_mid)
        k3 = f([a + 0.5 * h * b for a, b in zip(s, k2)], cmd, wind_mid)
        k4 = f([a + h * b for a, b in zip(s, k3)], cmd, wind_end)
        h6 = h / 6.0
        s = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
        self._steps += 1
        self.t_s = self._t0_s + self._steps * h
        # Renormalise the quaternion (RK4 does not preserve the unit norm exactly).
        qn = math.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
        if not (qn > 0.0 and math.isfinite(qn)) or not all(math.isfinite(v) for v in s):
            self.status = ExitStatus.NONFINITE
            return self.status
        s[6] /= qn
        s[7] /= qn
        s[8] /= qn
        s[9] /= qn
        kf = self.airframe.thrust_coefficient_n_s2
        self._thrust_n = kf * (s[13] * s[13] + s[14] * s[14] + s[15] * s[15] + s[16] * s[16])
        self._on_ground = False
        if self.ground_z_m is not None and s[2] <= self.ground_z_m:
            self._ground_contact(s)
        self._s = s
        return self._check_limits(s)

    def _ground_contact(self, s: list[float]) -> None:
        """Inelastic floor: no sinking; while thrust cannot lift, the vehicle rests.

        Resting means standing level on its legs (yaw kept), motionless: friction stops
        sliding and the contact stops any rotation. It lifts off once the vertical thrust
        exceeds its weight.
        """
        s[2] = self.ground_z_m  # type: ignore[assignment]
        if s[5] < 0.0:
            s[5] = 0.0
        qw, qx, qy, qz = s[6], s[7], s[8], s[9]
        lift_n = self._thrust_n * (1.0 - 2.0 * (qx * qx + qy * qy))
        if lift_n < self.airframe.weight_n:
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            s[6], s[7], s[8], s[9] = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
            s[3] = s[4] = s[5] = 0.0
            s[10] = s[11] = s[12] = 0.0
            self._on_ground = True

    def _check_limits(self, s: list[float]) -> ExitStatus:
        lim = self.limits
        if s[0] * s[0] + s[1] * s[1] + s[2] * s[2] > lim.fly_away_distance_m**2 or (
            s[3] * s[3] + s[4] * s[4] + s[5] * s[5] > lim.fly_away_speed_m_s**2
        ):
            self.status = ExitStatus.FLY_AWAY
        elif s[10] * s[10] + s[11] * s[11] + s[12] * s[12] > lim.over_spin_rad_s**2:
            self.status = ExitStatus.OVER_SPIN
        return self.status
