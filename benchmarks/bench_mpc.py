"""The MPC's speed: QP solve time at N = 20 (issue 5 target: p99 <= 2 ms) and the 500 Hz tick.

Run: python benchmarks/bench_mpc.py   (~1 minute)

Prints, from one run, side by side:

* per scenario (0.072 s motor), the shipped configuration (the bound-free Riccati shortcut,
  OSQP only for replans that break a bound) against every replan by OSQP (the configuration
  before it, ``mpc.unconstrained_shortcut=false``), alternating, ROUNDS times each: the
  solve (shortcut and/or OSQP's data update with its refactorisation plus its ADMM
  iterations, wall clock), the whole replan in wall and in thread CPU time, the replans
  OSQP solved and its iterations, the failures, and the tracking RMSE; and the load average;
* the horizon N = 10, 20, 40 on the constant-rate circle, and OSQP's default initial
  rho (0.1) against the shipped 1.0 (every replan by OSQP, where rho matters);
* the tick (controller + mixer, as ``fly(time_ticks=True)`` measures it): p50 of all ticks,
  of the between-solve ticks and of the solve ticks;
* the start-up cost of the schedule (reference, Jacobians, discretisation) for the 12 s
  circle.

Times are wall-clock on a shared machine: compare rows of one run, not runs.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics
import time

import numpy as np

from flightctl.controllers import make_controller
from flightctl.sim.flight import fly
from flightctl.params import load_setup
from flightctl.trajectories import make_trajectory

TAU_S = 0.072
SCENARIOS = (("circle", "constant"), ("circle", "quintic"), ("diamond", "constant"))


def ms(values, q: float) -> float:
    return float(np.percentile(values, q) * 1e3) if len(values) else float("nan")


def fly_mpc(trajectory: str, profile: str, *overrides: str):
    setup = load_setup(overrides=[f"motor_time_constant_s={TAU_S}", *overrides])
    result = fly("mpc", trajectory, setup=setup, profile=profile, time_ticks=True)
    return result, setup


ROUNDS = 3
OSQP_ONLY = "mpc.unconstrained_shortcut=false"


def solve_row(label: str, result) -> str:
    d = result.diagnostics
    qp = d["mpc_solves"] - d["mpc_unconstrained_solves"]
    return (f"  {label:28s} solve p50 {d['mpc_solve_ms_p50']:5.2f} p99 {d['mpc_solve_ms_p99']:5.2f} "
            f"max {d['mpc_solve_ms_max']:5.2f} ms | replan wall p50 {d['mpc_replan_ms_p50']:5.2f} "
            f"p99 {d['mpc_replan_ms_p99']:5.2f}, cpu p50 {d['mpc_replan_cpu_ms_p50']:5.2f} p99 "
            f"{d['mpc_replan_cpu_ms_p99']:5.2f} ms | OSQP {qp:3d}/{d['mpc_solves']} replans, iterations mean "
            f"{d['mpc_iterations_mean']:4.1f} max {d['mpc_iterations_max']:3d} | "
            f"failures {d['mpc_failures']} | RMSE {result.metrics()['rmse_m'] * 1e3:6.3f} mm")


def load() -> str:
    return "load average {:.1f} {:.1f} {:.1f} (2 cores)".format(*os.getloadavg())


def tick_row(label: str, result, rate_hz: float, attitude_hz: float) -> str:
    ticks = np.asarray(result.tick_s)
    per_solve = round(attitude_hz / rate_hz)
    solve = ticks[::per_solve]
    between = np.delete(ticks, np.s_[::per_solve])
    return (f"  {label:28s} tick p50 {np.median(ticks) * 1e6:7.1f} us (between solves p50 "
            f"{np.median(between) * 1e6:6.1f} us, p99 {np.percentile(between, 99) * 1e6:6.1f} us; "
            f"solve ticks p50 {np.median(solve) * 1e3:5.2f} ms), mean {ticks.mean() * 1e6:6.1f} us")


def main() -> None:
    print(f"== solve time at N = 20, 50 Hz, motor tau {TAU_S} s (target: p99 <= 2 ms); {load()} ==")
    flights = {}
    for trajectory, profile in SCENARIOS:
        for r in range(ROUNDS):
            result, setup = fly_mpc(trajectory, profile)
            flights.setdefault((trajectory, profile), (result, setup))
            print(solve_row(f"{trajectory} {profile} shipped", result))
            result, _ = fly_mpc(trajectory, profile, OSQP_ONLY)
            print(solve_row(f"{trajectory} {profile} OSQP only", result))
    print(f"  ({load()})")

    print("== horizon and OSQP's initial rho, constant-rate circle ==")
    for label, overrides in (
        ("N = 10", ("mpc.horizon_steps=10",)),
        ("N = 20 (shipped)", ()),
        ("N = 40", ("mpc.horizon_steps=40",)),
        ("N = 20, OSQP only", (OSQP_ONLY,)),
        ("N = 20, OSQP only, rho 0.1", (OSQP_ONLY, "mpc.rho=0.1")),
    ):
        result, _ = fly_mpc("circle", "constant", *overrides)
        print(solve_row(label, result))

    print("== the 500 Hz tick (controller + mixer), replans included ==")
    for (trajectory, profile), (result, setup) in flights.items():
        p = setup.params
        print(tick_row(f"{trajectory} {profile}", result, p.mpc.rate_hz, p.rates.attitude_hz))
    setup = load_setup(overrides=[f"motor_time_constant_s={TAU_S}"])
    lqr = fly("lqr", "circle", setup=setup, time_ticks=True)
    print(f"  {'lqr (for scale)':28s} tick p50 {np.median(lqr.tick_s) * 1e6:7.1f} us")

    print("== start-up: the schedule along the 12 s circle (median of 5) ==")
    traj = make_trajectory("circle")
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        make_controller("mpc", setup.airframe, setup.params, traj)
        times.append(time.perf_counter() - t0)
    print(f"  make_controller('mpc', trajectory=circle): {statistics.median(times) * 1e3:.0f} ms")
    setup = load_setup(overrides=[f"motor_time_constant_s={TAU_S}", OSQP_ONLY])
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        make_controller("mpc", setup.airframe, setup.params, traj)
        times.append(time.perf_counter() - t0)
    print(f"  ... without the shortcut's precomputed maps: {statistics.median(times) * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
