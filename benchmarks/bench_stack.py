"""Speed of the whole stack over MAVLink in lockstep: sim_bridge + flightctl serve + a client.

Run: python benchmarks/bench_stack.py
The plant steps at 1 kHz and the attitude loop runs at 500 Hz. The bundled client arms,
takes off, holds a position setpoint in offboard, and measures how many simulated seconds
pass per wall-clock second.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time

from flightctl.launch import start_stack

FLIGHT_SIM_S = 20.0


def main() -> None:
    for controller in ("pd", "lqr"):
        stack = start_stack(controller)
        try:
            api = stack.api
            api.command(400, 1)
            api.command(22)
            api.wait("LOCAL_POSITION_NED", 60.0, lambda m: abs(m.z + 1.0) < 0.02)
            api.position_ned(0.0, 0.0, -1.0)
            api.command(176, 1, 6, 0)
            sim0, wall0 = api.sim_ms, time.perf_counter()
            api.fly_for(FLIGHT_SIM_S, lambda: api.position_ned(0.0, 0.0, -1.0), timeout_s=600.0)
            wall = time.perf_counter() - wall0
            sim = (api.sim_ms - sim0) / 1000.0
            print(f"{controller:4s} lockstep over MAVLink, armed in offboard: {sim:.1f} s simulated in {wall:.1f} s "
                  f"wall = {sim / wall:.1f}x real time (1 kHz physics, 500/100 Hz loops)")
        finally:
            stack.stop()


if __name__ == "__main__":
    main()
