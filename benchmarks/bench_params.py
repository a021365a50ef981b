"""How fast a full parameter list reaches MAVProxy (issue 4 target: under 2 s).

Run: python benchmarks/bench_params.py   (about 30 s; needs the test extras: MAVProxy)
Starts the stack in real time, connects MAVProxy to the ground-station port and prints:
the time from MAVProxy's start to "Received N parameters" (that includes waiting for a
heartbeat, its MAVLink FTP attempt, which the daemon NAKs as an FTP server with no files, and
its fallback to PARAM_REQUEST_LIST), and then, several times, the time of a `param fetch`
once connected. Fetches are spaced 2.5 s apart: pymavlink's ``param_fetch_all`` silently
drops a request made within 2 s of the previous one (MAVProxy then re-requests on its next
1 s check), so back-to-back fetches would time that client-side throttle, not the list.
"""

from __future__ import annotations

import statistics
import time

from _mavproxy import start_mavproxy

from flightctl.launch import Ports, start_processes
from flightctl.service.parameters import PARAMETERS

FETCHES = 5
FETCH_SPACING_S = 2.5  # > pymavlink's 2 s param_fetch_all throttle


def main() -> None:
    ports = Ports.free()
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep", "--no-log"))
    needle = f"Received {len(PARAMETERS)} parameters"
    console = None
    try:
        t0 = time.monotonic()
        console = start_mavproxy(ports.gcs_remote)
        console.wait_for("Mode LOITER", 60.0)  # MAVProxy has seen the vehicle's heartbeat
        seen_s = time.monotonic() - t0
        console.wait_for(needle, 60.0)
        first_s = time.monotonic() - t0
        fetches = [[], []]
        for ftp in (1, 0):
            console.send(f"set param_ftp {ftp}")
            for _ in range(FETCHES):
                fetches[ftp].append(_fetch(console, needle))
    finally:
        if console is not None:
            try:
                console.send("exit")
                console.proc.wait(timeout=10)
            except Exception:  # noqa: BLE001
                console.proc.kill()
        procs.stop()
    print(f"MAVProxy start to '{needle}': {first_s:.2f} s; from seeing the vehicle: {first_s - seen_s:.2f} s "
          "(its FTP attempt, the NAK, and its fallback on its next 1 s check)")
    for ftp, label in ((1, "MAVProxy tries MAVLink FTP first (its default)"), (0, "set param_ftp 0: PARAM_REQUEST_LIST")):
        f = fetches[ftp]
        print(f"'param fetch' of all {len(PARAMETERS)}, {label}: median {statistics.median(f):.3f} s, "
              f"max {max(f):.3f} s over {FETCHES} (target < 2 s)")


def _fetch(console, needle: str) -> float:
    time.sleep(FETCH_SPACING_S)
    seen = console.text.count(needle)
    start = time.monotonic()
    console.send("param fetch")
    while console.text.count(needle) <= seen:
        if time.monotonic() - start > 30.0:
            raise TimeoutError(console.text[-2000:])
        time.sleep(0.005)
    return time.monotonic() - start


if __name__ == "__main__":
    main()
