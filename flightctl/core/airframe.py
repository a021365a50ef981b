"""The airframe: mass properties, rotor geometry and motor model of a quadrotor.

Shared by the plant (which integrates it) and the flight controller (whose mixer inverts
its allocation), so the rotor geometry is written down exactly once, in
:meth:`Airframe.allocation_matrix`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightctl.core.paramfile import PARAMS_DIR, ParamError, Section, apply_overrides, load_yaml_mapping

LAYOUTS = ("x", "plus")
INERTIA_TRIANGLE_TOLERANCE = 1.05  # allow 5 % measurement error in I_a <= I_b + I_c
CCW = 1  # counter-clockwise seen from above: reaction torque about body z is negative
CW = -1


@dataclass(frozen=True)
class Rotor:
    """One rotor: its position in the body x-y plane and its spin direction (CCW = +1)."""

    name: str
    x_m: float
    y_m: float
    spin: int


@dataclass(frozen=True)
class Airframe:
    """Physical description of a quadrotor (SI units, body frame FLU)."""

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]  # principal moments (Ixx, Iyy, Izz)
    arm_length_m: float
    thrust_coefficient_n_s2: float  # k_f: rotor thrust = k_f * omega^2, N/(rad/s)^2
    torque_per_thrust_m: float  # kappa: yaw reaction torque = kappa * thrust
    max_rotor_speed_rad_s: float
    motor_time_constant_s: float
    layout: str
    gravity_m_s2: float
    drag_coefficient_n_s_m: float  # linear translational drag, N per m/s of air-relative speed
    source: str = "<code>"

    @property
    def rotors(self) -> tuple[Rotor, ...]:
        return rotor_geometry(self.layout, self.arm_length_m)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def max_rotor_thrust_n(self) -> float:
        return self.thrust_coefficient_n_s2 * self.max_rotor_speed_rad_s**2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return math.sqrt(self.weight_n / (4.0 * self.thrust_coefficient_n_s2))

    def allocation_matrix(self) -> np.ndarray:
        """``[T, tau_x, tau_y, tau_z]^T = A @ f`` for rotor thrusts ``f`` (N).

        Row 0 sums thrust; rows 1-2 are ``r_i x (0, 0, f_i)`` (``tau_x = y_i f_i``,
        ``tau_y = -x_i f_i``); row 3 is each rotor's reaction torque ``-spin_i * kappa * f_i``.
        """
        rotors = self.rotors
        return np.array(
            [
                [1.0] * len(rotors),
                [r.y_m for r in rotors],
                [-r.x_m for r in rotors],
                [-r.spin * self.torque_per_thrust_m for r in rotors],
            ]
        )

    def replace(self, **changes: float | str) -> Airframe:
        """A copy with some fields changed (for robustness studies: mass +20 %, slower motors)."""
        return dataclasses.replace(self, **changes)


def rotor_geometry(layout: str, arm_length_m: float) -> tuple[Rotor, ...]:
    """Rotor positions and spins.

    ``x``: the Crazyflie firmware numbering, M1 front-right CCW, M2 back-right CW,
    M3 back-left CCW, M4 front-left CW, each arm at 45 degrees.
    ``plus``: seed 000 / Luukkonen 2011 numbering, rotor 1 front (+x), 2 right (-y),
    3 back (-x), 4 left (+y); rotors 1 and 3 spin CCW so that the allocation inverts to
    seed 000 eq. 2 exactly (``omega_1^2 = T/4k - tau_theta/2kl - tau_psi/4b``).
    """
    a = arm_length_m
    if layout == "x":
        d = a / math.sqrt(2.0)
        return (
            Rotor("M1", d, -d, CCW),
            Rotor("M2", -d, -d, CW),
            Rotor("M3", -d, d, CCW),
            Rotor("M4", d, d, CW),
        )
    if layout == "plus":
        return (
            Rotor("1", a, 0.0, CCW),
            Rotor("2", 0.0, -a, CW),
            Rotor("3", -a, 0.0, CCW),
            Rotor("4", 0.0, a, CW),
        )
    raise ValueError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")


def airframe_from_mapping(data: dict, source: str) -> Airframe:
    """Validate an airframe mapping (the schema of ``params/crazyflie.yaml``)."""
    s = Section(source, data)
    inertia = s.section("inertia_kg_m2")
    ixx, iyy, izz = (inertia.number(k, gt=0.0) for k in ("xx", "yy", "zz"))
    inertia.finish()
    # Triangle inequality of principal moments: no rigid body violates it by more than
    # measurement error. (The published Crazyflie values do, by 1 %: 2.89 > 1.43 + 1.43.)
    for key, a, b, c in (("xx", ixx, iyy, izz), ("yy", iyy, ixx, izz), ("zz", izz, ixx, iyy)):
        if a > INERTIA_TRIANGLE_TOLERANCE * (b + c):
            raise inertia.error(
                key, f"principal moments must satisfy the triangle inequality ({a:g} > {b:g} + {c:g} beyond 5 %)"
            )
    frame = Airframe(
        mass_kg=s.number("mass_kg", gt=0.0),
        inertia_kg_m2=(ixx, iyy, izz),
        arm_length_m=s.number("arm_length_m", gt=0.0),
        thrust_coefficient_n_s2=s.number("thrust_coefficient_n_s2", gt=0.0),
        torque_per_thrust_m=s.number("torque_per_thrust_m", gt=0.0),
        max_rotor_speed_rad_s=s.number("max_rotor_speed_rad_s", gt=0.0),
        motor_time_constant_s=s.number("motor_time_constant_s", gt=0.0, le=1.0),
        layout=s.choice("layout", LAYOUTS),
        gravity_m_s2=s.number("gravity_m_s2", gt=0.0),
        drag_coefficient_n_s_m=s.number("drag_coefficient_n_s_m", ge=0.0),
        source=source,
    )
    s.finish()
    if 4.0 * frame.max_rotor_thrust_n <= frame.weight_n:
        raise ParamError(
            source,
            "max_rotor_speed_rad_s",
            f"the rotors cannot lift the vehicle (max total thrust {4 * frame.max_rotor_thrust_n:.4g} N "
            f"<= weight {frame.weight_n:.4g} N)",
        )
    return frame


def load_airframe(path: str | Path, overrides: Iterable[str] = ()) -> Airframe:
    """Load and validate an airframe YAML file, with optional ``key=value`` overrides."""
    source = str(path)
    data = apply_overrides(load_yaml_mapping(path), overrides, source)
    return airframe_from_mapping(data, source)


DEFAULT_AIRFRAME_PATH = PARAMS_DIR / "crazyflie.yaml"
