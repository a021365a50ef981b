"""The fast forms of the flight core's hot paths against the forms they replace, to the bit.

benchmarks/bench_core.py's targets were met by compiling the plant's RK4 step and the LQR
tick with numba (flightctl.core.jit: no fastmath, IEEE operations in source order), by writing
calls out (the RK4 stages, the flat reference state, the mixer's fast path), by skipping
work whose result is known exactly (cos and sin of yaw 0) and by building NamedTuples with
``tuple.__new__``. Each claims the same floating-point result as the form it replaced;
tests/compiled/test_speed_equivalence.py holds whole flights to recorded values within 1e-12, these
hold each step to the bit (``==`` on floats, or ``repr`` where the sign of a zero matters).
"""

from __future__ import annotations

import math
import random

import pytest

from flightctl.controllers.base import desired_axes, euler_angles_of_axes, euler_rates, jerk_body_rates
from flightctl.controllers.lqr import flat_reference_state
from flightctl.core.types import AttitudeTarget, MotorCommand, Reference, VehicleState, Wrench, fast_new
from flightctl.core.airframe import Airframe
from sim_bridge.plant import ExitStatus, Quadrotor, Wind, rigid_body, rotor_wrench
from flightctl.core.rotation import wrap_pi


def _interpreted(kernel):
    """A compiled kernel's own source run by the interpreter (itself under NUMBA_DISABLE_JIT)."""
    return getattr(kernel, "py_func", kernel)


def interpreted_step(quad: Quadrotor, s: list[float], start_wrench, cmd, t_s: float):
    """One RK4 step assembled here from the plant's stage functions run by the interpreter
    (``py_func``: the same source as the compiled ``rigid_body`` and ``rotor_wrench``), the
    classical RK4 sums written independently of ``rk4_step``."""
    k = quad._k
    w_max = quad.airframe.max_rotor_speed_rad_s
    c1, c2, c3, c4 = (0.0 if not c > 0.0 else w_max if c > w_max else c for c in cmd)
    h = quad.dt_s
    wind, wind_mid, wind_end = (quad.wind.velocity_m_s(t) for t in (t_s, t_s + 0.5 * h, t_s + h))
    px, py, pz, vx, vy, vz, qw, qx, qy, qz, p, q, r, w1, w2, w3, w4 = s
    dh = math.exp(-0.5 * h / quad.airframe.motor_time_constant_s)
    de = math.exp(-h / quad.airframe.motor_time_constant_s)
    m1, m2, m3, m4 = c1 + (w1 - c1) * dh, c2 + (w2 - c2) * dh, c3 + (w3 - c3) * dh, c4 + (w4 - c4) * dh
    e1, e2, e3, e4 = c1 + (w1 - c1) * de, c2 + (w2 - c2) * de, c3 + (w3 - c3) * de, c4 + (w4 - c4) * de

    def f(*args):
        *rest, air = args
        return tuple(map(float, _interpreted(rigid_body)(*rest, *air, k)))

    def wrench(*w):
        return tuple(map(float, _interpreted(rotor_wrench)(*w, k)))

    a1, x1, y1, z1 = start_wrench
    _, am, xm, ym, zm = wrench(m1, m2, m3, m4)
    _, ae, xe, ye, ze = wrench(e1, e2, e3, e4)
    hh, h6, qh, qhh, qh6 = 0.5 * h, h / 6.0, 0.5 * h, 0.25 * h, h / 12.0
    ax1, ay1, az1, dw1, dx1, dy1, dz1, dp1, dq1, dr1 = f(vx, vy, vz, qw, qx, qy, qz, p, q, r, a1, x1, y1, z1, wind)
    vx2, vy2, vz2 = vx + hh * ax1, vy + hh * ay1, vz + hh * az1
    ax2, ay2, az2, dw2, dx2, dy2, dz2, dp2, dq2, dr2 = f(
        vx2, vy2, vz2, qw + qhh * dw1, qx + qhh * dx1, qy + qhh * dy1, qz + qhh * dz1,
        p + hh * dp1, q + hh * dq1, r + hh * dr1, am, xm, ym, zm, wind_mid)
    vx3, vy3, vz3 = vx + hh * ax2, vy + hh * ay2, vz + hh * az2
    ax3, ay3, az3, dw3, dx3, dy3, dz3, dp3, dq3, dr3 = f(
        vx3, vy3, vz3, qw + qhh * dw2, qx + qhh * dx2, qy + qhh * dy2, qz + qhh * dz2,
        p + hh * dp2, q + hh * dq2, r + hh * dr2, am, xm, ym, zm, wind_mid)
    vx4, vy4, vz4 = vx + h * ax3, vy + h * ay3, vz + h * az3
    ax4, ay4, az4, dw4, dx4, dy4, dz4, dp4, dq4, dr4 = f(
        vx4, vy4, vz4, qw + qh * dw3, qx + qh * dx3, qy + qh * dy3, qz + qh * dz3,
        p + h * dp3, q + h * dq3, r + h * dr3, ae, xe, ye, ze, wind_end)
    qw += qh6 * (dw1 + 2.0 * (dw2 + dw3) + dw4)
    qx += qh6 * (dx1 + 2.0 * (dx2 + dx3) + dx4)
    qy += qh6 * (dy1 + 2.0 * (dy2 + dy3) + dy4)
    qz += qh6 * (dz1 + 2.0 * (dz2 + dz3) + dz4)
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return [
        px + h6 * (vx + 2.0 * (vx2 + vx3) + vx4),
        py + h6 * (vy + 2.0 * (vy2 + vy3) + vy4),
        pz + h6 * (vz + 2.0 * (vz2 + vz3) + vz4),
        vx + h6 * (ax1 + 2.0 * (ax2 + ax3) + ax4),
        vy + h6 * (ay1 + 2.0 * (ay2 + ay3) + ay4),
        vz + h6 * (az1 + 2.0 * (az2 + az3) + az4),
        qw / qn, qx / qn, qy / qn, qz / qn,
        p + h6 * (dp1 + 2.0 * (dp2 + dp3) + dp4),
        q + h6 * (dq1 + 2.0 * (dq2 + dq3) + dq4),
        r + h6 * (dr1 + 2.0 * (dr2 + dr3) + dr4),
        e1, e2, e3, e4,
    ], (ae, xe, ye, ze)


