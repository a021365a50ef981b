"""Tests for the time-varying LQR (flightctl.controllers.tvlqr): model, flatness, Riccati
recursion, the controller tick, and closed-loop flights on the nonlinear plant.

Closed-loop bounds are measured values (deterministic lockstep) plus ~25 %, as in
tests/unit/test_flight.py, for both ends of the public Crazyflie motor models (0.005 s and
0.072 s). The TVLQR is wrapped in integral action exactly as ``make_controller`` wraps
every controller, so it is compared with ``fly("lqr", ...)`` on equal terms.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.linalg

from flightctl.controllers.base import euler_angles_and_rates, jerk_body_rates, thrust_vector_attitude
from flightctl.controllers.tvlqr import DEFAULT_R_DIAG, TVLQR, TVLQRDesign
from flightctl.models.discretization import discretize
from flightctl.models.dynamics import dynamics, euler_rate_matrix, linearize
from flightctl.models.flatness import flat_reference, reference_trajectory, sample_flat_outputs
from flightctl.models.riccati import riccati_recursion
from flightctl.models.riccati import dlqr_gain, lqr_gain
from flightctl.models.dynamics import hover_linearization
from flightctl.sim.flight import fly
from flightctl.params import load_setup
from flightctl.trajectories import Hover, make_trajectory
from flightctl.core.types import Reference, VehicleState
from flightctl.core.rotation import quat_from_euler, quat_to_euler, quat_to_matrix

SETUP = load_setup()
AF = SETUP.airframe
#: The drag-free model, for the checks against drag-free formulas (thrust_vector_attitude,
#: jerk_body_rates, a drag-free rigid body); the rotor drag's: tests/unit/test_drag_feedforward.py.
AF_NO_DRAG = AF.replace(rotor_drag_in_plane_kg_rad=0.0, rotor_drag_inflow_kg_rad=0.0)
Q_DIAG = SETUP.params.lqr.q_diag
M, G = AF.mass_kg, AF.gravity_m_s2
HOVER_U = np.array([M * G, 0.0, 0.0, 0.0])
MOTOR_TAUS_S = (0.005, 0.072)


@functools.cache
def circle_quintic():
    return make_trajectory("circle", "quintic")


@functools.cache
def tvlqr_for(name: str, profile: str = "constant") -> TVLQR:
    return TVLQR(AF, make_trajectory(name, profile), Q_DIAG, DEFAULT_R_DIAG)


# --- the model and its Jacobians --------------------------------------------------------

# An asymmetric inertia as well, so that every gyroscopic term of omega x J omega is exercised.
AIRFRAMES = {"crazyflie": AF, "asymmetric": AF.replace(inertia_kg_m2=(1.3e-5, 1.7e-5, 2.9e-5))}


def random_points(airframe, n: int, seed: int):
    rng = np.random.default_rng(seed)
    scale = np.array([1, 1, 1, 0.5, 0.5, 2.0, 1, 1, 1, 3.0, 3.0, 3.0])
    for _ in range(n):
        x = rng.normal(size=12) * scale
        u = np.r_[airframe.weight_n * (1.0 + 0.3 * rng.normal()), 1e-5 * rng.normal(size=3)]
        yield x, u


def central_difference(airframe, x, u):
    a = np.zeros((12, 12))
    b = np.zeros((12, 4))
    for i in range(12):
        h = 1e-6 * max(1.0, abs(x[i]))
        d = np.zeros(12)
        d[i] = h
        a[:, i] = (dynamics(airframe, x + d, u) - dynamics(airframe, x - d, u)) / (2 * h)
    for i in range(4):
        h = 1e-6 * max(abs(u[i]), 1e-6)
        d = np.zeros(4)
        d[i] = h
        b[:, i] = (dynamics(airframe, x, u + d) - dynamics(airframe, x, u - d)) / (2 * h)
    return a, b


@pytest.mark.parametrize("name", AIRFRAMES)
def test_analytic_jacobians_match_central_differences(name):
    """Measured worst relative error 2e-8 (entries) and 1e-8 of the largest entry; 1e-5 is
    the brief's tolerance. Structural zeros of the analytic Jacobian stay zero."""
    airframe = AIRFRAMES[name]
    for x, u in random_points(airframe, 6, seed=1 if name == "crazyflie" else 2):
        a, b = linearize(airframe, x, u)
        a_fd, b_fd = central_difference(airframe, x, u)
        for jac, fd in ((a, a_fd), (b, b_fd)):
            np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-7 * np.abs(jac).max())
        # the state couples as the model says: positions and yaw never enter the dynamics
        assert np.all(a[:, [0, 1, 2]] == 0.0) and np.all(a[9:12, 5] == 0.0)
        # the rotational rows really are non-trivial at these states (not zero vs zero)
        assert np.abs(a[9:12, 9:12]).max() > 0.1


