"""Tests for flightctl.trajectories: exact derivatives, seed geometry, factory errors."""

from __future__ import annotations

import dataclasses
import math

import pytest

from flightctl.trajectories import (
    PROFILES,
    TRAJECTORIES,
    Circle,
    Diamond,
    Hover,
    Step,
    Trajectory,
    make_trajectory,
)

SQRT2 = math.sqrt(2.0)
DERIVS = ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3", "snap_m_s4")


def close3(a, b, tol=1e-12):
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def s_quintic(u):
    return 10 * u**3 - 15 * u**4 + 6 * u**5


# --- every derivative is the finite-difference derivative of the one below -------------
#
# Central difference with h = 1e-5: truncation error h^2/6 |f'''| and rounding error
# ~eps |f| / h are both ~1e-11 times the magnitudes involved here (|f| <= ~100), so a
# tolerance of 1e-6 * (1 + |exact|) leaves four orders of margin, while any wrong
# coefficient or sign in the chain rule is an O(1) relative error.

H = 1e-5

FD_CASES = [
    (Circle("constant"), (0.7, 2.5, 3.1, 5.0, 8.2, 9.9)),
    (Circle("quintic"), (0.3, 2.5, 4.9, 5.0, 7.3, 9.7)),
    (Circle("quintic", radius_m=0.4, period_s=3.0, climb_m=-0.2), (0.2, 1.1, 2.9)),
    (Diamond(), (0.3, 1.0, 1.7, 2.6, 3.9, 4.5, 5.2, 6.8, 7.95)),
    (Diamond(leg_time_s=0.7), (0.1, 0.9, 1.5, 2.7)),
]


@pytest.mark.parametrize(("traj", "times"), FD_CASES, ids=repr)
def test_each_derivative_matches_finite_difference_of_the_one_below(traj, times):
    for t in times:
        plus, minus, here = traj.reference(t + H), traj.reference(t - H), traj.reference(t)
        for lower, upper in zip(DERIVS[:-1], DERIVS[1:]):
            exact = getattr(here, upper)
            for k in range(3):
                fd = (getattr(plus, lower)[k] - getattr(minus, lower)[k]) / (2 * H)
                tol = 1e-6 * (1.0 + abs(exact[k]))
                assert abs(fd - exact[k]) <= tol, (t, upper, k, fd, exact[k])
        assert (here.yaw_rad, here.yaw_rate_rad_s, here.yaw_accel_rad_s2) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("name", TRAJECTORIES)
@pytest.mark.parametrize("profile", PROFILES)
def test_returns_tuples_of_floats_and_satisfies_protocol(name, profile):
    traj = make_trajectory(name, profile)
    assert isinstance(traj, Trajectory)
    for t in (-1.0, 0.0, 0.37 * traj.duration_s, traj.duration_s, traj.duration_s + 5.0):
        ref = traj.reference(t)
        for field in DERIVS:
            v = getattr(ref, field)
            assert isinstance(v, tuple) and len(v) == 3
            assert all(type(c) is float for c in v), (field, v)
        assert all(type(c) is float for c in ref[5:])


@pytest.mark.parametrize("name", TRAJECTORIES)
@pytest.mark.parametrize("profile", PROFILES)
def test_before_start_and_after_end(name, profile):
    traj = make_trajectory(name, profile)
    zero = (0.0, 0.0, 0.0)
    start, end = traj.reference(0.0), traj.reference(traj.duration_s)
    for t in (-1e-9, -3.0):
        ref = traj.reference(t)
        assert ref.position_m == start.position_m and ref.yaw_rad == start.yaw_rad
        assert all(getattr(ref, f) == zero for f in DERIVS[1:])
    for t in (traj.duration_s, traj.duration_s + 1e-9, traj.duration_s + 100.0):
        ref = traj.reference(t)
        assert ref == end
        assert all(getattr(ref, f) == zero for f in DERIVS[1:])


def test_trajectories_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Circle().radius_m = 2.0  # type: ignore[misc]


# --- hover and step --------------------------------------------------------------------


def test_hover_is_constant():
    h = Hover(position_m=(0.5, -0.2, 1.5), yaw_rad=0.3, duration_s=4.0)
    assert h.duration_s == 4.0
    for t in (-1.0, 0.0, 2.0, 10.0):
        ref = h.reference(t)
        assert ref.position_m == (0.5, -0.2, 1.5)
        assert ref.yaw_rad == 0.3 and ref.yaw_rate_rad_s == 0.0 and ref.yaw_accel_rad_s2 == 0.0
        assert ref.velocity_m_s == ref.acceleration_m_s2 == ref.snap_m_s4 == (0.0, 0.0, 0.0)
    assert Hover().reference(1.0).position_m == (0.0, 0.0, 1.0)


