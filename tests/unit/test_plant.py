"""Tests for sim_bridge.plant: the rigid-body quadrotor measured against closed-form physics.

Conventions (flightctl.core.rotation): world z up, body FLU, quaternion (w, x, y, z) body to
world. Every tolerance is a named constant with the reason for its size.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe
from sim_bridge.plant import ExitStatus, PlantState, Quadrotor, SafetyLimits, Wind
from flightctl.core.rotation import quat_from_euler, quat_to_matrix

# The rigid body's closed forms hold without aerodynamics: the shipped airframe with its rotor
# drag off (the rotor drag is measured against its own equations in tests/unit/test_rotor_drag.py).
# Its motors are made fast (5 ms, the published Crazyflie's 0.072 s being the default), so that a
# closed form for a step of the rotor command is off by a few milliseconds of spin-up only; the
# motor lag is measured on its own below, at both time constants.
AF = load_airframe(DEFAULT_AIRFRAME_PATH, ["rotor_drag_in_plane_kg_rad=0", "rotor_drag_inflow_kg_rad=0",
                                           "motor_time_constant_s=0.005"])
G = AF.gravity_m_s2
M = AF.mass_kg
KF = AF.thrust_coefficient_n_s2
W_HOVER = AF.hover_rotor_speed_rad_s
W_MAX = AF.max_rotor_speed_rad_s
HOVER4 = (W_HOVER,) * 4
OFF4 = (0.0, 0.0, 0.0, 0.0)

# RK4 integrates a constant acceleration exactly (the solution is a quadratic); what is
# left is float rounding, ~1e-16 relative per step over 1000-2000 steps of O(10) m
# magnitudes, i.e. ~1e-12 m. 1e-10 keeps two orders of margin; a wrong coefficient in the
# RK4 weights or the gravity sign is an O(1) error.
EXACT_KINEMATICS_TOL = 1e-10
# Hover: 4 k_f w_h^2 equals m g up to one rounding (~1e-16 relative); the resulting
# acceleration error ~1e-15 m/s^2 moves the vehicle ~1e-15 m in 2 s.
HOVER_THRUST_REL_TOL = 1e-12
HOVER_DRIFT_TOL_M = 1e-9
# derivative() is a handful of float operations on O(1e4) rad/s^2 quantities: a relative
# 1e-9 is ~1e7 ulp of slack and still catches any wrong inertia axis or sign.
DERIV_REL_TOL = 1e-9
# The motor lag is advanced with the exact exponential, so after N steps the remaining gap
# is exp(-N dt / tau) up to ~N ulp of rounding.
MOTOR_LAG_REL_TOL = 1e-9
# The textbook "63.2 %" is 1 - 1/e = 0.63212...; quoted to three digits.
ONE_TIME_CONSTANT_FRACTION = 0.632
ONE_TIME_CONSTANT_TOL = 5e-4
# Renormalised every step: the norm can only be off by rounding of the division.
QUAT_NORM_TOL = 1e-12
# Torque-free tumbling conserves world angular momentum and kinetic energy. RK4 at dt = 1 ms
# and rates of a few rad/s has a local error ~(|w| dt)^5 / 120 ~ 1e-14 per step; over 2000
# steps (plus the renormalisation, a second-order projection) measured drift is ~1e-12.
# 1e-9 catches any wrong term in the quaternion kinematics or in the gyroscopic torque,
# which show up as percent-level drift within a second.
CONSERVATION_REL_TOL = 1e-9
# Spin-up: the thrust varies on the motor time scale tau = 5 ms, sampled at h = 1 ms, so
# RK4's fourth-order error in h / tau = 0.2 is measurable: 3e-7 m/s after 50 ms (of a
# 0.32 m/s velocity). Feeding the wrong (start-of-step) rotor speeds to the midpoint
# stages is a first-order error, ~1e-3 m/s.
SPIN_UP_TOL_M_S = 1e-6
# Linear drag v' = c (w - v) / m has the closed form v = w (1 - exp(-c t / m)); RK4's
# truncation error at c dt / m = 3e-4 is ~1e-19 per step, so only rounding remains.
DRAG_CLOSED_FORM_TOL = 1e-12
# Gust: the forcing is smooth except for jumps in its second derivative at the gust edges
# (which sit on step boundaries); measured error vs the closed form is ~1e-13 m/s.
# Sampling the wind at the wrong RK4 stage times is a first-order error, ~1e-5 m/s here.
GUST_TOL_M_S = 1e-11


def make(airframe=AF, **kwargs) -> Quadrotor:
    kwargs.setdefault("ground_z_m", None)
    return Quadrotor(airframe, **kwargs)


def state17(
    position=(0.0, 0.0, 0.0),
    velocity=(0.0, 0.0, 0.0),
    q=(1.0, 0.0, 0.0, 0.0),
    rate=(0.0, 0.0, 0.0),
    rotors=HOVER4,
):
    return (*position, *velocity, *q, *rate, *rotors)


def speeds_for_wrench(airframe, thrust_n, torque_n_m):
    """Rotor speeds producing ``[T, tau]`` exactly (solve A f = wrench, w = sqrt(f / k_f))."""
    f = np.linalg.solve(airframe.allocation_matrix(), np.array([thrust_n, *torque_n_m]))
    assert np.all(f > 0.0), f  # the chosen wrench must be realisable
    return tuple(float(v) for v in np.sqrt(f / airframe.thrust_coefficient_n_s2))


def run(quad: Quadrotor, cmd, n_steps: int) -> ExitStatus:
    status = ExitStatus.RUNNING
    for _ in range(n_steps):
        status = quad.step(cmd)
        if status is not ExitStatus.RUNNING:
            break
    return status


def all_finite(state: PlantState) -> bool:
    return all(math.isfinite(v) for part in state for v in part)


# --- translation -----------------------------------------------------------------------


def test_free_fall_matches_constant_gravity():
    quad = make()
    quad.reset(rotor_speed_rad_s=OFF4)
    assert run(quad, OFF4, 1000) is ExitStatus.RUNNING
    t = quad.t_s
    assert t == pytest.approx(1.0, abs=1e-12)
    s = quad.state
    assert abs(s.position_m[2] - (-0.5 * G * t * t)) <= EXACT_KINEMATICS_TOL
    assert abs(s.velocity_m_s[2] - (-G * t)) <= EXACT_KINEMATICS_TOL
    assert all(abs(v) <= EXACT_KINEMATICS_TOL for v in (*s.position_m[:2], *s.velocity_m_s[:2]))
    assert s.rotor_speed_rad_s == OFF4


def test_hover_thrust_equals_weight_and_vehicle_stays_put():
    assert 4.0 * KF * W_HOVER**2 == pytest.approx(M * G, rel=HOVER_THRUST_REL_TOL)
    quad = make()
    quad.reset()  # rotors default to the hover speed
    assert quad.state.rotor_speed_rad_s == HOVER4
    assert run(quad, HOVER4, 2000) is ExitStatus.RUNNING
    s = quad.state
    assert math.dist(s.position_m, (0.0, 0.0, 0.0)) < HOVER_DRIFT_TOL_M
    assert math.dist(s.velocity_m_s, (0.0, 0.0, 0.0)) < HOVER_DRIFT_TOL_M
    assert s.attitude_q == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-15)
    assert s.body_rate_rad_s == (0.0, 0.0, 0.0)


def test_plus_layout_hovers_the_same():
    plus = AF.replace(layout="plus")
    assert plus.hover_rotor_speed_rad_s == W_HOVER
    quad = make(plus)
    d = quad.derivative(state17(), HOVER4)
    # zero linear and angular acceleration, zero motor drift
    assert all(abs(v) <= 1e-12 for v in d[3:6]), d
    assert all(abs(v) <= 1e-9 for v in d[10:17]), d
    assert run(quad, HOVER4, 2000) is ExitStatus.RUNNING
    s = quad.state
    assert math.dist(s.position_m, (0.0, 0.0, 0.0)) < HOVER_DRIFT_TOL_M
    assert s.body_rate_rad_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_rolled_thrust_accelerates_towards_minus_y():
    roll = math.radians(30.0)
    q = quat_from_euler(roll, 0.0, 0.0)
    quad = make()
    d = quad.derivative(state17(q=q), HOVER4)
    # a = T/m b3 - g e_z with T = m g and b3 = Rx(phi) e_z = (0, -sin phi, cos phi)
    expected = (0.0, -G * math.sin(roll), G * (math.cos(roll) - 1.0))
    assert d[3:6] == pytest.approx(expected, rel=DERIV_REL_TOL, abs=1e-12)
    assert d[4] < 0.0  # positive roll tilts the thrust towards -y (FLU: y is left)
    # integrated: attitude does not change (no rates, no torque) -> constant acceleration
    quad.reset(attitude_q=q)
    assert run(quad, HOVER4, 500) is ExitStatus.RUNNING
    t = quad.t_s
    s = quad.state
    for k in range(3):
        assert abs(s.velocity_m_s[k] - expected[k] * t) <= EXACT_KINEMATICS_TOL
        assert abs(s.position_m[k] - 0.5 * expected[k] * t * t) <= EXACT_KINEMATICS_TOL


def test_upside_down_accelerates_down_at_two_g():
    quad = make()
    quad.reset(attitude_q=quat_from_euler(math.pi, 0.0, 0.0))
    assert run(quad, HOVER4, 200) is ExitStatus.RUNNING
    t = quad.t_s
    s = quad.state
    assert all_finite(s)
    assert abs(s.velocity_m_s[2] - (-2.0 * G * t)) <= EXACT_KINEMATICS_TOL
    assert abs(s.position_m[2] - (-G * t * t)) <= EXACT_KINEMATICS_TOL
    # thrust points straight down: no horizontal motion beyond cos(pi/2) ~ 6e-17 rounding
    assert abs(s.velocity_m_s[1]) <= EXACT_KINEMATICS_TOL


# --- rotation --------------------------------------------------------------------------


TORQUE_N_M = 2e-5  # ~15 % of a rotor's hover thrust times the arm: realisable on every axis


@pytest.mark.parametrize("layout", ["x", "plus"])
@pytest.mark.parametrize("axis", [0, 1, 2], ids=["roll", "pitch", "yaw"])
def test_pure_body_torque_gives_tau_over_inertia_on_that_axis_only(layout, axis):
    af = AF.replace(layout=layout)
    torque = [0.0, 0.0, 0.0]
    torque[axis] = TORQUE_N_M
    w = speeds_for_wrench(af, af.weight_n, torque)
    quad = make(af)
    d = quad.derivative(state17(rotors=w), w)
    inertia = af.inertia_kg_m2
    expected = [0.0, 0.0, 0.0]
    expected[axis] = TORQUE_N_M / inertia[axis]
    scale = TORQUE_N_M / min(inertia)
    for k in range(3):
        assert abs(d[10 + k] - expected[k]) <= DERIV_REL_TOL * scale, (k, d[10:13])
    # collective still equals the weight: no linear acceleration
    assert all(abs(v) <= 1e-12 for v in d[3:6])
    # commanded = actual rotor speeds: no motor drift; attitude at rest: no quaternion rate
    assert all(abs(v) <= 1e-9 for v in d[13:17])
    assert d[6:10] == (0.0, 0.0, 0.0, 0.0)


def test_positive_torques_rotate_the_right_way_when_integrated():
    """Step the plant with a roll torque: p grows as tau / Ixx * t (rate still small)."""
    w = speeds_for_wrench(AF, AF.weight_n, (TORQUE_N_M, 0.0, 0.0))
    quad = make()
    quad.reset(rotor_speed_rad_s=w)
    assert run(quad, w, 10) is ExitStatus.RUNNING
    p, q, r = quad.state.body_rate_rad_s
    # Ixx = Iyy, so the gyroscopic term (Izz - Iyy) q r stays zero with q = r = 0.
    assert p == pytest.approx(TORQUE_N_M / AF.inertia_kg_m2[0] * quad.t_s, rel=DERIV_REL_TOL)
    assert abs(q) <= 1e-12 and abs(r) <= 1e-12
    assert quad.state.attitude_q[1] > 0.0  # rolling about +x


ASYMMETRIC = AF.replace(inertia_kg_m2=(1.2e-5, 1.6e-5, 2.6e-5))


@pytest.mark.parametrize("airframe", [AF, ASYMMETRIC], ids=["crazyflie", "asymmetric"])
def test_gyroscopic_coupling_without_torque(airframe):
    rate = np.array([3.0, -2.0, 5.0])
    inertia = np.diag(airframe.inertia_kg_m2)
    expected = -np.linalg.solve(inertia, np.cross(rate, inertia @ rate))
    hover = (airframe.hover_rotor_speed_rad_s,) * 4
    quad = make(airframe)
    d = quad.derivative(state17(rate=tuple(rate), rotors=hover), hover)
    scale = float(np.max(np.abs(rate))) ** 2  # |w x I w| / I ~ |w|^2
    for k in range(3):
        assert abs(d[10 + k] - expected[k]) <= DERIV_REL_TOL * scale, (k, d[10:13], expected)
    if airframe is ASYMMETRIC:
        assert all(abs(v) > 0.5 for v in expected)  # every axis actually coupled (8.3, 13.1, 0.92)


def test_quaternion_kinematics_match_body_rate():
    """q_dot = 1/2 q (0, w) checked against numpy for a generic attitude and rate."""
    q = quat_from_euler(0.3, -0.4, 1.1)
    rate = (0.7, -1.3, 2.1)
    d = make().derivative(state17(q=q, rate=rate), HOVER4)
    w, x, y, z = q
    # left-multiplication matrix of q applied to the pure quaternion (0, rate)
    lq = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    expected = 0.5 * lq @ np.array([0.0, *rate])
    assert d[6:10] == pytest.approx(tuple(expected), abs=1e-15)


def test_torque_free_tumble_keeps_unit_quaternion_and_conserves_momentum():
    af = ASYMMETRIC
    hover = (af.hover_rotor_speed_rad_s,) * 4  # equal speeds: zero torque in both layouts
    quad = make(af)
    quad.reset(attitude_q=quat_from_euler(0.2, 0.1, -0.3), body_rate_rad_s=(2.0, -1.5, 4.0), rotor_speed_rad_s=hover)
    inertia = np.array(af.inertia_kg_m2)

    def momentum_energy():
        s = quad.state
        omega = np.array(s.body_rate_rad_s)
        r = np.array(quat_to_matrix(s.attitude_q))
        return r @ (inertia * omega), 0.5 * float(omega @ (inertia * omega))

    l0, e0 = momentum_energy()
    for _ in range(2000):
        assert quad.step(hover) is ExitStatus.RUNNING
        assert abs(math.sqrt(sum(c * c for c in quad.state.attitude_q)) - 1.0) <= QUAT_NORM_TOL
    l1, e1 = momentum_energy()
    assert np.linalg.norm(l1 - l0) <= CONSERVATION_REL_TOL * np.linalg.norm(l0)
    assert abs(e1 - e0) <= CONSERVATION_REL_TOL * e0
    # it really tumbled (the body rates changed direction, not a trivial steady spin)
    assert np.linalg.norm(np.array(quad.state.body_rate_rad_s) - np.array((2.0, -1.5, 4.0))) > 0.5


def test_quaternion_stays_unit_with_unequal_rotors():
    quad = make()
    w = tuple(W_HOVER * k for k in (1.002, 0.998, 1.001, 0.999))
    quad.reset(body_rate_rad_s=(1.0, -0.5, 2.0), rotor_speed_rad_s=w)
    for _ in range(2000):
        assert quad.step(w) is ExitStatus.RUNNING
        assert abs(math.sqrt(sum(c * c for c in quad.state.attitude_q)) - 1.0) <= QUAT_NORM_TOL
    assert all_finite(quad.state)


# --- motors ----------------------------------------------------------------------------


@pytest.mark.parametrize("slot", range(4))
def test_nan_command_in_any_slot_is_a_zero_command(slot):
    nan_cmd, zero_cmd = [W_HOVER] * 4, [W_HOVER] * 4
    nan_cmd[slot], zero_cmd[slot] = math.nan, 0.0
    a, b = make(), make()
    for _ in range(20):
        a.step(nan_cmd)
        b.step(zero_cmd)
    assert a.state == b.state
    assert a.state.rotor_speed_rad_s[slot] < W_HOVER * 0.1  # spun down, not held or maxed


@pytest.mark.parametrize("tau_s", [0.005, 0.072])
def test_motor_lag_reaches_63_percent_after_one_time_constant(tau_s):
    af = AF.replace(motor_time_constant_s=tau_s)
    dt = 0.001
    n = round(tau_s / dt)
    quad = make(af, dt_s=dt)
    quad.reset()
    target = W_HOVER + 200.0
    w0 = quad.state.rotor_speed_rad_s[0]
    assert run(quad, (target,) * 4, n) is ExitStatus.RUNNING
    w = quad.state.rotor_speed_rad_s
    fraction = (w[0] - w0) / (target - w0)
    exact = 1.0 - math.exp(-n * dt / tau_s)
    assert fraction == pytest.approx(exact, rel=MOTOR_LAG_REL_TOL)
    assert abs(fraction - ONE_TIME_CONSTANT_FRACTION) <= ONE_TIME_CONSTANT_TOL
    assert w[0] == w[1] == w[2] == w[3]


def test_motor_commands_are_clipped_and_nan_is_zero():
    quad = make()
    de = math.exp(-quad.dt_s / AF.motor_time_constant_s)
    quad.reset()
    quad.step((1e9, -50.0, math.inf, math.nan))
    w = quad.state.rotor_speed_rad_s
    expected = (
        W_MAX + (W_HOVER - W_MAX) * de,  # clipped to max
        W_HOVER * de,  # negative -> 0
        W_MAX + (W_HOVER - W_MAX) * de,  # +inf -> max
        W_HOVER * de,  # NaN -> 0
    )
    assert w == pytest.approx(expected, rel=1e-12)
    # NaN is treated exactly like a zero command (bit-identical trajectory)
    a, b = make(), make()
    a.reset(), b.reset()
    for _ in range(50):
        a.step((W_HOVER, math.nan, W_HOVER, -math.nan))
        b.step((W_HOVER, 0.0, W_HOVER, 0.0))
    assert a.state == b.state
    # a held over-range command settles at, and never beyond, the speed limit
    quad.reset()
    run(quad, (5e3, 5e3, 5e3, 5e3), 200)
    assert max(quad.state.rotor_speed_rad_s) <= W_MAX
    assert quad.state.rotor_speed_rad_s[0] == pytest.approx(W_MAX, rel=1e-12)


def test_rotor_spin_up_feeds_the_lagged_thrust_into_every_rk4_stage():
    """Free fall while the rotors spin up from 0 to w_max: closed-form vertical velocity.

    w(t) = c (1 - exp(-t / tau)), so a_z = 4 k_f c^2 (1 - exp(-t/tau))^2 / m - g integrates to
    v(t) = A (t - 2 tau (1 - e^(-t/tau)) + tau/2 (1 - e^(-2t/tau))) - g t.
    """
    c = W_MAX
    tau = AF.motor_time_constant_s
    quad = make()
    quad.reset(rotor_speed_rad_s=OFF4)
    assert run(quad, (c,) * 4, 50) is ExitStatus.RUNNING
    t = quad.t_s
    a = 4.0 * KF * c * c / M
    v = a * (t - 2.0 * tau * (1.0 - math.exp(-t / tau)) + 0.5 * tau * (1.0 - math.exp(-2.0 * t / tau))) - G * t
    assert abs(quad.state.velocity_m_s[2] - v) <= SPIN_UP_TOL_M_S


# --- ground ----------------------------------------------------------------------------


def test_dropped_vehicle_lands_and_rests_on_the_ground():
    quad = Quadrotor(AF, ground_z_m=0.0)
    z0 = 0.5
    quad.reset(position_m=(0.0, 0.0, z0), rotor_speed_rad_s=OFF4)
    assert not quad.on_ground
    touchdown_s = None
    for _ in range(1000):
        assert quad.step(OFF4) is ExitStatus.RUNNING
        s = quad.state
        assert s.position_m[2] >= 0.0  # never sinks
        if quad.on_ground and touchdown_s is None:
            touchdown_s = quad.t_s
        if touchdown_s is None:  # in the air: free fall
            assert abs(s.position_m[2] - (z0 - 0.5 * G * quad.t_s**2)) <= EXACT_KINEMATICS_TOL
    # first step whose free-fall altitude would be <= 0: t = sqrt(2 z0 / g) = 0.319 s
    expected_touchdown = math.ceil(math.sqrt(2.0 * z0 / G) / quad.dt_s) * quad.dt_s
    assert touchdown_s == pytest.approx(expected_touchdown, abs=1e-9)
    s = quad.state
    assert quad.on_ground
    assert s.position_m == (0.0, 0.0, 0.0)
    assert s.velocity_m_s == (0.0, 0.0, 0.0)
    assert s.body_rate_rad_s == (0.0, 0.0, 0.0)
    # the floor carries the weight: an accelerometer reads +g along body z
    assert quad.specific_force_body_m_s2() == pytest.approx((0.0, 0.0, G), abs=1e-12)


def test_ten_percent_over_hover_lifts_off_the_ground():
    quad = Quadrotor(AF, ground_z_m=0.0)
    w = (W_HOVER * math.sqrt(1.1),) * 4  # thrust = 1.1 m g
    # from standing still with the rotors off: it rests while the rotors spin up
    quad.reset(rotor_speed_rad_s=OFF4)
    quad.step(w)
    assert quad.on_ground
    assert run(quad, w, 999) is ExitStatus.RUNNING
    assert not quad.on_ground
    # net 0.1 g upwards, minus the few-ms spin-up: z(1 s) just under 0.1 g / 2
    z = quad.state.position_m[2]
    assert 0.9 * 0.05 * G < z < 0.05 * G
    # starting with the rotors already at speed it is exactly 0.1 g from t = 0
    quad.reset(rotor_speed_rad_s=w)
    run(quad, w, 500)
    t = quad.t_s
    assert quad.state.position_m[2] == pytest.approx(0.5 * 0.1 * G * t * t, rel=1e-9)
    assert not quad.on_ground


def test_landing_with_thrust_above_weight_stops_the_descent():
    """Touching down at -1 m/s while thrust exceeds the weight: no sinking, no resting."""
    quad = Quadrotor(AF, ground_z_m=0.0)
    w = (W_HOVER * math.sqrt(1.1),) * 4
    quad.reset(position_m=(0.0, 0.0, 0.0005), velocity_m_s=(0.3, 0.0, -1.0), rotor_speed_rad_s=w)
    quad.step(w)
    s = quad.state
    assert s.position_m[2] == 0.0
    assert s.velocity_m_s[2] == 0.0  # inelastic: the downward velocity is absorbed
    assert not quad.on_ground  # lift 1.1 m g > weight: not resting
    run(quad, w, 100)
    assert quad.state.position_m[2] > 0.0
    assert quad.state.velocity_m_s[2] > 0.0


def test_below_hover_on_the_ground_stays_put():
    quad = Quadrotor(AF, ground_z_m=0.0)
    w = (W_HOVER * math.sqrt(0.9),) * 4
    quad.reset(rotor_speed_rad_s=w)
    run(quad, w, 200)
    assert quad.on_ground
    assert quad.state.position_m == (0.0, 0.0, 0.0)
    assert quad.state.velocity_m_s == (0.0, 0.0, 0.0)


def test_reset_on_ground_at_full_thrust_is_not_resting():
    quad = Quadrotor(AF, ground_z_m=0.0)
    quad.reset(rotor_speed_rad_s=(W_MAX,) * 4)
    thrust_accel = 4.0 * AF.max_rotor_thrust_n / M  # ~19 m/s^2, no floor reaction
    assert not quad.on_ground  # lift 1.95 m g > weight: nothing rests on the floor
    assert quad.specific_force_body_m_s2()[2] == pytest.approx(thrust_accel, rel=1e-9)


# --- accelerometer ---------------------------------------------------------------------


def test_specific_force_hover_free_fall_and_tilt():
    quad = make()
    quad.reset()
    quad.step(HOVER4)
    assert quad.specific_force_body_m_s2() == pytest.approx((0.0, 0.0, G), rel=1e-12, abs=1e-12)
    quad.reset(rotor_speed_rad_s=OFF4)
    run(quad, OFF4, 100)
    assert quad.specific_force_body_m_s2() == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # tilted hover: thrust is still along body z, so the reading is (0, 0, T/m) in body axes
    quad.reset(attitude_q=quat_from_euler(0.5, -0.2, 1.0))
    quad.step(HOVER4)
    assert quad.specific_force_body_m_s2() == pytest.approx((0.0, 0.0, G), rel=1e-12, abs=1e-12)


def test_specific_force_uses_the_current_rotor_speeds():
    quad = make()
    quad.reset()
    quad.step((W_MAX,) * 4)  # rotors accelerate during the step
    w = quad.state.rotor_speed_rad_s
    assert quad.specific_force_body_m_s2()[2] == pytest.approx(KF * sum(x * x for x in w) / M, rel=1e-12)


def test_specific_force_includes_drag_in_body_axes():
    c = 0.01
    af = AF.replace(drag_coefficient_n_s_m=c)
    quad = make(af, wind=Wind(steady_m_s=(1.0, 0.0, 0.0)))
    quad.reset(attitude_q=quat_from_euler(0.0, 0.0, math.pi / 2))  # yawed 90 deg: world +x is body -y
    f = quad.specific_force_body_m_s2()
    assert f == pytest.approx((0.0, -c * 1.0 / M, G), rel=1e-12, abs=1e-12)


# --- wind and drag ---------------------------------------------------------------------


def test_steady_wind_drags_hovering_vehicle_along_plus_x():
    c = 0.01
    af = AF.replace(drag_coefficient_n_s_m=c)
    wind = (1.0, 0.0, 0.0)
    quad = make(af, wind=Wind(steady_m_s=wind))
    d = quad.derivative(state17(), HOVER4, wind)
    assert d[3:6] == pytest.approx((c * 1.0 / M, 0.0, 0.0), rel=DERIV_REL_TOL, abs=1e-12)
    assert run(quad, HOVER4, 500) is ExitStatus.RUNNING
    t = quad.t_s
    k = c / M
    s = quad.state
    assert s.velocity_m_s[0] == pytest.approx(1.0 - math.exp(-k * t), abs=DRAG_CLOSED_FORM_TOL)
    assert s.position_m[0] == pytest.approx(t - (1.0 - math.exp(-k * t)) / k, abs=DRAG_CLOSED_FORM_TOL)
    assert abs(s.velocity_m_s[1]) <= 1e-15 and abs(s.velocity_m_s[2]) <= 1e-12
    # no drag coefficient, no wind effect
    still = make(wind=Wind(steady_m_s=wind))
    run(still, HOVER4, 100)
    assert still.state.velocity_m_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)


def test_gust_is_one_minus_cosine():
    peak = (2.0, -1.0, 0.5)
    steady = (0.3, 0.0, 0.0)
    wind = Wind(steady_m_s=steady, gust_peak_m_s=peak, gust_start_s=0.5, gust_duration_s=1.0)
    for t in (0.0, 0.5, 1.5, 2.0):  # before, at start, at end, after
        assert wind.velocity_m_s(t) == pytest.approx(steady, abs=1e-15)
    mid = wind.velocity_m_s(1.0)
    assert mid == pytest.approx(tuple(s + p for s, p in zip(steady, peak)), abs=1e-15)
    quarter = wind.velocity_m_s(0.75)  # 0.5 (1 - cos(pi/2)) = 0.5 of the peak
    assert quarter == pytest.approx(tuple(s + 0.5 * p for s, p in zip(steady, peak)), abs=1e-15)


def test_plant_feels_the_gust_at_its_peak():
    c = 0.01
    af = AF.replace(drag_coefficient_n_s_m=c)
    wind = Wind(gust_peak_m_s=(2.0, 0.0, 0.0), gust_start_s=0.5, gust_duration_s=1.0)
    quad = make(af, wind=wind)
    quad.reset(t_s=0.0)
    quad.step(HOVER4)
    # at t in [0, dt] the gust has not started
    assert quad.state.velocity_m_s[0] == 0.0
    quad.reset(t_s=1.0 - 0.5e-3)  # step centred on the gust peak
    quad.step(HOVER4)
    # v ~ c * 2 / m * dt (the shape is 1 - O((pi dt)^2) around the peak, drag on v is 3e-4 relative)
    assert quad.state.velocity_m_s[0] == pytest.approx(c * 2.0 / M * quad.dt_s, rel=1e-3)


@pytest.mark.parametrize("n_steps", [300, 500, 700])
def test_gust_drag_matches_closed_form(n_steps):
    """v' = k (w(t) - v), k = c / m, v(0) = 0, w = (g/2) (1 - cos(omega (t - t0))) on the gust.

    With u the time spent inside the gust (U at the end of it) and e^(-k (T - t0 - U)) the
    decay after it: v = k g/2 e^(-k (T - t0 - U)) [(1 - e^(-kU)) / k
    - (k cos(omega U) + omega sin(omega U) - k e^(-kU)) / (k^2 + omega^2)].
    """
    c = 0.01
    k = c / M
    peak, t0, duration = 2.0, 0.1, 0.4
    af = AF.replace(drag_coefficient_n_s_m=c)
    wind = Wind(gust_peak_m_s=(peak, 0.0, 0.0), gust_start_s=t0, gust_duration_s=duration)
    plant = make(af, wind=wind)
    assert run(plant, HOVER4, n_steps) is ExitStatus.RUNNING
    t_end = plant.t_s
    u_end = min(t_end, t0 + duration) - t0
    omega = 2.0 * math.pi / duration
    decay = math.exp(-k * u_end)
    inside = (1.0 - decay) / k - (k * math.cos(omega * u_end) + omega * math.sin(omega * u_end) - k * decay) / (
        k * k + omega * omega
    )
    expected = k * 0.5 * peak * math.exp(-k * (t_end - t0 - u_end)) * inside
    assert plant.state.velocity_m_s[0] == pytest.approx(expected, abs=GUST_TOL_M_S)


# --- exit statuses ---------------------------------------------------------------------


def assert_frozen(quad: Quadrotor, status: ExitStatus):
    before, t_before = quad.state, quad.t_s
    for cmd in (HOVER4, OFF4, (W_MAX,) * 4):
        assert quad.step(cmd) is status
    assert quad.state == before
    assert quad.t_s == t_before
    assert quad.status is status


def test_full_throttle_flies_away():
    quad = make(limits=SafetyLimits(fly_away_distance_m=1.0))
    quad.reset()
    full = (W_MAX,) * 4
    status = run(quad, full, 3000)
    assert status is ExitStatus.FLY_AWAY
    # net upward acceleration 4 f_max / m - g = 9.4 m/s^2: 1 m after sqrt(2 / a) = 0.46 s
    # (+ a few ms of motor spin-up)
    a = 4.0 * AF.max_rotor_thrust_n / M - G
    assert math.sqrt(2.0 / a) < quad.t_s < math.sqrt(2.0 / a) + 0.02
    assert quad.state.position_m[2] > 1.0
    assert_frozen(quad, ExitStatus.FLY_AWAY)


def test_fly_away_speed_limit():
    quad = make(limits=SafetyLimits(fly_away_speed_m_s=2.0))
    quad.reset(rotor_speed_rad_s=OFF4)
    assert run(quad, OFF4, 1000) is ExitStatus.FLY_AWAY
    # free fall passes 2 m/s at t = 2 / g = 0.204 s
    assert quad.t_s == pytest.approx(2.0 / G, abs=2 * quad.dt_s)
    assert_frozen(quad, ExitStatus.FLY_AWAY)


def test_differential_thrust_over_spins():
    quad = make()
    quad.reset()
    cmd = (0.0, 0.0, W_MAX, W_MAX)  # left rotors M3, M4 full, right off: roll +
    status = run(quad, cmd, 1000)
    assert status is ExitStatus.OVER_SPIN
    p, q, r = quad.state.body_rate_rad_s
    assert math.sqrt(p * p + q * q + r * r) > SafetyLimits().over_spin_rad_s
    assert p > 0.0
    # roll acceleration 2 f_max (l / sqrt 2) / Ixx = 654 rad/s^2 reaches 100 rad/s in 0.153 s
    alpha = 2.0 * AF.max_rotor_thrust_n * AF.arm_length_m / math.sqrt(2.0) / AF.inertia_kg_m2[0]
    t_min = SafetyLimits().over_spin_rad_s / alpha
    assert t_min < quad.t_s < t_min + 0.02
    assert_frozen(quad, ExitStatus.OVER_SPIN)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"position_m": (math.nan, 0.0, 0.0)},
        {"velocity_m_s": (0.0, math.inf, 0.0)},
        {"body_rate_rad_s": (0.0, 0.0, math.nan)},
        {"rotor_speed_rad_s": (W_HOVER, math.nan, W_HOVER, W_HOVER)},
        {"attitude_q": (math.nan, 0.0, 0.0, 0.0)},
    ],
    ids=["nan-position", "inf-velocity", "nan-rate", "nan-rotor", "nan-quaternion"],
)
def test_non_finite_state_stops_with_nonfinite(kwargs):
    quad = make()
    quad.reset(**kwargs)
    assert quad.step(HOVER4) is ExitStatus.NONFINITE
    assert_frozen(quad, ExitStatus.NONFINITE)
    # reset() clears the status
    quad.reset()
    assert quad.status is ExitStatus.RUNNING
    assert quad.step(HOVER4) is ExitStatus.RUNNING


def test_opposite_infinities_stop_with_nonfinite():
    quad = make()
    quad.reset(position_m=(math.inf, -math.inf, 0.0))
    assert quad.step(HOVER4) is ExitStatus.NONFINITE


def test_huge_finite_state_is_a_fly_away_not_a_crash():
    quad = make()
    quad.reset(position_m=(1e308, 1e308, 0.0))
    assert quad.step(HOVER4) is ExitStatus.FLY_AWAY


# --- determinism -----------------------------------------------------------------------


def test_identical_command_sequences_give_bit_identical_states():
    rng = np.random.default_rng(7)
    cmds = [tuple(float(v) for v in W_HOVER * (1.0 + 0.01 * rng.standard_normal(4))) for _ in range(500)]
    wind = Wind(steady_m_s=(0.5, -0.2, 0.0), gust_peak_m_s=(1.0, 0.0, 0.3), gust_start_s=0.1, gust_duration_s=0.2)
    af = AF.replace(drag_coefficient_n_s_m=0.005)
    a, b = make(af, wind=wind), make(af, wind=wind)
    for quad in (a, b):
        quad.reset(attitude_q=quat_from_euler(0.1, 0.0, 0.2), body_rate_rad_s=(0.3, 0.1, -0.2))
    for cmd in cmds:
        assert a.step(cmd) is b.step(cmd) is ExitStatus.RUNNING
        assert a.state == b.state
    assert a.t_s == b.t_s
    assert a.state.rotor_speed_rad_s != HOVER4  # the commands did something
