"""What the MCAP flight log costs, measured side by side with logging off.

Run: python benchmarks/bench_logging.py   (about 2 minutes)

1. Hot path, in-process: the daemon-side cost per 500 Hz tick of handing the logger one
   tick and the tick's share of MAVLink traffic (4 simulator datagrams, 2 ms of 1 kHz
   physics), against the 2000 us tick budget (target: under 10 %, 200 us).
2. Real time, whole stack: the daemon's attitude-loop compute time, lateness and misses,
   and the CPU of the daemon and of the writer process, while hovering, with and without
   the log, runs interleaved (off, on, off, on).
3. Lockstep, whole stack: wall time of the same scripted flight with and without the log.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import statistics
import sys
import tempfile
import time

from flightctl.client import Client
from flightctl.launch import Ports, start_processes, start_stack
from flightctl.log.process import FlightLog
from flightctl.log.records import Tick
from flightctl.core.types import Reference, VehicleState, Wrench
from pymavlink.dialects.v20 import common as mavlink

TICK_BUDGET_US = 2000.0
HOVER_S = 10.0


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def hot_path(tmp: str, ticks: int = 5000) -> float:
    mav = mavlink.MAVLink(None, 1, 1)
    odo = mav.odometry_encode(1, 1, 0, 0.1, 0.2, 0.3, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0.1, 0.2, 0.3,
                              [float("nan")] * 21, [float("nan")] * 21, 0, 0, 0).pack(mav)
    act = mav.hil_actuator_controls_encode(1, [0.5] * 16, 129, 1).pack(mav)
    state = VehicleState((0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    ref = Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    log = FlightLog(os.path.join(tmp, "hot.mcap"), {})
    samples = []
    for k in range(ticks):
        t = k * 2_000_000
        t0 = time.perf_counter()
        for _ in range(2):
            log.datagram(t, "in", "sim", "", odo)
            log.datagram(t, "out", "sim", "", act)
        log.tick(Tick(t, state, ref, Wrench(0.3, (0.0, 0.0, 0.0)), (1000.0,) * 4, (0.5,) * 4, False, True,
                      "HOLD", 1, False, 1e-5, 0.0, 0))
        samples.append(time.perf_counter() - t0)
        time.sleep(0.0002)  # let the writer keep up, as at 500 Hz
    log.close()
    samples.sort()
    return statistics.mean(samples) * 1e6, samples[int(0.99 * len(samples))] * 1e6


def realtime(serve_args: tuple[str, ...]) -> dict:
    ports = Ports.free()
    api = Client(ports.api_remote)
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep", *serve_args))
    try:
        api.wait("HEARTBEAT", 10.0)
        api.command(400, 1)
        api.command(22)
        api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.0) < 0.02)
        writer = None
        for line in procs.output["flightctl"]:
            if "writer pid" in line:
                writer = int(line.split("writer pid ")[1].rstrip(")\n"))
        pids = {"daemon": procs.daemon.pid, **({"writer": writer} if writer else {})}
        cpu0, wall0 = {k: cpu_seconds(p) for k, p in pids.items()}, time.monotonic()
        while time.monotonic() - wall0 < HOVER_S:
            api.poll()
        wall = time.monotonic() - wall0
        cpu = {k: (cpu_seconds(p) - cpu0[k]) / wall * 100 for k, p in pids.items()}
    finally:
        procs.stop()
        api.close()
    line = next((x.strip() for x in procs.output["flightctl"] if "attitude loop" in x), "?")
    return {"cpu": cpu, "line": line}


def lockstep_flight(serve_args: tuple[str, ...]) -> float:
    stack = start_stack(serve_args=serve_args)
    try:
        api = stack.api
        t0 = time.monotonic()
        api.command(400, 1)
        api.command(22)
        api.wait("LOCAL_POSITION_NED", 60.0, lambda m: abs(m.z + 1.0) < 0.02 and abs(m.vz) < 0.05)
        api.fly_for(5.0)
        return time.monotonic() - t0
    finally:
        stack.stop()


def main() -> None:
    tmp = tempfile.mkdtemp(prefix="bench-logging-")
    on = ("--log-dir", tmp)
    off = ("--no-log",)
    mean_us, p99_us = hot_path(tmp)
    print(f"hot path per 500 Hz tick (tick + 4 simulator datagrams): mean {mean_us:.1f} us, p99 {p99_us:.1f} us "
          f"= {mean_us / TICK_BUDGET_US * 100:.2f} % / {p99_us / TICK_BUDGET_US * 100:.2f} % of the 2 ms budget")
    sys.stdout.flush()
    for label, args in (("off", off), ("on", on), ("off", off), ("on", on)):
        r = realtime(args)
        cpu = ", ".join(f"{k} {v:.1f} %" for k, v in r["cpu"].items())
        print(f"real time, log {label:>3}: CPU {cpu}\n    {r['line']}")
        sys.stdout.flush()
    walls = {"off": [], "on": []}
    for label, args in (("off", off), ("on", on), ("off", off), ("on", on)):
        walls[label].append(lockstep_flight(args))
    print(f"lockstep scripted flight (take off, 5 s hover) wall time: log off {min(walls['off']):.2f} s, "
          f"on {min(walls['on']):.2f} s (best of 2 each): {min(walls['on']) / min(walls['off']):.2f}x")


if __name__ == "__main__":
    main()
