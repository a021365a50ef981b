"""Discretisation of (batched) linear models: exact zero-order hold by series, scipy's expm, or Euler."""

from __future__ import annotations

import math

import numpy as np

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
