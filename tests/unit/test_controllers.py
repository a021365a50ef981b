"""Tests for the controllers' shared math (flightctl.controllers.base), the motor-lag
compensator, the integral wrapper and the three controllers' one-tick behaviour.

Conventions (flightctl.core.rotation): world z up, body FLU, q = (w, x, y, z) body to world,
Z-Y-X Euler angles. Everything here is pure math or a handful of controller ticks; the
closed-loop flights live in tests/unit/test_flight.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightctl.controllers import CONTROLLERS, SETPOINT_CONTROLLERS, make_controller
from flightctl.controllers.base import (
    RateDivider,
    attitude_error,
    euler_angles_and_rates,
    jerk_body_rates,
    limit_tilt,
    thrust_vector_attitude,
)
from flightctl.controllers.integral import IntegralAction
from flightctl.controllers.luukkonen import LuukkonenPD
from flightctl.controllers.pd import CascadedPD
from flightctl.controllers.pipeline import build_pipeline
from flightctl.params import load_setup
from flightctl.controllers.motor_lag import MotorLagCompensator
from flightctl.trajectories import make_trajectory
from flightctl.core.types import Reference, VehicleState, Wrench
from flightctl.core.rotation import (
    IDENTITY_Q,
    quat_from_euler,
    quat_multiply,
    quat_to_euler,
    quat_to_matrix,
    rotate,
    tilt_rad,
)

SETUP = load_setup()
AF = SETUP.airframe
PARAMS = SETUP.params
M = AF.mass_kg
G = AF.gravity_m_s2
GENERIC_Q = quat_from_euler(0.3, -0.2, 1.0)  # no symmetry hides a sign or an axis swap

# Pure float identities (quaternion products, matrix_to_quat of an orthonormal matrix):
# a few ulp of O(1) numbers.
EXACT_TOL = 1e-12


def axis_angle_q(axis, angle_rad):
    n = math.sqrt(sum(a * a for a in axis))
    s = math.sin(0.5 * angle_rad) / n
    return (math.cos(0.5 * angle_rad), axis[0] * s, axis[1] * s, axis[2] * s)


def column(mat, j):
    return np.array([mat[0][j], mat[1][j], mat[2][j]])


def hover_state(position=(0.0, 0.0, 1.0)):
    return VehicleState(position, (0.0, 0.0, 0.0), IDENTITY_Q, (0.0, 0.0, 0.0))


# --- attitude_error ----------------------------------------------------------------------


def test_attitude_error_is_zero_for_equal_attitudes():
    for q in (IDENTITY_Q, GENERIC_Q, quat_from_euler(-2.0, 1.2, -3.0)):
        assert np.allclose(attitude_error(q, q), 0.0, atol=EXACT_TOL)


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)], ids=["x", "y", "z"])
@pytest.mark.parametrize("angle", [0.1, 0.03, -0.05])
def test_attitude_error_of_a_small_body_rotation_is_its_rotation_vector(axis, angle):
    """Target = q0 rotated by ``angle`` about a *body* axis (right multiplication). The
    error is 2 sin(angle/2) * axis = angle*axis - angle^3/24 axis: cubic deviation."""
    target = quat_multiply(GENERIC_Q, axis_angle_q(axis, angle))
    err = np.array(attitude_error(GENERIC_Q, target))
    rotvec = angle * np.array(axis)
    deviation = np.linalg.norm(err - rotvec)
    # The deviation must be the cubic term itself (1 % covers the a^5 term), not just small.
    assert deviation == pytest.approx(abs(angle) ** 3 / 24.0, rel=1e-2)
    # ...and it points along the axis (no leakage into the other two components).
    assert np.linalg.norm(np.cross(err, axis)) < EXACT_TOL


def test_attitude_error_equals_the_euler_difference_for_small_angles():
    """From level, a small ZYX Euler target (d_roll, d_pitch, d_yaw) gives an error equal to
    that difference up to second-order cross terms (|delta|^2 ~ 1e-6 here)."""
    small = 1e-3
    second_order_tol = 2.0 * small**2
    for d in [(small, 0.0, 0.0), (0.0, -small, 0.0), (0.0, 0.0, small), (small, -0.7 * small, 0.5 * small)]:
        err = attitude_error(IDENTITY_Q, quat_from_euler(*d))
        assert np.allclose(err, d, atol=second_order_tol, rtol=0.0)


def test_attitude_error_sign_target_rolled_positive_gives_positive_x():
    err = attitude_error(IDENTITY_Q, quat_from_euler(0.1, 0.0, 0.0))
    # 2 sin(0.05) = 0.09996: the cubic term is 4e-5
    assert err[0] == pytest.approx(0.1, abs=1e-4)
    assert err[0] == pytest.approx(2.0 * math.sin(0.05), abs=EXACT_TOL)
    assert abs(err[1]) < EXACT_TOL and abs(err[2]) < EXACT_TOL


def test_attitude_error_is_the_same_for_q_and_minus_q_targets():
    target = quat_multiply(GENERIC_Q, axis_angle_q((0.2, -1.0, 0.4), 0.8))
    neg = tuple(-c for c in target)
    assert attitude_error(GENERIC_Q, target) == attitude_error(GENERIC_Q, neg)
    # and the current attitude's sign does not matter either
    assert np.allclose(attitude_error(tuple(-c for c in GENERIC_Q), target), attitude_error(GENERIC_Q, target),
                       atol=EXACT_TOL)


def test_attitude_error_takes_the_short_way_near_180_deg():
    axis = np.array((0.3, 0.5, -0.8))
    axis /= np.linalg.norm(axis)
    for deg, sign in ((179.0, 1.0), (181.0, -1.0)):  # 181 deg one way is 179 deg the other
        target = quat_multiply(GENERIC_Q, axis_angle_q(tuple(axis), math.radians(deg)))
        err = np.array(attitude_error(GENERIC_Q, target))
        assert np.linalg.norm(err) == pytest.approx(2.0 * math.sin(math.radians(179.0 / 2.0)), rel=1e-12)
        assert np.dot(err, axis) * sign > 0.0


# --- thrust_vector_attitude --------------------------------------------------------------

FORCES = [(0.0, 0.0, 0.3), (0.05, -0.02, 0.29), (-0.1, 0.08, 0.2), (0.2, 0.0, 0.05), (0.0, -0.3, 0.01)]
YAWS = [0.0, 1.0, -2.5, math.pi - 1e-3]


@pytest.mark.parametrize("force", FORCES)
@pytest.mark.parametrize("yaw", YAWS)
def test_thrust_vector_attitude_body_z_is_the_force_direction_and_frame_is_right_handed(force, yaw):
    q, b1, b2, b3, norm = thrust_vector_attitude(*force, yaw)
    f = np.array(force)
    assert norm == pytest.approx(np.linalg.norm(f), rel=EXACT_TOL)
    r = quat_to_matrix(q)
    assert np.allclose(column(r, 2), f / np.linalg.norm(f), atol=EXACT_TOL)
    # returned axes are the columns of the returned attitude
    for j, b in enumerate((b1, b2, b3)):
        assert np.allclose(column(r, j), b, atol=EXACT_TOL)
    frame = np.array([b1, b2, b3]).T
    assert np.allclose(frame.T @ frame, np.eye(3), atol=EXACT_TOL)
    assert np.linalg.det(frame) == pytest.approx(1.0, abs=EXACT_TOL)
    assert np.allclose(np.cross(b1, b2), b3, atol=EXACT_TOL)
    # b2 = b3 x heading: the heading (cos yaw, sin yaw, 0) lies in the b1-b3 plane, ahead
    assert np.dot(b2, (math.cos(yaw), math.sin(yaw), 0.0)) == pytest.approx(0.0, abs=EXACT_TOL)
    assert np.dot(b1, (math.cos(yaw), math.sin(yaw), 0.0)) > 0.0


@pytest.mark.parametrize("yaw", YAWS)
def test_thrust_vector_attitude_yaw_for_a_vertical_force(yaw):
    q, *_ = thrust_vector_attitude(0.0, 0.0, M * G, yaw)
    roll, pitch, psi = quat_to_euler(q)
    assert abs(roll) < EXACT_TOL and abs(pitch) < EXACT_TOL
    assert math.remainder(psi - yaw, 2.0 * math.pi) == pytest.approx(0.0, abs=EXACT_TOL)


# --- limit_tilt --------------------------------------------------------------------------

TILT_MAX = math.radians(35.0)
MIN_FZ = 0.1 * M * G


def test_limit_tilt_leaves_a_force_inside_the_cone_unchanged():
    f = (0.05, -0.03, 0.3)  # tilt 11 deg
    assert limit_tilt(*f, TILT_MAX, MIN_FZ) == (*f, False)


def test_limit_tilt_scales_the_horizontal_part_onto_the_cone_edge():
    f = (0.4, -0.3, 0.25)  # tilt 63 deg
    fx, fy, fz, limited = limit_tilt(*f, TILT_MAX, MIN_FZ)
    assert limited
    assert fz == f[2]  # vertical component kept exactly
    assert math.atan2(math.hypot(fx, fy), fz) == pytest.approx(TILT_MAX, rel=EXACT_TOL)
    assert math.atan2(fy, fx) == pytest.approx(math.atan2(f[1], f[0]), abs=EXACT_TOL)  # direction kept


def test_limit_tilt_raises_a_downward_force_to_min_force_z():
    fx, fy, fz, limited = limit_tilt(0.0, 0.0, -0.2, TILT_MAX, MIN_FZ)
    assert (fx, fy, fz, limited) == (0.0, 0.0, MIN_FZ, True)
    fx, fy, fz, limited = limit_tilt(0.1, 0.0, -0.2, TILT_MAX, MIN_FZ)
    assert limited and fz == MIN_FZ
    assert fx == pytest.approx(MIN_FZ * math.tan(TILT_MAX), rel=EXACT_TOL)


# --- euler_angles_and_rates --------------------------------------------------------------


def test_euler_rates_match_a_finite_difference_of_quat_to_euler():
    """Integrate q' = 0.5 q * (0, w) for +-2 us (exactly: q(t) = q0 * exp(w t / 2) for a
    constant body rate) and central-difference quat_to_euler."""
    q0 = quat_from_euler(0.3, -0.2, 1.0)
    w = (0.7, -0.4, 0.9)
    h = 2e-6
    # central difference: truncation ~h^2 |angle'''| ~ 1e-11, rounding ~1e-16 / h ~ 5e-11
    fd_tol = 1e-8

    def q_at(t):
        n = math.sqrt(sum(c * c for c in w))
        return quat_multiply(q0, axis_angle_q(w, n * t))

    angles, rates = euler_angles_and_rates(q0, w)
    assert np.allclose(angles, (0.3, -0.2, 1.0), atol=EXACT_TOL)
    assert np.allclose(angles, quat_to_euler(q0), atol=EXACT_TOL)
    fd = (np.array(quat_to_euler(q_at(h))) - np.array(quat_to_euler(q_at(-h)))) / (2.0 * h)
    assert np.allclose(rates, fd, atol=fd_tol, rtol=0.0)
    # and the body rates are not the Euler rates at this attitude (the test can tell)
    assert np.max(np.abs(np.array(rates) - np.array(w))) > 0.1


# --- jerk_body_rates ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "a0, jerk, yaw",
    [
        ((1.0, -0.5, 0.3), (2.0, 1.5, -0.7), 0.4),
        ((0.0, 0.0, 0.0), (0.0, 3.0, 0.0), 0.0),
        ((-2.0, 1.0, -1.0), (0.5, -4.0, 2.0), -2.2),
    ],
)
def test_jerk_body_rates_turn_the_thrust_axis_as_the_reference_does(a0, jerk, yaw):
    """b3(t) = (a0 + j t + g e_z)/|.|; its finite-difference derivative must equal
    w x b3 with w = R(q) * jerk_body_rates(...) (the yaw rate term is along b3 and drops out)."""
    a0, jerk = np.array(a0), np.array(jerk)
    e_z = np.array((0.0, 0.0, G))
    h = 1e-5
    # central difference: truncation h^2 |b3'''| ~ 1e-9, rounding ~1e-16 / h ~ 1e-11
    fd_tol = 1e-8

    def b3(t):
        f = a0 + jerk * t + e_z
        return f / np.linalg.norm(f)

    force = M * (a0 + e_z)
    q, b1, b2, b3_0, f_norm = thrust_vector_attitude(*force, yaw)
    omega_body = jerk_body_rates(tuple(jerk), 0.6, b1, b2, b3_0, f_norm, M)
    omega_world = np.array(rotate(q, omega_body))
    db3 = (b3(h) - b3(-h)) / (2.0 * h)
    assert np.allclose(np.cross(omega_world, b3_0), db3, atol=fd_tol, rtol=0.0)
    assert np.linalg.norm(db3) > 0.05  # a real turn, not 0 == 0
    assert omega_body[2] == pytest.approx(0.6 * b3_0[2], rel=EXACT_TOL)  # r = yaw rate * b3_z


# --- RateDivider -------------------------------------------------------------------------


def test_rate_divider_fires_exactly_every_5th_tick():
    div = RateDivider(100.0, 500.0)
    fired = [k for k in range(1000) if div.due(k * 0.002)]
    assert fired == list(range(0, 1000, 5))


@pytest.mark.parametrize("rate", [300.0, 1000.0, 70.0, -100.0])
def test_rate_divider_rejects_rates_that_do_not_divide(rate):
    with pytest.raises(ValueError):
        RateDivider(rate, 500.0)


def test_rate_divider_rejects_a_zero_rate_with_value_error():
    with pytest.raises(ValueError):
        RateDivider(0.0, 500.0)


def test_rate_divider_resynchronises_after_a_jump_in_time():
    div = RateDivider(100.0, 500.0)
    for k in range(10):
        div.due(k * 0.002)
    # jump forward 3.3 s (a pause): it fires at once, then every 5th tick from the new time
    t0 = 3.3
    fired = [k for k in range(50) if div.due(t0 + k * 0.002)]
    assert fired == list(range(0, 50, 5))
    # reset: a jump backwards fires at once too
    div.reset()
    assert div.due(0.0)
    assert not div.due(0.002)


# --- MotorLagCompensator -----------------------------------------------------------------

DT = 1.0 / PARAMS.rates.attitude_hz  # 0.002 s
SLOW = load_setup(overrides=["motor_time_constant_s=0.072"]).airframe  # the default, said here: these tests need it
FAST = load_setup(overrides=["motor_time_constant_s=0.005"]).airframe
TAU_EFF = 0.015


def simulate_motor(comp, desired, w0, n, tau):
    """Exact ZOH first-order motor: w_{k+1} = cmd + (w_k - cmd) exp(-dt/tau)."""
    decay = math.exp(-DT / tau)
    w = np.full(4, w0)
    speeds, cmds = [], []
    for _ in range(n):
        cmd = np.array(comp.update(desired))
        cmds.append(cmd)
        w = cmd + (w - cmd) * decay
        speeds.append(w.copy())
    return np.array(speeds), np.array(cmds)


def test_motor_lag_compensator_speeds_the_step_response_to_the_effective_time_constant():
    comp = MotorLagCompensator(SLOW, TAU_EFF, DT)
    assert comp.enabled and comp.gain == pytest.approx(0.072 / 0.015)
    w_h = SLOW.hover_rotor_speed_rad_s
    step = 100.0  # small enough that w_h + gain * step (2269 rad/s) stays below w_max: no clipping
    speeds, cmds = simulate_motor(comp, (w_h + step,) * 4, w_h, 200, 0.072)
    frac = (speeds[:, 0] - w_h) / step
    t63 = (np.argmax(frac >= 1.0 - math.exp(-1.0)) + 1) * DT
    # "within a tick or two" of 15 ms (measured 16 ms: 8 ticks; the uncompensated motor needs 72 ms)
    assert abs(t63 - TAU_EFF) <= 2 * DT
    assert frac[-1] == pytest.approx(1.0, abs=1e-6)  # settles on the desired speed, no offset
    assert np.all(frac <= 1.0 + 1e-12)  # first-order lead: no overshoot
    assert np.all((cmds >= 0.0) & (cmds <= SLOW.max_rotor_speed_rad_s))


def test_motor_lag_compensator_commands_stay_within_the_motor_range():
    comp = MotorLagCompensator(SLOW, TAU_EFF, DT)
    w_max = SLOW.max_rotor_speed_rad_s
    w_h = SLOW.hover_rotor_speed_rad_s
    _, up = simulate_motor(comp, (w_max,) * 4, w_h, 100, 0.072)
    _, down = simulate_motor(comp, (0.0, 100.0, 0.0, 100.0), w_max, 100, 0.072)
    cmds = np.vstack([up, down])
    assert cmds.min() >= 0.0 and cmds.max() <= w_max
    assert up.max() == w_max and down.min() == 0.0  # the clip was really exercised


@pytest.mark.parametrize("tau_eff", [0.005, 0.015, 0.0])
def test_motor_lag_compensator_passes_through_when_motor_is_already_fast(tau_eff):
    comp = MotorLagCompensator(FAST, tau_eff, DT)  # a 5 ms motor: already as fast as asked
    assert comp.enabled is False
    desired = (1234.5, 0.0, 2500.0, 1788.0)
    assert comp.update(desired) == desired


# --- IntegralAction ----------------------------------------------------------------------


class RecordingController:
    name = "recorder"

    def __init__(self):
        self.references = []
        self.resets = 0

    def update(self, t_s, state, reference):
        self.references.append(reference)
        return Wrench(0.0, (0.0, 0.0, 0.0))

    def reset(self):
        self.resets += 1


KI = (1.0, 2.0, 3.0)
ERR = (0.01, -0.02, 0.03)  # |e| = 3.7 cm < engage 0.3 m


def run_integral(wrapper, reference, state, n_ticks, dt=DT):
    for k in range(n_ticks + 1):  # n+1 calls span n intervals of dt
        wrapper.update(k * dt, state, reference)


def test_integral_adds_ki_e_n_dt_to_the_reference_acceleration():
    inner = RecordingController()
    wrap = IntegralAction(inner, KI, limit_m_s2=3.0, engage_error_m=0.3)
    state = hover_state((0.0, 0.0, 1.0))
    ref = Reference((ERR[0], ERR[1], 1.0 + ERR[2]), acceleration_m_s2=(0.1, 0.2, 0.3))
    n = 250
    run_integral(wrap, ref, state, n)
    expected = [KI[i] * ERR[i] * n * DT for i in range(3)]
    # summing n products of dt = t_k - t_{k-1}: ~n ulp relative
    assert np.allclose(wrap.acceleration_m_s2, expected, rtol=1e-10, atol=0.0)
    assert np.allclose(inner.references[-1].acceleration_m_s2, np.add((0.1, 0.2, 0.3), expected), rtol=1e-10)
    assert inner.references[0].acceleration_m_s2 == (0.1, 0.2, 0.3)  # first call: no dt yet
    assert inner.references[-1].position_m == ref.position_m  # only the acceleration changes


def test_integral_is_clamped_at_the_limit():
    inner = RecordingController()
    wrap = IntegralAction(inner, (100.0, 100.0, 100.0), limit_m_s2=0.5, engage_error_m=0.3)
    run_integral(wrap, Reference((ERR[0], ERR[1], 1.0 + ERR[2])), hover_state(), 500)
    assert wrap.acceleration_m_s2 == (0.5, -0.5, 0.5)


def test_integral_does_not_accumulate_beyond_engage_error_or_without_position():
    inner = RecordingController()
    wrap = IntegralAction(inner, KI, limit_m_s2=3.0, engage_error_m=0.3)
    run_integral(wrap, Reference((0.31, 0.0, 1.0)), hover_state(), 100)  # 31 cm > 30 cm
    assert wrap.acceleration_m_s2 == (0.0, 0.0, 0.0)
    run_integral(wrap, Reference(None, velocity_m_s=(1.0, 0.0, 0.0)), hover_state(), 100)
    assert wrap.acceleration_m_s2 == (0.0, 0.0, 0.0)
    assert all(r.acceleration_m_s2 == (0.0, 0.0, 0.0) for r in inner.references)


def test_integral_reset_clears_it_and_resets_the_inner_controller():
    inner = RecordingController()
    wrap = IntegralAction(inner, KI, limit_m_s2=3.0, engage_error_m=0.3)
    resets_before = inner.resets
    run_integral(wrap, Reference((ERR[0], ERR[1], 1.0 + ERR[2])), hover_state(), 50)
    assert wrap.acceleration_m_s2 != (0.0, 0.0, 0.0)
    wrap.reset()
    assert wrap.acceleration_m_s2 == (0.0, 0.0, 0.0)
    assert inner.resets == resets_before + 1
    # after reset the first call has no dt again (no jump integrated across the reset)
    wrap.update(100.0, hover_state(), Reference((ERR[0], ERR[1], 1.0 + ERR[2])))
    assert wrap.acceleration_m_s2 == (0.0, 0.0, 0.0)


# --- CascadedPD --------------------------------------------------------------------------


def bare_pd(params=PARAMS):
    return CascadedPD(
        AF,
        params.pd_position,
        params.pd_attitude,
        tilt_max_rad=params.tilt_max_rad,
        position_rate_hz=params.rates.position_hz,
        attitude_rate_hz=params.rates.attitude_hz,
    )


def test_cascaded_pd_runs_the_position_loop_every_attitude_over_position_ticks(monkeypatch):
    pd = bare_pd()
    ratio = round(PARAMS.rates.attitude_hz / PARAMS.rates.position_hz)
    assert ratio == 5
    calls = []
    original = pd.position.update

    def counting(t_s, state, reference):
        calls.append(t_s)
        return original(t_s, state, reference)

    monkeypatch.setattr(pd.position, "update", counting)
    ref = Reference((0.01, 0.0, 1.0))
    targets = []
    for k in range(50):
        pd.update(k * DT, hover_state(), ref)
        targets.append(pd.attitude_target)
    assert calls == [k * DT for k in range(0, 50, ratio)]
    # the target object changes only on those ticks
    changed = [k for k in range(1, 50) if targets[k] is not targets[k - 1]]
    assert changed == list(range(ratio, 50, ratio))


def test_cascaded_pd_at_exact_hover_commands_weight_and_no_torque():
    pd = bare_pd()
    w = pd.update(0.0, hover_state((0.3, -0.2, 1.0)), Reference((0.3, -0.2, 1.0)))
    assert w.thrust_n == pytest.approx(M * G, abs=1e-12)
    assert np.allclose(w.torque_n_m, 0.0, atol=1e-12)


def test_cascaded_pd_sign_of_the_pitch_torque_for_an_x_error():
    """Reference 1 cm ahead (+x). To accelerate toward +x the FLU body z axis must tilt
    toward +x; Ry(theta) e_z = (sin theta, 0, cos theta), so that is a *positive* rotation
    about +y (nose down in FLU): the pitch torque demand is positive. Likewise a +y error
    needs body z toward +y, Rx(phi) e_z = (0, -sin phi, cos phi): a negative roll."""
    pd = bare_pd()
    kp_x = PARAMS.pd_position.kp[0]
    w = pd.update(0.0, hover_state(), Reference((0.01, 0.0, 1.0)))
    theta = math.atan2(kp_x * 0.01, G)  # desired tilt of the thrust vector
    expected = AF.inertia_kg_m2[1] * PARAMS.pd_attitude.kp[1] * 2.0 * math.sin(0.5 * theta)
    assert w.torque_n_m[1] > 0.0
    assert w.torque_n_m[1] == pytest.approx(expected, rel=1e-9)
    assert abs(w.torque_n_m[0]) < 1e-15 and abs(w.torque_n_m[2]) < 1e-15
    assert w.thrust_n == pytest.approx(M * G, rel=1e-12)  # level: F . b3 = F_z = m g
    pd.reset()
    w = pd.update(0.0, hover_state(), Reference((0.0, 0.01, 1.0)))
    assert w.torque_n_m[0] < 0.0
    assert w.torque_n_m[0] == pytest.approx(-expected * AF.inertia_kg_m2[0] / AF.inertia_kg_m2[1], rel=1e-9)


# --- LuukkonenPD -------------------------------------------------------------------------


def test_luukkonen_hover_thrust_is_seed000_eq1_for_a_tilted_state():
    ctrl = LuukkonenPD(AF, PARAMS.luukkonen, mode="hover")
    roll, pitch = 0.25, -0.15
    state = VehicleState((0.4, -0.3, 0.8), (0.2, 0.1, -0.3), quat_from_euler(roll, pitch, 0.7), (0.0, 0.0, 0.0))
    ref = Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.1))
    kp_z, kd_z = PARAMS.luukkonen.position_kp[2], PARAMS.luukkonen.position_kd[2]
    expected = (G + kd_z * (0.1 - (-0.3)) + kp_z * (1.0 - 0.8)) * M / (math.cos(roll) * math.cos(pitch))
    w = ctrl.update(0.0, state, ref)
    assert w.thrust_n == pytest.approx(expected, rel=EXACT_TOL)
    # hover mode levels the vehicle: roll/pitch torques oppose the tilt (no x/y control)
    kp_att = PARAMS.luukkonen.attitude_kp
    assert w.torque_n_m[0] == pytest.approx(-kp_att[0] * roll * AF.inertia_kg_m2[0], rel=1e-9)
    assert w.torque_n_m[1] == pytest.approx(-kp_att[1] * pitch * AF.inertia_kg_m2[1], rel=1e-9)


def test_luukkonen_tracking_at_hover_gives_weight_and_no_torque():
    ctrl = LuukkonenPD(AF, PARAMS.luukkonen)
    w = ctrl.update(0.0, hover_state(), Reference((0.0, 0.0, 1.0)))
    assert w.thrust_n == pytest.approx(M * G, abs=1e-12)
    assert np.allclose(w.torque_n_m, 0.0, atol=1e-15)


# --- every controller --------------------------------------------------------------------


def make(name):
    return make_controller(name, AF, PARAMS, make_trajectory("circle") if name in ("tvlqr", "nmpc") else None)


def tilted_state(position):
    return VehicleState(position, (0.3, -0.2, 0.1), quat_from_euler(0.1, -0.05, 0.2), (0.2, -0.1, 0.05))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_is_finite_for_velocity_only_and_far_references(name):
    ctrl = make(name)
    for t, state, ref in [
        (0.0, tilted_state((0.0, 0.0, 1.0)), Reference(None, velocity_m_s=(1.0, -0.5, 0.2))),
        (0.002, tilted_state((0.0, 0.0, 1.0)), Reference(None, velocity_m_s=None)),
        (0.004, hover_state((5.0, 0.0, 1.0)), Reference((0.0, 0.0, 1.0))),
        (0.006, tilted_state((-3.0, 4.0, 1.0)), Reference((0.0, 0.0, 1.0))),
    ]:
        w = ctrl.update(t, state, ref)
        assert math.isfinite(w.thrust_n) and w.thrust_n >= 0.0
        assert all(math.isfinite(c) for c in w.torque_n_m)
        # stays within what the rotors can do at all (4 f_max): no runaway demand
        assert w.thrust_n < 4.0 * AF.max_rotor_thrust_n


def test_pd_far_away_target_is_held_at_the_tilt_cone():
    pd = make("pd")
    pd.update(0.0, hover_state((5.0, 0.0, 1.0)), Reference((0.0, 0.0, 1.0)))
    assert tilt_rad(pd.attitude_target.attitude_q) == pytest.approx(PARAMS.tilt_max_rad, rel=1e-9)


def test_lqr_far_away_position_error_is_clamped():
    """max_position_error_m = 1 m: a target 5 m or 10 m above gives the identical thrust,
    that of a 1 m error (thrust is not touched by the tilt cone, so only the clamp can
    make them equal)."""
    lqr = make("lqr")
    k = lqr.gain_matrix
    assert PARAMS.lqr.max_position_error_m == 1.0
    ref = Reference((0.0, 0.0, 1.0))
    w5 = lqr.update(0.0, hover_state((0.0, 0.0, -4.0)), ref)
    w10 = lqr.update(0.0, hover_state((0.0, 0.0, -9.0)), ref)
    # e_z = -1 m after the clamp: T = m g - K[0, 2] * (-1)
    assert w5.thrust_n == pytest.approx(M * G + k[0, 2], rel=1e-12)
    assert w10.thrust_n == pytest.approx(w5.thrust_n, rel=1e-12)
    w_half = lqr.update(0.0, hover_state((0.0, 0.0, 0.5)), ref)  # inside the clamp: linear
    assert w_half.thrust_n == pytest.approx(M * G + 0.5 * k[0, 2], rel=1e-12)


def update_sequence(ctrl):
    rng = np.random.default_rng(7)
    out = []
    for k in range(40):
        pos = tuple(float(v) for v in rng.normal(0.0, 0.05, 3) + (0.0, 0.0, 1.0))
        vel = tuple(float(v) for v in rng.normal(0.0, 0.1, 3))
        q = quat_from_euler(*(float(v) for v in rng.normal(0.0, 0.05, 3)))
        rate = tuple(float(v) for v in rng.normal(0.0, 0.2, 3))
        ref = Reference((0.0, 0.0, 1.0), (0.1, 0.0, 0.0), acceleration_m_s2=(0.0, 0.2, 0.0), yaw_rad=0.1)
        out.append(ctrl.update(k * DT, VehicleState(pos, vel, q, rate), ref))
    return out


@pytest.mark.parametrize("name", CONTROLLERS)
def test_reset_makes_a_repeated_sequence_identical(name):
    pipeline = build_pipeline(name, AF, PARAMS, make_trajectory("circle") if name in ("tvlqr", "nmpc") else None)
    ctrl = pipeline.controller
    assert isinstance(ctrl, IntegralAction)  # z integral on in the shipped gains: state to reset
    first = update_sequence(ctrl)
    assert ctrl.acceleration_m_s2 != (0.0, 0.0, 0.0)
    second_without_reset = update_sequence(ctrl)
    ctrl.reset()
    second = update_sequence(ctrl)
    assert second == first
    assert second_without_reset != first  # the state carried over really matters


def test_every_controller_builds_without_a_trajectory_as_the_service_builds_it():
    """The service knows no trajectory: each controller it offers (CTRL_SEL) builds without
    one and answers a hover setpoint with about the weight (tvlqr, mpc and nmpc hold it)."""
    import importlib.util

    from flightctl.controllers import SETPOINT_CONTROLLERS
    from flightctl.service.parameters import CONTROLLER_CHOICES

    assert set(CONTROLLER_CHOICES) == set(SETPOINT_CONTROLLERS) == set(CONTROLLERS)
    ref = Reference((0.0, 0.0, 1.0))
    state = VehicleState((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for name in SETPOINT_CONTROLLERS:
        if name == "nmpc" and importlib.util.find_spec("casadi") is None:
            continue  # the optional extra (tests/unit/test_nmpc.py covers its absence)
        wrench = make_controller(name, AF, PARAMS).update(0.0, state, ref)
        assert wrench.thrust_n == pytest.approx(AF.weight_n, rel=0.02), name


@pytest.mark.parametrize("rpy", [(0.3, -0.2, 1.0), (-1.2, 0.7, -2.5), (0.0, 0.0, 3.1)])
def test_euler_angles_of_axes_match_the_quaternion_route(rpy):
    from flightctl.controllers.base import euler_angles_of_axes
    from flightctl.core.rotation import quat_to_matrix

    r = quat_to_matrix(quat_from_euler(*rpy))
    b1, b2, b3 = ((r[0][0], r[1][0], r[2][0]), (r[0][1], r[1][1], r[2][1]), (r[0][2], r[1][2], r[2][2]))
    assert euler_angles_of_axes(b1, b2, b3) == pytest.approx(rpy, abs=1e-12)


@pytest.mark.parametrize("yaw_rad", [math.pi / 2, math.pi, -2.5])
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "nmpc" else n
                                  for n in SETPOINT_CONTROLLERS])  # nmpc: ~6 s a heading
def test_every_setpoint_controller_recovers_an_offset_at_any_heading(name, yaw_rad):
    """A hover setpoint at a heading other than east (ENU yaw 0): MAVLink's yaw 0 faces north,
    ENU 90 degrees. The hover LQR, designed at yaw 0, once flew away there (21 m in 5 s)."""
    from flightctl.controllers.pipeline import build_pipeline
    from flightctl.params import load_setup
    from flightctl.sim.runner import simulate
    from flightctl.trajectories import Hover
    from sim_bridge.plant import Quadrotor
    from flightctl.core.rotation import quat_from_euler

    setup = load_setup()
    plant = Quadrotor(setup.airframe, dt_s=1.0 / setup.params.rates.physics_hz)
    pipeline = build_pipeline(name, setup.airframe, setup.params)
    result = simulate(plant, pipeline, Hover(yaw_rad=yaw_rad, duration_s=5.0), duration_s=5.0,
                      attitude_rate_hz=setup.params.rates.attitude_hz, start_offset_m=(0.3, 0.5, 0.2),
                      initial_attitude_q=quat_from_euler(0.0, 0.0, yaw_rad))
    err = result.position_error_m
    # measured at yaw 0: every controller is within 2.5 cm of the setpoint after 4 s of a 0.62 m
    # offset (pd's slow position pole is the slowest); the heading must not matter
    assert err[result.t_s >= 4.0].max() < 0.025, name


@pytest.mark.parametrize("name", ["pd", "luukkonen-pd", "lqr", "se3", "tvlqr", "mpc", "nmpc", "feedback-linearization"])
def test_every_service_controller_flies_a_yaw_rate_setpoint(name):
    """A yaw-rate setpoint as the service builds it (type_mask ignores yaw: the reference
    yaw is the vehicle's own, re-read every tick, plus a yaw rate): hovering, each
    controller the service offers turns at the commanded 1 rad/s within 1.5 s and holds its
    position. Measured with the shipped rotor drag: 1.000 rad/s for the controllers whose
    model has it (lqr, se3, tvlqr, mpc, feedback-linearization); pd 0.981 (it models the drag
    too; its yaw loop is the slowest, 0.98 without rotor drag as well), luukkonen-pd 0.974 and
    nmpc 0.926 (planning through its 0.08 s motor), whose models leave out the drag's yaw
    damping (B_z / I_zz = 0.54 /s, which a rate loop without integral action falls short by;
    without rotor drag 1.000 and 1.000). The held-reference MPCs had kept the yaw still until
    their reference advanced with r."""
    import importlib.util
    import math

    from flightctl.controllers.pipeline import build_pipeline
    from flightctl.params import load_setup
    from sim_bridge.plant import Quadrotor
    from flightctl.core.rotation import quat_to_euler

    if name == "nmpc" and importlib.util.find_spec("casadi") is None:
        pytest.skip("CasADi (the nmpc extra) is not installed")
    setup = load_setup(overrides=["nmpc.solve_time_budget_s=1.0", "mpc.solve_time_budget_s=1.0"])
    pipeline = build_pipeline(name, setup.airframe, setup.params, None)
    plant = Quadrotor(setup.airframe, dt_s=1e-3, ground_z_m=None)
    plant.reset(position_m=(0.0, 0.0, 1.0), attitude_q=(1.0, 0.0, 0.0, 0.0))
    pipeline.reset()
    for k in range(750):  # 1.5 s at 500 Hz
        x = plant.state_vector()
        state = VehicleState(x[0:3], x[3:6], x[6:10], x[10:13])
        ref = Reference((0.0, 0.0, 1.0), yaw_rad=quat_to_euler(state.attitude_q)[2], yaw_rate_rad_s=1.0)
        command = pipeline.step(k * 0.002, state, ref)
        for _ in range(2):
            plant.step(command.rotor_speed_rad_s)
    x = plant.state_vector()
    drag_free_model = name in ("luukkonen-pd", "nmpc")
    assert x[12] == pytest.approx(1.0, abs=(0.09 if name == "nmpc" else 0.06) if drag_free_model else 0.05)  # body yaw rate (level: the world's)
    assert math.dist(x[0:3], (0.0, 0.0, 1.0)) < 0.005
