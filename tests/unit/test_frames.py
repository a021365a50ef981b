"""The wire-edge frame conversions (NED/FRD <-> ENU/FLU), against hand-worked cases."""

import math

import numpy as np
import pytest

from flightctl.core.frames import (
    attitude_enu_from_ned,
    attitude_ned_from_enu,
    body_vector,
    swap_attitude,
    world_vector,
    yaw_enu_from_ned,
    yaw_ned_from_enu,
)
from flightctl.core.rotation import quat_from_euler, quat_multiply, quat_to_euler, quat_to_matrix

TOL = 1e-12  # exact 180-degree rotations: only rounding


def test_world_vector_north_east_down():
    # 1 m north, 2 m east, 3 m down is x=2 (east), y=1 (north), z=-3 (up) in ENU
    assert world_vector((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert world_vector(world_vector((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)


def test_body_vector_forward_right_down():
    assert body_vector((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)


def test_level_vehicle_facing_east_has_ned_yaw_90_deg():
    q_ned = attitude_ned_from_enu((1.0, 0.0, 0.0, 0.0))  # ENU yaw 0 = facing east
    roll, pitch, yaw = quat_to_euler(q_ned)
    assert abs(roll) < TOL and abs(pitch) < TOL
    assert yaw == pytest.approx(math.pi / 2, abs=TOL)
    assert yaw_ned_from_enu(0.0) == pytest.approx(math.pi / 2, abs=TOL)


@pytest.mark.parametrize("rpy", [(0.3, -0.2, 1.0), (2.5, 0.4, -2.0), (0.0, 0.0, 3.0)])
def test_attitude_round_trip_and_consistency_with_vector_maps(rpy):
    q_enu = quat_from_euler(*rpy)
    q_ned = attitude_ned_from_enu(q_enu)
    back = attitude_enu_from_ned(q_ned)
    assert np.allclose(np.abs(np.dot(back, q_enu)), 1.0, atol=TOL)
    # A body vector rotated in ENU equals the same physical vector rotated in NED.
    v_flu = (0.3, -1.2, 0.7)
    in_enu = np.array(quat_to_matrix(q_enu)) @ np.array(v_flu)
    in_ned = np.array(quat_to_matrix(q_ned)) @ np.array(body_vector(v_flu))
    assert np.allclose(world_vector(tuple(in_ned)), in_enu, atol=1e-12)


def test_positive_ned_roll_is_positive_enu_roll_but_pitch_and_yaw_flip():
    """Right wing down is positive roll in both FRD and FLU; nose up is positive pitch in FRD
    (about right) but negative in FLU (about left)."""
    roll, pitch, _ = quat_to_euler(attitude_enu_from_ned(quat_from_euler(0.2, 0.0, math.pi / 2)))
    assert roll == pytest.approx(0.2, abs=1e-12)
    roll, pitch, _ = quat_to_euler(attitude_enu_from_ned(quat_from_euler(0.0, 0.2, math.pi / 2)))
    assert pitch == pytest.approx(-0.2, abs=1e-12)


def test_yaw_maps_are_inverse():
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert yaw_enu_from_ned(yaw_ned_from_enu(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_the_attitude_swap_is_the_quaternion_products_it_writes_out():
    """swap_attitude (both attitude maps; compiled for the sensor step) against
    ``q_ENU_NED q q_FLU_FRD`` computed with quaternion products, on random attitudes of both
    signs; equal to the bit (a zero may differ in sign)."""
    s = math.sqrt(0.5)
    rng = np.random.default_rng(5)
    for q in rng.normal(size=(2000, 4)):
        q = tuple(float(v) for v in q / np.linalg.norm(q))
        p = quat_multiply(quat_multiply((0.0, s, s, 0.0), q), (0.0, 1.0, 0.0, 0.0))
        p = p if p[0] >= 0.0 else (-p[0], -p[1], -p[2], -p[3])
        assert swap_attitude(*q) == attitude_ned_from_enu(q) == attitude_enu_from_ned(q) == p
