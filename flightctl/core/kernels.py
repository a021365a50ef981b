"""The rotation formulas compiled for the numba kernels (flightctl.core.jit) that call them.

A kernel can call only compiled functions, so the plant's step and the compiled controller
ticks call these: each is the function of the same name in :mod:`flightctl.core.rotation`
compiled, not a copy of it (``fn.py_func`` is that function). Interpreted code calls the
functions in :mod:`flightctl.core.rotation`: for formulas this short, a call into the
compiled form (numba's dispatch, a tuple unboxed) costs as much as the interpreted lines.
"""

from __future__ import annotations

from flightctl.core import rotation
from flightctl.core.jit import kernel

_V3 = "UniTuple(float64, 3)"
_V4 = "UniTuple(float64, 4)"

quat_multiply = kernel(f"{_V4}({_V4}, {_V4})")(rotation.quat_multiply)
quat_to_matrix = kernel(f"UniTuple({_V3}, 3)({_V4})")(rotation.quat_to_matrix)
quat_to_euler = kernel(f"{_V3}({_V4})")(rotation.quat_to_euler)
euler_rates = kernel(f"{_V3}(float64, float64, {_V3})")(rotation.euler_rates)
wrap_pi = kernel("float64(float64)")(rotation.wrap_pi)


@kernel(f"Tuple(({_V3}, {_V3}))({_V4}, {_V3})")
def euler_angles_and_rates(attitude_q, body_rate_rad_s):
    """Z-Y-X Euler angles and their rates, ``(quat_to_euler(q), euler_rates(roll, pitch, w))``.

    Interpreted controllers call this compiled form (flightctl.controllers.base re-exports
    it; mpc and tvlqr, on every tick): one call into the compiled pair costs less than the
    two interpreted."""
    angles = quat_to_euler(attitude_q)
    return angles, euler_rates(angles[0], angles[1], body_rate_rad_s)
