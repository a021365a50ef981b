"""The controllers' shared helpers compiled for their numba kernels (flightctl.core.jit).

A kernel can call only compiled functions, so the compiled ticks (the LQR's) call these:
each is the function of the same name in :mod:`flightctl.controllers.base` compiled, not a
copy of it (``fn.py_func`` is that function). The rotation formulas' compiled forms are in
:mod:`flightctl.core.kernels`. Interpreted controllers call the functions in ``base``: for
these, a call into the compiled form costs as much as the interpreted lines or more (the
tuples it is given are unboxed one by one).
"""

from __future__ import annotations

from flightctl.controllers import base
from flightctl.core.jit import kernel

_V3 = "UniTuple(float64, 3)"

desired_axes = kernel(f"Tuple(({_V3}, {_V3}, {_V3}, float64))(float64, float64, float64, float64)")(base.desired_axes)
jerk_body_rates = kernel(f"{_V3}({_V3}, float64, {_V3}, {_V3}, {_V3}, float64, float64)")(base.jerk_body_rates)
euler_angles_of_axes = kernel(f"{_V3}({_V3}, {_V3}, {_V3})")(base.euler_angles_of_axes)