@pytest.mark.parametrize(("layout", "inertia", "drag", "wind"), [
    ("x", (1.43e-5, 1.43e-5, 2.89e-5), 0.0, None),  # the default vehicle in still air
    ("x", (1.43e-5, 1.43e-5, 2.89e-5), 0.005, Wind((0.5, -0.2, 0.1), (1.0, 0.5, -0.3), 0.2, 0.5)),
    ("plus", (1.43e-5, 1.7e-5, 2.89e-5), 0.0, None),  # every gyroscopic term non-zero
], ids=["x-still", "x-drag-gust", "plus-asymmetric"])
def test_compiled_plant_step_equals_its_stages_interpreted_to_the_bit(layout, inertia, drag, wind):
    # A tumbling vehicle under random commands, beyond both ends of the motor range, for
    # 1500 steps: the compiled step must equal the interpreted stages' step exactly.
    airframe = Airframe(0.030, inertia, 0.046, 2.3e-8, 0.00699, 2500.0, 0.03, layout, 9.81, drag)
    quad = Quadrotor(airframe, wind=wind, ground_z_m=None)
    quad.reset((0.0, 0.0, 1.0), (0.1, 0.2, -0.3), (0.9, 0.3, -0.2, 0.1), (1.0, -2.0, 0.5))
    s, start_wrench = list(quad.state_vector()), quad.start_wrench
    rnd = random.Random(11)
    hover = airframe.hover_rotor_speed_rad_s
    for _ in range(1500):
        command = tuple(hover * rnd.uniform(-0.2, 1.6) for _ in range(4))
        t_s = quad.t_s
        assert quad.step(command) is ExitStatus.RUNNING
        s, start_wrench = interpreted_step(quad, s, start_wrench, command, t_s)
        assert repr(quad.state_vector()) == repr(tuple(s))
        assert quad.start_wrench == start_wrench


