"""Time-varying LQR along a flat reference trajectory (seed 000, "LQR Tracking").

Seed 000's recipe, done at design time and then gain-scheduled:

1. the reference ``x0(t), u0(t)`` from differential flatness of the trajectory's flat
   outputs (position .. snap, yaw): :func:`reference_trajectory`;
2. the 12-state Euler-angle model of seed 000 eq. 3 linearised about it, analytically:
   :func:`linearize` (``A(t), B(t)``);
3. the Riccati equation integrated backwards from ``S(t_f) = Q_f``, here as the discrete
   recursion on the zero-order-hold discretisation at the schedule rate (100 Hz by
   default): :meth:`TVLQRDesign.solve` stores ``K_k`` (4x12) for every interval;
4. while flying (:class:`TVLQR`, 500 Hz), ``u = u0(t) - K_k (x - x0(t))`` with the gain
   switched every ``1 / rate_hz`` ("gain scheduling").

State and input are those of :mod:`flightctl.controllers.lqr` and
:data:`flightctl.design.STATE_NAMES`: ``x = [x y z roll pitch yaw vx vy vz droll dpitch dyaw]``
(world position, Z-Y-X Euler angles, world velocity, Euler-angle *rates*) and
``u = [T, tau_roll, tau_pitch, tau_yaw]`` (collective thrust along body z, N, and body
torques, N m; the hover LQR's first input is ``T - m g``, which only shifts ``u0``).

Model (seed 000 eq. 3, written with matrices; frames of :mod:`sim_bridge.rotation`)::

    p' = v
    v' = (T / m) R(eta) e3 - g e3                      (no drag: the seeds model none)
    omega = W(eta) eta'                                 (body rates from Euler rates)
    omega' = J^-1 (tau - omega x J omega)               (Euler's rigid-body equations)
    eta'' = W^-1 (omega' - W' eta')

    W = [[1, 0, -s_theta], [0, c_phi, s_phi c_theta], [0, -s_phi, c_phi c_theta]]

At hover the Jacobians reduce to :func:`flightctl.design.hover_linearization` exactly.

Decisions (measured in ``tests/test_tvlqr.py`` and ``benchmarks/bench_tvlqr.py``):

* The reference attitude is that of :func:`~flightctl.controllers.base.thrust_vector_attitude`
  (body z along the thrust, ``b2 = b3 x (cos yaw, sin yaw, 0)``), the convention every
  controller of this stack shares. Its Euler angles, Euler rates and Euler accelerations
  are derived analytically from the flat outputs up to snap (no finite differences): the
  body frame ``[b1 b2 b3]`` and its first two time derivatives give ``omega`` and
  ``omega'`` exactly. :func:`~flightctl.controllers.base.jerk_body_rates` gives the same
  ``p, q``; its ``r = yaw_rate b3_z`` is the usual approximation and is *not* used (it
  misses ``r = b1' . b2`` terms of order tilt x tilt rate, which would make ``x0, u0``
  inconsistent with the model).
* The nominal between schedule samples is interpolated: cubic Hermite for position and
  velocity (their exact derivatives, velocity and acceleration, are stored), linear for
  angles, Euler rates and ``u0``. At 100 Hz the position interpolation error is below
  1e-9 m on the shipped trajectories (linear would be up to 2.6e-5 m, a third of the
  hover LQR's whole quintic-circle error); re-evaluating flatness every tick would cost
  more than the rest of the tick.
* The discretisation is the exact zero-order hold, ``expm([[A, B], [0, 0]] dt)``, by a
  batched series (:func:`_zoh_series`, equal to ``scipy.linalg.expm`` to 1e-15 and 3-4x
  faster); ``method="expm"`` runs scipy's, ``method="euler"`` the first-order
  ``I + A dt, B dt``. At 100 Hz first order moves the gains by 2.8 % of the largest
  entry and the closed-loop RMSE by -2.5 .. +2.5 % (benchmark: better on the smooth
  trajectories, worse on the constant-rate circle); it saves ~5 ms of ~30, so the exact
  hold stays the default (and keeps ``K_0 -> dlqr_gain`` exact).
* The cost is discretised as ``Q dt, R dt`` so that ``P_k`` stays in the units of the
  continuous cost-to-go ``S(t)``; the default ``Q_f`` is the hover CARE solution (the
  cost-to-go of the hover LQR that takes over after the horizon). A constant ``Q, R``
  scale leaves ``K`` unchanged, so over a long hover horizon ``K_0`` equals
  :func:`flightctl.design.dlqr_gain` at the schedule rate. (At 100 Hz that gain is ~20 %
  softer than the CARE gain: it assumes the input held for 10 ms. Scheduling at 500 Hz
  changes the tracking by ~1 %, so 100 Hz stays.)

Measured against the hover LQR (same weights, both with integral action): 4x lower RMSE
on the quintic circle (0.005 s motors; 2x at 0.072 s), equal on the constant-rate circle
(its velocity steps at 0 and T dominate; lower after 2 s), and 1.4x *higher* on the
diamond with the shipped ``Q``: ``Q_z = 16 Q_x,y``, and on tilted legs the exact
linearisation lets roll and pitch act on z, so the optimal gain spends horizontal error
on vertical error, which the unmodelled thrust lag keeps producing.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from flightctl.controllers.base import euler_angles_and_rates
from flightctl.controllers.lqr import LQR, flat_reference_state
from flightctl.design import hover_linearization
from flightctl.trajectories import Trajectory
from flightctl.types import Reference, VehicleState, Wrench
from sim_bridge.airframe import Airframe
from sim_bridge.rotation import quat_multiply, wrap_pi

#: The seed's input weights (seed 001 ``R = diag(0.1, 1, 1, 1)``, as ``params/gains.yaml``).
DEFAULT_R_DIAG = (0.1, 1.0, 1.0, 1.0)
#: A reference further than this from the schedule's nominal position is not the
#: trajectory the gains were designed for: fall back to the hover LQR on ``reference``.
SCHEDULE_TOLERANCE_M = 0.5
#: Above this reference pitch the Euler-angle model (singular at 90 deg) is refused.
MAX_REFERENCE_PITCH_RAD = math.radians(80.0)
_SCHEDULE_TOLERANCE_SQ = SCHEDULE_TOLERANCE_M * SCHEDULE_TOLERANCE_M
#: Setpoint mode: the grid of operating points the held reference's gain is designed on
#: (attitude, rad, and thrust, a fraction of the weight), and how many designs are kept.
#: A reference is at most half a cell from its grid point: measured 0.7 % of the gain's
#: largest entry at the circle helix's 2.3 deg tilt and 1.3 % at 20 deg, where the gain
#: differs from hover's by 2.9 % and 38 %; half a thrust cell (5 % of the weight) moves it
#: by 0.05 % at small tilt and 0.55 % at 20 deg. Yaw is not a coordinate (see TVLQR._update_held).
HELD_GRID_RAD = 0.02
HELD_GRID_THRUST = 0.1
HELD_CACHE_SIZE = 4096
#: Deferred designs (``defer_held_designs``): while a cell waits for its design, the nearest
#: designed cell within this many cells on each axis flies (see TVLQR._held_stand_in).
HELD_STAND_IN_CELLS = 2
_MISSING = object()
#: The grid offsets a stand-in is looked for at, nearest first (Euclidean in cells; ties in
#: a fixed order, so a flight is reproducible).
_STAND_IN_OFFSETS = tuple(sorted(
    ((i, j, k) for i in range(-HELD_STAND_IN_CELLS, HELD_STAND_IN_CELLS + 1)
     for j in range(-HELD_STAND_IN_CELLS, HELD_STAND_IN_CELLS + 1)
     for k in range(-HELD_STAND_IN_CELLS, HELD_STAND_IN_CELLS + 1) if (i, j, k) != (0, 0, 0)),
    key=lambda d: (d[0] * d[0] + d[1] * d[1] + d[2] * d[2], d)))


# --- the model ---------------------------------------------------------------------------


def _inertia(airframe: Airframe) -> np.ndarray:
    return np.asarray(airframe.inertia_kg_m2, dtype=float)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (np.cross is slow on small batches)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx), axis=-1)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` for (..., 3) -> (..., 3, 3)."""
    z = np.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        (np.stack((z, -w, y), -1), np.stack((w, z, -x), -1), np.stack((-y, x, z), -1)), -2
    )


