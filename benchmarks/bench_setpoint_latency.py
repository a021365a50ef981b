"""From a setpoint's arrival to the motor commands that answer it (issue 3 target: within one
attitude period, 2 ms at 500 Hz).

Run: python benchmarks/bench_setpoint_latency.py   (about 40 s)
For each controller, in real time (wall clock, the daemon's log stamps are wall time) and in
lockstep (log stamps are vehicle time, so the figure is in ticks), the bundled client flies
STEPS position steps of 0.3 m in offboard; the flight log then gives, per step, the time from
the datagram's arrival to the HIL_ACTUATOR_CONTROLS of the tick that answered it, and
whether that was the first tick after its arrival (:func:`flightctl.log.reader.setpoint_responses`).
The client answers each LOCAL_POSITION_NED, which the daemon sends just after a tick's
motor commands, so its setpoints arrive just after a tick: the worst phase, about one whole
period before the next tick, which in real time then comes as late as the loop runs late.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics
import tempfile
import time
from pathlib import Path

from flightctl.client import Client
from flightctl.launch import Ports, start_processes
from flightctl.log.reader import SetpointResponse, read_log, setpoint_responses

STEPS = 20
ATTITUDE_PERIOD_S = 0.002


def fly_steps(controller: str, lockstep: bool, log_dir: str) -> list[SetpointResponse]:
    ports = Ports.free()
    api = Client(ports.api_remote)
    serve_args = ("--log-dir", log_dir) + (() if lockstep else ("--no-lockstep",))
    procs = start_processes(ports, controller=controller, lockstep=lockstep, serve_args=serve_args)
    try:
        api.wait("HEARTBEAT", 10.0)
        api.command(400, 1)
        api.command(22)
        api.wait("LOCAL_POSITION_NED", 60.0, lambda m: abs(m.z + 1.0) < 0.02)
        api.position_ned(0.0, 0.0, -1.0)
        api.command(176, 1, 6, 0)
        for k in range(STEPS):
            x = 0.3 * (k % 2 == 0)
            if lockstep:
                api.fly_for(0.3 + 0.0007 * k, lambda x=x: api.position_ned(x, 0.0, -1.0))
            else:
                end = time.monotonic() + 0.3 + 0.0007 * k
                while time.monotonic() < end:
                    if any(m.get_type() == "LOCAL_POSITION_NED" for m in api.poll()):
                        api.position_ned(x, 0.0, -1.0)
    finally:
        procs.stop()
        api.close()
    (path,) = Path(log_dir).glob("*.mcap")
    return setpoint_responses(read_log(path, topics=("/mavlink", "/setpoint", "/control")))


def main() -> None:
    for lockstep in (False, True):
        for controller in ("pd", "lqr"):
            with tempfile.TemporaryDirectory() as d:
                responses = fly_steps(controller, lockstep, d)
            if not responses:
                print(f"{controller}: no step answered")
                continue
            lat = sorted(r.latency_s for r in responses)
            next_tick = sum(r.ticks_passed == 0 for r in responses)
            p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
            within = sum(v <= ATTITUDE_PERIOD_S + 1e-5 for v in lat)
            mode = "lockstep (vehicle time)" if lockstep else "real time (wall)"
            print(f"{controller:4s} {mode:24s}: setpoint to motors median {statistics.median(lat) * 1e3:.2f} ms, "
                  f"p99 {p99 * 1e3:.2f} ms, max {lat[-1] * 1e3:.2f} ms; {within}/{len(lat)} within one "
                  f"attitude period (target {ATTITUDE_PERIOD_S * 1e3:.0f} ms), {next_tick}/{len(lat)} by the first tick "
                  "after its arrival")


if __name__ == "__main__":
    main()