@pytest.mark.parametrize("yaw_rad", [0.0, -0.0])
def test_lqr_flat_reference_at_yaw_zero_is_the_composition_of_the_shared_helpers(yaw_rad):
    # The skipped cos(0) and sin(0); tests/compiled/test_speed_equivalence.py checks random yaws.
    m, g = 0.030, 9.81
    min_force_z_n = 0.1 * m * g
    rnd = random.Random(12)
    for _ in range(2000):
        acceleration = tuple(rnd.uniform(-12.0, 12.0) for _ in range(3))
        jerk = tuple(rnd.uniform(-20.0, 20.0) for _ in range(3))
        yaw_rate = rnd.uniform(-2.0, 2.0)
        fz = max(m * (acceleration[2] + g), min_force_z_n)
        b1, b2, b3, f_norm = desired_axes(m * acceleration[0], m * acceleration[1], fz, yaw_rad)
        rates = jerk_body_rates(jerk, yaw_rate, b1, b2, b3, f_norm, m)
        angles = euler_angles_of_axes(b1, b2, b3)
        expected = (f_norm, b3[2], *angles, *euler_rates(angles[0], angles[1], rates), b3[0], b3[1])
        assert flat_reference_state(m, g, min_force_z_n, acceleration, jerk, yaw_rad, yaw_rate) == expected


def test_lqr_compiled_angle_wrap_equals_wrap_pi():
    # The LQR's kernels wrap angle errors with their own compiled wrap_pi (numba's float
    # modulo); against flightctl.core.rotation.wrap_pi at the edges of each branch and beyond.
    from flightctl.controllers.kernels import wrap_pi as compiled_wrap_pi

    rnd = random.Random(13)
    edges = [k * math.pi + d for k in range(-5, 6) for d in (0.0, 1e-15, -1e-15, 4e-16, -4e-16)]
    values = edges + [rnd.uniform(-12.0, 12.0) for _ in range(20000)] + [0.0, -0.0, math.nan, math.inf, -math.inf]
    for a in values:
        assert repr(compiled_wrap_pi(a)) == repr(wrap_pi(a))


def test_compiled_euler_helpers_equal_the_interpreted_ones_to_the_bit():
    from flightctl.controllers.base import euler_angles_and_rates
    from flightctl.controllers.kernels import euler_angles, euler_rates

    rnd = random.Random(14)
    for i in range(5000):
        q = [rnd.gauss(0.0, 1.0) for _ in range(4)]
        if i % 50 == 0:  # at the pitch singularity: nose straight up or down
            q = [1.0, 0.0, rnd.choice((1.0, -1.0)), 0.0]
        n = math.sqrt(sum(c * c for c in q))
        q = tuple(c / n for c in q)
        rates = tuple(rnd.uniform(-10.0, 10.0) for _ in range(3))
        angles, angle_rates = euler_angles_and_rates(q, rates)
        assert repr(euler_angles(*q)) == repr(angles)
        assert repr(euler_rates(angles[0], angles[1], *rates)) == repr(angle_rates)