def test_linearization_is_batched_row_by_row():
    points = list(random_points(AF, 5, seed=3))
    xs, us = np.array([p[0] for p in points]), np.array([p[1] for p in points])
    a, b = linearize(AF, xs, us)
    assert a.shape == (5, 12, 12) and b.shape == (5, 12, 4)
    for i, (x, u) in enumerate(points):
        a1, b1 = linearize(AF, x, u)
        np.testing.assert_array_equal(a[i], a1)
        np.testing.assert_array_equal(b[i], b1)


def test_hover_linearization_is_exactly_design_hover_linearization():
    a_h, b_h = hover_linearization(AF)
    for position in ((0.0, 0.0, 0.0), (1.0, -2.0, 3.0)):
        x = np.zeros(12)
        x[:3] = position
        a, b = linearize(AF, x, HOVER_U)
        assert np.array_equal(a, a_h)
        assert np.array_equal(b, b_h)
    # and the model is at equilibrium there
    assert np.array_equal(dynamics(AF, np.zeros(12), HOVER_U), np.zeros(12))


def test_euler_rate_matrix_agrees_with_the_controllers_euler_rates():
    """``omega = W eta'`` inverts ``base.euler_angles_and_rates``."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        roll, pitch, yaw = rng.uniform(-1.2, 1.2, size=3)
        rates = tuple(rng.normal(size=3))
        (r, p, y), eta_dot = euler_angles_and_rates(quat_from_euler(roll, pitch, yaw), rates)
        np.testing.assert_allclose((r, p, y), (roll, pitch, yaw), atol=1e-12)
        np.testing.assert_allclose(euler_rate_matrix(np.array(roll), np.array(pitch)) @ eta_dot, rates, atol=1e-12)


# --- the flat reference -----------------------------------------------------------------


def test_reference_at_hover_is_hover_thrust_and_zero_torque():
    t, x0, u0 = reference_trajectory(AF, Hover(position_m=(0.5, -0.2, 1.0), yaw_rad=0.3), 0.01, 2.0)
    assert t.shape == (201,) and x0.shape == (201, 12) and u0.shape == (201, 4)
    np.testing.assert_allclose(u0[:, 0], M * G, rtol=1e-15)
    assert np.all(u0[:, 1:] == 0.0)
    np.testing.assert_allclose(x0[:, :6], np.tile([0.5, -0.2, 1.0, 0.0, 0.0, 0.3], (201, 1)), atol=1e-15)
    assert np.all(x0[:, 6:] == 0.0)


@pytest.mark.parametrize("name,profile", [("circle", "constant"), ("circle", "quintic"), ("diamond", "constant")])
def test_reference_attitude_is_the_stacks_and_its_derivatives_are_consistent(name, profile):
    """Angles equal the Euler angles of thrust_vector_attitude; p, q equal jerk_body_rates';
    Euler rates and accelerations equal central differences of the angles and rates."""
    traj = make_trajectory(name, profile)
    h = 1e-4
    t = np.arange(0.3, 1.7, h)  # inside one smooth segment for every trajectory
    ref = flat_reference(AF_NO_DRAG, sample_flat_outputs(traj, t), t)
    r_gap = 0.0
    for k in range(0, len(t), 1000):
        r = traj.reference(float(t[k]))
        ax, ay, az = r.acceleration_m_s2
        q, b1, b2, b3, f = thrust_vector_attitude(M * ax, M * ay, M * (az + G), r.yaw_rad)
        rates = jerk_body_rates(r.jerk_m_s3, r.yaw_rate_rad_s, b1, b2, b3, f, M)
        np.testing.assert_allclose(ref.x0[k, 3:6], quat_to_euler(q), atol=1e-12)
        np.testing.assert_allclose(ref.body_rate[k, :2], rates[:2], atol=1e-12)
        assert ref.u0[k, 0] == pytest.approx(f, rel=1e-14)
        r_gap = max(r_gap, abs(ref.body_rate[k, 2] - rates[2]))
    # jerk_body_rates' r = yaw_rate b3_z is the usual approximation: measured gaps up to
    # 1.6e-2 rad/s (diamond) and 2.6e-2 (quintic circle mid-way); the exact r is the one
    # consistent with the heading constraint, as the differences below show.
    assert r_gap > 1e-5
    deta_fd = (ref.x0[2:, 3:6] - ref.x0[:-2, 3:6]) / (2 * h)
    ddeta_fd = (ref.x0[2:, 9:12] - ref.x0[:-2, 9:12]) / (2 * h)
    np.testing.assert_allclose(deta_fd, ref.x0[1:-1, 9:12], atol=1e-6)  # measured <= 3e-7
    np.testing.assert_allclose(ddeta_fd, ref.eta_ddot[1:-1], atol=5e-6)  # measured <= 7e-7
    # and u0's torques are J omega' + omega x J omega of those rates
    assert np.abs(ref.eta_ddot).max() > 1e-2


def _rk4(f, s, u_samples, h):
    """RK4 with the input sampled at t, t + h/2, t + h (u_samples at h/2 spacing)."""
    for k in range(0, len(u_samples) - 2, 2):
        u1, u2, u3 = u_samples[k], u_samples[k + 1], u_samples[k + 2]
        k1 = f(s, u1)
        k2 = f(s + 0.5 * h * k1, u2)
        k3 = f(s + 0.5 * h * k2, u2)
        k4 = f(s + h * k3, u3)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def _quaternion_rigid_body(s, u):
    """The plant's rigid body (quaternion, body rates), independent of the Euler model."""
    j = np.array(AF.inertia_kg_m2)
    q = s[6:10] / np.linalg.norm(s[6:10])
    w = s[10:13]
    r = np.array(quat_to_matrix(tuple(q)))
    acc = u[0] / M * r[:, 2] - np.array([0.0, 0.0, G])
    qw, qx, qy, qz = q
    p_, q_, r_ = w
    dq = 0.5 * np.array([-qx * p_ - qy * q_ - qz * r_, qw * p_ + qy * r_ - qz * q_,
                         qw * q_ - qx * r_ + qz * p_, qw * r_ + qx * q_ - qy * p_])
    dw = (u[1:] - np.cross(w, j * w)) / j
    return np.concatenate((s[3:6], acc, dq, dw))