def _rows(*rows) -> np.ndarray:
    """Stack nested lists of equally shaped arrays (or scalars) into (..., 3, 3)."""
    return np.stack([np.stack(np.broadcast_arrays(*r), -1) for r in rows], -2)


def euler_rate_matrix(phi: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``W(eta)`` with ``omega_body = W eta'`` (Z-Y-X angles), shape (..., 3, 3)."""
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    one, zero = np.ones_like(phi), np.zeros_like(phi)
    return _rows((one, zero, -st), (zero, cf, sf * ct), (zero, -sf, cf * ct))


def _inverse_euler_rate_matrix(sf, cf, st, ct) -> np.ndarray:
    one, zero = np.ones_like(sf), np.zeros_like(sf)
    return _rows((one, sf * st / ct, cf * st / ct), (zero, cf, -sf), (zero, sf / ct, cf / ct))


def _thrust_axis(sf, cf, st, ct, sp, cp) -> np.ndarray:
    """Body z axis in the world frame, ``R(eta) e3`` (seed 000 eq. 3 velocity rows)."""
    return np.stack((cp * st * cf + sp * sf, sp * st * cf - cp * sf, ct * cf), -1)


def dynamics(airframe: Airframe, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``x' = f(x, u)`` of the 12-state Euler-angle model (rows of ``x, u`` may be batched).

    Written directly from the equations in the module docstring (``W`` inverted by a
    linear solve), independently of :func:`linearize`, so each checks the other.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    m, g = airframe.mass_kg, airframe.gravity_m_s2
    j = _inertia(airframe)
    phi, theta, psi = x[..., 3], x[..., 4], x[..., 5]
    deta = x[..., 9:12]
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    b3 = _thrust_axis(sf, cf, st, ct, np.sin(psi), np.cos(psi))
    accel = (u[..., 0] / m)[..., None] * b3
    accel[..., 2] -= g
    w = euler_rate_matrix(phi, theta)
    dphi, dtheta = deta[..., 0], deta[..., 1]
    zero = np.zeros_like(phi)
    w_dot = _rows(
        (zero, zero, -ct * dtheta),
        (zero, -sf * dphi, cf * ct * dphi - sf * st * dtheta),
        (zero, -cf * dphi, -sf * ct * dphi - cf * st * dtheta),
    )
    omega = np.einsum("...ij,...j->...i", w, deta)
    omega_dot = (u[..., 1:4] - _cross(omega, j * omega)) / j
    rhs = omega_dot - np.einsum("...ij,...j->...i", w_dot, deta)
    eta_ddot = np.linalg.solve(w, rhs[..., None])[..., 0]
    return np.concatenate((x[..., 6:9], deta, accel, eta_ddot), axis=-1)


def linearize(airframe: Airframe, x0: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians ``A = df/dx``, ``B = df/du`` at ``(x0, u0)``.

    ``x0`` is (12,) or (N, 12), ``u0`` (4,) or (N, 4); returns (12, 12) and (12, 4) or
    (N, 12, 12) and (N, 12, 4), vectorised over N. With ``c = omega' - W' eta'`` and
    ``eta'' = W^-1 c``::

        d eta''/d eta_i  = W^-1 (dc/d eta_i - W_i eta'')           (i = roll, pitch)
        dc/d eta_i       = -J^-1 M W_i eta' - (dW'/d eta_i) eta'
        d eta''/d eta'   = W^-1 (-J^-1 M W - W' - [W_roll eta', W_pitch eta', 0])
        d eta''/d tau    = W^-1 J^-1
        M = d(omega x J omega)/d omega = [omega]x J - [J omega]x

    (``W_i = dW/d eta_i``; ``W`` does not depend on yaw.)
    """
    x0 = np.asarray(x0, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    single = x0.ndim == 1
    x0 = np.atleast_2d(x0)
    u0 = np.atleast_2d(u0)
    n = x0.shape[0]
    m = airframe.mass_kg
    j = _inertia(airframe)
    phi, theta, psi = x0[:, 3], x0[:, 4], x0[:, 5]
    deta = x0[:, 9:12]
    dphi, dtheta = deta[:, 0], deta[:, 1]
    thrust_acc = u0[:, 0] / m
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    sp, cp = np.sin(psi), np.cos(psi)
    zero = np.zeros_like(phi)

    a = np.zeros((n, 12, 12))
    b = np.zeros((n, 12, 4))
    idx = np.arange(3)
    a[:, idx, idx + 6] = 1.0
    a[:, idx + 3, idx + 9] = 1.0

    # Translation: v' = (T/m) b3(eta) - g e3.
    db3_dphi = np.stack((-cp * st * sf + sp * cf, -sp * st * sf - cp * cf, -ct * sf), -1)
    db3_dtheta = np.stack((cp * ct * cf, sp * ct * cf, -st * cf), -1)
    db3_dpsi = np.stack((-sp * st * cf + cp * sf, cp * st * cf + sp * sf, zero), -1)
    a[:, 6:9, 3] = thrust_acc[:, None] * db3_dphi
    a[:, 6:9, 4] = thrust_acc[:, None] * db3_dtheta
    a[:, 6:9, 5] = thrust_acc[:, None] * db3_dpsi
    b[:, 6:9, 0] = _thrust_axis(sf, cf, st, ct, sp, cp) / m

    # Rotation.
    w = _rows((1.0 + zero, zero, -st), (zero, cf, sf * ct), (zero, -sf, cf * ct))
    w_inv = _inverse_euler_rate_matrix(sf, cf, st, ct)
    w_phi = _rows((zero, zero, zero), (zero, -sf, cf * ct), (zero, -cf, -sf * ct))
    w_theta = _rows((zero, zero, -ct), (zero, zero, -sf * st), (zero, zero, -cf * st))
    w_phiphi = _rows((zero, zero, zero), (zero, -cf, -sf * ct), (zero, sf, -cf * ct))
    w_phitheta = _rows((zero, zero, zero), (zero, zero, -cf * st), (zero, zero, sf * st))
    w_thetatheta = _rows((zero, zero, st), (zero, zero, -sf * ct), (zero, zero, -cf * ct))
    dphi3, dtheta3 = dphi[:, None, None], dtheta[:, None, None]
    w_dot = w_phi * dphi3 + w_theta * dtheta3
    w_dot_phi = w_phiphi * dphi3 + w_phitheta * dtheta3  # d(W')/d roll
    w_dot_theta = w_phitheta * dphi3 + w_thetatheta * dtheta3  # d(W')/d pitch

    def mv(mat, vec):
        return np.einsum("nij,nj->ni", mat, vec)

    omega = mv(w, deta)
    j_omega = j * omega
    omega_dot = (u0[:, 1:4] - _cross(omega, j_omega)) / j
    eta_ddot = mv(w_inv, omega_dot - mv(w_dot, deta))
    gyro = _skew(omega) * j[None, None, :] - _skew(j_omega)  # M, (n, 3, 3)
    j_inv_gyro = gyro / j[None, :, None]  # J^-1 M
    for i, (w_i, w_dot_i) in enumerate(((w_phi, w_dot_phi), (w_theta, w_dot_theta))):
        dc = -mv(j_inv_gyro, mv(w_i, deta)) - mv(w_dot_i, deta)
        a[:, 9:12, 3 + i] = mv(w_inv, dc - mv(w_i, eta_ddot))
    d_rate = np.zeros((n, 3, 3))
    d_rate[:, :, 0] = mv(w_phi, deta)
    d_rate[:, :, 1] = mv(w_theta, deta)
    a[:, 9:12, 9:12] = w_inv @ (-(j_inv_gyro @ w) - w_dot - d_rate)
    b[:, 9:12, 1:4] = w_inv / j[None, None, :]
    if single:
        return a[0], b[0]
    return a, b


# --- the reference from differential flatness -------------------------------------------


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
    dn = _dot(e, dv)
    de = (dv - dn[:, None] * e) / n[:, None]
    ddn = _dot(de, dv) + _dot(e, ddv)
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
    j = _inertia(airframe)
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
    v2 = _cross(b3, c)
    if not np.all(np.linalg.norm(v2, axis=-1) > 1e-6):
        raise ValueError("the thrust points along the heading (pitch 90 deg): the yaw is undefined there")
    dv2 = _cross(db3, c) + _cross(b3, dc)
    ddv2 = _cross(ddb3, c) + 2.0 * _cross(db3, dc) + _cross(b3, ddc)
    b2, db2, ddb2, _ = _unit_and_derivatives(v2, dv2, ddv2)
    b1 = _cross(b2, b3)
    db1 = _cross(db2, b3) + _cross(b2, db3)
    ddb1 = _cross(ddb2, b3) + 2.0 * _cross(db2, db3) + _cross(b2, ddb3)
    # b_i' = omega x b_i (omega in the world frame, components p, q, r along b1, b2, b3).
    p = -_dot(db3, b2)
    q = _dot(db3, b1)
    r = _dot(db1, b2)
    omega = np.stack((p, q, r), -1)
    omega_dot = np.stack(
        (-_dot(ddb3, b2) - _dot(db3, db2), _dot(ddb3, b1) + _dot(db3, db1), _dot(ddb1, b2) + _dot(db1, db2)), -1
    )
    # Z-Y-X Euler angles of R = [b1 b2 b3].
    phi = np.arctan2(b2[:, 2], b3[:, 2])
    theta = np.arcsin(np.clip(-b1[:, 2], -1.0, 1.0))
    psi = np.arctan2(b1[:, 1], b1[:, 0])
    if np.any(np.abs(theta) > MAX_REFERENCE_PITCH_RAD):
        raise ValueError("the reference pitch exceeds 80 deg; the Euler-angle model is singular at 90 deg")
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    w_inv = _inverse_euler_rate_matrix(sf, cf, st, ct)
    deta = np.einsum("nij,nj->ni", w_inv, omega)
    dphi, dtheta = deta[:, 0], deta[:, 1]
    w_dot = _rows(
        (zero, zero, -ct * dtheta),
        (zero, -sf * dphi, cf * ct * dphi - sf * st * dtheta),
        (zero, -cf * dphi, -sf * ct * dphi - cf * st * dtheta),
    )
    eta_ddot = np.einsum("nij,nj->ni", w_inv, omega_dot - np.einsum("nij,nj->ni", w_dot, deta))
    torque = j * omega_dot + _cross(omega, j * omega)
    x0 = np.concatenate((pos, np.stack((phi, theta, psi), -1), vel, deta), axis=1)
    u0 = np.concatenate((thrust[:, None], torque), axis=1)
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(u0))):
        raise ValueError("the trajectory's flat outputs are not finite")
    return FlatReference(np.asarray(t, dtype=float), x0, u0, acc, eta_ddot, omega, omega_dot)


def _sample_times(trajectory: Trajectory, dt_s: float, duration_s: float | None) -> np.ndarray:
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
    t = _sample_times(trajectory, dt_s, duration_s)
    ref = flat_reference(airframe, sample_flat_outputs(trajectory, t), t)
    return ref.t, ref.x0, ref.u0


# --- design ------------------------------------------------------------------------------


DISCRETIZATIONS = ("zoh", "expm", "euler")


def _zoh_series(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold by the truncated series, batched, with scaling and squaring.

    ``expm([[A, B], [0, 0]] h) = [[e^Ah, Phi B h], [0, I]]`` with
    ``Phi = sum_k (A h)^k / (k+1)!`` (Horner), ``e^Ah = I + A h Phi``. The series is cut
    where the next term is below double precision for the largest ``|A h|`` of the batch
    (``h = dt / 2^s`` with ``|A h| <= 0.5``), then squared back ``s`` times:
    ``A_2h = A_h A_h``, ``B_2h = A_h B_h + B_h``. Same result as ``scipy.linalg.expm``
    of the augmented matrix (to ~1e-15) at a tenth of the cost, since the rows of ``B``
    (``1/I ~ 7e4``) do not enter the truncation error.
    """
    nx = a.shape[-1]
    eye = np.eye(nx)
    norm = float(np.abs(a).sum(axis=-1).max()) * dt_s if a.size else 0.0  # max inf-norm
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    h = dt_s / 2.0**squarings
    mh = a * h
    norm_h = norm / 2.0**squarings
    terms, bound = 1, norm_h
    while bound > 1e-17 and terms < 30:  # next term ~ |Ah|^(n+1) / (n+2)!
        terms += 1
        bound *= norm_h / (terms + 1)
    phi = np.broadcast_to(eye, a.shape).copy()
    for k in range(terms, 0, -1):
        phi = mh @ phi
        phi /= k + 1
        phi += eye
    ad = mh @ phi
    ad += eye
    bd = (phi @ b) * h
    for _ in range(squarings):
        bd = ad @ bd + bd
        ad = ad @ ad
    return ad, bd


def discretize(a: np.ndarray, b: np.ndarray, dt_s: float, method: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
    """``(A_d, B_d)`` of (batched) ``A, B`` over ``dt_s``.

    ``"zoh"``: zero-order hold by the series (:func:`_zoh_series`); ``"expm"``: the same
    with ``scipy.linalg.expm`` of the augmented matrix (the reference); ``"euler"``: first
    order, ``I + A dt`` and ``B dt``.
    """
    nx, nu = a.shape[-1], b.shape[-1]
    if method == "zoh":
        return _zoh_series(a, b, dt_s)
    if method == "expm":
        import scipy.linalg

        aug = np.zeros((*a.shape[:-2], nx + nu, nx + nu))
        aug[..., :nx, :nx] = a * dt_s
        aug[..., :nx, nx:] = b * dt_s
        e = scipy.linalg.expm(aug)
        return e[..., :nx, :nx], e[..., :nx, nx:]
    if method == "euler":
        return np.eye(nx) + a * dt_s, b * dt_s
    raise ValueError(f"unknown discretisation {method!r}; use one of {', '.join(DISCRETIZATIONS)}")


def riccati_recursion(
    ad: np.ndarray, bd: np.ndarray, qd: np.ndarray, rd: np.ndarray, p_final: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Backward discrete Riccati recursion over ``N`` steps from ``P_N = p_final``.

    With ``P = P_{k+1}``: ``K_k = (R + B^T P B)^-1 B^T P A`` (a Cholesky solve, never an
    inverse) and ``P_k = Q + A^T (P A - P B K_k)``, symmetrised. Returns ``K`` (N, nu, nx)
    and ``P_0``.

    The solve is LAPACK ``?posv``, the routine ``scipy.linalg.solve(..., assume_a="pos")``
    runs, called directly: scipy's wrapper spends ~30 us per call checking arguments
    (3/4 of the whole recursion at 1000 steps), the 4x4 solve itself ~2 us. If ``?posv``
    reports the matrix not positive definite, that step falls back to
    ``scipy.linalg.solve`` (general LU).
    """
    import scipy.linalg

    n, nx, nu = ad.shape[0], ad.shape[1], bd.shape[2]
    (posv,) = scipy.linalg.get_lapack_funcs(("posv",), (ad,))
    gains = np.empty((n, nu, nx))
    p = np.array(p_final, dtype=float)
    a_t = np.ascontiguousarray(ad.transpose(0, 2, 1))
    b_t = np.ascontiguousarray(bd.transpose(0, 2, 1))
    for k in range(n - 1, -1, -1):
        a, b, bt = ad[k], bd[k], b_t[k]
        btp = bt @ p  # B^T P = (P B)^T
        pa = p @ a
        g = bt @ pa  # B^T P A
        s = btp @ b
        s += rd
        _, kk, info = posv(s, g)
        if info != 0:
            kk = scipy.linalg.solve(rd + btp @ b, g)
        gains[k] = kk
        pa -= btp.T @ kk
        p = a_t[k] @ pa
        p += p.T
        p *= 0.5
        p += qd
    return gains, p


@dataclass
class TVLQRDesign:
    """A solved gain schedule: ``gains[k]`` is used on ``[t_k, t_k+1)``, ``k < N``."""

    airframe: Airframe
    rate_hz: float
    reference: FlatReference
    gains: np.ndarray  # (N, 4, 12)
    hover_gain: np.ndarray  # (4, 12): the CARE gain used beyond the horizon
    q: np.ndarray
    r: np.ndarray
    q_final: np.ndarray
    p0: np.ndarray
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return self.reference.t

    @property
    def x0(self) -> np.ndarray:
        return self.reference.x0

    @property
    def u0(self) -> np.ndarray:
        return self.reference.u0

    @property
    def horizon_s(self) -> float:
        return len(self.gains) / self.rate_hz

    @classmethod
    def solve(
        cls,
        airframe: Airframe,
        trajectory: Trajectory,
        q_diag,
        r_diag=DEFAULT_R_DIAG,
        qf_diag=None,
        rate_hz: float = 100.0,
        duration_s: float | None = None,
        *,
        method: str = "zoh",
    ) -> TVLQRDesign:
        """Linearise about the flat reference, discretise, recurse back from ``Q_f``.

        ``qf_diag=None``: ``Q_f`` is the hover CARE solution ``P`` (python-control ``lqr``)
        for ``Q, R``; its gain is ``hover_gain``, used after the horizon. ``duration_s``
        defaults to the trajectory's. ``timings_s`` has the wall time of each stage:
        ``reference`` (sampling and flatness), ``linearization``, ``discretization``,
        ``hover_care`` and ``riccati``.
        """
        import control

        clock = time.perf_counter
        t_start = clock()
        dt = 1.0 / rate_hz
        q = np.diag(np.asarray(q_diag, dtype=float))
        r = np.diag(np.asarray(r_diag, dtype=float))
        t = _sample_times(trajectory, dt, duration_s)
        ref = flat_reference(airframe, sample_flat_outputs(trajectory, t), t)
        t_ref = clock()
        a, b = linearize(airframe, ref.x0[:-1], ref.u0[:-1])
        t_lin = clock()
        ad, bd = discretize(a, b, dt, method)
        t_disc = clock()
        a_h, b_h = hover_linearization(airframe)
        k_h, p_h, _ = control.lqr(a_h, b_h, q, r)
        q_final = np.asarray(p_h, dtype=float) if qf_diag is None else np.diag(np.asarray(qf_diag, dtype=float))
        t_care = clock()
        gains, p0 = riccati_recursion(ad, bd, q * dt, r * dt, q_final)
        t_end = clock()
        return cls(
            airframe=airframe,
            rate_hz=float(rate_hz),
            reference=ref,
            gains=gains,
            hover_gain=np.asarray(k_h, dtype=float),
            q=q,
            r=r,
            q_final=q_final,
            p0=p0,
            timings_s={
                "reference": t_ref - t_start,
                "linearization": t_lin - t_ref,
                "discretization": t_disc - t_lin,
                "hover_care": t_care - t_disc,
                "riccati": t_end - t_care,
                "total": t_end - t_start,
            },
        )


# --- the controller ----------------------------------------------------------------------


class TVLQR:
    """Gain-scheduled time-varying LQR along one trajectory, one loop at the attitude rate.

    Without a trajectory (``trajectory=None``: the service, which flies setpoints whose
    future it does not know) it holds each reference as the LTV MPC does: see
    :meth:`_update_held`. Its gains are then designed as the grid cells they are scheduled
    on are first flown: inside :meth:`update` by default, or, with
    ``defer_held_designs=True`` (the service), by the owner off the tick through
    :meth:`pending_designs`, :meth:`design_held` and :meth:`store_held`.

    ``u = u0(t) - K_k (x - x0(t))`` with ``k = floor(t rate_hz)`` (clamped at 0; the hover
    CARE gain and the final hold after the horizon). The nominal ``x0, u0`` comes from the
    stored schedule (the gains are only valid along it), interpolated between samples
    (Hermite for position and velocity, linear otherwise). The ``reference`` argument is
    used for two things only:

    * if its position is unset or further than ``SCHEDULE_TOLERANCE_M`` (0.5 m) from the
      schedule's nominal position at ``t``, this is not the trajectory the schedule was
      designed for, and the tick is the hover LQR's (same weights and guards) on
      ``reference``;
    * its acceleration minus the schedule's is an acceleration offset (what
      :class:`~flightctl.controllers.integral.IntegralAction` adds, so integral action
      works when this controller is wrapped like the others), turned to first order into
      thrust ``m b3 . da`` and the roll/pitch offset that turns ``b3`` by
      ``(da - b3 (b3 . da)) m / T``. On the schedule's own trajectory it is only the
      interpolation error of the stored acceleration (<= 6e-4 m/s^2 at 100 Hz).

    Guards, as :class:`~flightctl.controllers.lqr.LQR`: the position error is clamped
    (``max_position_error_m``); the translational part of the roll/pitch torques, read as
    an attitude offset from the nominal, is kept inside the tilt cone; the thrust is scaled
    by ``b3z_lin b3z / max(b3z^2, cos^2 tilt_max)`` (zero when inverted), where ``b3z_lin``
    is the vertical thrust fraction the linear model predicts (first order about the
    nominal). This keeps the vertical part of the thrust the linear model asked for; about
    hover it is ``lqr.py``'s ``1 / cos tilt`` rule; ``lqr.py``'s ``cos_ref / cos tilt``
    would count the first-order tilt effect twice (the gain already has it) and measured
    1.3x the RMSE on the diamond. Unlike ``lqr.py`` no gyroscopic term is added: ``u0``
    has ``omega x J omega`` and the linearisation its variation.
    """

    name = "tvlqr"

    def __init__(
        self,
        airframe: Airframe,
        trajectory: Trajectory | None,
        q_diag=None,
        r_diag=None,
        *,
        rate_hz: float = 100.0,
        tilt_max_rad: float = math.radians(35.0),
        max_position_error_m: float = 1.0,
        qf_diag=None,
        duration_s: float | None = None,
        method: str = "zoh",
        defer_held_designs: bool = False,
    ) -> None:
        if q_diag is None:
            from flightctl.params import load_flight_params  # lazy: params imports controllers

            q_diag = load_flight_params().lqr.q_diag
        if r_diag is None:
            r_diag = DEFAULT_R_DIAG
        self.airframe = airframe
        self.trajectory = trajectory
        self.rate_hz = float(rate_hz)
        self.max_position_error_m = max_position_error_m
        self.tilt_max_rad = tilt_max_rad
        self._cos_tilt_max_sq = math.cos(tilt_max_rad) ** 2
        self._max_err_sq = max_position_error_m * max_position_error_m
        self._mass = airframe.mass_kg
        self.hover = LQR(
            airframe, tuple(q_diag), tuple(r_diag), max_position_error_m=max_position_error_m, tilt_max_rad=tilt_max_rad
        )
        self._q, self._r = np.diag(np.asarray(q_diag, dtype=float)), np.diag(np.asarray(r_diag, dtype=float))
        self._held_gains: dict[tuple[int, int, int], tuple | None] = {}
        #: Setpoint mode: False designs a cell's gain inside update(), on the tick that first
        #: flies it (in-process flights without an owner); True queues it for the owner (the
        #: service's daemon, which sets this before the controller flies), see pending_designs.
        self.defer_held_designs = defer_held_designs
        self._held_pending: dict[tuple[int, int, int], tuple | None] = {}  # queued cell -> its stand-in gains
        self.held_designs = 0  # setpoint mode: gains designed so far (grid points flown)
        self.held_design_failures = 0  # of which had no DARE solution (the hover gain flew there)
        if trajectory is None:  # setpoint mode (the service): the reference is held, see _update_held
            self.design = None
            return
        self.design = TVLQRDesign.solve(
            airframe, trajectory, q_diag, r_diag, qf_diag, rate_hz, duration_s, method=method
        )
        d = self.design
        ref = d.reference
        # Per sample: x0 (12), u0 (4), flat acceleration (3), dt * (v, a) slopes for Hermite.
        dt = 1.0 / rate_hz
        slopes = dt * np.concatenate((ref.x0[:, 6:9], ref.accel), axis=1)
        table = np.concatenate((ref.x0, ref.u0, ref.accel, slopes), axis=1)
        self._samples = tuple(tuple(float(v) for v in row) for row in table)
        self._gains = tuple(self._gain_entry(k) for k in d.gains)
        self._hover_gain = self._gain_entry(d.hover_gain)
        self._n = len(self._gains)
        # After the horizon: hold the last nominal position and yaw, at rest, hover thrust.
        last = table[-1]
        hold = np.zeros_like(last)
        hold[[0, 1, 2, 5]] = last[[0, 1, 2, 5]]
        hold[12] = airframe.mass_kg * airframe.gravity_m_s2
        self._final = tuple(float(v) for v in hold)

    @staticmethod
    def _gain_entry(k: np.ndarray) -> tuple:
        """Rows split into translational (x y z vx vy vz) and rotational parts, as tuples,
        and the roll/pitch angle gains of the tilt guard."""
        trans = tuple(tuple(float(row[i]) for i in (0, 1, 2, 6, 7, 8)) for row in k)
        rot = tuple(tuple(float(row[i]) for i in (3, 4, 5, 9, 10, 11)) for row in k)
        return trans, rot, float(k[1, 3]), float(k[2, 4])

    @property
    def off_tick_designer(self) -> TVLQR | None:
        """This controller if it has design work an owner may do off the tick (setpoint mode:
        :meth:`pending_designs`), else None; :class:`~flightctl.pipeline.ControlPipeline`
        reads it (through wrappers) into ``pipeline.designer``."""
        return self if self.design is None else None

    @property
    def gain_matrix(self) -> np.ndarray:
        """The hover gain (what :class:`LQR` exposes); the schedule is ``design.gains``."""
        return self.hover.gain_matrix if self.design is None else self.design.hover_gain

    def reset(self) -> None:
        self.hover.reset()

    def gain_at(self, t_s: float) -> np.ndarray:
        """The 4x12 gain the controller uses at ``t_s`` (along a known trajectory)."""
        if self.design is None:
            raise ValueError("setpoint mode: the gain follows the reference, not the time")
        k = int(t_s * self.rate_hz + 1e-9) if t_s > 0.0 else 0
        return self.design.gains[k] if k < self._n else self.design.hover_gain

    def update(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench:
        if self.design is None:
            return self._update_held(t_s, state, reference)
        s = t_s * self.rate_hz + 1e-9
        if 0.0 < s < self._n:
            k = int(s)
            return self._track(t_s, state, reference, s - k, self._samples[k], self._samples[k + 1], self._gains[k])
        if s < self._n:  # before the start: the first sample
            return self._track(t_s, state, reference, 0.0, self._samples[0], self._samples[0], self._gains[0])
        # after the horizon: the final hold and the hover gain
        return self._track(t_s, state, reference, 0.0, self._final, self._final, self._hover_gain)

    # --- setpoint mode: no known trajectory (the service) ---------------------------------

    def _update_held(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench:
        """The reference held: its flat state is the nominal (an equilibrium of the model with
        the reference acceleration as feed-forward, as the LTV MPC holds a setpoint), and
        the gain is the backward recursion's limit about it, the DARE gain of the model
        linearised there.

        The model is symmetric about the vertical, so the gain at yaw ``psi`` is the gain at
        yaw 0 turned by ``psi``: state and reference are turned into the reference's heading
        frame, where the operating point is the reference's roll, pitch and thrust alone.
        Gains are scheduled on a grid of those (``HELD_GRID_RAD``, ``HELD_GRID_THRUST`` of the
        weight), each designed when it is first flown (a DARE, 1.2-3 ms here) and kept (at
        most ``HELD_CACHE_SIZE``). By default the design runs here, on the tick that first
        flies the cell (that tick is late, once per grid point: fine in-process). With
        ``defer_held_designs`` (the service) this tick never designs: the cell is queued for
        the owner (:meth:`pending_designs`), and until its gain is stored (:meth:`store_held`)
        the cell flies a stand-in, the nearest designed cell's gain about this reference's own
        nominal (:meth:`_held_stand_in`; the hover LQR's tick if none is near). A reference that
        is not finite, or a grid point with no stabilising solution, is the hover LQR's tick."""
        hover = self.hover
        if reference.position_m is None:
            return hover.update(t_s, state, reference)
        psi = reference.yaw_rad
        if not (math.isfinite(psi) and all(math.isfinite(v) for v in reference.acceleration_m_s2)):
            return hover.update(t_s, state, reference)
        # world -> heading frame: a rotation by -psi about z (quaternion q_z(-psi) q)
        c, s = math.cos(psi), math.sin(psi)
        ch, sh = math.cos(0.5 * psi), math.sin(0.5 * psi)

        def turn(v):
            return None if v is None else (c * v[0] + s * v[1], c * v[1] - s * v[0], v[2])

        state_h = VehicleState(turn(state.position_m), turn(state.velocity_m_s),
                               quat_multiply((ch, 0.0, 0.0, -sh), state.attitude_q), state.body_rate_rad_s)
        acceleration = turn(reference.acceleration_m_s2)
        reference_h = Reference(turn(reference.position_m), turn(reference.velocity_m_s), acceleration,
                                turn(reference.jerk_m_s3), turn(reference.snap_m_s4), 0.0,
                                reference.yaw_rate_rad_s, reference.yaw_accel_rad_s2)
        af = self.airframe
        # The flat state of lqr.py: attitude from the acceleration (yaw 0 here), Euler rates
        # from the jerk (zero for a MAVLink setpoint, which has none) and the yaw rate.
        thrust, _, roll, pitch, yaw, droll, dpitch, dyaw, _, _ = flat_reference_state(
            af.mass_kg, af.gravity_m_s2, 0.1 * af.weight_n, acceleration, reference_h.jerk_m_s3,
            0.0, reference.yaw_rate_rad_s)
        px, py, pz = reference_h.position_m
        vx, vy, vz = reference_h.velocity_m_s or (0.0, 0.0, 0.0)
        ax, ay, az = acceleration
        sample = (px, py, pz, roll, pitch, yaw, vx, vy, vz, droll, dpitch, dyaw,
                  thrust, 0.0, 0.0, 0.0, ax, ay, az, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        cell = (round(roll / HELD_GRID_RAD), round(pitch / HELD_GRID_RAD),
                round(thrust / (HELD_GRID_THRUST * af.weight_n)))
        gains = self._held_gains.get(cell, _MISSING)
        if gains is _MISSING:
            if self.defer_held_designs:
                gains = self._held_pending.get(cell, _MISSING)
                if gains is _MISSING:  # queued for the owner; the stand-in flies meanwhile
                    gains = self._held_stand_in(cell)
                    self._held_pending[cell] = gains
                    if len(self._held_pending) > HELD_CACHE_SIZE:  # (an owner that never comes)
                        del self._held_pending[next(iter(self._held_pending))]
            else:
                gains = self.design_held(cell)
                self.store_held(cell, gains)
        if gains is None:
            return hover.update(t_s, state, reference)
        return self._track(t_s, state_h, reference_h, 0.0, sample, sample, gains)

    # --- setpoint mode: the owner's API for designs deferred off the tick --------------------

    def pending_designs(self) -> tuple[tuple[int, int, int], ...]:
        """The grid cells flown but not designed yet (deferred mode), oldest first: the work
        for :meth:`design_held` and :meth:`store_held`. Empty, and cheap, when there is none."""
        return tuple(self._held_pending) if self._held_pending else ()

    def design_held(self, cell: tuple[int, int, int]) -> tuple | None:
        """The gains of grid cell ``cell`` (:meth:`_held_design`), or None if the model has no
        stabilising solution there (the cell then flies the hover LQR). Pure: reads only the
        configuration fixed at construction (airframe, schedule rate, ``Q``, ``R``) and changes
        nothing, so the owner may run it in any thread; hand the result to :meth:`store_held`."""
        try:
            return self._held_design(cell)
        except (np.linalg.LinAlgError, ValueError):  # no stabilising solution there
            return None

    def store_held(self, cell: tuple[int, int, int], gains: tuple | None) -> None:
        """Keep :meth:`design_held`'s result for ``cell``: from the next :meth:`update` on the
        cell flies it. Call it in the thread that calls :meth:`update` (between ticks). A cell
        stored already keeps its first design; past ``HELD_CACHE_SIZE`` the oldest goes."""
        self._held_pending.pop(cell, None)
        held = self._held_gains
        if cell in held:
            return
        if gains is None:
            self.held_design_failures += 1
        else:
            self.held_designs += 1
        held[cell] = gains
        if len(held) > HELD_CACHE_SIZE:
            del held[next(iter(held))]  # the oldest

    def _held_stand_in(self, cell: tuple[int, int, int]) -> tuple | None:
        """What a queued cell flies until its own gain is stored: the gain of the nearest
        designed cell within ``HELD_STAND_IN_CELLS`` on each axis, else None (the hover LQR).

        A reference moves into a new cell from a neighbouring one, whose gain differs from
        the new cell's by about what the grid already allows within a cell (0.7-1.3 % of the
        largest entry per half attitude cell), flown about the new reference's own nominal;
        the hover LQR's tick is another controller (a CARE gain ~25 % stiffer than the 100 Hz
        DARE gain, its own thrust rule): a jump in, and one back out when the gain arrives.
        Measured in-process, the designs stored 1 tick (lockstep) or 3 ticks (real time)
        after they were queued: on a 0.5 m, 2.5 s circle (364 new cells in 4 s) the stand-in
        ticks' wrench differs from the designed gain's by 1.0e-4 N m on average against
        26e-4 for the hover LQR, and the RMSE is 194.7 / 209.4 mm against 253.3 / 347.5 (inline
        designs: 193.2); on the 12 s circle (17 cells) and the diamond (97) both stay within
        0.25 mm of the inline RMSE (the hover LQR's a little lower: it tracks those two a
        little better than this controller does), its deviation from the designed wrench 2x
        and 9x the stand-in's. Found once per cell, on the tick that queues it (at most
        ``len(_STAND_IN_OFFSETS)`` = 124 lookups)."""
        held = self._held_gains
        i, j, k = cell
        for di, dj, dk in _STAND_IN_OFFSETS:
            gains = held.get((i + di, j + dj, k + dk))
            if gains is not None:
                return gains
        return None

    def _held_design(self, cell: tuple[int, int, int]) -> tuple:
        """The DARE gain (``Q dt, R dt`` at the schedule rate, as the recursion) of the model
        linearised at the grid point ``cell``: the roll, pitch and thrust of the cell's
        centre, yaw 0, at rest. Raises if there is no stabilising solution; changes nothing."""
        import scipy.linalg

        x0 = np.zeros((1, 12))
        x0[0, 3:5] = cell[0] * HELD_GRID_RAD, cell[1] * HELD_GRID_RAD
        u0 = np.array([[cell[2] * HELD_GRID_THRUST * self.airframe.weight_n, 0.0, 0.0, 0.0]])
        dt = 1.0 / self.rate_hz
        ad, bd = discretize(*linearize(self.airframe, x0, u0), dt)
        qd, rd = self._q * dt, self._r * dt
        p = scipy.linalg.solve_discrete_are(ad[0], bd[0], qd, rd)
        k = np.linalg.solve(rd + bd[0].T @ p @ bd[0], bd[0].T @ p @ ad[0])
        if not np.all(np.isfinite(k)):
            raise ValueError("the DARE gain is not finite")
        return self._gain_entry(k)

    def _track(self, t_s: float, state: VehicleState, reference: Reference, f: float, lo: tuple, hi: tuple,
               gains: tuple) -> Wrench:
        """``u = u0 - K (x - x0)`` about the nominal ``f`` of the way from sample ``lo`` to ``hi``."""
        (k0, k1, k2, k3), (r0, r1, r2, r3), roll_gain, pitch_gain = gains
        (px_a, py_a, pz_a, roll_a, pitch_a, yaw_a, vx_a, vy_a, vz_a, droll_a, dpitch_a, dyaw_a,
         thrust_a, tx_a, ty_a, tz_a, ax_a, ay_a, az_a, spx_a, spy_a, spz_a, svx_a, svy_a, svz_a) = lo
        (px_b, py_b, pz_b, roll_b, pitch_b, yaw_b, vx_b, vy_b, vz_b, droll_b, dpitch_b, dyaw_b,
         thrust_b, tx_b, ty_b, tz_b, ax_b, ay_b, az_b, spx_b, spy_b, spz_b, svx_b, svy_b, svz_b) = hi
        # Cubic Hermite for position (slopes v dt) and velocity (slopes a dt); linear otherwise.
        f2 = f * f
        h01 = f2 * (3.0 - 2.0 * f)
        h00 = 1.0 - h01
        h10 = f * (1.0 - f) * (1.0 - f)
        h11 = f2 * (f - 1.0)
        x0 = h00 * px_a + h01 * px_b + h10 * spx_a + h11 * spx_b
        y0 = h00 * py_a + h01 * py_b + h10 * spy_a + h11 * spy_b
        z0 = h00 * pz_a + h01 * pz_b + h10 * spz_a + h11 * spz_b
        ref_p = reference.position_m
        if ref_p is None:
            return self.hover.update(t_s, state, reference)
        dx, dy, dz = ref_p[0] - x0, ref_p[1] - y0, ref_p[2] - z0
        if dx * dx + dy * dy + dz * dz > _SCHEDULE_TOLERANCE_SQ:
            return self.hover.update(t_s, state, reference)
        vx0 = h00 * vx_a + h01 * vx_b + h10 * svx_a + h11 * svx_b
        vy0 = h00 * vy_a + h01 * vy_b + h10 * svy_a + h11 * svy_b
        vz0 = h00 * vz_a + h01 * vz_b + h10 * svz_a + h11 * svz_b
        roll0 = roll_a + f * (roll_b - roll_a)
        pitch0 = pitch_a + f * (pitch_b - pitch_a)
        thrust0 = thrust_a + f * (thrust_b - thrust_a)
        sr, cr = math.sin(roll0), math.cos(roll0)
        sp, cp = math.sin(pitch0), math.cos(pitch0)

        # Acceleration offset of the reference (integral action) -> thrust and attitude,
        # to first order: dT = m b3.da, d(b3) = (da - b3 (b3.da)) m / T, then the roll and
        # pitch that turn b3 that way at the nominal yaw. Skipped below 1e-6 m/s^2 (the
        # interpolation error of the stored acceleration on the shipped trajectories).
        rax, ray, raz = reference.acceleration_m_s2
        dax = rax - ax_a - f * (ax_b - ax_a)
        day = ray - ay_a - f * (ay_b - ay_a)
        daz = raz - az_a - f * (az_b - az_a)
        if (dax * dax + day * day + daz * daz > 1e-12) and thrust0 > 0.0:
            yaw0 = yaw_a + f * (yaw_b - yaw_a)
            sy, cy = math.sin(yaw0), math.cos(yaw0)
            cx, cyh, cz = sp * cr, -sr, cp * cr  # b3 in the heading frame
            hx, hy = cy * dax + sy * day, cy * day - sy * dax
            along = cx * hx + cyh * hy + cz * daz
            scale = self._mass / thrust0
            thrust0 += self._mass * along
            dcx, dcy, dcz = (hx - along * cx) * scale, (hy - along * cyh) * scale, (daz - along * cz) * scale
            roll0 -= dcy / cr
            pitch0 += (cz * dcx - cx * dcz) / (cr * cr)

        (roll, pitch, yaw), (droll, dpitch, dyaw) = euler_angles_and_rates(state.attitude_q, state.body_rate_rad_s)
        px, py, pz = state.position_m
        vx, vy, vz = state.velocity_m_s
        ex, ey, ez = px - x0, py - y0, pz - z0
        norm_sq = ex * ex + ey * ey + ez * ez
        if norm_sq > self._max_err_sq:
            scale = self.max_position_error_m / math.sqrt(norm_sq)
            ex, ey, ez = ex * scale, ey * scale, ez * scale
        evx, evy, evz = vx - vx0, vy - vy0, vz - vz0
        er = wrap_pi(roll - roll0)
        ep = wrap_pi(pitch - pitch0)
        ew = wrap_pi(yaw - yaw_a - f * (yaw_b - yaw_a))
        edr = droll - droll_a - f * (droll_b - droll_a)
        edp = dpitch - dpitch_a - f * (dpitch_b - dpitch_a)
        edw = dyaw - dyaw_a - f * (dyaw_b - dyaw_a)
        t0 = k0[0] * ex + k0[1] * ey + k0[2] * ez + k0[3] * evx + k0[4] * evy + k0[5] * evz
        t1 = k1[0] * ex + k1[1] * ey + k1[2] * ez + k1[3] * evx + k1[4] * evy + k1[5] * evz
        t2 = k2[0] * ex + k2[1] * ey + k2[2] * ez + k2[3] * evx + k2[4] * evy + k2[5] * evz
        t3 = k3[0] * ex + k3[1] * ey + k3[2] * ez + k3[3] * evx + k3[4] * evy + k3[5] * evz
        if roll_gain > 0.0 and pitch_gain > 0.0:
            # Tilt limit (lqr.py): the translational torque is an attitude offset t / K_angle
            # from the nominal; keep nominal plus offset inside the cone.
            roll_des = roll0 - t1 / roll_gain
            pitch_des = pitch0 - t2 / pitch_gain
            tilt_des = math.hypot(roll_des, pitch_des)
            if tilt_des > self.tilt_max_rad:
                scale = self.tilt_max_rad / tilt_des
                t1 = (roll0 - roll_des * scale) * roll_gain
                t2 = (pitch0 - pitch_des * scale) * pitch_gain
        u0 = t0 + r0[0] * er + r0[1] * ep + r0[2] * ew + r0[3] * edr + r0[4] * edp + r0[5] * edw
        u1 = t1 + r1[0] * er + r1[1] * ep + r1[2] * ew + r1[3] * edr + r1[4] * edp + r1[5] * edw
        u2 = t2 + r2[0] * er + r2[1] * ep + r2[2] * ew + r2[3] * edr + r2[4] * edp + r2[5] * edw
        u3 = t3 + r3[0] * er + r3[1] * ep + r3[2] * ew + r3[3] * edr + r3[4] * edp + r3[5] * edw
        # Thrust: keep the vertical part the linear model predicts (first order about the
        # nominal tilt), fading to zero past 90 degrees.
        qx, qy = state.attitude_q[1], state.attitude_q[2]
        cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
        if cos_tilt > 0.0:
            lin_z = cp * cr - cp * sr * er - sp * cr * ep
            lin_z = 0.0 if lin_z < 0.0 else 1.0 if lin_z > 1.0 else lin_z
            c2 = cos_tilt * cos_tilt
            tilt_gain = lin_z * cos_tilt / (c2 if c2 > self._cos_tilt_max_sq else self._cos_tilt_max_sq)
        else:
            tilt_gain = 0.0
        thrust = (thrust0 - u0) * tilt_gain
        return Wrench(
            thrust if thrust > 0.0 else 0.0,
            (tx_a + f * (tx_b - tx_a) - u1, ty_a + f * (ty_b - ty_a) - u2, tz_a + f * (tz_b - tz_a) - u3),
        )
