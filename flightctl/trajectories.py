"""Reference trajectories: flat outputs (position and four derivatives, yaw) versus time.

Frames and units follow :mod:`flightctl.core.rotation`: world z up, SI units, ``Vec3`` a
tuple of three floats. Everything here is pure math in plain Python floats (no numpy, no
I/O) because :meth:`reference` is called on every control tick (500 Hz in a simulation
running at up to 50x real time). Constant states are built once and returned as the same
immutable :class:`~flightctl.core.types.Reference`, so holding costs no allocation.

Common time conventions, for every trajectory:

* ``t < 0``: the ``t = 0`` position (and yaw) with all derivatives zero.
* ``0 <= t < duration_s``: the active segment; all derivatives are analytically exact
  (chain rule on the timing law), never finite differences.
* ``t >= duration_s``: hold the final position with all derivatives zero. Runs may last
  longer than ``duration_s``.

Segments are half-open ``[start, end)``: at a segment boundary the *next* segment (or
the hold) is active. Where a derivative is discontinuous (constant-rate circle velocity at
0 and T; quintic jerk/snap at every rest point) the value returned at the boundary is the
one-sided value of the active segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from flightctl.core.types import ZERO3, Reference, Trajectory, fast_new
from flightctl.core.rotation import Vec3

__all__ = [
    "PROFILES",
    "TRAJECTORIES",
    "Circle",
    "Diamond",
    "Hover",
    "Step",
    "Trajectory",
    "make_trajectory",
    "quintic",
]

TRAJECTORIES = ("hover", "step", "circle", "diamond", "obstacles")
PROFILES = ("constant", "quintic")

_TWO_PI = 2.0 * math.pi
_SQRT2 = math.sqrt(2.0)


def quintic(u: float) -> tuple[float, float, float, float, float]:
    """Rest-to-rest quintic timing law ``s(u) = 10u^3 - 15u^4 + 6u^5`` and its derivatives.

    Returns ``(s, s', s'', s''', s'''')`` with respect to ``u``. ``s(0) = 0``, ``s(1) = 1``
    and ``s'``, ``s''`` vanish at both ends; ``s'''`` and ``s''''`` do not (60 and -360 at
    ``u = 0``, 60 and 360 at ``u = 1``).
    """
    u2 = u * u
    return (
        u2 * u * (10.0 + u * (-15.0 + 6.0 * u)),
        30.0 * u2 * (1.0 + u * (-2.0 + u)),
        60.0 * u * (1.0 + u * (-3.0 + 2.0 * u)),
        60.0 + u * (-360.0 + 360.0 * u),
        -360.0 + 720.0 * u,
    )


def _hold(position_m: Vec3, yaw_rad: float = 0.0) -> Reference:
    return Reference(
        (float(position_m[0]), float(position_m[1]), float(position_m[2])),
        ZERO3,
        ZERO3,
        ZERO3,
        ZERO3,
        float(yaw_rad),
        0.0,
        0.0,
    )


def _vec3(v: Vec3, name: str) -> Vec3:
    if len(v) != 3:
        raise ValueError(f"{name} must have 3 components, got {len(v)}")
    out = (float(v[0]), float(v[1]), float(v[2]))
    if not all(math.isfinite(c) for c in out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out


def _positive(x: float, name: str) -> float:
    x = float(x)
    if not (x > 0.0 and math.isfinite(x)):
        raise ValueError(f"{name} must be positive and finite, got {x}")
    return x


@dataclass(frozen=True, slots=True)
class Hover:
    """Constant position and yaw setpoint; all derivatives zero."""

    position_m: Vec3 = (0.0, 0.0, 1.0)
    yaw_rad: float = 0.0
    duration_s: float = 10.0
    _ref: Reference = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_ref", _hold(_vec3(self.position_m, "position_m"), self.yaw_rad))

    def reference(self, t_s: float) -> Reference:
        return self._ref


@dataclass(frozen=True, slots=True)
class Step:
    """A true step setpoint: ``start_m`` for ``t < step_time_s``, ``end_m`` from then on.

    All derivatives are zero (no feed-forward); the step response is the controller's.
    For ``t < 0`` the ``t = 0`` state is returned, which is ``start_m`` when
    ``step_time_s > 0``.
    """

    start_m: Vec3 = (0.0, 0.0, 1.0)
    end_m: Vec3 = (1.0, 0.0, 1.0)
    step_time_s: float = 1.0
    duration_s: float = 5.0
    _before: Reference = field(init=False, repr=False, compare=False)
    _after: Reference = field(init=False, repr=False, compare=False)
    _switch_s: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_before", _hold(_vec3(self.start_m, "start_m")))
        object.__setattr__(self, "_after", _hold(_vec3(self.end_m, "end_m")))
        # t < 0 maps to t = 0, so a step at or before 0 is "end" everywhere.
        object.__setattr__(self, "_switch_s", max(float(self.step_time_s), 0.0))

    def reference(self, t_s: float) -> Reference:
        if t_s < self._switch_s:
            return self._before
        return self._after


@dataclass(frozen=True, slots=True)
class Circle:
    """Helix "MEAM 620 circle.m scaled to Crazyflie size".

    Centre ``(0, 0, 0)``, radius ``radius_m``, starting at ``(radius_m, 0, 0)``,
    counter-clockwise seen from above (+z). The swept angle is
    ``theta(t) = 2 pi s(t / T)`` with ``T = period_s`` and ``s`` the timing profile:

    * ``"constant"``: ``s(u) = u``, constant angular rate. Velocity steps from zero to
      ``2 pi r / T`` (horizontal) at ``t = 0`` and back to zero at ``t = T``; this is
      intended and kept exact: derivatives are those of the active segment, zero after T.
    * ``"quintic"``: ``s(u) = 10u^3 - 15u^4 + 6u^5``, rest to rest.

    Position is ``(r cos theta, r sin theta, climb_m * theta / (2 pi))``: z rises linearly
    with the swept angle, from 0 to ``climb_m`` over the single revolution. After ``T`` the
    reference holds ``(r, 0, climb_m)``. ``duration_s = period_s``; yaw is 0.

    Note on the source: seed 001 says "radius 1 m, centred at (0.5, 0, 0), starting at
    (1, 0, 0)", which is self-inconsistent (a radius-1 circle about (0.5, 0, 0) passes
    through (1.5, 0, 0), not (1, 0, 0)). We keep the radius and the start point and centre
    the circle at the origin, as MEAM 620's circle.m does.
    """

    profile: str = "constant"
    radius_m: float = 1.0
    period_s: float = 10.0
    climb_m: float = 0.5
    duration_s: float = field(init=False)
    _quintic: bool = field(init=False, repr=False, compare=False)
    _start: Reference = field(init=False, repr=False, compare=False)
    _end: Reference = field(init=False, repr=False, compare=False)
    # theta^(k) = 2 pi s^(k)(u) / T^k and z^(k) = climb s^(k)(u) / T^k: per-k scale factors.
    _th: tuple[float, float, float, float] = field(init=False, repr=False, compare=False)
    _zk: tuple[float, float, float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(
                f"unknown circle profile {self.profile!r}; valid profiles: {', '.join(PROFILES)}"
            )
        r = _positive(self.radius_m, "radius_m")
        period = _positive(self.period_s, "period_s")
        climb = float(self.climb_m)
        if not math.isfinite(climb):
            raise ValueError(f"climb_m must be finite, got {climb}")
        inv = 1.0 / period
        s = object.__setattr__
        s(self, "duration_s", period)
        s(self, "_quintic", self.profile == "quintic")
        s(self, "_start", _hold((r, 0.0, 0.0)))
        s(self, "_end", _hold((r, 0.0, climb)))
        s(self, "_th", (_TWO_PI * inv, _TWO_PI * inv**2, _TWO_PI * inv**3, _TWO_PI * inv**4))
        s(self, "_zk", (climb, climb * inv, climb * inv**2, climb * inv**3, climb * inv**4))

    def reference(self, t_s: float) -> Reference:
        if t_s < 0.0:
            return self._start
        if t_s >= self.duration_s:
            return self._end
        u = t_s / self.duration_s
        if self._quintic:
            u2 = u * u
            s0 = u2 * u * (10.0 + u * (-15.0 + 6.0 * u))
            s1 = 30.0 * u2 * (1.0 + u * (-2.0 + u))
            s2 = 60.0 * u * (1.0 + u * (-3.0 + 2.0 * u))
            s3 = 60.0 + u * (-360.0 + 360.0 * u)
            s4 = -360.0 + 720.0 * u
        else:
            s0, s1, s2, s3, s4 = u, 1.0, 0.0, 0.0, 0.0
        k1, k2, k3, k4 = self._th
        z0, z1, z2, z3, z4 = self._zk
        th = _TWO_PI * s0
        w1 = k1 * s1  # theta'
        w2 = k2 * s2  # theta''
        w3 = k3 * s3  # theta'''
        w4 = k4 * s4  # theta''''
        r = self.radius_m
        rc = r * math.cos(th)
        rs = r * math.sin(th)
        # With p = r e^{i theta}: p^(k) = (a_k + i b_k) p, so
        # x^(k) = a_k rc - b_k rs and y^(k) = a_k rs + b_k rc.
        w1s = w1 * w1
        a2 = -w1s
        a3 = -3.0 * w1 * w2
        b3 = w3 - w1s * w1
        a4 = w1s * w1s - 3.0 * w2 * w2 - 4.0 * w1 * w3
        b4 = w4 - 6.0 * w1s * w2
        return fast_new(Reference, (  # Reference(...) at half the cost (flightctl.core.types)
            (rc, rs, z0 * s0),
            (-w1 * rs, w1 * rc, z1 * s1),
            (a2 * rc - w2 * rs, a2 * rs + w2 * rc, z2 * s2),
            (a3 * rc - b3 * rs, a3 * rs + b3 * rc, z3 * s3),
            (a4 * rc - b4 * rs, a4 * rs + b4 * rc, z4 * s4),
            0.0,
            0.0,
            0.0,
        ))


_DIAMOND_WAYPOINTS: tuple[Vec3, ...] = (
    (0.0, 0.0, 0.0),
    (0.25, _SQRT2, _SQRT2),
    (0.5, 0.0, 2.0 * _SQRT2),
    (0.75, -_SQRT2, _SQRT2),
    (1.0, 0.0, 0.0),
)


@dataclass(frozen=True, slots=True)
class Diamond:
    """Seed 001's "diamond helix": four straight legs through a diamond in the yz-plane.

    Waypoints ``P0 = (0, 0, 0)``, ``P1 = (0.25, sqrt2, sqrt2)``, ``P2 = (0.5, 0, 2 sqrt2)``,
    ``P3 = (0.75, -sqrt2, sqrt2)``, ``P4 = (1, 0, 0)``: x rises linearly from 0 to 1 across
    the legs. Leg ``i`` runs from ``P_i`` to ``P_{i+1}`` over ``leg_time_s`` with the
    rest-to-rest quintic ``s(u) = 10u^3 - 15u^4 + 6u^5`` (velocity and acceleration zero at
    every corner), so ``P_i`` is reached exactly at ``t = i * leg_time_s``.
    ``duration_s = 4 * leg_time_s`` (8 s by default); yaw is 0.
    """

    WAYPOINTS = _DIAMOND_WAYPOINTS  # class constant (not a dataclass field: no annotation)

    leg_time_s: float = 2.0
    duration_s: float = field(init=False)
    _start: Reference = field(init=False, repr=False, compare=False)
    _end: Reference = field(init=False, repr=False, compare=False)
    _inv: tuple[float, float, float, float] = field(init=False, repr=False, compare=False)
    _legs: tuple[tuple[Vec3, Vec3], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        leg = _positive(self.leg_time_s, "leg_time_s")
        wp = _DIAMOND_WAYPOINTS
        legs = tuple(
            (wp[i], (wp[i + 1][0] - wp[i][0], wp[i + 1][1] - wp[i][1], wp[i + 1][2] - wp[i][2]))
            for i in range(len(wp) - 1)
        )
        inv = 1.0 / leg
        s = object.__setattr__
        s(self, "duration_s", len(legs) * leg)
        s(self, "_start", _hold(wp[0]))
        s(self, "_end", _hold(wp[-1]))
        s(self, "_inv", (inv, inv**2, inv**3, inv**4))
        s(self, "_legs", legs)

    def reference(self, t_s: float) -> Reference:
        if t_s < 0.0:
            return self._start
        if t_s >= self.duration_s:
            return self._end
        leg = self.leg_time_s
        i = int(t_s // leg)
        if i >= len(self._legs):  # rounding just below duration_s
            i = len(self._legs) - 1
        u = (t_s - i * leg) / leg
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
        (px, py, pz), (dx, dy, dz) = self._legs[i]
        i1, i2, i3, i4 = self._inv
        u2 = u * u
        s0 = u2 * u * (10.0 + u * (-15.0 + 6.0 * u))
        s1 = 30.0 * u2 * (1.0 + u * (-2.0 + u)) * i1
        s2 = 60.0 * u * (1.0 + u * (-3.0 + 2.0 * u)) * i2
        s3 = (60.0 + u * (-360.0 + 360.0 * u)) * i3
        s4 = (-360.0 + 720.0 * u) * i4
        return fast_new(Reference, (  # Reference(...) at half the cost (flightctl.core.types)
            (px + s0 * dx, py + s0 * dy, pz + s0 * dz),
            (s1 * dx, s1 * dy, s1 * dz),
            (s2 * dx, s2 * dy, s2 * dz),
            (s3 * dx, s3 * dy, s3 * dz),
            (s4 * dx, s4 * dy, s4 * dz),
            0.0,
            0.0,
            0.0,
        ))


def make_trajectory(name: str, profile: str = "constant") -> Trajectory:
    """Build a named trajectory with its default parameters.

    ``name`` is one of :data:`TRAJECTORIES`. ``profile`` (one of :data:`PROFILES`) sets the
    circle's timing law and is ignored by the other trajectories, but an unknown profile is
    rejected for every name so that a typo never passes silently. ``"obstacles"`` is the DDP
    plan of ``params/obstacles.yaml`` (:func:`flightctl.planning.obstacle_course`), planned
    on first use and cached for the process.
    """
    if name not in TRAJECTORIES:
        raise ValueError(
            f"unknown trajectory {name!r}; valid trajectories: {', '.join(TRAJECTORIES)}"
        )
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
    if name == "hover":
        return Hover()
    if name == "step":
        return Step()
    if name == "circle":
        return Circle(profile=profile)
    if name == "obstacles":
        from flightctl.planning import obstacle_course  # lazy: plans once, on first use

        return obstacle_course()
    return Diamond()