def test_step_before_and_after():
    s = Step()
    assert s.duration_s == 5.0
    for t in (-1.0, 0.0, 0.5, 0.999999):
        assert s.reference(t).position_m == (0.0, 0.0, 1.0)
    for t in (1.0, 1.000001, 3.0, 5.0, 50.0):
        assert s.reference(t).position_m == (1.0, 0.0, 1.0)
    for t in (0.5, 1.0, 3.0):
        ref = s.reference(t)
        assert all(getattr(ref, f) == (0.0, 0.0, 0.0) for f in DERIVS[1:])
    custom = Step(start_m=(1.0, 2.0, 3.0), end_m=(-1.0, 0.0, 0.5), step_time_s=0.25)
    assert custom.reference(0.2).position_m == (1.0, 2.0, 3.0)
    assert custom.reference(0.25).position_m == (-1.0, 0.0, 0.5)


# --- circle ----------------------------------------------------------------------------


@pytest.mark.parametrize("profile", PROFILES)
def test_circle_start_end_and_hold(profile):
    c = Circle(profile)
    assert c.duration_s == 10.0
    assert close3(c.reference(0.0).position_m, (1.0, 0.0, 0.0))
    assert close3(c.reference(10.0 - 1e-9).position_m, (1.0, 0.0, 0.5), tol=1e-8)
    for t in (10.0, 12.0, 1000.0):
        ref = c.reference(t)
        assert ref.position_m == (1.0, 0.0, 0.5)
        assert ref.velocity_m_s == ref.acceleration_m_s2 == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("profile", PROFILES)
def test_circle_is_counter_clockwise_and_climbs_with_angle(profile):
    c = Circle(profile)
    # A quarter turn at t = T/4 for constant; s(1/2) = 1/2, so t = T/2 is half-way for quintic.
    if profile == "constant":
        assert close3(c.reference(2.5).position_m, (0.0, 1.0, 0.125))
        assert close3(c.reference(5.0).position_m, (-1.0, 0.0, 0.25))
        assert close3(c.reference(7.5).position_m, (0.0, -1.0, 0.375))
    else:
        assert close3(c.reference(5.0).position_m, (-1.0, 0.0, 0.25))
    for i in range(1, 100):
        t = i * 0.1
        u = t / 10.0
        theta = 2 * math.pi * (u if profile == "constant" else s_quintic(u))
        x, y, z = c.reference(t).position_m
        assert math.hypot(x, y) == pytest.approx(1.0, abs=1e-12)
        assert (x, y) == pytest.approx((math.cos(theta), math.sin(theta)), abs=1e-12)
        assert z == pytest.approx(0.5 * theta / (2 * math.pi), abs=1e-12)
        # counter-clockwise seen from +z: angular momentum about z is positive
        vx, vy, _ = c.reference(t).velocity_m_s
        assert x * vy - y * vx > 0.0


def test_circle_constant_speed():
    c = Circle("constant")
    speed = 2 * math.pi * 1.0 / 10.0
    for t in (0.0, 1e-6, 2.0, 4.4, 6.6, 9.999):
        vx, vy, vz = c.reference(t).velocity_m_s
        assert math.hypot(vx, vy) == pytest.approx(speed, rel=1e-12)
        assert vz == pytest.approx(0.5 / 10.0, rel=1e-12)
        ax, ay, az = c.reference(t).acceleration_m_s2
        assert math.hypot(ax, ay) == pytest.approx(speed**2 / 1.0, rel=1e-12)  # centripetal
        assert az == 0.0


def test_circle_quintic_rest_to_rest():
    c = Circle("quintic")
    for t in (0.0, 10.0):
        ref = c.reference(t)
        assert close3(ref.velocity_m_s, (0.0, 0.0, 0.0))
        assert close3(ref.acceleration_m_s2, (0.0, 0.0, 0.0))
    for t in (1e-7, 10.0 - 1e-7):  # and continuously so from inside the segment
        ref = c.reference(t)
        assert close3(ref.velocity_m_s, (0.0, 0.0, 0.0), tol=1e-9)
        assert close3(ref.acceleration_m_s2, (0.0, 0.0, 0.0), tol=1e-5)
    # peak angular rate of the quintic is 15/8 of the mean, at mid-revolution
    vx, vy, _ = c.reference(5.0).velocity_m_s
    assert math.hypot(vx, vy) == pytest.approx(15 / 8 * 2 * math.pi / 10.0, rel=1e-12)