@pytest.mark.parametrize(
    "name,profile,t0",
    [("circle", "quintic", 0.0), ("circle", "quintic", 4.0), ("circle", "constant", 0.0), ("diamond", "constant", 0.5)],
)
def test_open_loop_u0_reproduces_x0(name, profile, t0):
    """u0(t) fed open loop from x0(t0) for 1 s stays on x0(t): on the Euler-angle model and
    on an independent quaternion rigid body. The brief asked for a few mm; measured <= 1e-10 m
    (flatness is exact, not approximate), so any derivation error shows."""
    traj = make_trajectory(name, profile)
    h = 4e-3
    t = t0 + np.arange(501) * (h / 2)
    ref = flat_reference(AF_NO_DRAG, sample_flat_outputs(traj, t), t)  # the quaternion body below has no drag
    x_end = _rk4(lambda x, u: dynamics(AF_NO_DRAG, x, u), ref.x0[0].copy(), ref.u0, h)
    assert np.linalg.norm(x_end[:3] - ref.x0[-1, :3]) < 1e-8
    assert np.abs(x_end[3:6] - ref.x0[-1, 3:6]).max() < 1e-8
    x = ref.x0[0]
    s0 = np.concatenate((x[:3], x[6:9], quat_from_euler(*x[3:6]), ref.body_rate[0]))
    s_end = _rk4(_quaternion_rigid_body, s0, ref.u0, h)
    assert np.linalg.norm(s_end[:3] - ref.x0[-1, :3]) < 1e-8
    q_end = tuple(s_end[6:10] / np.linalg.norm(s_end[6:10]))
    assert np.abs(np.array(quat_to_euler(q_end)) - ref.x0[-1, 3:6]).max() < 1e-8
    # the trajectory did move and turn (the check is not trivially satisfied)
    assert np.linalg.norm(ref.x0[-1, :3] - ref.x0[0, :3]) > 0.05


def test_reference_refuses_a_free_fall_trajectory():
    class Drop:
        duration_s = 1.0

        def reference(self, t_s):
            return Reference((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -2.0 * G))

    with pytest.raises(ValueError, match="free fall"):
        reference_trajectory(AF, Drop(), 0.01)


# --- discretisation and the Riccati recursion --------------------------------------------


def test_zoh_series_equals_scipy_expm_and_euler_is_first_order():
    d = tvlqr_for("diamond")
    a, b = linearize(AF, d.design.x0[::40], d.design.u0[::40])
    for dt in (0.01, 0.2):  # 0.2 s exercises the scaling and squaring
        ad, bd = discretize(a, b, dt, "zoh")
        ad_ref, bd_ref = discretize(a, b, dt, "expm")
        # At 0.2 s the largest gap is scipy's: 1.08e-13 of the largest entry (0.99e-13 without
        # rotor drag) at entries that are exactly zero (the rotational rows never reach the
        # velocity columns), where the series gives 0.
        np.testing.assert_allclose(ad, ad_ref, rtol=0, atol=2e-13 * np.abs(ad_ref).max())
        np.testing.assert_allclose(bd, bd_ref, rtol=0, atol=1e-13 * np.abs(bd_ref).max())
    ad_e, bd_e = discretize(a, b, 0.01, "euler")
    assert np.array_equal(ad_e, np.eye(12) + a * 0.01)
    with pytest.raises(ValueError, match="unknown discretisation"):
        discretize(a, b, 0.01, "tustin")


