"""Tests for flightctl.controllers.mixer: allocation inverse, rotor numbering and saturation priority."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightctl.controllers.mixer import Mixer
from flightctl.core.types import MotorCommand, Wrench
from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe

AF = load_airframe(DEFAULT_AIRFRAME_PATH)
PLUS = AF.replace(layout="plus")
KF = AF.thrust_coefficient_n_s2
W_MAX = AF.max_rotor_speed_rad_s
F_MAX = AF.max_rotor_thrust_n  # 0.144 N per rotor
WEIGHT = AF.weight_n  # 0.294 N, i.e. 51 % of the 0.575 N maximum collective
KAPPA = AF.torque_per_thrust_m
D = AF.arm_length_m / math.sqrt(2.0)  # X layout: rotor offset along each body axis

# The mixer solves a well-conditioned 4x4 system (entries 1, ~0.03 m, ~0.007 m) once and
# then does a few multiply-adds: the round trip loses ~1e-14 relative. 1e-9 is generous
# but six orders below any wrong sign or layout (an O(1) error).
ROUND_TRIP_REL_TOL = 1e-9
# Absolute floor for components requested as 0 (torques ~1e-5 N m at most, thrust ~0.3 N):
# rounding leaves ~1e-18 N m.
TORQUE_ABS_TOL = 1e-15
THRUST_ABS_TOL = 1e-13
# Speeds are sqrt(f / k_f) ~ 1e3 rad/s; sqrt and division add a few ulp.
SPEED_REL_TOL = 1e-12


def mixer(airframe=AF) -> Mixer:
    return Mixer(airframe)



def assert_in_range(speeds):
    assert all(math.isfinite(w) and 0.0 <= w <= W_MAX for w in speeds), speeds


# --- round trip ------------------------------------------------------------------------


@pytest.mark.parametrize("airframe", [AF, PLUS], ids=["x", "plus"])
def test_round_trip_inside_envelope(airframe):
    rng = np.random.default_rng(1234)
    m = mixer(airframe)
    for _ in range(200):
        thrust = float(rng.uniform(0.5, 1.5)) * WEIGHT
        # |tau| <= 2e-4 N m (x, y) and 2e-5 N m (z) keep every rotor inside [0, f_max] at
        # 0.5..1.5 m g (rotor margin >= 0.037 N, roll/pitch spread <= 2e-4 / (2 * 0.0325))
        torque = (
            float(rng.uniform(-2e-4, 2e-4)),
            float(rng.uniform(-2e-4, 2e-4)),
            float(rng.uniform(-2e-5, 2e-5)),
        )
        request = Wrench(thrust, torque)
        f, saturated = m.rotor_thrusts_n(request)
        assert not saturated
        assert all(0.0 < fi < F_MAX for fi in f)
        out = m.wrench_of(f)
        assert out.thrust_n == pytest.approx(thrust, rel=ROUND_TRIP_REL_TOL)
        for k in range(3):
            assert out.torque_n_m[k] == pytest.approx(torque[k], rel=ROUND_TRIP_REL_TOL, abs=TORQUE_ABS_TOL)
        cmd = m.mix(request)
        assert isinstance(cmd, MotorCommand)
        assert cmd.saturated is False
        for w, fi in zip(cmd.rotor_speed_rad_s, f, strict=True):
            assert KF * w * w == pytest.approx(fi, rel=SPEED_REL_TOL)
        speeds, sat2 = m.rotor_speeds_rad_s(request)
        assert speeds == cmd.rotor_speed_rad_s and sat2 is False


def test_hover_request_gives_hover_speed_on_every_rotor():
    cmd = mixer().mix(Wrench(WEIGHT, (0.0, 0.0, 0.0)))
    assert cmd.rotor_speed_rad_s == pytest.approx((AF.hover_rotor_speed_rad_s,) * 4, rel=SPEED_REL_TOL)
    assert not cmd.saturated


# --- "+" layout: seed 000 eq. 2 --------------------------------------------------------


@pytest.mark.parametrize(
    "wrench",
    [
        Wrench(WEIGHT, (0.0, 0.0, 0.0)),
        Wrench(WEIGHT, (1e-4, 0.0, 0.0)),
        Wrench(WEIGHT, (0.0, 1e-4, 0.0)),
        Wrench(WEIGHT, (0.0, 0.0, 1e-5)),
        Wrench(1.2 * WEIGHT, (-7e-5, 4e-5, -1.3e-5)),
    ],
    ids=["hover", "roll", "pitch", "yaw", "mixed"],
)
def test_plus_layout_is_seed_000_eq_2(wrench):
    k, l, b = KF, PLUS.arm_length_m, KAPPA * KF
    t = wrench.thrust_n
    tau_phi, tau_theta, tau_psi = wrench.torque_n_m
    expected_sq = (
        t / (4 * k) - tau_theta / (2 * k * l) - tau_psi / (4 * b),
        t / (4 * k) - tau_phi / (2 * k * l) + tau_psi / (4 * b),
        t / (4 * k) + tau_theta / (2 * k * l) - tau_psi / (4 * b),
        t / (4 * k) + tau_phi / (2 * k * l) + tau_psi / (4 * b),
    )
    cmd = mixer(PLUS).mix(wrench)
    assert not cmd.saturated
    for w, w2 in zip(cmd.rotor_speed_rad_s, expected_sq, strict=True):
        assert w * w == pytest.approx(w2, rel=ROUND_TRIP_REL_TOL)


# --- X layout: firmware numbering M1 FR CCW, M2 BR CW, M3 BL CCW, M4 FL CW ----------------


def deltas(wrench_torque):
    """Rotor thrust change (N) from hover for a pure torque request."""
    m = mixer()
    hover, _ = m.rotor_thrusts_n(Wrench(WEIGHT, (0.0, 0.0, 0.0)))
    f, saturated = m.rotor_thrusts_n(Wrench(WEIGHT, wrench_torque))
    assert not saturated
    return [fi - hi for fi, hi in zip(f, hover, strict=True)]


def test_x_positive_roll_speeds_up_left_rotors():
    tau = 1e-4
    d = deltas((tau, 0.0, 0.0))
    # tau_x = sum y_i f_i with y = (-D, -D, +D, +D): each rotor moves by tau / (4 D)
    expected = tau / (4.0 * D)
    assert d == pytest.approx([-expected, -expected, expected, expected], rel=ROUND_TRIP_REL_TOL)


def test_x_positive_pitch_speeds_up_back_rotors():
    tau = 1e-4
    d = deltas((0.0, tau, 0.0))
    # tau_y = -sum x_i f_i with x = (+D, -D, -D, +D): M2, M3 (back) go up
    expected = tau / (4.0 * D)
    assert d == pytest.approx([-expected, expected, expected, -expected], rel=ROUND_TRIP_REL_TOL)


def test_x_positive_yaw_speeds_up_cw_rotors():
    tau = 1e-5
    d = deltas((0.0, 0.0, tau))
    # CCW rotors (M1, M3) react with -kappa f about z, CW (M2, M4) with +kappa f
    expected = tau / (4.0 * KAPPA)
    assert d == pytest.approx([-expected, expected, -expected, expected], rel=ROUND_TRIP_REL_TOL)


# --- saturation priority ---------------------------------------------------------------


def test_a_huge_yaw_is_reduced_roll_pitch_kept():
    m = mixer()
    request = Wrench(WEIGHT, (5e-4, -3e-4, 1.0))  # 1 N m of yaw is ~1000x what the rotors give
    f, saturated = m.rotor_thrusts_n(request)
    assert saturated
    out = m.wrench_of(f)
    assert out.torque_n_m[0] == pytest.approx(5e-4, rel=ROUND_TRIP_REL_TOL)
    assert out.torque_n_m[1] == pytest.approx(-3e-4, rel=ROUND_TRIP_REL_TOL)
    assert out.thrust_n == pytest.approx(WEIGHT, rel=ROUND_TRIP_REL_TOL)
    # yaw reduced but same sign and as large as fits: some rotor hits a limit
    assert 0.0 < out.torque_n_m[2] < 1.0
    assert out.torque_n_m[2] < 4.0 * KAPPA * F_MAX
    assert min(f) == pytest.approx(0.0, abs=1e-15) or max(f) == pytest.approx(F_MAX, rel=1e-12)
    cmd = m.mix(request)
    assert cmd.saturated
    assert_in_range(cmd.rotor_speed_rad_s)


def test_a_yaw_alone_is_scaled_to_the_largest_fit():
    m = mixer()
    f, saturated = m.rotor_thrusts_n(Wrench(WEIGHT, (0.0, 0.0, -1.0)))
    assert saturated
    # base WEIGHT / 4 = 0.0736 N per rotor; negative yaw moves the CCW rotors (M1, M3) up
    # and the CW rotors (M2, M4) down by the same amount. Hover is 51 % of f_max, so the
    # CCW rotors reach f_max (margin 0.0702 N) before the CW ones reach 0 (margin 0.0736 N):
    # realised yaw = -4 kappa (f_max - WEIGHT / 4), thrust unchanged.
    out = m.wrench_of(f)
    margin = min(F_MAX - WEIGHT / 4.0, WEIGHT / 4.0)
    assert margin == F_MAX - WEIGHT / 4.0
    assert out.torque_n_m[2] == pytest.approx(-4.0 * KAPPA * margin, rel=ROUND_TRIP_REL_TOL)
    assert out.thrust_n == pytest.approx(WEIGHT, rel=ROUND_TRIP_REL_TOL)
    assert f[0] == pytest.approx(F_MAX, rel=1e-12) and f[2] == pytest.approx(F_MAX, rel=1e-12)
    assert f[1] == pytest.approx(f[3]) and f[1] > 0.0


def test_b_thrust_above_maximum_gives_way_to_roll():
    m = mixer()
    tau_x = 1e-3
    request = Wrench(10.0 * WEIGHT, (tau_x, 0.0, 0.0))
    f, saturated = m.rotor_thrusts_n(request)
    assert saturated
    out = m.wrench_of(f)
    assert out.torque_n_m[0] == pytest.approx(tau_x, rel=ROUND_TRIP_REL_TOL)
    assert abs(out.torque_n_m[1]) <= TORQUE_ABS_TOL and abs(out.torque_n_m[2]) <= TORQUE_ABS_TOL
    # thrust drops exactly as far as needed: the left rotors sit at f_max
    delta = tau_x / (4.0 * D)
    assert out.thrust_n == pytest.approx(4.0 * (F_MAX - delta), rel=ROUND_TRIP_REL_TOL)
    assert f[2] == pytest.approx(F_MAX, rel=1e-12) and f[3] == pytest.approx(F_MAX, rel=1e-12)
    speeds, _ = m.rotor_speeds_rad_s(request)
    assert_in_range(speeds)


def test_c_thrust_near_zero_is_raised_for_roll():
    m = mixer()
    tau_x = 1e-3
    request = Wrench(1e-6, (tau_x, 0.0, 0.0))
    f, saturated = m.rotor_thrusts_n(request)
    assert saturated
    out = m.wrench_of(f)
    assert out.torque_n_m[0] == pytest.approx(tau_x, rel=ROUND_TRIP_REL_TOL)
    # thrust rises just enough: the right rotors sit at 0
    delta = tau_x / (4.0 * D)
    assert out.thrust_n == pytest.approx(4.0 * delta, rel=ROUND_TRIP_REL_TOL)
    assert f[0] == pytest.approx(0.0, abs=1e-15) and f[1] == pytest.approx(0.0, abs=1e-15)
    speeds, _ = m.rotor_speeds_rad_s(request)
    assert_in_range(speeds)


def test_negative_thrust_request_is_raised_to_zero():
    f, saturated = mixer().rotor_thrusts_n(Wrench(-1.0, (0.0, 0.0, 0.0)))
    assert saturated
    assert f == (0.0, 0.0, 0.0, 0.0)


# (0.012, 0.005) and (-0.009, 0.004) need 1.8 and 1.3 times the rotor range: just beyond it
@pytest.mark.parametrize(
    "torque", [(1.0, 0.5, 0.0), (-0.02, 0.07, 0.0), (0.3, -0.3, 0.01), (0.012, 0.005, 0.0), (-0.009, 0.004, 0.0)]
)
def test_d_roll_pitch_beyond_range_keeps_direction(torque):
    m = mixer()
    f, saturated = m.rotor_thrusts_n(Wrench(WEIGHT, torque))
    assert saturated
    out = m.wrench_of(f)
    tx, ty, _ = out.torque_n_m
    # scaled down, same direction: the ratio tau_x / tau_y and the signs are preserved
    assert abs(tx) < abs(torque[0]) and abs(ty) < abs(torque[1])
    assert tx * ty * torque[0] * torque[1] > 0.0
    assert tx / ty == pytest.approx(torque[0] / torque[1], rel=ROUND_TRIP_REL_TOL)
    # the roll/pitch spread uses the whole rotor range
    assert max(f) - min(f) == pytest.approx(F_MAX, rel=1e-12)
    speeds, sat = m.rotor_speeds_rad_s(Wrench(WEIGHT, torque))
    assert sat
    assert_in_range(speeds)


@pytest.mark.parametrize("airframe", [AF, PLUS], ids=["x", "plus"])
def test_every_output_within_rotor_range(airframe):
    rng = np.random.default_rng(99)
    m = mixer(airframe)
    for _ in range(300):
        request = Wrench(float(rng.uniform(-1.0, 2.0)), tuple(float(v) for v in rng.normal(0.0, 3e-3, 3)))
        speeds, _ = m.rotor_speeds_rad_s(request)
        assert_in_range(speeds)


# --- non-finite requests ---------------------------------------------------------------


@pytest.mark.parametrize(
    "wrench",
    [
        Wrench(math.nan, (0.0, 0.0, 0.0)),
        Wrench(math.inf, (0.0, 0.0, 0.0)),
        Wrench(-math.inf, (0.0, 0.0, 0.0)),
        Wrench(WEIGHT, (math.nan, 0.0, 0.0)),
        Wrench(WEIGHT, (0.0, math.inf, 0.0)),
        Wrench(WEIGHT, (0.0, 0.0, -math.inf)),
        Wrench(math.nan, (math.nan, math.nan, math.nan)),
    ],
    ids=["nan-T", "inf-T", "-inf-T", "nan-tx", "inf-ty", "-inf-tz", "all-nan"],
)
def test_non_finite_request_gives_finite_saturated_command(wrench):
    cmd = mixer().mix(wrench)
    assert cmd.saturated is True
    assert_in_range(cmd.rotor_speed_rad_s)


def test_non_finite_torque_keeps_finite_thrust_with_zero_torque():
    m = mixer()
    f, saturated = m.rotor_thrusts_n(Wrench(WEIGHT, (math.nan, 1e-4, 0.0)))
    assert saturated
    out = m.wrench_of(f)
    assert out.thrust_n == pytest.approx(WEIGHT, rel=ROUND_TRIP_REL_TOL)
    assert all(abs(v) <= TORQUE_ABS_TOL for v in out.torque_n_m)


@pytest.mark.parametrize("torque", [(1e308, 0.0, 0.0), (3e307, 3e307, 0.0)])
def test_huge_finite_torque_gives_finite_speeds(torque):
    cmd = mixer().mix(Wrench(WEIGHT, torque))
    assert cmd.saturated
    assert_in_range(cmd.rotor_speed_rad_s)
