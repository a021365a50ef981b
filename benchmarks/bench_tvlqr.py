"""Time-varying LQR: design time, tick time, and tracking against the hover LQR.

Run: python benchmarks/bench_tvlqr.py
Prints, from one run:

* the precompute time of the 10 s circle at 100 Hz (1000 steps), median of 5, split into
  reference (sampling + flatness), linearisation, discretisation, hover CARE (the
  terminal cost) and Riccati; plus the alternatives that were measured and not chosen
  (scipy.linalg.expm for the zero-order hold, scipy.linalg.solve in the recursion);
* the controller tick, median and p99 per call, timed in batches, against the hover LQR;
* the RMSE table versus the hover LQR for both motor time constants, with the first-order
  (Euler) discretisation as a column.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from _timing import per_call_us  # noqa: E402

import statistics
import time

import numpy as np
import scipy.linalg

from flightctl.controllers.base import euler_angles_and_rates
from flightctl.controllers.integral import IntegralAction
from flightctl.controllers.lqr import LQR
from flightctl.controllers.tvlqr import TVLQR, TVLQRDesign
from flightctl.models.discretization import discretize
from flightctl.models.dynamics import linearize
from flightctl.models.riccati import riccati_recursion
from flightctl.sim.flight import DEFAULT_DURATION_S, fly
from flightctl.controllers.pipeline import build_pipeline
from flightctl.params import load_setup
from flightctl.controllers.mixer import Mixer
from flightctl.controllers.pipeline import ControlPipeline
from flightctl.controllers.motor_lag import MotorLagCompensator
from flightctl.sim.runner import simulate
from flightctl.trajectories import make_trajectory
from flightctl.core.types import VehicleState
from sim_bridge.plant import Quadrotor
from flightctl.core.rotation import quat_from_euler

REPEATS = 5
CASES = (("circle", "constant"), ("circle", "quintic"), ("diamond", "constant"))


def riccati_with_scipy_solve(ad, bd, qd, rd, p_final):
    """The same recursion with scipy.linalg.solve per step (what the brief named)."""
    gains = np.empty((ad.shape[0], bd.shape[2], ad.shape[1]))
    p = p_final
    for k in range(ad.shape[0] - 1, -1, -1):
        a, b = ad[k], bd[k]
        btp = b.T @ p
        g = btp @ a
        kk = scipy.linalg.solve(rd + btp @ b, g, assume_a="pos", check_finite=False)
        gains[k] = kk
        p = qd + a.T @ (p @ a - btp.T @ kk)
        p = 0.5 * (p + p.T)
    return gains, p


def bench_design(setup) -> None:
    af, w = setup.airframe, setup.params.lqr
    traj = make_trajectory("circle", "quintic")
    runs = [TVLQRDesign.solve(af, traj, w.q_diag, w.r_diag, rate_hz=100.0).timings_s for _ in range(REPEATS)]
    print("== precompute: 10 s circle (quintic) at 100 Hz, 1000 steps, median of 5 ==")
    for key in ("reference", "linearization", "discretization", "hover_care", "riccati", "total"):
        print(f"  {key:15s} {statistics.median(r[key] for r in runs) * 1e3:7.2f} ms")
    design = TVLQRDesign.solve(af, traj, w.q_diag, w.r_diag, rate_hz=100.0)
    a, b = linearize(af, design.x0[:-1], design.u0[:-1])
    dt = 0.01
    q, r = np.diag(w.q_diag) * dt, np.diag(w.r_diag) * dt

    def median_ms(fn) -> float:
        times = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1e3

    ad, bd = discretize(a, b, dt, "zoh")
    alternatives = (
        ("zero-order hold by scipy.linalg.expm (batched)", lambda: discretize(a, b, dt, "expm")),
        ("first-order I + A dt", lambda: discretize(a, b, dt, "euler")),
        ("Riccati with scipy.linalg.solve per step", lambda: riccati_with_scipy_solve(ad, bd, q, r, design.q_final)),
        ("Riccati with LAPACK posv (used)", lambda: riccati_recursion(ad, bd, q, r, design.q_final)),
    )
    print("  alternatives:")
    for label, fn in alternatives:
        print(f"    {label:48s} {median_ms(fn):7.2f} ms")
    ad_e, bd_e = discretize(a, b, dt, "euler")
    k_e, _ = riccati_recursion(ad_e, bd_e, q, r, design.q_final)
    rel = np.abs(k_e - design.gains).max() / np.abs(design.gains).max()
    print(f"  first-order vs zero-order-hold gains: max difference {rel * 100:.2f} % of the largest entry")


def bench_tick(setup) -> None:
    """Ticks along the schedule: each call takes the next 500 Hz time, its (new) reference
    and a state 1 cm / a few degrees off it, as in flight."""
    af, w = setup.airframe, setup.params.lqr
    traj = make_trajectory("circle", "quintic")
    ticks = []
    for i in range(4000):  # 1 s .. 9 s
        t = 1.0 + i * 0.002
        ref = traj.reference(t)
        px, py, pz = ref.position_m
        attitude = quat_from_euler(0.05, -0.03, 0.01)
        ticks.append((t, VehicleState((px + 0.01, py - 0.005, pz), ref.velocity_m_s, attitude, (0.1, -0.2, 0.05)), ref))
    tv = TVLQR(af, traj, w.q_diag, w.r_diag)
    lqr = LQR(af, w.q_diag, w.r_diag)

    def timed(step) -> tuple[float, float]:
        index = [0]

        def call() -> None:
            i = index[0] = (index[0] + 1) % len(ticks)
            step(*ticks[i])

        return per_call_us(call)

    print("== tick along the quintic circle (a new reference every call, as in flight) ==")
    for name, ctrl in (("tvlqr", tv), ("lqr", lqr)):
        med, p99 = timed(ctrl.update)
        print(f"  {name:6s} controller                  median {med:6.2f} us   p99 {p99:6.2f} us")
    for name, pipe in (("tvlqr", pipeline_for(setup, tv)), ("lqr", build_pipeline("lqr", af, setup.params))):
        pipe.reset()
        med, p99 = timed(pipe.step)
        print(f"  {name:6s} + integral + mixer + lag    median {med:6.2f} us   p99 {p99:6.2f} us")
    med, p99 = per_call_us(lambda: euler_angles_and_rates(ticks[0][1].attitude_q, ticks[0][1].body_rate_rad_s))
    print(f"  (of which the Euler conversion            median {med:6.2f} us)")


def pipeline_for(setup, ctrl: TVLQR) -> ControlPipeline:
    """Integral action, mixer and lag compensation around ``ctrl``, as make_controller and
    build_pipeline assemble every registered controller."""
    params = setup.params
    gains = params.integral
    wrapped = IntegralAction(ctrl, gains.ki, limit_m_s2=gains.limit_m_s2, engage_error_m=gains.engage_error_m)
    dt = 1.0 / params.rates.attitude_hz
    lag = MotorLagCompensator(setup.airframe, params.motor_lag_effective_time_constant_s, dt)
    return ControlPipeline(wrapped, Mixer(setup.airframe), lag)


def fly_tvlqr(setup, name: str, profile: str, method: str = "zoh"):
    params = setup.params
    traj = make_trajectory(name, profile)
    ctrl = TVLQR(
        setup.airframe,
        traj,
        params.lqr.q_diag,
        params.lqr.r_diag,
        tilt_max_rad=params.tilt_max_rad,
        max_position_error_m=params.lqr.max_position_error_m,
        method=method,
    )
    plant = Quadrotor(setup.airframe, dt_s=1.0 / params.rates.physics_hz, ground_z_m=None)
    pipeline = pipeline_for(setup, ctrl)
    rate = params.rates.attitude_hz
    return simulate(plant, pipeline, traj, duration_s=DEFAULT_DURATION_S[name], attitude_rate_hz=rate)


def bench_rmse() -> None:
    print("== position RMSE (m), whole run and after 2 s; both with integral action (as make_controller) ==")
    print(f"  {'tau_s':6s} {'trajectory':17s} {'tvlqr':>10s} {'lqr':>10s} {'tv/lqr':>7s}   "
          f"{'tv >2s':>10s} {'lqr >2s':>10s}   {'tv euler':>10s}")
    for tau in (0.005, 0.072):
        setup = load_setup(overrides=[f"motor_time_constant_s={tau}"])
        for name, profile in CASES:
            tv = fly_tvlqr(setup, name, profile).metrics()
            tv_e = fly_tvlqr(setup, name, profile, method="euler").metrics()
            lqr = fly("lqr", name, setup=setup, profile=profile).metrics()
            label = name if name != "circle" else f"circle-{profile}"
            ratio = tv["rmse_m"] / lqr["rmse_m"]
            print(
                f"  {tau:<6g} {label:17s} {tv['rmse_m']:10.3e} {lqr['rmse_m']:10.3e} {ratio:7.3f}   "
                f"{tv['rmse_after_2s_m']:10.3e} {lqr['rmse_after_2s_m']:10.3e}   {tv_e['rmse_m']:10.3e}"
            )


def main() -> None:
    setup = load_setup()
    bench_design(setup)
    bench_tick(setup)
    bench_rmse()


if __name__ == "__main__":
    main()