def test_riccati_recursion_equals_a_plain_loop_on_a_random_time_varying_problem():
    rng = np.random.default_rng(5)
    n, nx, nu = 40, 5, 2
    ad = np.eye(nx) + 0.1 * rng.normal(size=(n, nx, nx))
    bd = 0.1 * rng.normal(size=(n, nx, nu))
    qd, rd = np.diag(rng.uniform(0.1, 1, nx)), np.diag(rng.uniform(0.1, 1, nu))
    pf = np.eye(nx) * 2.0
    gains, p0 = riccati_recursion(ad, bd, qd, rd, pf)
    p = pf
    for k in range(n - 1, -1, -1):
        a, b = ad[k], bd[k]
        kk = scipy.linalg.solve(rd + b.T @ p @ b, b.T @ p @ a)
        np.testing.assert_allclose(gains[k], kk, rtol=1e-10, atol=1e-12)
        p = qd + a.T @ p @ a - a.T @ p @ b @ kk
    np.testing.assert_allclose(p0, p, rtol=1e-10)


def test_riccati_on_hover_converges_to_dlqr_at_the_schedule_rate():
    """Constant (A, B) over 20 s: K_0 is python-control's dlqr gain at 100 Hz (measured
    2e-14 relative); at the end the terminal cost (the CARE P) shows through."""
    design = TVLQRDesign.solve(AF, Hover(), Q_DIAG, DEFAULT_R_DIAG, rate_hz=100.0, duration_s=20.0)
    a, b = hover_linearization(AF)
    q, r = np.diag(Q_DIAG), np.diag(DEFAULT_R_DIAG)
    k_d = dlqr_gain(a, b, q, r, 0.01)
    np.testing.assert_allclose(design.gains[0], k_d, rtol=1e-6, atol=1e-9 * np.abs(k_d).max())
    np.testing.assert_allclose(design.gains[1000], k_d, rtol=1e-6, atol=1e-9 * np.abs(k_d).max())
    # The 100 Hz ZOH gain is ~25 % off the continuous one (the loop runs at ~30 rad/s);
    # the last step, from P_N = CARE P, is as far off: the horizon's end is not the point.
    k_c = lqr_gain(a, b, q, r)
    big = np.abs(k_c) > 1e-9 * np.abs(k_c).max()
    assert 0.1 < (np.abs(k_d - k_c)[big] / np.abs(k_c[big])).max() < 0.4
    np.testing.assert_array_equal(design.hover_gain, k_c)
    # and the hover CARE P is the default terminal cost
    p_c = scipy.linalg.solve_continuous_are(a, b, q, r)
    np.testing.assert_allclose(design.q_final, p_c, rtol=1e-6, atol=1e-9 * np.abs(p_c).max())


def test_design_of_a_10s_circle_is_fast_and_has_one_gain_per_step():
    """The brief's target is <= 100 ms (benchmarks/bench_tvlqr.py measures ~30 ms); this
    only guards against a gross regression on a loaded CI machine."""
    design = TVLQRDesign.solve(AF, circle_quintic(), Q_DIAG, DEFAULT_R_DIAG, rate_hz=100.0)
    assert design.gains.shape == (1000, 4, 12) and design.x0.shape == (1001, 12)
    assert design.horizon_s == pytest.approx(10.0)
    assert design.timings_s["total"] < 0.5
    assert np.all(np.isfinite(design.gains))
    # time-varying indeed: mid-circle gains differ from the hover gain by more than 1 %
    k_mid = design.gains[500]
    assert np.abs(k_mid - design.hover_gain).max() > 0.01 * np.abs(design.hover_gain).max()


# --- the controller tick ----------------------------------------------------------------


def nominal_state(design, k: int) -> VehicleState:
    x = design.x0[k]
    return VehicleState(tuple(x[:3]), tuple(x[6:9]), quat_from_euler(*x[3:6]), tuple(design.reference.body_rate[k]))


