"""Real-time mode: attitude-loop lateness, misses and the daemon's CPU share.

Run: python benchmarks/bench_realtime.py   (about 30 s of wall time)
Starts sim_bridge --no-lockstep and flightctl serve --no-lockstep on free ports, arms, takes
off, hovers for HOVER_S seconds, then prints the daemon's own loop statistics (its exit
line) and its CPU time over the hover from /proc.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time

from flightctl.client import Client
from flightctl.launch import Ports, start_processes

HOVER_S = 20.0


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ports = Ports.free()
    api = Client(ports.api_remote)
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep",))
    try:
        api.wait("HEARTBEAT", 10.0)
        api.command(400, 1)
        api.command(22)
        api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.0) < 0.02)
        pid = procs.daemon.pid
        cpu0, wall0 = cpu_seconds(pid), time.monotonic()
        while time.monotonic() - wall0 < HOVER_S:
            api.poll()
        cpu = cpu_seconds(pid) - cpu0
        wall = time.monotonic() - wall0
    finally:
        procs.stop()
        api.close()
    stats = [line.strip() for line in procs.output["flightctl"] if "attitude loop" in line]
    print(f"daemon CPU while hovering in real time: {cpu / wall * 100:.1f} % of one core "
          f"(includes decoding 1 kHz ODOMETRY and answering the simulator)")
    print(stats[-1] if stats else "no loop statistics line from the daemon")


if __name__ == "__main__":
    main()
