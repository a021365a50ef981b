"""LQR gains: the continuous and discrete algebraic Riccati equations (python-control) and the
backward discrete Riccati recursion of a time-varying design.
"""

from __future__ import annotations

import warnings

import numpy as np

#: A state weight of 0 is allowed (``Q >= 0``), but on a state the model integrates
#: (position, yaw) it leaves that mode unobservable in the cost with its eigenvalue on the
#: stability boundary (``s = 0``, ``z = 1``): the Riccati equation then has no stabilising
#: solution, and whether LAPACK still returns a finite one is luck of the machine (it did on
#: one CPU and raised on another). A zero weight is therefore raised to this fraction of the
#: largest weight, with a warning. With the shipped MPC weights and x or yaw zeroed, that puts
#: the unweighted mode's discrete pole at 0.9994 or 0.977 (1.0 unfloored): four orders of
#: magnitude further from the unit circle than rounding reaches. The shipped weights have no zero.
MIN_STATE_WEIGHT_FRACTION = 1.0e-6


def well_posed_state_weights(diag, what: str) -> tuple[float, ...]:
    """``diag`` (a state-weight diagonal, ``>= 0``) with each zero raised to
    :data:`MIN_STATE_WEIGHT_FRACTION` of its largest entry; a :class:`RuntimeWarning` names
    ``what`` (the parameter, e.g. ``mpc.state_weights``) and the entries raised."""
    values = [float(v) for v in diag]
    floor = MIN_STATE_WEIGHT_FRACTION * max(values, default=0.0)
    raised = [i for i, v in enumerate(values) if v == 0.0]
    if not raised or floor <= 0.0:
        return tuple(values)
    for i in raised:
        values[i] = floor
    warnings.warn(
        f"{what}: weight {', '.join(f'[{i}]' for i in raised)} is 0; designed with {floor:g} "
        f"({MIN_STATE_WEIGHT_FRACTION:g} of the largest weight) so that the Riccati equation is well posed",
        RuntimeWarning, stacklevel=2)
    return tuple(values)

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