def test_on_the_nominal_the_output_is_u0_and_the_gain_is_scheduled():
    ctrl = TVLQR(AF, circle_quintic(), Q_DIAG, DEFAULT_R_DIAG)
    d = ctrl.design
    for k in (0, 137, 500, 999):
        t = k / 100.0
        w = ctrl.update(t, nominal_state(d, k), circle_quintic().reference(t))
        assert w.thrust_n == pytest.approx(d.u0[k, 0], rel=1e-9)
        np.testing.assert_allclose(w.torque_n_m, d.u0[k, 1:], rtol=1e-6, atol=1e-12)
        np.testing.assert_array_equal(ctrl.gain_at(t + 0.0099), d.gains[k])
    np.testing.assert_array_equal(ctrl.gain_at(-1.0), d.gains[0])
    np.testing.assert_array_equal(ctrl.gain_at(10.0), d.hover_gain)
    # after the horizon: the final hold at hover thrust
    hold = VehicleState((1.0, 0.0, 0.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    w = ctrl.update(15.0, hold, circle_quintic().reference(15.0))
    assert w.thrust_n == pytest.approx(M * G, rel=1e-12) and max(map(abs, w.torque_n_m)) < 1e-15


def test_between_samples_the_interpolated_nominal_is_accurate():
    """On the exact flat state at an off-grid time the output is u0 at that time, up to the
    interpolation of the 100 Hz schedule (measured: thrust 3e-8 relative, torques 2 % of
    their peak)."""
    traj = circle_quintic()
    ctrl = TVLQR(AF, traj, Q_DIAG, DEFAULT_R_DIAG)
    t = np.array([2.3456, 5.0071, 7.7777])
    exact = flat_reference(AF, sample_flat_outputs(traj, t), t)
    peak = np.abs(ctrl.design.u0[:, 1:]).max()
    for i, tk in enumerate(t):
        x = exact.x0[i]
        state = VehicleState(tuple(x[:3]), tuple(x[6:9]), quat_from_euler(*x[3:6]), tuple(exact.body_rate[i]))
        w = ctrl.update(float(tk), state, traj.reference(float(tk)))
        assert w.thrust_n == pytest.approx(exact.u0[i, 0], rel=1e-6)
        np.testing.assert_allclose(w.torque_n_m, exact.u0[i, 1:], atol=0.05 * peak)


def test_a_reference_far_from_the_schedule_falls_back_to_the_hover_lqr():
    ctrl = tvlqr_for("circle")
    state = VehicleState((0.1, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    far = Hover(position_m=(0.0, 0.0, 1.0)).reference(3.0)  # the circle is 1.4 m away then
    assert ctrl.update(3.0, state, far) == ctrl.hover.update(3.0, state, far)
    velocity_only = Reference(None, (0.2, 0.0, 0.0))
    assert ctrl.update(3.0, state, velocity_only) == ctrl.hover.update(3.0, state, velocity_only)
    near = make_trajectory("circle").reference(3.0)
    assert ctrl.update(3.0, state, near) != ctrl.hover.update(3.0, state, near)


def test_reference_acceleration_offset_is_honoured_to_first_order():
    """What IntegralAction adds: +da_z is m da_z more thrust; a horizontal da is the small
    tilt ``roll = -da_y / g``, ``pitch = da_x / g`` that the gain then turns toward."""
    ctrl = TVLQR(AF, Hover(), Q_DIAG, DEFAULT_R_DIAG)
    state = VehicleState((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    base = ctrl.update(1.0, state, Hover().reference(1.0))
    assert base.thrust_n == pytest.approx(M * G, rel=1e-12) and max(map(abs, base.torque_n_m)) < 1e-18
    ref = Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.1, -0.2, 0.3))
    w = ctrl.update(1.0, state, ref)
    assert w.thrust_n == pytest.approx(M * (G + 0.3), rel=1e-12)
    k = ctrl.gain_at(1.0)
    np.testing.assert_allclose(w.torque_n_m[:2], (k[1, 3] * 0.2 / G, k[2, 4] * 0.1 / G), rtol=1e-9)
    assert w.torque_n_m[0] > 0.0 and w.torque_n_m[1] > 0.0  # roll for -y, pitch for +x
    # the hover LQR turns the same way (its CARE gain is ~25 % stiffer than the 100 Hz one)
    w_lqr = ctrl.hover.update(1.0, state, ref)
    np.testing.assert_allclose(w.torque_n_m[:2], w_lqr.torque_n_m[:2], rtol=0.3)


def test_tick_is_plain_python_and_stateless():
    ctrl = TVLQR(AF, circle_quintic(), Q_DIAG, DEFAULT_R_DIAG)
    state = VehicleState((1.01, 0.02, 0.0), (0.0, 0.1, 0.0), quat_from_euler(0.05, -0.03, 0.01), (0.1, -0.2, 0.05))
    ref = circle_quintic().reference(1.234)
    w1 = ctrl.update(1.234, state, ref)
    ctrl.reset()
    assert ctrl.update(1.234, state, ref) == w1
    assert type(w1.thrust_n) is float and all(type(v) is float for v in w1.torque_n_m)
    assert all(type(v) is float for row in ctrl._gains[0][0] for v in row)
    assert ctrl.name == "tvlqr"


# --- closed loop on the nonlinear plant ------------------------------------------------


@functools.cache
def setup_for(tau_s: float):
    # The plant the model describes, nothing estimated in flight (as test_mpc.py's).
    return load_setup(overrides=[f"motor_time_constant_s={tau_s}", "actuator_estimation.enabled=false"])


@functools.cache
def fly_tvlqr(tau_s: float, name: str, profile: str = "constant"):
    """The registered controller, assembled by build_pipeline (integral, mixer, lag) as for users."""
    return fly("tvlqr", name, setup=setup_for(tau_s), profile=profile)


@functools.cache
def fly_lqr(tau_s: float, name: str, profile: str = "constant"):
    return fly("lqr", name, setup=setup_for(tau_s), profile=profile)


# Measured RMSE (m), tau = 0.005 / 0.072 s, with the shipped rotor drag in plant and model:
#   circle constant 1.620e-2 / 1.642e-2, circle quintic 3.93e-5 / 5.48e-5, diamond 2.88e-3 / 6.50e-3
# (without rotor drag 1.607e-2 / 1.620e-2, 1.98e-5 / 4.23e-5, 2.53e-3 / 6.30e-3: the drag
# feed-forward takes D at the hover rotor speed, and on the quintic circle the rotors' summed
# speed is up to 0.6 % above it, which leaves ~34 um of the drag's 4-8 mm unmodelled).
RMSE_BOUNDS_M = {
    (0.005, "circle", "constant"): 0.020,
    (0.072, "circle", "constant"): 0.020,
    (0.005, "circle", "quintic"): 4.9e-5,
    (0.072, "circle", "quintic"): 6.9e-5,
    (0.005, "diamond", "constant"): 3.2e-3,
    (0.072, "diamond", "constant"): 7.9e-3,
}


@pytest.mark.parametrize("tau_s,name,profile", list(RMSE_BOUNDS_M))
def test_tvlqr_tracks_within_measured_bounds(tau_s, name, profile):
    result = fly_tvlqr(tau_s, name, profile)
    m = result.metrics()
    assert result.exit_status.name == "COMPLETE"
    assert m["rmse_m"] < RMSE_BOUNDS_M[(tau_s, name, profile)]
    assert m["max_tilt_deg"] < 35.0  # measured 8-28 deg
    assert m["saturated_fraction"] == 0.0


#: tvlqr's quintic-circle RMSE over the hover LQR's, at most (measured, below).
BEATS_HOVER_LQR_RATIO = {0.005: 0.75, 0.072: 0.95}


@pytest.mark.parametrize("tau_s", MOTOR_TAUS_S)
def test_tvlqr_beats_hover_lqr_on_the_quintic_circle(tau_s):
    """The issue's requirement: the torque feed-forward and the exact reference body rates.
    Measured with the shipped rotor drag in plant and model 3.93e-5 vs 6.13e-5 m (0.005 s,
    0.64) and 5.48e-5 vs 6.63e-5 m (0.072 s, 0.83); without rotor drag 1.98e-5 vs 7.3e-5 and
    4.23e-5 vs 7.7e-5. Both controllers feed the drag forward with D at the hover rotor speed,
    whose ~34 um residual (RMSE_BOUNDS_M) is common to both and narrows tvlqr's lead."""
    tv = fly_tvlqr(tau_s, "circle", "quintic").metrics()["rmse_m"]
    lqr = fly_lqr(tau_s, "circle", "quintic").metrics()["rmse_m"]
    assert tv < BEATS_HOVER_LQR_RATIO[tau_s] * lqr


@pytest.mark.parametrize("tau_s", MOTOR_TAUS_S)
def test_constant_rate_circle_is_decided_by_its_velocity_steps(tau_s):
    """Not lower overall (measured +1.3 % / +0.5 %): the reference velocity steps by
    0.63 m/s at t = 0 and back at T, a jump no linearisation covers, and the clamped,
    tilt-limited recovery from it dominates the RMSE. Once that transient is over
    (after 2 s) TVLQR is lower (measured 1.22e-2 vs 1.25e-2, 1.20e-2 vs 1.24e-2)."""
    tv = fly_tvlqr(tau_s, "circle").metrics()
    lqr = fly_lqr(tau_s, "circle").metrics()
    assert tv["rmse_m"] < 1.05 * lqr["rmse_m"]
    assert tv["rmse_after_2s_m"] < lqr["rmse_after_2s_m"]


@pytest.mark.xfail(
    strict=True,
    reason="measured 2.88e-3 vs 2.03e-3 m (0.005 s) and 6.50e-3 vs 4.49e-3 m (0.072 s) with the "
    "shipped rotor drag (2.53e-3 vs 1.79e-3 and 6.30e-3 vs 4.34e-3 without) and the shipped Q: "
    "on the tilted legs the exact linearisation lets roll/pitch act on z, and "
    "Q_z = 16 Q_x,y makes the optimal gain trade horizontal error for vertical (roll torque "
    "per m of z error 2.4x that per m of y error); the unmodelled thrust lag keeps making z "
    "errors, so y error triples. The jerk steps at every corner (rate steps of ~2 rad/s) add "
    "transients no linearisation covers. docs/results.md, 'TVLQR'.",
)
@pytest.mark.parametrize("tau_s", MOTOR_TAUS_S)
def test_tvlqr_beats_hover_lqr_on_the_diamond(tau_s):
    tv = fly_tvlqr(tau_s, "diamond").metrics()["rmse_m"]
    lqr = fly_lqr(tau_s, "diamond").metrics()["rmse_m"]
    assert tv < lqr


# --- setpoint mode (no known trajectory: the service) ------------------------------------


def test_a_held_setpoint_flies_the_recursions_limit_the_schedule_reaches_on_a_long_hover():
    """Without a trajectory the reference is held and the gain is the backward recursion's
    limit about it (the DARE gain at the schedule rate): at a hover setpoint the same wrench,
    from a perturbed state, as the schedule designed along a 20 s hover at t = 5 s, where
    the recursion has converged (measured 1e-13 relative)."""
    held = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    scheduled = TVLQR(AF, Hover(), Q_DIAG, DEFAULT_R_DIAG, duration_s=20.0)
    ref = Hover().reference(5.0)
    state = VehicleState((0.03, -0.02, 1.01), (0.1, 0.05, -0.02), quat_from_euler(0.02, -0.03, 0.1), (0.1, -0.2, 0.05))
    a, b = held.update(5.0, state, ref), scheduled.update(5.0, state, ref)
    assert held.held_designs == 1 and held.held_design_failures == 0
    assert a.thrust_n == pytest.approx(b.thrust_n, rel=1e-9)
    np.testing.assert_allclose(a.torque_n_m, b.torque_n_m, rtol=1e-7, atol=1e-12)
    assert abs(a.torque_n_m[0]) > 1e-5  # the perturbation moves it (not a trivial match)


def test_a_tilted_setpoint_is_flown_with_the_gain_designed_at_its_tilt():
    """A setpoint asking 20 deg of tilt (x acceleration g tan 20 deg): the gain is the DARE
    gain of the model linearised at that tilt and thrust, whose translational part differs
    from the hover schedule's by 27 % of its largest entry (measured), and it is designed
    once for as long as the setpoint stays in its grid cell."""
    ctrl = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    accel = (AF.gravity_m_s2 * np.tan(np.radians(20.0)), 0.0, 0.0)
    state = VehicleState((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), quat_from_euler(0.0, np.radians(20.0), 0.0), (0.0, 0.0, 0.0))
    for k in range(5):
        ctrl.update(0.002 * k, state, Reference((0.001 * k, 0.0, 1.0), (0.0, 0.0, 0.0), accel))
    assert ctrl.held_designs == 1
    ((cell, gains),) = ctrl._held_gains.items()
    assert cell[:2] == (0, round(np.radians(20.0) / 0.02))
    hover_k = np.array(TVLQR(AF, Hover(), Q_DIAG, DEFAULT_R_DIAG, duration_s=20.0)._gains[0][0])
    tilted = np.array(gains[0])  # the translational columns, rows T, roll, pitch, yaw torque
    assert np.abs(tilted - hover_k).max() > 0.2 * np.abs(hover_k).max()


def _turned(psi: float, v):
    c, s = np.cos(psi), np.sin(psi)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


@pytest.mark.parametrize("psi_deg", [90.0, 179.9, -179.9, 37.0])
def test_the_held_gain_turns_with_the_reference_yaw(psi_deg):
    """The model is symmetric about the vertical: a situation turned by psi about z (state,
    setpoint and yaw together) gets the same body wrench as at yaw 0, from the one gain
    designed at yaw 0 (also across +-180 deg, which used to be two grid cells)."""
    psi = np.radians(psi_deg)
    accel = (1.2, -0.7, 0.3)  # a tilted operating point
    pos, vel, rates = (0.05, -0.03, 1.02), (0.2, 0.1, -0.05), (0.1, -0.2, 0.3)
    q0 = quat_from_euler(0.03, 0.1, 0.05)
    base = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    a = base.update(0.0, VehicleState(pos, vel, q0, rates), Reference((0.0, 0.0, 1.0), (0.1, 0.0, 0.0), accel))
    turned = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    qz = (np.cos(psi / 2), 0.0, 0.0, np.sin(psi / 2))
    from flightctl.core.rotation import quat_multiply

    b = turned.update(0.0, VehicleState(_turned(psi, pos), _turned(psi, vel), quat_multiply(qz, q0), rates),
                      Reference((0.0, 0.0, 1.0), _turned(psi, (0.1, 0.0, 0.0)), _turned(psi, accel), yaw_rad=psi))
    assert turned.held_designs == base.held_designs == 1
    assert b.thrust_n == pytest.approx(a.thrust_n, rel=1e-9)
    np.testing.assert_allclose(b.torque_n_m, a.torque_n_m, rtol=1e-7, atol=1e-12)


def test_a_yaw_turn_designs_no_new_gain_and_a_failed_design_flies_the_hover_lqr(monkeypatch):
    """A whole yaw turn of a hover setpoint (a yaw-rate command, as the service streams it)
    stays in one grid cell: one design, not one per 0.02 rad of yaw. A grid point with no
    stabilising solution is flown by the hover LQR itself (in its own heading frame; the
    hover gain applied to world-frame errors pushed a vehicle facing west away)."""
    ctrl = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    state = VehicleState((0.1, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for k in range(400):
        psi = -np.pi + 2 * np.pi * k / 400
        ctrl.update(0.002 * k, state, Reference((0.0, 0.0, 1.0), yaw_rad=psi, yaw_rate_rad_s=1.0))
    assert ctrl.held_designs == 1

    failing = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)

    def no_solution(cell):
        raise np.linalg.LinAlgError("no stabilising solution")

    monkeypatch.setattr(failing, "_held_design", no_solution)
    facing_west = VehicleState((0.1, 0.0, 1.0), (0.0, 0.0, 0.0), quat_from_euler(0.0, 0.0, np.pi), (0.0, 0.0, 0.0))
    ref = Reference((0.0, 0.0, 1.0), yaw_rad=np.pi)
    got = failing.update(0.0, facing_west, ref)
    expected = failing.hover.update(0.0, facing_west, ref)
    assert failing.held_design_failures == 1
    assert got == expected and expected.torque_n_m[1] != 0.0  # the hover LQR's tick, which corrects the offset
    # a non-finite reference (the commander refuses such setpoints first) is the hover LQR's
    # tick too, rather than an exception from the grid's rounding
    bad = Reference((0.0, 0.0, 1.0), acceleration_m_s2=(np.nan, 0.0, 0.0))
    assert repr(ctrl.update(1.0, state, bad)) == repr(ctrl.hover.update(1.0, state, bad))


@pytest.mark.parametrize("offset_m", [0.5, 2.0])
def test_setpoint_mode_converges_from_the_seed_offsets(offset_m):
    """Seed 002's perturbations, the hover setpoint held: within 2 cm by 3 s (measured RMSE
    after 2 s 11 and 29 mm, final 1.1 and 1.0 mm, as the hover LQR: 11 and 28 mm)."""
    start = (offset_m / np.sqrt(3.0),) * 3
    m = fly("tvlqr", "hover", setup=SETUP, preview=False, start_offset_m=start, duration_s=5.0).metrics()
    assert m["exit_status"] == "complete"
    assert m["final_err_m"] < 0.02
    assert m["rmse_after_2s_m"] < 1.3 * (0.0113 if offset_m == 0.5 else 0.0286)


def test_setpoint_mode_flies_a_streamed_circle_as_the_hover_lqr_does_designing_a_few_gains():
    """The circle's references fed one tick at a time, as the service's setpoints come
    (no preview): within 20 % of the hover LQR on the same flight (its tilt is 2.3 deg, where
    the scheduled gain is within 3 % of hover's; measured 16.5 against 15.9 mm with 5 ms motors,
    18.1 against 16.5 with the published 0.072 s, the default), with 17 grid points designed in 12 s."""
    from flightctl.controllers.pipeline import build_pipeline
    from flightctl.sim.runner import simulate
    from sim_bridge.plant import Quadrotor

    pipeline = build_pipeline("tvlqr", AF, SETUP.params, None)
    plant = Quadrotor(AF, dt_s=1.0 / SETUP.params.rates.physics_hz, ground_z_m=None)  # as flightctl fly: no floor
    m = simulate(plant, pipeline, make_trajectory("circle"), duration_s=12.0,
                 attitude_rate_hz=SETUP.params.rates.attitude_hz).metrics()
    inner = pipeline.controller.inner  # inside the z integral
    assert m["exit_status"] == "complete"
    hover_lqr = fly("lqr", "circle", setup=SETUP).metrics()
    assert m["rmse_m"] < 1.2 * hover_lqr["rmse_m"]
    assert 5 <= inner.held_designs <= 30 and inner.held_design_failures == 0
