"""The stack as a user starts it, from outside: ``flightctl sim`` and ``flightctl demo`` as
real processes in their own session, stopped by Ctrl-C (SIGINT to the process group, as a
terminal sends it) or by a signal to the launcher alone; and the BLAS pool of ``flightctl
serve`` and ``sim_bridge`` started by hand without OPENBLAS_NUM_THREADS.

Clean stop: the documented exit status (``sim``: 0, stopping is what Ctrl-C is for;
``demo``: 130, the flight was cut short), no traceback on either stream, no process of the
session left (sim_bridge, the daemon, its log writer), and every port they bound can be
bound again.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flightctl.client import Client, free_port

BIN = Path(sys.executable).parent
FLIGHTCTL = shutil.which("flightctl", path=str(BIN))
SIM_BRIDGE = shutil.which("sim_bridge", path=str(BIN))
needs_scripts = pytest.mark.skipif(FLIGHTCTL is None or SIM_BRIDGE is None,
                                   reason="the flightctl and sim_bridge console scripts are not installed next to python")
BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
PX4_TCP = (4560,)  # sim_bridge <- flightctl serve
PX4_UDP = (14580, 18570, 14540, 14550)  # the daemon's two local ports, the API and ground-station remotes


# --------------------------------------------------------------------------- helpers


def _port_free(port: int, kind: int) -> bool:
    """Bind the port on every address, as a new server would (TCP with SO_REUSEADDR, which
    still fails while anyone listens on it; UDP without, which fails while anyone holds it)."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
            if kind == socket.SOCK_STREAM:
                s.listen()
        except OSError:
            return False
    return True


def _busy(tcp=(), udp=()) -> list[str]:
    return ([f"tcp {p}" for p in tcp if not _port_free(p, socket.SOCK_STREAM)]
            + [f"udp {p}" for p in udp if not _port_free(p, socket.SOCK_DGRAM)])


