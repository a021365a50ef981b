"""flightctl serve --rt-priority: the real-time daemon's threads run SCHED_FIFO (what keeps
other work on a loaded machine from delaying its ticks), and a bad value is refused."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from flightctl.client import Client
from flightctl.launch import Ports, start_processes


def _policy_and_priority(pid: int, tid: int) -> tuple[int, int]:
    with open(f"/proc/{pid}/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[38]), int(fields[37])  # policy (field 41), rt_priority (field 40)


def _fifo_allowed() -> bool:
    try:
        pid = os.fork()
    except OSError:
        return False
    if pid == 0:  # try in a child, so the test process keeps its own scheduling
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except OSError:
            os._exit(1)
        os._exit(0)
    return os.waitpid(pid, 0)[1] == 0


@pytest.mark.skipif(not hasattr(os, "SCHED_FIFO") or not _fifo_allowed(), reason="SCHED_FIFO not permitted here")
def test_the_real_time_daemon_runs_sched_fifo_and_flies():
    ports = Ports.free()
    api = Client(ports.api_remote)
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep", "--rt-priority", "7", "--no-log"))
    try:
        api.wait("HEARTBEAT", 10.0)
        pid = procs.daemon.pid
        threads = {int(t): _policy_and_priority(pid, int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        assert threads[pid] == (os.SCHED_FIFO, 7)  # the event loop's thread: the timerfd wakes it for each tick
        assert api.command(400, 1).result == 0  # it still flies: arms, takes off
        assert api.command(22).result == 0
        api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.0) < 0.05)
    finally:
        procs.stop()
        api.close()
    assert any("SCHED_FIFO priority 7" in line for line in procs.output["flightctl"])


@pytest.mark.parametrize("value", ["100", "-1", "high"])
def test_a_bad_priority_is_refused(value):
    result = subprocess.run([sys.executable, "-m", "flightctl.cli", "serve", "--rt-priority", value],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "--rt-priority" in result.stderr and "Traceback" not in result.stderr
