"""The nonlinear MPC's speed: solve time per control period (issue 5 item 2, the CasADi option).

Run: python benchmarks/bench_nmpc.py   (~2 minutes; needs the nmpc extra)

Prints, from one run, per scenario (0.072 s motor, N = 20 at 50 Hz, a 1 s budget so that no
solve is late and every flight is the same): the solve in wall and in thread CPU time
(p50, p99, max), the solver's iterations, the failures and the tracking RMSE, for Fatrop
(shipped) and IPOPT alternating, ROUNDS times; the LTV MPC's replan on the same flight for
scale; where a solve's time goes (CasADi's own counters: the Hessian of the Lagrangian,
the constraint Jacobian, the rest); the load average.

Times are from a shared machine: compare rows of one run, not runs.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from collections import Counter

from flightctl.controllers.nmpc import NMPC
from flightctl.sim.flight import fly
from flightctl.params import load_setup

TAU_S = 0.072
ROUNDS = 2
SCENARIOS = (("circle", "constant"), ("diamond", "constant"))


def load() -> str:
    return "load average {:.1f} {:.1f} {:.1f} (2 cores)".format(*os.getloadavg())


def row(label: str, result) -> str:
    d = result.diagnostics
    return (f"  {label:30s} solve wall p50 {d['nmpc_solve_ms_p50']:6.2f} p99 {d['nmpc_solve_ms_p99']:6.2f} "
            f"max {d['nmpc_solve_ms_max']:6.2f} ms, cpu p50 {d['nmpc_solve_cpu_ms_p50']:6.2f} "
            f"p99 {d['nmpc_solve_cpu_ms_p99']:6.2f} ms | iterations mean {d['nmpc_iterations_mean']:4.1f} "
            f"max {d['nmpc_iterations_max']:3d} | failures {d['nmpc_failures']} | "
            f"RMSE {result.metrics()['rmse_m'] * 1e3:6.3f} mm")


def main() -> None:
    base = [f"motor_time_constant_s={TAU_S}", "nmpc.solve_time_budget_s=1.0", "mpc.solve_time_budget_s=1.0"]
    print(f"== NMPC solve at N = 20, 50 Hz, motor tau {TAU_S} s; {load()} ==")
    for trajectory, profile in SCENARIOS:
        for _ in range(ROUNDS):
            for solver in ("fatrop", "ipopt"):
                setup = load_setup(overrides=[*base, f"nmpc.solver={solver}"])
                print(row(f"{trajectory} {profile} {solver}", fly("nmpc", trajectory, setup=setup, profile=profile)),
                      flush=True)
        mpc = fly("mpc", trajectory, setup=load_setup(overrides=base), profile=profile).diagnostics
        print(f"  {trajectory + ' ' + profile + ' LTV mpc':30s} replan wall p50 {mpc['mpc_replan_ms_p50']:6.2f} "
              f"p99 {mpc['mpc_replan_ms_p99']:6.2f} ms, cpu p99 {mpc['mpc_replan_cpu_ms_p99']:6.2f} ms")
    print(f"  ({load()})")

    print("== where a Fatrop solve's time goes (CasADi's counters, constant-rate circle, 4 s) ==")
    totals: Counter = Counter()
    solve = NMPC._solve

    def counted(self, *args):
        t0 = time.thread_time()
        out = solve(self, *args)
        totals["cpu"] += time.thread_time() - t0
        for key, value in self._solver.stats().items():
            if key.startswith(("t_proc", "t_wall", "n_call")) and isinstance(value, (int, float)):
                totals[key] += value
        return out

    NMPC._solve = counted
    try:
        result = fly("nmpc", "circle", setup=load_setup(overrides=base), duration_s=4.0)
    finally:
        NMPC._solve = solve
    n = result.diagnostics["nmpc_solves"]
    whole = totals["cpu"]  # the whole _solve, thread CPU time
    keys = ("t_proc_nlp_hess_l", "t_proc_nlp_jac_g", "t_proc_nlp_grad_f", "t_proc_nlp_g", "t_proc_nlp_f")
    for key in keys:
        calls = totals["n_call_" + key[len("t_proc_"):]]
        print(f"  {key[len('t_proc_'):]:14s} {totals[key] / n * 1e3:6.2f} ms a solve ({calls / n:4.1f} calls), "
              f"{100.0 * totals[key] / whole:4.1f} % of it")
    rest = whole - sum(totals[k] for k in keys)
    print(f"  {'the rest':14s} {rest / n * 1e3:6.2f} ms a solve (Fatrop's own algebra, the Python around it), "
          f"{100.0 * rest / whole:4.1f} %; whole solve {whole / n * 1e3:.2f} ms CPU")
    print(f"  ({load()}; solve wall p50 {result.diagnostics['nmpc_solve_ms_p50']:.2f} ms)")


if __name__ == "__main__":
    main()
