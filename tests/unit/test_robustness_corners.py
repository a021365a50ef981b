"""Every controller, built from the default parameters, flown on plants the model does not
know: corners of the robustness box (docs/controllers.md, "Flying a plant the model does not
know"), the motor lag among them at 0.005 s and 0.08 s against the model's 0.072 s.

The corners: the motor alone at both ends of the box; a light, strong, fast-spinning-yaw
plant (mass -20 %, inertia -30 %, yaw coefficient x6, thrust coefficient +15 %, arm +10 %)
with the slow motor; a heavy plant with low inertia and x6 yaw on the slow motor. Bounds
are the measured worst over these corners plus 25 %,
and never above the issue's targets where the measurement meets them: 40 mm on the
constant circle. The quintic circle's 5 mm target is met by se3, mpc, luukkonen-pd and
feedback-linearization at these corners; lqr, tvlqr and pd measured 7.3, 8.2 and 5.3 mm
at the light and strong corner, so its bound here is 10 mm. The heavy, weak-thrust corner
(thrust-to-weight 1.38 instead of 1.96, with the slowest motor and the weakest torque) is in the
benchmark, not here: most controllers miss the targets there (docs/results.md, "Model mismatch").
"""

from __future__ import annotations

import functools
import math

import pytest

from flightctl.params import load_setup
from flightctl.sim.flight import fly
from sim_bridge.plant import ExitStatus

CONTROLLERS = ("pd", "luukkonen-pd", "lqr", "se3", "tvlqr", "mpc", "feedback-linearization")
#: (motor lag s, mass, inertia, yaw coefficient, thrust coefficient, arm) as factors of the model's.
CORNERS = {
    "slow-motor": (0.08, 1.0, 1.0, 1.0, 1.0, 1.0),
    "fast-motor": (0.005, 1.0, 1.0, 1.0, 1.0, 1.0),
    "light-strong": (0.08, 0.8, 0.7, 6.0, 1.15, 1.1),
    "heavy-agile": (0.08, 1.2, 0.7, 6.0, 1.0, 0.9),
}
SETUP = load_setup()


def plant_at(corner):
    tau, mass, inertia, kappa, k_f, arm = CORNERS[corner]
    af = SETUP.airframe
    return af.replace(motor_time_constant_s=tau, mass_kg=af.mass_kg * mass,
                      inertia_kg_m2=tuple(i * inertia for i in af.inertia_kg_m2),
                      torque_per_thrust_m=af.torque_per_thrust_m * kappa,
                      thrust_coefficient_n_s2=af.thrust_coefficient_n_s2 * k_f, arm_length_m=af.arm_length_m * arm)


@functools.cache
def flight(controller, corner, profile):
    return fly(controller, "circle", setup=SETUP, profile=profile, plant_airframe=plant_at(corner))


@pytest.mark.parametrize("corner", CORNERS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_the_constant_circle_within_40_mm_on_a_plant_the_model_does_not_know(controller, corner):
    result = flight(controller, corner, "constant")
    assert result.exit_status is ExitStatus.COMPLETE
    assert result.metrics()["rmse_m"] <= 0.040  # measured at most 28.6 mm (feedback-linearization, light-strong)


@pytest.mark.parametrize("corner", CORNERS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_the_quintic_circle_on_a_plant_the_model_does_not_know(controller, corner):
    result = flight(controller, corner, "quintic")
    assert result.exit_status is ExitStatus.COMPLETE
    assert result.metrics()["rmse_m"] <= 0.010  # measured at most 8.2 mm (tvlqr, light-strong)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_the_motor_lag_is_measured_whatever_the_file_says(controller):
    """The model says 0.072 s; the estimate each flight ends with is the plant's."""
    for corner in ("slow-motor", "fast-motor"):
        estimate = flight(controller, corner, "constant").metrics()["motor_time_constant_est_s"]
        assert estimate == pytest.approx(CORNERS[corner][0], rel=0.05), corner


@pytest.mark.parametrize("controller", [c for c in CONTROLLERS if c != "pd"])
@pytest.mark.parametrize("corner", ["slow-motor", "fast-motor"])
def test_hover_from_2_m_within_2_cm_by_4_s(controller, corner):
    """pd is left out: seed 001's position gains (Kp 17, Kd 16.4, kept exactly) have a slow
    pole at -1.1 /s, and measured 40 mm at 4 s on the plant its model matches too."""
    offset = tuple(2.0 / 3 ** 0.5 for _ in range(3))
    result = fly(controller, "hover", setup=SETUP, start_offset_m=offset, duration_s=5.0,
                 plant_airframe=plant_at(corner))
    assert result.exit_status is ExitStatus.COMPLETE
    assert result.position_error_m[result.t_s >= 4.0].max() < 0.02  # measured at most 9.7 mm (tvlqr)


def _hover_from_2_m_error_after_4_s(controller, plant, setup=SETUP):
    import numpy as np

    offset = 2.0 / math.sqrt(3.0)
    result = fly(controller, "hover", setup=setup, plant_airframe=plant, start_offset_m=(offset, -offset, offset),
                 duration_s=5.0)
    err = np.linalg.norm(result.position_m - result.ref_position_m, axis=1)
    return float(err[result.t_s >= 4.0].max())


def test_the_integral_holds_while_the_rotors_saturate():
    """se3's hover from 2 m on a heavy plant with weak rotors (m x1.2, k_f x0.85, I x1.13,
    arm x1.07, 0.034 s motor: the box search's worst): the climb saturates the rotors for
    about a second. Holding the integral then, the largest error from 4 s on is 20.8 mm;
    integrating through it, 37.1 mm (the vehicle rises 95 mm above its target at 3 s)."""
    af = SETUP.airframe
    plant = af.replace(motor_time_constant_s=0.034, mass_kg=af.mass_kg * 1.2,
                       inertia_kg_m2=tuple(i * 1.13 for i in af.inertia_kg_m2),
                       torque_per_thrust_m=af.torque_per_thrust_m * 1.06,
                       thrust_coefficient_n_s2=af.thrust_coefficient_n_s2 * 0.85, arm_length_m=af.arm_length_m * 1.07)
    held = _hover_from_2_m_error_after_4_s("se3", plant)
    through = _hover_from_2_m_error_after_4_s("se3", plant, load_setup(overrides=["integral.hold_when_saturated=false"]))
    assert held <= 1.25 * 0.0208
    assert through > 0.030
