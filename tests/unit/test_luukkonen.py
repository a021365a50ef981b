"""Seed 000's tracking PD (flightctl.controllers.luukkonen) while it turns to a new yaw.

Its desired roll and pitch take the vehicle's measured yaw, not the reference's: Z-Y-X roll
and pitch tilt about the axes of the vehicle's own heading frame. With the reference's yaw the
commanded tilt was turned by the yaw still to go. Told to turn 178 deg while 0.36 m from its
target, the vehicle pushed almost directly away from the target and the offset grew to 0.53 m.
"""

from __future__ import annotations

import math

import pytest

from flightctl.controllers.luukkonen import LuukkonenPD
from flightctl.controllers.pipeline import build_pipeline
from flightctl.params import load_setup
from flightctl.core.types import Reference, VehicleState
from sim_bridge.plant import Quadrotor
from flightctl.core.rotation import quat_from_euler, rotate

SETUP = load_setup()
AF = SETUP.airframe
#: The yaw-change flights isolate the frame of phi_d, theta_d: their plant and model have 5 ms motors, as
#: when they were measured, because the published 0.072 s (the default) adds a height error of its own
#: while the vehicle moves 0.36 m, yaw change or not (20 mm without one, 32-42 mm with).
FAST_MOTORS = load_setup(overrides=["motor_time_constant_s=0.005"])
GAINS = SETUP.params.luukkonen


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -135.0, 178.0])
def test_the_desired_tilt_points_the_thrust_axis_along_d_whatever_the_yaw_setpoint(yaw_deg):
    """A level vehicle facing ``yaw_deg``, 0.1 m from its target, at rest. The roll and
    pitch it asks for must tilt its thrust axis along d = K_P (p_d - p) + (0, 0, g), and
    they must not depend on the reference's yaw. With the reference's yaw in phi_d, theta_d,
    the axis came out turned by yaw - psi_d (up to 178 deg here)."""
    ctrl = LuukkonenPD(AF, GAINS, tilt_max_rad=SETUP.params.tilt_max_rad)
    yaw = math.radians(yaw_deg)
    position, target = (0.06, -0.08, 1.0), (0.0, 0.0, 1.02)
    state = VehicleState(position, (0.0, 0.0, 0.0), quat_from_euler(0.0, 0.0, yaw), (0.0, 0.0, 0.0))
    kp, g = GAINS.position_kp, AF.gravity_m_s2
    d = [kp[i] * (target[i] - position[i]) for i in range(3)]
    d[2] += g  # 3.7 m/s^2 horizontal: inside the 35 deg cone, so the tilt limit does not act
    norm = math.sqrt(sum(c * c for c in d))
    torques = set()
    for psi_d_deg in (-178.0, -90.0, 0.0, 45.0, 178.0):
        w = ctrl.update(0.0, state, Reference(target, (0.0, 0.0, 0.0), yaw_rad=math.radians(psi_d_deg)))
        # Level and at rest, the roll and pitch torques are K_P phi_d I_xx and K_P theta_d I_yy.
        roll_d = w.torque_n_m[0] / (GAINS.attitude_kp[0] * AF.inertia_kg_m2[0])
        pitch_d = w.torque_n_m[1] / (GAINS.attitude_kp[1] * AF.inertia_kg_m2[1])
        axis = rotate(quat_from_euler(roll_d, pitch_d, yaw), (0.0, 0.0, 1.0))
        for a, c in zip(axis, d):
            assert a == pytest.approx(c / norm, abs=1e-12)  # the same vector to rounding
        torques.add(w.torque_n_m[:2])
    assert len(torques) == 1  # bit for bit, whatever psi_d is


def fly_yaw_change(yaw_deg: float):
    """Hover 0.36 m from (0, 0, 1), facing east, told to face ``yaw_deg``. Returns the largest
    distance from the target, the largest height error, the time after which the vehicle stays
    within 2 cm, and the final distance."""
    plant = Quadrotor(FAST_MOTORS.airframe, dt_s=0.001)
    start, target = (0.3, 0.2, 1.0), (0.0, 0.0, 1.0)
    plant.reset(start)
    pipeline = build_pipeline("luukkonen-pd", FAST_MOTORS.airframe, FAST_MOTORS.params)
    reference = Reference(target, (0.0, 0.0, 0.0), yaw_rad=math.radians(yaw_deg))
    worst = worst_dz = 0.0
    settled_s = None
    for k in range(5000):
        if k % 2 == 0:  # the 500 Hz attitude loop on the 1 kHz plant
            s = plant.state
            command = pipeline.step(k * 0.001, VehicleState(s[0], s[1], s[2], s[3]), reference)
        plant.step(command.rotor_speed_rad_s)
        p = plant.state[0]
        distance = math.dist(p, target)
        worst = max(worst, distance)
        worst_dz = max(worst_dz, abs(p[2] - target[2]))
        if distance > 0.02:
            settled_s = None
        elif settled_s is None:
            settled_s = (k + 1) * 0.001
    return worst, worst_dz, settled_s, math.dist(plant.state[0], target)


@pytest.mark.parametrize("yaw_deg", [90.0, 178.0, -178.0])
def test_a_large_yaw_change_does_not_push_luukkonen_pd_away_from_its_position_target(yaw_deg):
    # Measured with the vehicle's yaw in phi_d, theta_d (with the reference's in brackets):
    # largest distance 0.361 m, the start, at 90 and +-178 deg (0.361 / 0.527 / 0.509 m);
    # height error 5.5-6.3 mm (49 / 157 / 149 mm); within 2 cm from 0.90-0.91 s, as without a
    # yaw change (1.01 / 1.43 / 2.32 s); 0.04-0.06 mm away after 5 s (0.3-0.7 mm).
    worst, worst_dz, settled_s, final = fly_yaw_change(yaw_deg)
    assert worst < math.dist((0.3, 0.2, 1.0), (0.0, 0.0, 1.0)) + 0.005  # never beyond the start
    assert worst_dz < 0.010
    assert settled_s is not None and settled_s < 1.0
    assert final < 0.001