@pytest.mark.parametrize("mode", ["tracking", "hover"])
def test_luukkonen_compiled_tick_equals_its_source_interpreted_to_the_bit(mode):
    from flightctl.controllers.luukkonen import LuukkonenGains, LuukkonenPD, luukkonen_wrench

    airframe = Airframe(0.030, (1.43e-5, 1.43e-5, 2.89e-5), 0.046, 2.3e-8, 0.00699, 2500.0, 0.03, "x", 9.81, 0.0)
    gains = LuukkonenGains((1.5, 1.5, 30.0), (2.5, 2.5, 10.0), (1.0, 1.0, 1.0), (6.0, 6.0, 6.0), (1.75, 1.75, 1.75))
    controller = LuukkonenPD(airframe, gains, mode=mode)
    rnd = random.Random(15)
    for _ in range(4000):
        q = [rnd.gauss(0.0, 1.0) for _ in range(4)]
        n = math.sqrt(sum(c * c for c in q))
        args = (*(rnd.uniform(-3.0, 3.0) for _ in range(6)), *(c / n for c in q),
                *(rnd.uniform(-8.0, 8.0) for _ in range(3)), *(rnd.uniform(-3.0, 3.0) for _ in range(6)),
                *(rnd.uniform(-15.0, 15.0) for _ in range(3)), rnd.uniform(-4.0, 4.0), rnd.uniform(-2.0, 2.0))
        compiled = tuple(map(float, luukkonen_wrench(*args, controller._constants)))
        assert repr(compiled) == repr(tuple(map(float, _interpreted(luukkonen_wrench)(*args, controller._constants))))


def test_lqr_compiled_tick_equals_its_source_interpreted_to_the_bit():
    # lqr_wrench is numba-compiled (flightctl.core.jit, no fastmath); py_func is the same lines
    # run by CPython. Random states (tumbling, inverted, far from the reference) and
    # references with and without position and velocity, through both K products.
    from flightctl.controllers.lqr import LQR, lqr_wrench

    airframe = Airframe(0.030, (1.43e-5, 1.43e-5, 2.89e-5), 0.046, 2.3e-8, 0.00699, 2500.0, 0.03, "x", 9.81, 0.0)
    block_sparse = LQR(airframe, (1.0,) * 12, (0.1, 1.0, 1.0, 1.0))
    full = LQR(airframe, (1.0,) * 12, (0.1, 1.0, 1.0, 1.0))
    full._constants[11] = 0.0  # _BLOCK_SPARSE off: the 48-product path
    rnd = random.Random(13)
    for i in range(4000):
        q = [rnd.gauss(0.0, 1.0) for _ in range(4)]
        n = math.sqrt(sum(c * c for c in q))
        args = (*(rnd.uniform(-3.0, 3.0) for _ in range(6)), *(c / n for c in q),
                *(rnd.uniform(-8.0, 8.0) for _ in range(3)), i % 3 != 0, *(rnd.uniform(-3.0, 3.0) for _ in range(3)),
                i % 4 != 0, *(rnd.uniform(-2.0, 2.0) for _ in range(3)), *(rnd.uniform(-15.0, 15.0) for _ in range(6)),
                rnd.uniform(-4.0, 4.0), rnd.uniform(-2.0, 2.0))
        wrenches = []
        for controller in (block_sparse, full):
            compiled = tuple(map(float, lqr_wrench(*args, controller._constants)))
            assert repr(compiled) == repr(tuple(map(float, _interpreted(lqr_wrench)(*args, controller._constants))))
            wrenches.append(compiled)
        # the 48 products of a block-sparse K: the 12, plus entries within 1e-9 of zero
        assert wrenches[0] == pytest.approx(wrenches[1], rel=1e-6, abs=1e-9)


@pytest.mark.parametrize(("cls", "fields"), [
    (Wrench, (0.3, (1e-4, -2e-4, 0.0))),
    (MotorCommand, ((1.0, 2.0, 3.0, 4.0), True)),
    (VehicleState, ((0.0, 0.0, 1.0), (0.1, 0.2, 0.3), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))),
    (Reference, (None, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5, 0.1, 0.0)),
    (AttitudeTarget, ((1.0, 0.0, 0.0, 0.0), 0.29, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))),
])
def test_fast_new_builds_what_the_class_call_builds(cls, fields):
    built = fast_new(cls, fields)
    assert type(built) is cls
    assert built == cls(*fields)
    assert built._asdict() == cls(*fields)._asdict()  # each field under its name
