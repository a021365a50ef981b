"""Typed values passed between the flight-control modules.

Frames and units follow :mod:`flightctl.core.rotation`: world z up, body FLU, SI units,
quaternions ``(w, x, y, z)`` rotating body to world. NamedTuples are used because they are
immutable, typed and cheap to build on every control tick.

A ``None`` field in a :class:`Reference` means "not set" (PX4's NaN rule, stated once
here): a velocity-only reference has ``position_m=None``.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

from flightctl.core.rotation import Quat, Vec3

ZERO3: Vec3 = (0.0, 0.0, 0.0)

#: ``fast_new(Wrench, (thrust_n, torque_n_m))`` builds the same value as
#: ``Wrench(thrust_n, torque_n_m)`` in about half the time in CPython 3.11, whose class call
#: runs each NamedTuple's Python-level ``__new__``. For the per-tick paths (runner, pipeline,
#: trajectories, controllers); every field must be given, in order (no defaults, no check).
fast_new = tuple.__new__


class VehicleState(NamedTuple):
    """The estimated (or true) state the controllers act on."""

    position_m: Vec3
    velocity_m_s: Vec3
    attitude_q: Quat
    body_rate_rad_s: Vec3


class Reference(NamedTuple):
    """A flat-output reference: position and its derivatives, and yaw.

    ``position_m`` or ``velocity_m_s`` may be ``None`` (not set); the derivatives
    default to zero, which is exact for a setpoint and an approximation otherwise.
    """

    position_m: Vec3 | None
    velocity_m_s: Vec3 | None = ZERO3
    acceleration_m_s2: Vec3 = ZERO3
    jerk_m_s3: Vec3 = ZERO3
    snap_m_s4: Vec3 = ZERO3
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    yaw_accel_rad_s2: float = 0.0


class AttitudeTarget(NamedTuple):
    """Output of a position loop, input of an attitude loop."""

    attitude_q: Quat
    thrust_n: float
    body_rate_rad_s: Vec3 = ZERO3  # feed-forward rates (from jerk and yaw rate)
    body_accel_rad_s2: Vec3 = ZERO3  # feed-forward angular acceleration (from snap)


class Wrench(NamedTuple):
    """Collective thrust along body z and body torques: what every controller outputs."""

    thrust_n: float
    torque_n_m: Vec3


class MotorCommand(NamedTuple):
    """Rotor speed commands (rad/s, firmware rotor order) from the mixer."""

    rotor_speed_rad_s: tuple[float, float, float, float]
    saturated: bool


@runtime_checkable
class Trajectory(Protocol):
    """Anything that yields a :class:`Reference` for a time since start."""

    @property
    def duration_s(self) -> float:
        """Time after which the reference holds still (runs may last longer)."""
        ...

    def reference(self, t_s: float) -> Reference:
        """Flat-output reference at ``t_s`` seconds since the trajectory started."""
        ...
