"""The omega-squared mixer: thrust and body torques to rotor speeds.

Seed 000 eq. 2 (Luukkonen 2011 eq. 24) generalised to any rotor layout: the allocation
``[T, tau]^T = A f`` comes from the airframe geometry (:meth:`Airframe.allocation_matrix`),
its inverse is computed once, and per-rotor thrust ``f_i = k_f w_i^2`` gives
``w_i = sqrt(f_i / k_f)``. For the "+" layout this reproduces eq. 2 term by term.

Saturation priority (like the Crazyflie's thrust capping and PX4's air-mode): roll and
pitch torque are kept first, then yaw torque, and collective thrust gives way. Concretely:

1. the roll/pitch part of the rotor thrusts is scaled down only if its spread alone
   exceeds the rotor range ``[0, f_max]``;
2. collective thrust is shifted (up or down) as little as possible so that
   thrust + roll/pitch fits every rotor;
3. the yaw part is scaled by the largest factor in [0, 1] that still fits;
4. a final clip to ``[0, w_max]`` guards numerics.

Any of steps 1-3 changing the request marks the command ``saturated``.

Most ticks saturate nothing: every rotor's thrust with the full request lies inside the
range, with a margin far above rounding. That is checked first, on the same sums steps
1-3 would form, and then steps 1-4 are skipped because they would change nothing.
"""

from __future__ import annotations

import math
from math import sqrt as _sqrt

import numpy as np

from flightctl.core.types import MotorCommand, Wrench
from flightctl.core.airframe import Airframe


