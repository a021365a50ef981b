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
"""

from __future__ import annotations

import math

import numpy as np

from flightctl.types import MotorCommand, Wrench
from sim_bridge.airframe import Airframe


class Mixer:
    """Allocation inverse precomputed at construction; :meth:`mix` is plain floats."""

    def __init__(self, airframe: Airframe) -> None:
        alloc = airframe.allocation_matrix()
        if alloc.shape != (4, 4):
            raise ValueError(f"the mixer needs 4 rotors (allocation shape {alloc.shape})")
        inverse = np.linalg.inv(alloc)
        # Columns of the inverse: rotor thrust per unit of T, tau_x, tau_y, tau_z.
        self._c_thrust = tuple(float(v) for v in inverse[:, 0])
        self._c_roll = tuple(float(v) for v in inverse[:, 1])
        self._c_pitch = tuple(float(v) for v in inverse[:, 2])
        self._c_yaw = tuple(float(v) for v in inverse[:, 3])
        if min(self._c_thrust) <= 0.0:
            raise ValueError("every rotor must contribute positive thrust to the collective")
        self.airframe = airframe
        self.k_f = airframe.thrust_coefficient_n_s2
        self.max_rotor_thrust_n = airframe.max_rotor_thrust_n
        self.max_rotor_speed_rad_s = airframe.max_rotor_speed_rad_s
        self._allocation = alloc

    def rotor_thrusts_n(self, wrench: Wrench) -> tuple[tuple[float, float, float, float], bool]:
        """Per-rotor thrust (N) realising ``wrench`` under the saturation priority."""
        thrust = wrench.thrust_n
        tx, ty, tz = wrench.torque_n_m
        f_max = self.max_rotor_thrust_n
        ct, cr, cp, cy = self._c_thrust, self._c_roll, self._c_pitch, self._c_yaw
        saturated = False
        if not (math.isfinite(thrust) and math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz)):
            # A non-finite request is a controller fault: command zero torque at the
            # requested (or zero) thrust rather than pass NaN to the motors.
            thrust = thrust if math.isfinite(thrust) else 0.0
            tx = ty = tz = 0.0
            saturated = True
        d = [cr[i] * tx + cp[i] * ty for i in range(4)]
        spread = max(d) - min(d)
        if spread > f_max:
            scale = f_max / spread
            d = [v * scale for v in d]
            saturated = True
        # Collective range that keeps thrust + roll/pitch inside [0, f_max] on every rotor.
        lo = max(-d[i] / ct[i] for i in range(4))
        hi = min((f_max - d[i]) / ct[i] for i in range(4))
        if thrust < lo:
            thrust, saturated = lo, True
        elif thrust > hi:
            thrust, saturated = hi, True
        base = [ct[i] * thrust + d[i] for i in range(4)]
        # Largest yaw fraction that still fits.
        alpha = 1.0
        for i in range(4):
            y = cy[i] * tz
            if y > 0.0 and base[i] + y > f_max:
                alpha = min(alpha, (f_max - base[i]) / y)
            elif y < 0.0 and base[i] + y < 0.0:
                alpha = min(alpha, -base[i] / y)
        if alpha < 1.0:
            alpha = max(alpha, 0.0)
            saturated = True
        f = tuple(min(max(base[i] + alpha * cy[i] * tz, 0.0), f_max) for i in range(4))
        return f, saturated  # type: ignore[return-value]

    def mix(self, wrench: Wrench) -> MotorCommand:
        """Rotor speed commands (rad/s) for a thrust and torque request."""
        f, saturated = self.rotor_thrusts_n(wrench)
        k = self.k_f
        w = (math.sqrt(f[0] / k), math.sqrt(f[1] / k), math.sqrt(f[2] / k), math.sqrt(f[3] / k))
        return MotorCommand(w, saturated)

    def wrench_of(self, rotor_thrusts_n: tuple[float, ...]) -> Wrench:
        """The forward map: thrust and torque produced by given rotor thrusts."""
        out = self._allocation @ np.asarray(rotor_thrusts_n, dtype=float)
        return Wrench(float(out[0]), (float(out[1]), float(out[2]), float(out[3])))
