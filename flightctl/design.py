"""Design-time math (numpy, python-control): linearisations and LQR gains.

Runs once at start-up (or when a parameter changes), never on a control tick.
"""

from __future__ import annotations

import numpy as np

from sim_bridge.airframe import Airframe

#: Seed 000 state order: x, y, z, roll, pitch, yaw, their rates (world velocities and
#: Euler-angle rates). Input order: thrust deviation from hover (N), roll, pitch, yaw torque.
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "roll_rate", "pitch_rate", "yaw_rate")
INPUT_NAMES = ("thrust", "tau_roll", "tau_pitch", "tau_yaw")


def hover_linearization(airframe: Airframe) -> tuple[np.ndarray, np.ndarray]:
    """``A`` and ``B`` of seed 000 eq. 4: the model linearised about hover.

    ``x_ddot = g theta``, ``y_ddot = -g phi``, ``z_ddot = dT / m``, ``angle_ddot = tau / I``.
    """
    g = airframe.gravity_m_s2
    a = np.zeros((12, 12))
    a[0:6, 6:12] = np.eye(6)
    a[6, 4] = g
    a[7, 3] = -g
    b = np.zeros((12, 4))
    b[8, 0] = 1.0 / airframe.mass_kg
    ixx, iyy, izz = airframe.inertia_kg_m2
    b[9, 1] = 1.0 / ixx
    b[10, 2] = 1.0 / iyy
    b[11, 3] = 1.0 / izz
    return a, b


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Continuous LQR gain ``K = R^-1 B^T P`` from the CARE (python-control ``lqr``)."""
    import control

    k, _, _ = control.lqr(a, b, q, r)
    return np.asarray(k)


def dlqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray, dt_s: float) -> np.ndarray:
    """Discrete LQR gain of the zero-order-hold discretisation at ``dt_s`` (seed 001's form:
    ``K = (R + B^T P B)^-1 B^T P A`` with ``P`` from the DARE, python-control ``dlqr``)."""
    import control

    sys_d = control.c2d(control.ss(a, b, np.eye(a.shape[0]), np.zeros((a.shape[0], b.shape[1]))), dt_s, method="zoh")
    k, _, _ = control.dlqr(sys_d.A, sys_d.B, q, r)
    return np.asarray(k)


def closed_loop_poles(a: np.ndarray, b: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``A - B K``."""
    return np.linalg.eigvals(a - b @ k)


def cascaded_pd_xy_polynomial(kp_pos: float, kd_pos: float, kp_att: float, kd_att: float) -> np.ndarray:
    """Characteristic polynomial of one horizontal axis under the seed 001 cascade.

    With ``x'' = g theta``, ``theta_des = (kp e + kd e')/g`` and
    ``theta'' = kp_att (theta_des - theta) - kd_att theta'`` the loop is
    ``s^4 + kd_att s^3 + kp_att s^2 + kp_att kd s + kp_att kp`` (motor lag neglected).
    """
    return np.array([1.0, kd_att, kp_att, kp_att * kd_pos, kp_att * kp_pos])
