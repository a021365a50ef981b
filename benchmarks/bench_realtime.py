"""Real-time mode: attitude-loop lateness, misses and the daemon's CPU share, side by side.

Run: python benchmarks/bench_realtime.py [--hover S] [--rounds N] [--baseline DIR]
     (about 2 minutes at the defaults)

Each configuration starts sim_bridge --no-lockstep and flightctl serve --no-lockstep on free
ports, arms, takes off, hovers for --hover seconds, and reads the daemon's own loop
statistics (its exit line) and its CPU time over the hover from /proc:

* the daemon at the normal priority, with the flight log and without it;
* the daemon at ``--rt-priority 10`` (SCHED_FIFO), with the log;
* with ``--baseline DIR`` (another checkout, e.g. ``git worktree add /tmp/base <commit>``),
  that checkout's daemon at the normal priority with the log, alternating with ours.

Then the precise ticker alone (an empty tick, no simulator), at the normal priority and at
SCHED_FIFO, and a bare sleep loop with no event loop: what the machine itself allows, apart
from our code. Last, where it is installed (Debian's rt-tests), the C cyclictest at 500 Hz,
the machine reference issue 3 gives beside its target (p99 about 230 us when the issue was
written): the machine's scheduling latency moves from hour to hour. Other people's jobs
share this machine: the load average is printed with every figure, and figures are only
comparable within one run.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import json
import re
import shutil
import subprocess
import time
from pathlib import Path

from _timing import run_child  # noqa: E402

TARGET = "p99 <= 350 us, misses < 0.5 %, CPU <= 20 % of a core"
LINE = re.compile(r"(\d+) ticks, (\d+) missed \(([\d.]+) %\).*lateness p50 (\d+) / p99 (\d+) / max (\d+) us")


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def hover(hover_s: float, serve_args: list[str]) -> dict:
    """One real-time hover (run in a child process, so a --baseline checkout imports its own code)."""
    from flightctl.client import Client
    from flightctl.launch import Ports, start_processes

    ports = Ports.free()
    api = Client(ports.api_remote)
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep", *serve_args))
    try:
        api.wait("HEARTBEAT", 10.0)
        api.command(400, 1)
        api.command(22)
        api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.0) < 0.02)
        pid = procs.daemon.pid
        load0 = os.getloadavg()[0]
        cpu0, wall0 = cpu_seconds(pid), time.monotonic()
        while time.monotonic() - wall0 < hover_s:
            api.poll()
        cpu = cpu_seconds(pid) - cpu0
        wall = time.monotonic() - wall0
        load = (load0 + os.getloadavg()[0]) / 2
    finally:
        procs.stop()
        api.close()
    stats = [line.strip() for line in procs.output["flightctl"] if "attitude loop" in line]
    match = LINE.search(stats[-1]) if stats else None
    if match is None:
        return {"error": "no loop statistics line from the daemon"}
    ticks, missed, miss_pct, p50, p99, late_max = match.groups()
    return {"cpu_pct": cpu / wall * 100, "miss_pct": float(miss_pct), "p50_us": int(p50), "p99_us": int(p99),
            "max_us": int(late_max), "ticks": int(ticks), "missed": int(missed), "load": load}


def ticker_alone(seconds: float, fifo: int, bare: bool) -> dict:
    """The precise ticker handing an empty tick to the event loop (or a bare sleep loop)."""
    from flightctl.service.timing import LoopStats, PreciseTicker
    from flightctl.mavlink import eventloop

    if fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
    load0 = os.getloadavg()[0]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    period = 0.002
    if bare:
        clock, late = time.perf_counter, []
        start = clock()
        for k in range(1, int(seconds / period)):
            deadline = start + k * period
            remaining = deadline - clock()
            if remaining > 0.0:
                time.sleep(remaining)
            late.append(clock() - deadline)
        misses = sum(1 for x in late if x > period)
    else:
        async def run() -> tuple[list[float], int]:
            loop = asyncio.get_running_loop()
            stats = LoopStats("ticker", period, window=int(seconds / period) + 10)
            done = loop.create_future()

            def tick(deadline: float) -> None:
                stats.record(deadline, time.perf_counter(), 0.0)
                if stats.ticks + stats.misses >= seconds / period and not done.done():
                    done.set_result(None)

            ticker = PreciseTicker(1.0 / period, loop, tick, stats)
            ticker.start()
            await done
            ticker.stop()
            return stats.lateness_window_s(), stats.misses

        late, misses = eventloop.run(run())
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0) * 100
    late.sort()

    def pct(q: float) -> float:
        return late[min(len(late) - 1, int(q * (len(late) - 1) + 0.5))] * 1e6

    return {"p50_us": pct(0.5), "p99_us": pct(0.99), "max_us": late[-1] * 1e6, "missed": misses,
            "miss_pct": misses / (len(late) + misses) * 100, "cpu_pct": cpu, "load": (load0 + os.getloadavg()[0]) / 2}


def cyclictest(seconds: float, fifo: int) -> dict | None:
    """cyclictest's wake-up latency at 500 Hz (one thread, clock_nanosleep; SCHED_FIFO ``fifo``
    if not 0) from its histogram, as :func:`row` prints it; None where it is not installed."""
    if shutil.which("cyclictest") is None:
        return None
    loops = max(int(seconds * 500), 100)
    args = ["cyclictest", "-t1", "-i", "2000", "-l", str(loops), "-q", "-h", "10000"] + (["-p", str(fifo)] if fifo else [])
    load0 = os.getloadavg()[0]
    out = subprocess.run(args, capture_output=True, text=True, timeout=seconds * 3 + 60)
    hist = [(int(line.split()[0]), int(line.split()[1])) for line in out.stdout.splitlines() if line[:1].isdigit()]
    total = sum(n for _, n in hist)
    if out.returncode != 0 or not total:
        return {"error": (out.stderr.strip().splitlines() or ["cyclictest failed"])[-1][:200]}

    def pct(q: float) -> float:
        seen = 0
        for us, n in hist:
            seen += n
            if seen >= q * total:
                return float(us)
        return float(hist[-1][0])

    max_us = float(max(us for us, n in hist if n))
    return {"p50_us": pct(0.5), "p99_us": pct(0.99), "max_us": max_us, "missed": 0,
            "miss_pct": float("nan"), "cpu_pct": float("nan"), "load": (load0 + os.getloadavg()[0]) / 2}


def child(config: dict, cwd: str | None) -> dict:
    return run_child(__file__, config, cwd, timeout_s=600)


def row(name: str, r: dict) -> str:
    if "error" in r:
        return f"| {name} | {r['error']} |||||"
    def opt(value: float, spec: str) -> str:  # cyclictest reports neither misses nor its CPU
        return "-" if value != value else format(value, spec)

    return (f"| {name} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['max_us']:.0f} | {opt(r['miss_pct'], '.2f')} | "
            f"{opt(r['cpu_pct'], '.1f')} | {r['load']:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hover", type=float, default=20.0, help="seconds of hover per configuration (default 20)")
    parser.add_argument("--rounds", type=int, default=1, help="alternating rounds (default 1)")
    parser.add_argument("--baseline", default=None, metavar="DIR", help="another checkout to measure alongside")
    parser.add_argument("--ticker-s", type=float, default=10.0, help="seconds per ticker-alone run (default 10)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        config = json.loads(args.child)
        if config["kind"] == "hover":
            print(json.dumps(hover(config["hover_s"], config["serve_args"])))
        else:
            print(json.dumps(ticker_alone(config["seconds"], config["fifo"], config["bare"])))
        return
    stack = [
        ("normal priority, log on", ["--log-dir", "/tmp/flightctl-bench-logs"], None),
        ("normal priority, --no-log", ["--no-log"], None),
        ("--rt-priority 10, log on", ["--rt-priority", "10", "--log-dir", "/tmp/flightctl-bench-logs"], None),
    ]
    if args.baseline:
        stack.insert(1, (f"baseline {args.baseline}, normal priority, log on",
                         ["--log-dir", "/tmp/flightctl-bench-logs"], str(Path(args.baseline).resolve())))
    results: dict[str, list[dict]] = {name: [] for name, _, _ in stack}
    for _ in range(args.rounds):
        for name, serve_args, cwd in stack:
            results[name].append(child({"kind": "hover", "hover_s": args.hover, "serve_args": serve_args}, cwd))
    print(f"Real time, 500 Hz attitude loop, {args.hover:g} s hover per run (target: {TARGET}); lateness in us")
    print("| daemon | p50 | p99 | max | missed % | CPU % of a core | load avg |")
    print("|---|---|---|---|---|---|---|")
    for name, runs in results.items():
        for r in runs:
            print(row(name, r))
    print(f"\nThe precise ticker alone ({args.ticker_s:g} s, empty tick), and a bare sleep loop:")
    print("| clock | p50 | p99 | max | missed % | CPU % of a core | load avg |")
    print("|---|---|---|---|---|---|---|")
    for name, fifo, bare in (("ticker, normal priority", 0, False), ("ticker, SCHED_FIFO 10", 10, False),
                             ("bare time.sleep loop, normal priority", 0, True),
                             ("bare time.sleep loop, SCHED_FIFO 10", 10, True)):
        print(row(name, child({"kind": "ticker", "seconds": args.ticker_s, "fifo": fifo, "bare": bare}, None)))
    for name, fifo in (("C cyclictest, normal priority", 0), ("C cyclictest, SCHED_FIFO 10", 10)):
        r = cyclictest(args.ticker_s, fifo)
        print(row(name, r) if r is not None else f"| {name} | not installed (Debian: apt install rt-tests) |||||")


if __name__ == "__main__":
    main()
