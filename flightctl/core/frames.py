"""The wire edge's frame conversions: MAVLink NED / FRD <-> internal ENU / FLU.

Inside flightctl and sim_bridge the world frame is ENU (x east, y north, z up) and the body
frame FLU (x forward, y left, z up); see :mod:`flightctl.core.rotation`. MAVLink's local frame
is NED (x north, y east, z down) and its body frame FRD. Every process converts exactly
once, where a MAVLink message is built or parsed, with these functions.

Both changes of frame are 180-degree rotations, so each map is its own inverse:

* world: ``ENU <-> NED`` swaps x and y and negates z;
* body:  ``FLU <-> FRD`` negates y and z;
* attitude ``q_enu_flu = q_enu_ned * q_ned_frd * q_frd_flu``;
* yaw (heading) ``psi_ned = pi/2 - psi_enu``: NED yaw is clockwise from north, ENU yaw
  counter-clockwise from east.
"""

from __future__ import annotations

import math

from flightctl.core.jit import kernel
from flightctl.core.rotation import Quat, Vec3, wrap_pi

_S = math.sqrt(0.5)
# The attitude map is q_ENU_NED q q_FLU_FRD, with these (swap_attitude writes the products out):
# rotation taking NED coordinates to ENU: 180 deg about the axis (1, 1, 0)/sqrt(2);
_Q_ENU_NED: Quat = (0.0, _S, _S, 0.0)
# rotation taking FRD coordinates to FLU (and back): 180 deg about x.
_Q_FLU_FRD: Quat = (0.0, 1.0, 0.0, 0.0)


def world_vector(v: Vec3) -> Vec3:
    """A world vector from NED to ENU, or from ENU to NED (the map is an involution)."""
    return (v[1], v[0], -v[2])


def body_vector(v: Vec3) -> Vec3:
    """A body vector from FRD to FLU, or from FLU to FRD."""
    return (v[0], -v[1], -v[2])


@kernel("UniTuple(float64, 4)(float64, float64, float64, float64)")
def swap_attitude(w: float, x: float, y: float, z: float) -> Quat:
    """The attitude's change of frame, either way (the map is an involution), with w >= 0:
    ``q_ENU_NED q q_FLU_FRD`` (module docstring), which is a fixed signed permutation of the
    components times 1/sqrt(2), written so (tests/unit/test_frames.py holds it to the products).
    Compiled, since the simulator's compiled sensor step calls it; the interpreted callers
    call it compiled too, which costs about a third of the two products interpreted."""
    a = _S
    qw, qx, qy, qz = -a * w - a * z, -a * x - a * y, a * y - a * x, a * z - a * w
    return (qw, qx, qy, qz) if qw >= 0.0 else (-qw, -qx, -qy, -qz)


def attitude_ned_from_enu(q_enu_flu: Quat) -> Quat:
    """``q_ned_frd`` (FRD body to NED world) from ``q_enu_flu``, with w >= 0."""
    return swap_attitude(q_enu_flu[0], q_enu_flu[1], q_enu_flu[2], q_enu_flu[3])


def attitude_enu_from_ned(q_ned_frd: Quat) -> Quat:
    """``q_enu_flu`` (FLU body to ENU world) from ``q_ned_frd``, with w >= 0."""
    return swap_attitude(q_ned_frd[0], q_ned_frd[1], q_ned_frd[2], q_ned_frd[3])


def yaw_ned_from_enu(yaw_enu_rad: float) -> float:
    return wrap_pi(0.5 * math.pi - yaw_enu_rad)


def yaw_enu_from_ned(yaw_ned_rad: float) -> float:
    return wrap_pi(0.5 * math.pi - yaw_ned_rad)