class Mixer:
    """Allocation inverse precomputed at construction; :meth:`mix` is plain floats."""

    def __init__(self, airframe: Airframe) -> None:
        alloc = airframe.allocation_matrix()
        if alloc.shape != (4, 4):
            raise ValueError(f"the mixer needs 4 rotors (allocation shape {alloc.shape})")
        inverse = np.linalg.inv(alloc)
        # Columns of the inverse: rotor thrust per unit of T, tau_x, tau_y, tau_z.
        self._columns = tuple(tuple(float(v) for v in inverse[:, j]) for j in range(4))
        if min(self._columns[0]) <= 0.0:
            raise ValueError("every rotor must contribute positive thrust to the collective")
        self.airframe = airframe
        self.k_f = airframe.thrust_coefficient_n_s2
        self.max_rotor_thrust_n = airframe.max_rotor_thrust_n
        # The fast path's margin: 1e-9 of the range, ~1e7 times the rounding of the sums, so a
        # request it accepts is strictly inside every bound of steps 1-3.
        self._inside_lo_n = 1e-9 * airframe.max_rotor_thrust_n
        self._inside_hi_n = (1.0 - 1e-9) * airframe.max_rotor_thrust_n
        self.max_rotor_speed_rad_s = airframe.max_rotor_speed_rad_s
        self._allocation = alloc

    def rotor_thrusts_n(self, wrench: Wrench) -> tuple[tuple[float, float, float, float], bool]:
        """Per-rotor thrust (N) realising ``wrench`` under the saturation priority.

        Unrolled over the four rotors: this runs on every attitude tick.
        """
        thrust, (tx, ty, tz) = wrench
        (t1, t2, t3, t4), (r1, r2, r3, r4), (p1, p2, p3, p4), (y1, y2, y3, y4) = self._columns
        # Nothing saturates: thrust plus roll/pitch (b), and plus yaw (f), inside the range on
        # every rotor. Steps 1-3 would keep the request as it is, and step 4 clip nothing.
        # (Any NaN or infinity fails a comparison and takes the full path.)
        d1, d2, d3, d4 = r1 * tx + p1 * ty, r2 * tx + p2 * ty, r3 * tx + p3 * ty, r4 * tx + p4 * ty
        b1, b2, b3, b4 = t1 * thrust + d1, t2 * thrust + d2, t3 * thrust + d3, t4 * thrust + d4
        f1, f2, f3, f4 = b1 + y1 * tz, b2 + y2 * tz, b3 + y3 * tz, b4 + y4 * tz
        lo, hi = self._inside_lo_n, self._inside_hi_n
        if (lo < b1 < hi and lo < b2 < hi and lo < b3 < hi and lo < b4 < hi
                and lo < f1 < hi and lo < f2 < hi and lo < f3 < hi and lo < f4 < hi):
            return (f1, f2, f3, f4), False
        return self._prioritised_thrusts_n(thrust, tx, ty, tz, (d1, d2, d3, d4))

    def _prioritised_thrusts_n(
        self, thrust: float, tx: float, ty: float, tz: float, roll_pitch_n: tuple[float, float, float, float]
    ) -> tuple[tuple[float, float, float, float], bool]:
        """Steps 1-4 of the module docstring for a request (``roll_pitch_n``: its roll/pitch
        part per rotor, as :meth:`rotor_thrusts_n` formed it)."""
        f_max = self.max_rotor_thrust_n
        (t1, t2, t3, t4), (r1, r2, r3, r4), (p1, p2, p3, p4), (y1, y2, y3, y4) = self._columns
        d1, d2, d3, d4 = roll_pitch_n
        saturated = False
        # A finite sum means four finite values (the sum of finite but absurd values can
        # overflow: only then is each one checked). Minima and maxima below are _min4/_max4:
        # a builtin min or max call costs ~0.4 us in CPython 3.11, several times the comparisons.
        if not math.isfinite(thrust + tx + ty + tz) and not (
            math.isfinite(thrust) and math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz)
        ):
            # A non-finite request is a controller fault: command zero torque at the
            # requested (or zero) thrust rather than pass NaN to the motors.
            thrust = thrust if math.isfinite(thrust) else 0.0
            tx = ty = tz = 0.0
            saturated = True
            d1, d2, d3, d4 = r1 * tx + p1 * ty, r2 * tx + p2 * ty, r3 * tx + p3 * ty, r4 * tx + p4 * ty
        # 1. roll/pitch part (d, formed above); scaled only if its spread alone exceeds the rotor range
        spread = _max4(d1, d2, d3, d4) - _min4(d1, d2, d3, d4)
        if not math.isfinite(spread):  # a finite but absurd torque overflowed
            d1 = d2 = d3 = d4 = 0.0
            saturated = True
        elif spread > f_max:
            scale = f_max / spread
            d1, d2, d3, d4 = d1 * scale, d2 * scale, d3 * scale, d4 * scale
            saturated = True
        # 2. collective range keeping thrust + roll/pitch inside [0, f_max] on every rotor
        lo = _max4(-d1 / t1, -d2 / t2, -d3 / t3, -d4 / t4)
        hi = _min4((f_max - d1) / t1, (f_max - d2) / t2, (f_max - d3) / t3, (f_max - d4) / t4)
        if thrust < lo:
            thrust, saturated = lo, True
        elif thrust > hi:
            thrust, saturated = hi, True
        b1, b2, b3, b4 = t1 * thrust + d1, t2 * thrust + d2, t3 * thrust + d3, t4 * thrust + d4
        # 3. largest yaw fraction that still fits (unrolled over the rotors)
        alpha = 1.0
        if tz != 0.0:
            for base, y in ((b1, y1 * tz), (b2, y2 * tz), (b3, y3 * tz), (b4, y4 * tz)):
                if y > 0.0:
                    if base + y > f_max:
                        fraction = (f_max - base) / y
                        alpha = fraction if fraction < alpha else alpha
                elif base + y < 0.0:
                    fraction = -base / y
                    alpha = fraction if fraction < alpha else alpha
            if alpha < 1.0:
                alpha = 0.0 if 0.0 > alpha else alpha
                saturated = True
        yaw = alpha * tz
        # 4. final clip against rounding
        f1, f2, f3, f4 = b1 + y1 * yaw, b2 + y2 * yaw, b3 + y3 * yaw, b4 + y4 * yaw
        return (
            (0.0 if not f1 > 0.0 else f_max if f1 > f_max else f1),
            (0.0 if not f2 > 0.0 else f_max if f2 > f_max else f2),
            (0.0 if not f3 > 0.0 else f_max if f3 > f_max else f3),
            (0.0 if not f4 > 0.0 else f_max if f4 > f_max else f4),
        ), saturated

    def mix(self, wrench: Wrench) -> MotorCommand:
        """Rotor speed commands (rad/s) for a thrust and torque request."""
        return MotorCommand(*self.rotor_speeds_rad_s(wrench))

    def rotor_speeds_rad_s(self, wrench: Wrench) -> tuple[tuple[float, float, float, float], bool]:
        """``(rotor speeds, saturated)``: :meth:`mix` without building the result type.

        :meth:`rotor_thrusts_n` written out, operation for operation (this runs on every
        attitude tick): its fast path here, the full logic called when a bound is near.
        """
        thrust, (tx, ty, tz) = wrench
        (t1, t2, t3, t4), (r1, r2, r3, r4), (p1, p2, p3, p4), (y1, y2, y3, y4) = self._columns
        d1, d2, d3, d4 = r1 * tx + p1 * ty, r2 * tx + p2 * ty, r3 * tx + p3 * ty, r4 * tx + p4 * ty
        b1, b2, b3, b4 = t1 * thrust + d1, t2 * thrust + d2, t3 * thrust + d3, t4 * thrust + d4
        f1, f2, f3, f4 = b1 + y1 * tz, b2 + y2 * tz, b3 + y3 * tz, b4 + y4 * tz
        lo, hi = self._inside_lo_n, self._inside_hi_n
        if (lo < b1 < hi and lo < b2 < hi and lo < b3 < hi and lo < b4 < hi
                and lo < f1 < hi and lo < f2 < hi and lo < f3 < hi and lo < f4 < hi):
            saturated = False
        else:
            (f1, f2, f3, f4), saturated = self._prioritised_thrusts_n(thrust, tx, ty, tz, (d1, d2, d3, d4))
        k = self.k_f
        return (_sqrt(f1 / k), _sqrt(f2 / k), _sqrt(f3 / k), _sqrt(f4 / k)), saturated

    def wrench_of(self, rotor_thrusts_n: tuple[float, ...]) -> Wrench:
        """The forward map: thrust and torque produced by given rotor thrusts."""
        out = self._allocation @ np.asarray(rotor_thrusts_n, dtype=float)
        return Wrench(float(out[0]), (float(out[1]), float(out[2]), float(out[3])))


def _max4(a: float, b: float, c: float, d: float) -> float:
    """``max(a, b, c, d)`` with the builtin's semantics (the first of equal values, NaN
    handling included) as three comparisons, a fraction of a builtin call's cost."""
    if b > a:
        a = b
    if c > a:
        a = c
    if d > a:
        a = d
    return a


def _min4(a: float, b: float, c: float, d: float) -> float:
    """``min(a, b, c, d)``, likewise."""
    if b < a:
        a = b
    if c < a:
        a = c
    if d < a:
        a = d
    return a
