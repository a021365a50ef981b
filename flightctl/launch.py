"""Start the whole stack as real processes: ``sim_bridge`` and ``flightctl serve``.

Used by ``flightctl sim`` / ``flightctl demo`` and by the tests. Processes are stopped with
SIGTERM (SIGKILL after 5 s), so nothing is orphaned and no port stays bound: also when the
launcher is interrupted (Ctrl-C, KeyboardInterrupt) while it starts them, and however often
Ctrl-C is pressed while it stops them (SIGINT and SIGTERM are held until they are gone).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from flightctl.client import Client, free_port


@dataclass
class Ports:
    """The four MAVLink endpoints. Defaults are PX4 SITL's."""

    sim: int = 4560
    api_local: int = 14580
    api_remote: int = 14540
    gcs_local: int = 18570
    gcs_remote: int = 14550

    @classmethod
    def free(cls) -> Ports:
        udp = socket.SOCK_DGRAM
        return cls(free_port(), free_port(udp), free_port(udp), free_port(udp), free_port(udp))


@dataclass
class Processes:
    sim: subprocess.Popen
    daemon: subprocess.Popen
    ports: Ports
    output: dict[str, list[str]] = field(default_factory=dict)
    cpu: int | None = None  # lockstep: the CPU both run on (colocate_lockstep), None: unpinned

    def running(self) -> bool:
        return self.sim.poll() is None and self.daemon.poll() is None

    def stop(self) -> None:
        _terminate(self.daemon, self.sim)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM (main thread only): a Ctrl-C while the children are being
    stopped must not leave them running. What came meanwhile is handled afterwards, as the
    handler in force would have: KeyboardInterrupt for SIGINT, death for a default SIGTERM."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    signals = {signal.SIGINT, signal.SIGTERM}
    caught: list[int] = []
    previous = {}
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, signals)  # no gap between the handlers
    try:
        for sig in signals:
            previous[sig] = signal.signal(sig, lambda signum, frame: caught.append(signum))
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
    for sig in dict.fromkeys(caught):
        handler = previous[sig]
        if callable(handler):
            handler(sig, None)
        elif handler == signal.SIG_DFL:
            signal.raise_signal(sig)


def _terminate(*procs: subprocess.Popen | None) -> None:
    """SIGTERM each process, wait for it (SIGKILL after 5 s), then read its last lines."""
    live = [p for p in procs if p is not None]
    with _signals_held():
        for proc in live:
            if proc.poll() is None:
                proc.terminate()
        for proc in live:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for proc in live:  # their last lines (exit statistics, log path) are read
            thread = getattr(proc, "drain_thread", None)
            if thread is not None:
                thread.join(timeout=2.0)


def _drain(proc: subprocess.Popen, lines: list[str], echo: bool) -> None:
    """Keep reading a child's output so it never blocks on a full pipe."""

    def run() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if echo:
                sys.stdout.write(line)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    proc.drain_thread = thread  # type: ignore[attr-defined]  # joined by Processes.stop


def _wait_line(proc: subprocess.Popen, lines: list[str], needle: str, timeout_s: float, echo: bool) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()  # type: ignore[union-attr]
        lines.append(line)
        if echo and line:
            sys.stdout.write(line)
        if needle in line:
            _drain(proc, lines, echo)
            return
        if not line and proc.poll() is not None:
            raise RuntimeError(f"{proc.args[2] if len(proc.args) > 2 else proc.args}: exited with "
                               f"{proc.returncode} before it was ready:\n{''.join(lines[-20:])}")
    raise TimeoutError(f"no {needle!r} within {timeout_s} s:\n{''.join(lines[-20:])}")


