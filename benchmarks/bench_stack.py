"""Speed of the whole stack over MAVLink in lockstep: sim_bridge + flightctl serve + a client,
with the flight log on and off, side by side.

Run: python benchmarks/bench_stack.py [--sim-s S] [--rounds N] [--controllers pd lqr] [--baseline DIR]
     (about a minute at the defaults; --baseline DIR, e.g. a ``git worktree add /tmp/base
     <commit>``, measures that checkout too, alternating with this one)

The plant steps at 1 kHz, the simulator sends sensors at 500 Hz (one lockstep exchange, a
loopback TCP round trip, per 2 ms) and the attitude loop runs at 500 Hz. The bundled client
arms, takes off, holds a position setpoint in offboard and reads its telemetry, as the tests
do. Printed per run: simulated seconds per wall second, and the CPU time each process spent
per simulated second (simulator, daemon, log writer, the client), which is what the wall
figure is made of and moves less with others' load than the wall figure does. The load
average is printed with every run: the machine is shared, so compare rows of one run.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import time
from pathlib import Path

from _roundtrip import round_trip_us  # noqa: E402
from _timing import run_child  # noqa: E402

from flightctl.mavlink.eventloop import loop_name  # noqa: E402

TARGET_X = 20.0


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def writer_pid(daemon_pid: int) -> int | None:
    try:
        with open(f"/proc/{daemon_pid}/task/{daemon_pid}/children") as f:
            children = f.read().split()
    except OSError:
        return None
    return int(children[0]) if children else None


def fly(controller: str, sim_s: float, log: bool) -> dict:
    """One lockstep flight (run in a child process, so a --baseline checkout imports its own code)."""
    from flightctl.launch import start_stack

    serve_args = ("--log-dir", "/tmp/flightctl-bench-logs") if log else ("--no-log",)
    stack = start_stack(controller, serve_args=serve_args)
    try:
        api = stack.api
        api.command(400, 1)
        api.command(22)
        api.wait("LOCAL_POSITION_NED", 60.0, lambda m: abs(m.z + 1.0) < 0.02)
        api.position_ned(0.0, 0.0, -1.0)
        api.command(176, 1, 6, 0)
        pids = {"sim": stack.processes.sim.pid, "daemon": stack.processes.daemon.pid, "client": os.getpid()}
        if log and (pid := writer_pid(pids["daemon"])) is not None:
            pids["writer"] = pid
        load0 = os.getloadavg()[0]
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        sim0, wall0 = api.sim_ms, time.perf_counter()
        api.fly_for(sim_s, lambda: api.position_ned(0.0, 0.0, -1.0), timeout_s=600.0)
        wall = time.perf_counter() - wall0
        sim = (api.sim_ms - sim0) / 1000.0
        cpu = {name: (cpu_seconds(pid) - cpu0[name]) / sim * 1000.0 for name, pid in pids.items()}
        load = (load0 + os.getloadavg()[0]) / 2
    finally:
        stack.stop()
    return {"x": sim / wall, "sim_s": sim, "wall_s": wall, "cpu_ms": cpu, "load": load}


def child(config: dict, cwd: str | None) -> dict:
    return run_child(__file__, config, cwd, timeout_s=900)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-s", type=float, default=20.0, help="simulated seconds per flight (default 20)")
    parser.add_argument("--rounds", type=int, default=1, help="alternating rounds (default 1)")
    parser.add_argument("--controllers", nargs="+", default=["pd", "lqr"])
    parser.add_argument("--baseline", default=None, metavar="DIR", help="another checkout to measure alongside")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        config = json.loads(args.child)
        print(json.dumps(fly(config["controller"], config["sim_s"], config["log"])))
        return
    trees = [("now", None)] + ([("baseline", str(Path(args.baseline).resolve()))] if args.baseline else [])
    rows = []
    round_trips = [round_trip_us()]
    for _ in range(args.rounds):
        for controller in args.controllers:
            for log in (True, False):
                for tree, cwd in trees:
                    r = child({"controller": controller, "sim_s": args.sim_s, "log": log}, cwd)
                    rows.append((controller, "on" if log else "off", tree, r))
    round_trips.append(round_trip_us())
    print(f"Lockstep over MAVLink, 1 kHz physics, 500 Hz sensors and attitude loop, {args.sim_s:g} s simulated "
          f"per flight (target >= {TARGET_X:g}x real time)")
    print("| controller | log | code | real-time factor | CPU ms per simulated s: sim / daemon / writer / client "
          "| serial bound (sim + daemon) | load avg |")
    print("|---|---|---|---|---|---|---|")
    for controller, log, tree, r in rows:
        if "error" in r:
            print(f"| {controller} | {log} | {tree} | {r['error']} ||||")
            continue
        c = r["cpu_ms"]
        serial = 1000.0 / (c["sim"] + c["daemon"])
        print(f"| {controller} | {log} | {tree} | {r['x']:.1f}x | {c['sim']:.0f} / {c['daemon']:.0f} / "
              f"{c.get('writer', 0.0):.0f} / {c['client']:.0f} | {serial:.1f}x | {r['load']:.1f} |")
    print(f"\nThe machine at the time: a bare MAVLink round trip over loopback (pymavlink at both ends, "
          f"{loop_name()}) took {round_trips[0]:.0f} us before the flights and {round_trips[1]:.0f} us after "
          "(issue 3 measured 42-62 us under uvloop, 54-80 us without). 20x is 100 us an exchange.")
    print("serial bound: the real-time factor if the simulator and the daemon (which take turns in lockstep) "
          "had a core to themselves and nothing else cost time.")


if __name__ == "__main__":
    main()