def _stat(pid: int) -> list[str] | None:
    """/proc/PID/stat from the state field on (state, ppid, pgrp, session, ...); None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _alive(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] not in ("Z", "X")  # a zombie has exited


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _descendants(pid: int) -> dict[int, str]:
    """Every live descendant (children of any of its threads), with its command line."""
    found: dict[int, str] = {}
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return found
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                children = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for child in children:
            if _alive(child):
                found[child] = _cmdline(child)
                found.update(_descendants(child))
    return found


def _session(sid: int) -> dict[int, str]:
    """Live processes of session ``sid``: reparented orphans included."""
    out = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            fields = _stat(int(entry))
            if fields is not None and fields[3] == str(sid) and fields[0] not in ("Z", "X"):
                out[int(entry)] = _cmdline(int(entry))
    return out


class Launched:
    """A command in a new session (so it has its own process group, as a terminal gives a
    foreground job), both streams read by threads."""

    def __init__(self, argv: list[str], env: dict[str, str], cwd: Path) -> None:
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                     cwd=cwd, start_new_session=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._read, args=(s, l), daemon=True)
                         for s, l in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    @staticmethod
    def _read(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    def wait_for(self, needle: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while needle not in self.stdout:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"no {needle!r} on stdout (status {self.proc.poll()}):\n"
                                     f"{self.stdout[-3000:]}\nstderr:\n{self.stderr[-3000:]}")
            time.sleep(0.05)

    def finish(self, timeout_s: float = 30.0) -> int:
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"still running {timeout_s} s after the signal:\n{self.stdout[-3000:]}") from None
        for t in self._threads:
            t.join(timeout=5.0)
        return code

    def kill(self) -> None:
        """Kill what is left of the session (a failed test's launcher, or orphans it left), so
        no test leaves processes behind; nothing if all is gone."""
        for pid in [self.proc.pid, *_session(self.proc.pid)]:
            if _alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
        self.proc.wait()


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg", FLIGHTCTL_LOG_DIR=str(tmp_path / "logs"))
    env.update(extra)
    return env


def _send(launched: Launched, how: str) -> None:
    if how == "ctrl-c":  # the terminal's way: SIGINT to every process of the foreground group
        os.killpg(launched.proc.pid, signal.SIGINT)
    else:
        os.kill(launched.proc.pid, signal.SIGINT if how == "sigint-alone" else signal.SIGTERM)


def _assert_clean_stop(launched: Launched, seen: dict[int, str], expected_code: int) -> None:
    code = launched.finish()
    out, err = launched.stdout, launched.stderr
    assert "Traceback" not in err and "Traceback" not in out, f"stdout:\n{out}\nstderr:\n{err}"
    assert code == expected_code, f"exit status {code}\nstdout:\n{out[-3000:]}\nstderr:\n{err}"
    left = {pid: cmd for pid, cmd in seen.items() if _alive(pid)}
    assert not left, f"still running after the launcher exited: {left}"
    assert not _session(launched.proc.pid), f"processes left in the session: {_session(launched.proc.pid)}"


def _kinds(processes: dict[int, str]) -> set[str]:
    kinds = set()
    for cmd in processes.values():
        if "-m sim_bridge" in cmd:
            kinds.add("sim_bridge")
        elif "flightctl.cli serve" in cmd:
            kinds.add("daemon")
        elif "flightctl.log.process" in cmd:
            kinds.add("log writer")
    return kinds


# --------------------------------------------------------------------------- flightctl sim


@needs_scripts
@pytest.mark.parametrize("when,how", [
    ("serving", "ctrl-c"), ("serving", "sigint-alone"), ("serving", "sigterm-alone"),
    ("starting", "ctrl-c"), ("starting", "sigint-alone"),
])
def test_sim_serves_on_px4_ports_and_stops_cleanly(tmp_path, when, how):
    """``flightctl sim`` on PX4's SITL ports: HEARTBEATs of system 1 component 1 reach a client
    on UDP 14540; a stop signal while it serves, or while it is still starting the daemon
    ("starting": right after sim_bridge listens), ends everything with status 0."""
    busy = _busy(PX4_TCP, PX4_UDP)
    if busy:
        pytest.skip(f"PX4 SITL port(s) already in use on this machine: {', '.join(busy)}")
    api = Client(14540)  # where a MAVSDK script listens (udpin://0.0.0.0:14540)
    sim = Launched([FLIGHTCTL, "sim"], _env(tmp_path), tmp_path)
    try:
        if when == "serving":
            sim.wait_for("Ctrl-C stops.", 90.0)
            beat = api.wait("HEARTBEAT", 10.0, lambda m: (m.get_srcSystem(), m.get_srcComponent()) == (1, 1))
            assert beat.autopilot == 12  # MAV_AUTOPILOT_PX4
        else:
            sim.wait_for("sim_bridge: listening on 127.0.0.1:4560", 90.0)
        seen = _descendants(sim.proc.pid)
        if when == "serving":
            assert _kinds(seen) == {"sim_bridge", "daemon", "log writer"}, seen
        else:
            assert "sim_bridge" in _kinds(seen), seen
        _send(sim, how)
        _assert_clean_stop(sim, seen, expected_code=0)
    finally:
        sim.kill()
        api.close()
    if when == "serving":
        assert "flightctl sim: stopped" in sim.stdout
        assert "flightctl: log closed:" in sim.stdout  # the daemon finished its log, not killed
    assert not _busy(PX4_TCP, PX4_UDP), f"ports still bound: {_busy(PX4_TCP, PX4_UDP)}"


# --------------------------------------------------------------------------- flightctl demo


def _ports_of(processes: dict[int, str]) -> tuple[list[int], list[int]]:
    """The TCP and UDP ports the demo's sim_bridge and daemon were told to bind."""
    tcp, udp = [], []
    for cmd in processes.values():
        if "-m sim_bridge" in cmd:
            tcp += [int(p) for p in re.findall(r"--port (\d+)", cmd)]
        if "flightctl.cli serve" in cmd:
            udp += [int(p) for p in re.findall(r"--(?:api|gcs)-port (\d+)", cmd)]
    return tcp, udp


@needs_scripts
def test_demo_ctrl_c_during_the_flight_stops_everything(tmp_path):
    demo = Launched([FLIGHTCTL, "demo", "--plot", str(tmp_path / "out")], _env(tmp_path), tmp_path)
    try:
        demo.wait_for("flying the circle helix", 90.0)
        time.sleep(2.0)  # arming, taking off
        seen = _descendants(demo.proc.pid)
        assert _kinds(seen) == {"sim_bridge", "daemon", "log writer"}, seen
        tcp, udp = _ports_of(seen)
        assert len(tcp) == 1 and len(udp) == 2, seen
        os.killpg(demo.proc.pid, signal.SIGINT)
        _assert_clean_stop(demo, seen, expected_code=130)
    finally:
        demo.kill()
    assert "flightctl: interrupted" in demo.stderr
    assert "position error" not in demo.stdout and not list((tmp_path / "out").glob("*.png"))  # cut short
    assert not _busy(tcp, udp), f"ports still bound: {_busy(tcp, udp)}"


@needs_scripts
def test_demo_flies_the_helix_and_writes_its_figures(tmp_path):
    """A whole run (about 20 s here: lockstep capped at 2x real time)."""
    out = tmp_path / "out"
    demo = Launched([FLIGHTCTL, "demo", "--plot", str(out)], _env(tmp_path), tmp_path)
    try:
        code = demo.finish(timeout_s=120.0)
    finally:
        demo.kill()
    assert code == 0, demo.stderr
    assert "Traceback" not in demo.stderr
    match = re.search(r"position error: RMSE ([0-9.]+) mm, max ([0-9.]+) mm", demo.stdout)
    assert match, demo.stdout
    rmse_mm, max_mm = float(match[1]), float(match[2])
    assert math.isfinite(rmse_mm) and 0.0 < rmse_mm < 50.0 and rmse_mm <= max_mm < 200.0, demo.stdout
    figures = sorted(p.name for p in out.glob("*.png"))
    assert figures == [f"demo_lqr_circle_{k}.png" for k in ("motors", "path3d", "position", "velocity")], figures
    for name in figures:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((tmp_path / "logs").glob("*.mcap")) and "flight log:" in demo.stdout


# --------------------------------------------------------------------------- one BLAS thread


def _unnamed_threads(pid: int) -> int:
    """Threads still called what the process is called: the main thread and those started
    without a name, as OpenBLAS's pool workers are (libuv names its workers libuv-worker)."""
    tasks = os.listdir(f"/proc/{pid}/task")
    with open(f"/proc/{pid}/comm") as f:
        main = f.read()
    count = 0
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                count += f.read() == main
        except OSError:
            pass
    return count


CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1


@needs_scripts
@pytest.mark.skipif(CPUS < 2, reason="with one CPU OpenBLAS starts no pool threads: nothing to tell apart")
def test_serve_and_sim_bridge_started_by_hand_run_one_blas_thread(tmp_path):
    """Without OPENBLAS_NUM_THREADS (nor OMP_/MKL_) in the environment, ``flightctl serve`` and
    ``sim_bridge`` have as many threads as when started with OPENBLAS_NUM_THREADS=1. A plain
    ``import numpy`` under both environments shows that the count does tell a pool apart."""
    bare = {k: v for k, v in _env(tmp_path).items() if k not in BLAS_VARS}
    one = dict(bare, OPENBLAS_NUM_THREADS="1")

    def serve_cmd() -> list[str]:
        api, gcs = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
        return [FLIGHTCTL, "serve", "--no-log", "--sim", f"127.0.0.1:{free_port()}",  # nobody there: it retries
                "--api-port", str(api), "--api-remote", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                "--gcs-port", str(gcs), "--gcs-remote", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}"]

    numpy_cmd = [sys.executable, "-c", "import numpy, scipy.linalg, time; print('ready', flush=True); time.sleep(120)"]
    kinds = {
        "flightctl serve": (serve_cmd, "flightctl: serving"),
        "sim_bridge": (lambda: [SIM_BRIDGE, "--port", "0"], "sim_bridge: listening"),
        "import numpy": (lambda: numpy_cmd, "ready"),
    }
    started = {(name, env_name): Launched(cmd(), env, tmp_path)
               for name, (cmd, _) in kinds.items() for env_name, env in (("bare", bare), ("one", one))}
    counts = {}
    try:
        for (name, env_name), launched in started.items():
            launched.wait_for(kinds[name][1], 90.0)
        time.sleep(1.0)  # whatever starts threads at start-up has
        counts = {key: _unnamed_threads(launched.proc.pid) for key, launched in started.items()}
    finally:
        for launched in started.values():
            if launched.proc.poll() is None:
                launched.proc.send_signal(signal.SIGINT)
        for launched in started.values():
            try:
                launched.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
            launched.kill()
    assert counts[("import numpy", "bare")] > counts[("import numpy", "one")], counts  # the measurement sees a pool
    assert counts[("flightctl serve", "bare")] == counts[("flightctl serve", "one")], counts
    assert counts[("sim_bridge", "bare")] == counts[("sim_bridge", "one")], counts