def test_circle_parameters_and_validation():
    c = Circle("quintic", radius_m=0.3, period_s=4.0, climb_m=0.2)
    assert c.duration_s == 4.0
    assert close3(c.reference(0.0).position_m, (0.3, 0.0, 0.0))
    assert c.reference(4.0).position_m == (0.3, 0.0, 0.2)
    assert close3(c.reference(2.0).position_m, (-0.3, 0.0, 0.1))
    with pytest.raises(ValueError, match="constant, quintic"):
        Circle("linear")
    with pytest.raises(ValueError):
        Circle(radius_m=0.0)
    with pytest.raises(ValueError):
        Circle(period_s=-1.0)


# --- diamond ---------------------------------------------------------------------------

WAYPOINTS = [
    (0.0, 0.0, 0.0),
    (0.25, SQRT2, SQRT2),
    (0.5, 0.0, 2 * SQRT2),
    (0.75, -SQRT2, SQRT2),
    (1.0, 0.0, 0.0),
]


def test_diamond_passes_each_waypoint_at_rest():
    d = Diamond()
    assert d.duration_s == 8.0
    zero = (0.0, 0.0, 0.0)
    for i, p in enumerate(WAYPOINTS):
        ref = d.reference(2.0 * i)
        assert ref.position_m == pytest.approx(p, abs=1e-15), i
        assert ref.velocity_m_s == zero and ref.acceleration_m_s2 == zero, i
        # and from the leg that arrives there
        if i > 0:
            before = d.reference(2.0 * i - 1e-7)
            assert close3(before.position_m, p, tol=1e-12)
            assert close3(before.velocity_m_s, zero, tol=1e-10)
            assert close3(before.acceleration_m_s2, zero, tol=1e-5)
    assert d.reference(8.0).position_m == (1.0, 0.0, 0.0)
    assert d.reference(30.0).position_m == (1.0, 0.0, 0.0)


def test_diamond_legs_are_straight_and_quintic_timed():
    d = Diamond()
    for i in range(4):
        a, b = WAYPOINTS[i], WAYPOINTS[i + 1]
        for u in (0.1, 0.5, 0.8):
            s = s_quintic(u)
            expect = tuple(a[k] + s * (b[k] - a[k]) for k in range(3))
            assert close3(d.reference(2.0 * (i + u)).position_m, expect, tol=1e-12)
    # x advances 1/4 per leg; midpoint of leg 2 in the yz-plane is halfway P1 -> P2
    assert d.reference(3.0).position_m == pytest.approx((0.375, SQRT2 / 2, 1.5 * SQRT2), abs=1e-12)
    # peak speed on a leg is 15/8 of leg length / leg time
    leg_len = math.sqrt(0.25**2 + 2 + 2)
    assert math.hypot(*d.reference(1.0).velocity_m_s) == pytest.approx(15 / 8 * leg_len / 2.0)


def test_diamond_leg_time():
    d = Diamond(leg_time_s=0.5)
    assert d.duration_s == 2.0
    assert d.reference(1.0).position_m == pytest.approx(WAYPOINTS[2], abs=1e-15)
    assert d.reference(2.0).position_m == (1.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        Diamond(leg_time_s=0.0)


# --- factory ---------------------------------------------------------------------------


def test_exports():
    assert TRAJECTORIES == ("hover", "step", "circle", "diamond", "obstacles")
    assert PROFILES == ("constant", "quintic")


@pytest.mark.parametrize(
    ("name", "profile", "cls"),
    [
        ("hover", "constant", Hover),
        ("step", "constant", Step),
        ("circle", "constant", Circle),
        ("circle", "quintic", Circle),
        ("diamond", "constant", Diamond),
        ("diamond", "quintic", Diamond),
    ],
)
def test_make_trajectory(name, profile, cls):
    traj = make_trajectory(name, profile)
    assert type(traj) is cls
    if cls is Circle:
        assert traj.profile == profile
    assert make_trajectory(name, profile) == traj


def test_make_trajectory_default_profile_is_constant():
    assert make_trajectory("circle") == Circle("constant")


def test_make_trajectory_unknown_name_lists_choices():
    with pytest.raises(ValueError) as exc:
        make_trajectory("figure8")
    msg = str(exc.value)
    assert "figure8" in msg
    for name in TRAJECTORIES:
        assert name in msg


@pytest.mark.parametrize("name", TRAJECTORIES)
def test_make_trajectory_unknown_profile_lists_choices(name):
    with pytest.raises(ValueError) as exc:
        make_trajectory(name, "cubic")
    msg = str(exc.value)
    assert "cubic" in msg
    for profile in PROFILES:
        assert profile in msg
