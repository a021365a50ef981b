"""sim_bridge.plant: several plant steps in one compiled call (Quadrotor.step_many, the
simulator's steps between two sensor steps) against step() called as often, to the bit."""

from __future__ import annotations

import math

from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe
from sim_bridge.plant import ExitStatus, Quadrotor, SafetyLimits, Wind

AF = load_airframe(DEFAULT_AIRFRAME_PATH)
W_HOVER = AF.hover_rotor_speed_rad_s
W_MAX = AF.max_rotor_speed_rad_s
HOVER4 = (W_HOVER,) * 4


def _snapshot(quad: Quadrotor):
    return (quad.status, quad.t_s, quad._steps, quad._thrust_n, quad.on_ground, quad.state_vector(),
            tuple(quad.step_arrays[0].tolist()))


def test_step_many_is_repeated_step_to_the_bit():
    """Quadrotor.step_many (the simulator's steps between two sensor steps, one compiled call)
    against step() called as often: random commands (NaN, negative, over the limit), on and
    off the floor, with and without one, tight limits so that fly-aways and over-spins stop it
    part way, and non-finite states; the same states, times, statuses and step counts."""
    import random

    rng = random.Random(3)
    seen = set()
    for trial in range(240):
        limits = SafetyLimits(fly_away_distance_m=rng.choice([100.0, 0.3]), fly_away_speed_m_s=rng.choice([50.0, 0.5]),
                              over_spin_rad_s=rng.choice([100.0, 3.0]))
        kwargs = dict(ground_z_m=rng.choice([0.0, None, -0.5]), limits=limits)
        one, many = Quadrotor(AF, **kwargs), Quadrotor(AF, **kwargs)
        z0 = rng.choice([0.0, 0.3, 1.0])
        start = {"position_m": (0.0, 0.0, z0), "rotor_speed_rad_s": (W_HOVER,) * 4 if z0 else (0.0,) * 4}
        if trial % 40 == 0:
            start["velocity_m_s"] = (0.0, math.inf, 0.0)
        for quad in (one, many):
            quad.reset(**start)
        for _ in range(60):
            cmd = [rng.choice([0.0, 0.9 * W_HOVER, 1.1 * W_HOVER, W_MAX, rng.uniform(0, 1.2 * W_MAX), math.nan, -5.0])
                   for _ in range(4)]
            status, taken = many.step_many(cmd, rng.randrange(1, 6))
            for _ in range(taken):
                one.step(cmd)
            assert _snapshot(many) == _snapshot(one)
            seen.add(status)
            if status is not ExitStatus.RUNNING:
                break
    assert seen == set(ExitStatus) - {ExitStatus.COMPLETE}


def test_step_many_in_moving_air_steps_in_python_alike():
    """With drag against a gust (evaluated per RK4 stage in Python), step_many is step()
    repeated as well."""
    wind = Wind(steady_m_s=(1.0, 0.0, 0.0), gust_peak_m_s=(2.0, 1.0, 0.0), gust_start_s=0.002, gust_duration_s=0.01)
    af = AF.replace(drag_coefficient_n_s_m=0.005)
    one, many = Quadrotor(af, wind=wind), Quadrotor(af, wind=wind)
    for _ in range(10):
        assert many.step_many(HOVER4, 3) == (ExitStatus.RUNNING, 3)
        for _ in range(3):
            one.step(HOVER4)
        assert _snapshot(many) == _snapshot(one)
