"""flightctl.launch: the bundled launcher (demo, tests, benchmarks) puts a lockstep stack's
simulator and daemon on one CPU and the log writer on the others (colocate_lockstep), and
leaves a real-time stack alone."""

from __future__ import annotations

import os

import pytest

from flightctl.launch import Ports, start_processes

CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


@pytest.mark.skipif(len(CPUS) < 2, reason="needs two CPUs")
def test_a_lockstep_stack_shares_one_cpu_and_its_log_writer_runs_elsewhere(tmp_path):
    procs = start_processes(Ports.free(), serve_args=("--log-dir", str(tmp_path)))
    try:
        assert procs.cpu == CPUS[-1]
        assert os.sched_getaffinity(procs.sim.pid) == os.sched_getaffinity(procs.daemon.pid) == {CPUS[-1]}
        (writer,) = _children(procs.daemon.pid)
        assert os.sched_getaffinity(writer) == set(CPUS[:-1])
    finally:
        procs.stop()


def test_a_real_time_stack_is_not_pinned():
    procs = start_processes(Ports.free(), lockstep=False, serve_args=("--no-lockstep", "--no-log"))
    try:
        assert procs.cpu is None
        assert os.sched_getaffinity(procs.daemon.pid) == set(CPUS)
    finally:
        procs.stop()