def colocate_lockstep(sim_pid: int, daemon_pid: int) -> int | None:
    """Lockstep: put the simulator and the daemon on one CPU, and the daemon's children (the
    log writer) on the others; the CPU used, or None if there is only one.

    In lockstep the two take turns, so they never need two cores at once, and a hand-off
    between them is a wake-up on the same core instead of a cross-core one, which on this
    virtual machine costs more than the work it wakes up for. Measured (lqr, 15 s hover,
    alternating): 8.9-11.4x against 6.0-9.9x unpinned without the log, 7.0-7.8x against
    5.9-6.9x with it; on two different cores, 5.3-6.6x. Threads the daemon starts later
    inherit its CPU."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return None
    if len(cpus) < 2:
        return None
    cpu, others = cpus[-1], set(cpus[:-1])
    try:
        os.sched_setaffinity(sim_pid, {cpu})
        os.sched_setaffinity(daemon_pid, {cpu})
        with open(f"/proc/{daemon_pid}/task/{daemon_pid}/children") as f:
            children = [int(c) for c in f.read().split()]
        for child in children:
            os.sched_setaffinity(child, others)
    except OSError:  # a process gone, or affinity refused: they run where the kernel puts them
        return None
    return cpu


def override_args(
    overrides: Sequence[str] = (), plant_overrides: Sequence[str] = ()
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(sim_bridge's options, flightctl serve's)`` for ``flightctl sim --set ... --plant-set
    ...``: each ``--set`` to the daemon, whose loader routes it to the file that has the key,
    and an airframe key's to sim_bridge too, so that the plant and the controllers' model
    change together; each ``--plant-set`` to sim_bridge's ``--set`` only, after ``--set``'s
    (so that it wins a key both name), leaving the daemon's model at its files. The values are
    not checked here (:func:`flightctl.params.plant_airframe` checks them); an unknown
    ``--set`` key is a :class:`~flightctl.core.paramfile.ParamError`."""
    airframe_overrides: Sequence[str] = ()
    if overrides:
        from flightctl.params import split_overrides

        airframe_overrides, _ = split_overrides(overrides)
    sim_args = tuple(arg for item in (*airframe_overrides, *plant_overrides) for arg in ("--set", item))
    serve_args = tuple(arg for item in overrides for arg in ("--set", item))
    return sim_args, serve_args


def start_processes(
    ports: Ports,
    *,
    controller: str = "pd",
    lockstep: bool = True,
    sim_args: tuple[str, ...] = (),
    serve_args: tuple[str, ...] = (),
    echo: bool = False,
    colocate: bool = True,
) -> Processes:
    """Start the plant, then the daemon; return once the daemon is connected to it. In
    lockstep (and with ``colocate``) both then run on one CPU: :func:`colocate_lockstep`."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
    sim_cmd = [sys.executable, "-m", "sim_bridge", "--port", str(ports.sim), *sim_args]
    if not lockstep:
        sim_cmd.append("--no-lockstep")
    output: dict[str, list[str]] = {"sim_bridge": [], "flightctl": []}
    daemon_cmd = [sys.executable, "-m", "flightctl.cli", "serve", "--controller", controller,
                  "--sim", f"127.0.0.1:{ports.sim}",
                  "--api-port", str(ports.api_local), "--api-remote", f"127.0.0.1:{ports.api_remote}",
                  "--gcs-port", str(ports.gcs_local), "--gcs-remote", f"127.0.0.1:{ports.gcs_remote}", *serve_args]
    sim = daemon = None
    try:  # whatever ends the start-up early (a child's failure, Ctrl-C), nothing is left running
        # Each child is spawned with Ctrl-C and SIGTERM held until it is bound to its name: a signal
        # arriving inside Popen, after the fork, left that child running unseen by the cleanup below.
        with _signals_held():
            sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        # (generous: a first start after an install compiles its kernels first, 5-7 s here, twice that when slow)
        _wait_line(sim, output["sim_bridge"], "listening", 60.0, echo)
        with _signals_held():
            daemon = subprocess.Popen(daemon_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        _wait_line(daemon, output["flightctl"], "simulator connected", 60.0, echo)
    except BaseException:
        _terminate(daemon, sim)
        raise
    procs = Processes(sim, daemon, ports, output)
    if lockstep and colocate:
        procs.cpu = colocate_lockstep(sim.pid, daemon.pid)
    return procs


@dataclass
class Stack:
    """Both processes plus a client on each link (for tests and the demo)."""

    processes: Processes
    api: Client
    gcs: Client

    def stop(self) -> None:
        self.processes.stop()
        self.api.close()
        self.gcs.close()


def start_stack(controller: str = "pd", sim_args: tuple[str, ...] = (), serve_args: tuple[str, ...] = ()) -> Stack:
    """The lockstep stack on free ports, with an API client and a ground-station client."""
    ports = Ports.free()
    api = Client(ports.api_remote)
    gcs = Client(ports.gcs_remote, sysid=255, compid=230)
    try:
        procs = start_processes(ports, controller=controller, sim_args=sim_args, serve_args=serve_args)
    except BaseException:
        api.close()
        gcs.close()
        raise
    stack = Stack(procs, api, gcs)
    try:
        api.wait("HEARTBEAT", 20.0)
        gcs.wait("HEARTBEAT", 20.0)
    except BaseException:
        stack.stop()
        raise
    return stack
