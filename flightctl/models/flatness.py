"""The state and input reference of a trajectory from differential flatness (seed 000):
position .. snap and yaw give attitude, body rates, their derivatives, thrust and torques
analytically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightctl.core.airframe import Airframe
from flightctl.core.types import Trajectory
from flightctl.models.dynamics import (
    inertia_diag,
    inverse_euler_rate_matrix,
    rowwise_cross,
    rowwise_dot,
    stack_rows,
)

#: Above this reference pitch the Euler-angle model (singular at 90 deg) is refused.
MAX_REFERENCE_PITCH_RAD = math.radians(80.0)


@dataclass(frozen=True)
class FlatReference:
    """Samples of the reference: ``t`` (N+1,), ``x0`` (N+1, 12), ``u0`` (N+1, 4), and the
    derivatives the interpolation and checks use: ``accel`` (flat acceleration, N+1 x 3),
    ``eta_ddot`` (Euler accelerations), ``body_rate`` and ``body_accel`` (``omega``, ``omega'``)."""

    t: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    accel: np.ndarray
    eta_ddot: np.ndarray
    body_rate: np.ndarray
    body_accel: np.ndarray


def _unit_and_derivatives(v, dv, ddv):
    """``e = v/|v|`` and its first two time derivatives (rows)."""
    n = np.linalg.norm(v, axis=-1)
    e = v / n[:, None]
    dn = rowwise_dot(e, dv)
    de = (dv - dn[:, None] * e) / n[:, None]
    ddn = rowwise_dot(de, dv) + rowwise_dot(e, ddv)
    dde = (ddv - ddn[:, None] * e - 2.0 * dn[:, None] * de) / n[:, None]
    return e, de, dde, n


def sample_flat_outputs(trajectory: Trajectory, t: np.ndarray) -> np.ndarray:
    """``trajectory.reference(t_k)`` as rows ``[p v a j s (3 each), yaw, yaw', yaw'']`` (N, 18)."""
    reference = trajectory.reference
    rows = []
    for tk in t.tolist():
        r = reference(tk)
        rows.append((*r.position_m, *r.velocity_m_s, *r.acceleration_m_s2, *r.jerk_m_s3, *r.snap_m_s4,
                     r.yaw_rad, r.yaw_rate_rad_s, r.yaw_accel_rad_s2))
    return np.array(rows, dtype=float).reshape(len(rows), 18)


def flat_reference(airframe: Airframe, flat: np.ndarray, t: np.ndarray) -> FlatReference:
    """``x0, u0`` of flat-output samples (rows of :func:`sample_flat_outputs`)."""
    m, g = airframe.mass_kg, airframe.gravity_m_s2
    j = inertia_diag(airframe)
    flat = np.asarray(flat, dtype=float)
    pos, vel, acc, jerk, snap = (flat[:, 3 * i : 3 * i + 3] for i in range(5))
    yaw, dyaw, ddyaw = flat[:, 15], flat[:, 16], flat[:, 17]

    force = m * acc
    force[:, 2] += m * g
    if np.any(force[:, 2] <= 0.0):
        raise ValueError("the trajectory demands thrust at or below the horizon (free fall); "
                         "the Euler-angle model cannot follow it")
    # Body z along the thrust; F' = m j, F'' = m s.
    b3, db3, ddb3, thrust = _unit_and_derivatives(force, m * jerk, m * snap)
    # b2 = b3 x c / |b3 x c| with the heading c = (cos yaw, sin yaw, 0) (thrust_vector_attitude).
    cy, sy, zero = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)
    c = np.stack((cy, sy, zero), -1)
    dc = dyaw[:, None] * np.stack((-sy, cy, zero), -1)
    ddc = ddyaw[:, None] * np.stack((-sy, cy, zero), -1) - (dyaw**2)[:, None] * c
    v2 = rowwise_cross(b3, c)
    if not np.all(np.linalg.norm(v2, axis=-1) > 1e-6):
        raise ValueError("the thrust points along the heading (pitch 90 deg): the yaw is undefined there")
    dv2 = rowwise_cross(db3, c) + rowwise_cross(b3, dc)
    ddv2 = rowwise_cross(ddb3, c) + 2.0 * rowwise_cross(db3, dc) + rowwise_cross(b3, ddc)
    b2, db2, ddb2, _ = _unit_and_derivatives(v2, dv2, ddv2)
    b1 = rowwise_cross(b2, b3)
    db1 = rowwise_cross(db2, b3) + rowwise_cross(b2, db3)
    ddb1 = rowwise_cross(ddb2, b3) + 2.0 * rowwise_cross(db2, db3) + rowwise_cross(b2, ddb3)
    # b_i' = omega x b_i (omega in the world frame, components p, q, r along b1, b2, b3).
    p = -rowwise_dot(db3, b2)
    q = rowwise_dot(db3, b1)
    r = rowwise_dot(db1, b2)
    omega = np.stack((p, q, r), -1)
    omega_dot = np.stack(
        (-rowwise_dot(ddb3, b2) - rowwise_dot(db3, db2), rowwise_dot(ddb3, b1) + rowwise_dot(db3, db1), rowwise_dot(ddb1, b2) + rowwise_dot(db1, db2)), -1
    )
    # Z-Y-X Euler angles of R = [b1 b2 b3].
    phi = np.arctan2(b2[:, 2], b3[:, 2])
    theta = np.arcsin(np.clip(-b1[:, 2], -1.0, 1.0))
    psi = np.arctan2(b1[:, 1], b1[:, 0])
    if np.any(np.abs(theta) > MAX_REFERENCE_PITCH_RAD):
        raise ValueError("the reference pitch exceeds 80 deg; the Euler-angle model is singular at 90 deg")
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    w_inv = inverse_euler_rate_matrix(sf, cf, st, ct)
    deta = np.einsum("nij,nj->ni", w_inv, omega)
    dphi, dtheta = deta[:, 0], deta[:, 1]
    w_dot = stack_rows(
        (zero, zero, -ct * dtheta),
        (zero, -sf * dphi, cf * ct * dphi - sf * st * dtheta),
        (zero, -cf * dphi, -sf * ct * dphi - cf * st * dtheta),
    )
    eta_ddot = np.einsum("nij,nj->ni", w_inv, omega_dot - np.einsum("nij,nj->ni", w_dot, deta))
    torque = j * omega_dot + rowwise_cross(omega, j * omega)
    x0 = np.concatenate((pos, np.stack((phi, theta, psi), -1), vel, deta), axis=1)
    u0 = np.concatenate((thrust[:, None], torque), axis=1)
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u0))):
        raise ValueError("the trajectory's flat outputs are not finite")
    return FlatReference(np.asarray(t, dtype=float), x0, u0, acc, eta_ddot, omega, omega_dot)


def sample_times(trajectory: Trajectory, dt_s: float, duration_s: float | None) -> np.ndarray:
    duration = trajectory.duration_s if duration_s is None else float(duration_s)
    n = int(round(duration / dt_s))
    if n < 1:
        raise ValueError(f"duration {duration} s is shorter than one schedule step ({dt_s} s)")
    return np.arange(n + 1) * dt_s


def reference_trajectory(
    airframe: Airframe, trajectory: Trajectory, dt_s: float, duration_s: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, X0, U0)``: the flat reference sampled at ``t_k = k dt_s``, ``k = 0 .. N``.

    ``N = round(duration_s / dt_s)`` (``duration_s`` defaults to the trajectory's). Each
    sample is the trajectory's ``reference(t_k)`` (the active segment's one-sided values
    at a boundary, the hold after the end) mapped through flatness (see
    :func:`flat_reference`).
    """
    t = sample_times(trajectory, dt_s, duration_s)
    ref = flat_reference(airframe, sample_flat_outputs(trajectory, t), t)
    return ref.t, ref.x0, ref.u0
