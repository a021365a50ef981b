"""sim_bridge: the simulator process over a real loopback socket (the sensor models and the
stream parser in-process: tests/unit/test_sim_bridge_sensors.py).

The process tests start ``python -m sim_bridge`` and play a minimal PX4-style autopilot with
pymavlink: a HEARTBEAT, then one HIL_ACTUATOR_CONTROLS per HIL_SENSOR received (free-run
ones included, as the lockstep protocol asks; see :mod:`sim_bridge.server`).
Frames: MAVLink NED / FRD on the wire, ENU / FLU inside (:mod:`flightctl.core.rotation`).
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"

import pytest  # noqa: E402

from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe  # noqa: E402
from flightctl.core.rotation import quat_to_euler  # noqa: E402

from tests.helpers.frames import GARBAGE, actuator_frame, crc_broken, mav_encoder, unknown_id_frame  # noqa: E402

AF = load_airframe(DEFAULT_AIRFRAME_PATH)
G = AF.gravity_m_s2
HOVER_U = AF.hover_rotor_speed_rad_s / AF.max_rotor_speed_rad_s
STEP_US = 2000  # a sensor step (one lockstep exchange): 500 Hz, every other 1 kHz physics step
STATE_DIVIDER = 20  # 1000 Hz / 50 Hz HIL_STATE_QUATERNION
READY_TIMEOUT_S = 10.0
RECV_TIMEOUT_S = 5.0
# HIL_SENSOR and ODOMETRY carry float32: a value of ~10 keeps ~1e-6 of it.
FLOAT32_TOL = 1e-5
# Open-loop hover from rest at the hover rotor speed: 4 k_f (u w_max)^2 = m g up to the
# float32 rounding of u (~6e-8 relative), ~1e-6 m/s^2, i.e. ~1 um in 1 s; 1 mm is the brief's
# bound and catches a wrong frame sign (a fall of 5 mm within 32 ms) or a lost step.
HOVER_TOL_M = 1e-3
NED_YAW_TOL_RAD = 1e-6  # float32 quaternion


# -- the process ----------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimProcess:
    """``python -m sim_bridge`` on a free port; its merged stdout/stderr is collected by a thread."""

    def __init__(self, *args: str) -> None:
        self.port = _free_port()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge", "--port", str(self.port), *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        )
        self.lines: list[str] = []
        self._ready = threading.Event()
        threading.Thread(target=self._drain, daemon=True).start()
        if not self._ready.wait(READY_TIMEOUT_S):
            self.kill()
            raise AssertionError(f"sim_bridge not ready within {READY_TIMEOUT_S} s:\n{self.output}")

    def _drain(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self.lines.append(line)
            if line.startswith("sim_bridge: listening on "):
                self._ready.set()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for_output(self, needle: str, timeout_s: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if needle in self.output:
                return True
            time.sleep(0.01)
        return False

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


@pytest.fixture
def start_sim():
    procs: list[SimProcess] = []

    def start(*args: str) -> SimProcess:
        procs.append(SimProcess(*args))
        return procs[-1]

    yield start
    for p in procs:
        p.kill()


class Autopilot:
    """A minimal lockstep autopilot: answers every HIL_SENSOR with one HIL_ACTUATOR_CONTROLS."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=RECV_TIMEOUT_S)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mav_encoder(1, 1)
        self.parser = mav_encoder(255, 0)
        self.sensors: list = []
        self.odometry: list = []
        self.states: list = []
        self.unanswered = 0
        self.actuators_sent = 0
        self.controls: tuple[float, ...] | None = None  # None: do not answer
        self.heartbeat()

    def close(self) -> None:
        self.sock.close()

    def heartbeat(self) -> None:
        self.sock.sendall(self.mav.heartbeat_encode(2, 12, 0, 0, 3).pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def answer(self, prefix: bytes = b"") -> None:
        if self.controls is None or not self.unanswered:
            return
        frames = b"".join(actuator_frame(self.mav, self.controls) for _ in range(self.unanswered))
        self.sock.sendall(prefix + frames)
        self.actuators_sent += self.unanswered
        self.unanswered = 0

    def pump(self, timeout_s: float = RECV_TIMEOUT_S) -> bool:
        """One recv: file the messages, answer if answering. False on timeout."""
        self.sock.settimeout(timeout_s)
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return False
        if not data:
            raise ConnectionError("sim_bridge closed the connection")
        for msg in self.parser.parse_buffer(data) or []:
            mid = msg.get_msgId()
            if mid == 107:
                self.sensors.append(msg)
                self.unanswered += 1
            elif mid == 331:
                self.odometry.append(msg)
            elif mid == 115:
                self.states.append(msg)
        self.answer()
        return True

    def pump_for(self, duration_s: float) -> None:
        deadline = time.perf_counter() + duration_s
        while (left := deadline - time.perf_counter()) > 0:
            self.pump(left)

    def run_steps(self, n: int, controls) -> None:
        """Answer from now on with ``controls`` until ``n`` more HIL_SENSOR have arrived."""
        self.controls = tuple(controls)
        self.answer()
        target = len(self.sensors) + n
        while len(self.sensors) < target:
            assert self.pump(), f"no sensor step within {RECV_TIMEOUT_S} s"


def _diffs(msgs) -> set[int]:
    return {b.time_usec - a.time_usec for a, b in zip(msgs, msgs[1:])}


def test_free_run_then_lockstep_one_step_per_actuator_message(start_sim):
    sim = start_sim()
    ap = Autopilot(sim.port)
    wall0 = time.perf_counter()
    ap.pump_for(0.5)  # not answering: the simulator free-runs on the wall clock
    wall_s = time.perf_counter() - wall0
    free = list(ap.sensors)
    assert free[0].time_usec % STEP_US == 0
    sim_s = (free[-1].time_usec - free[0].time_usec) / 1e6
    assert 0.5 * wall_s < sim_s < wall_s + 0.05, (sim_s, wall_s)  # roughly real time, never ahead

    lock_wall0 = time.perf_counter()
    ap.run_steps(500, (0.0,) * 4)
    lock_wall_s = time.perf_counter() - lock_wall0
    assert _diffs(ap.sensors) == {STEP_US}  # one sensor step per message, exactly 2000 us each, no gap
    assert [o.time_usec for o in ap.odometry] == [s.time_usec for s in ap.sensors]
    if not os.environ.get("NUMBA_DISABLE_JIT"):  # (interpreted, the frames take ~1 ms a step: docs/architecture.md)
        assert lock_wall_s < 1.0  # 1 s of sim time: lockstep runs faster than the wall clock

    ap.controls = None  # stop answering: the simulator sends the next step, then waits
    ap.pump_for(0.3)
    assert len(ap.sensors) == ap.actuators_sent + 1
    assert sim.wait_for_output("lockstep stalled", 1.5)  # the 1 s warning
    ap.pump_for(0.1)
    assert len(ap.sensors) == ap.actuators_sent + 1  # it warned and still waits
    assert sim.output.count("lockstep stalled") == 1


def test_sensor_rate_1000_sends_every_physics_step(start_sim):
    sim = start_sim("--sensor-rate", "1000")
    ap = Autopilot(sim.port)
    ap.run_steps(200, (0.0,) * 4)
    assert _diffs(ap.sensors) == {1000}  # PX4's simulators' convention: a sensor step per physics step
    assert ap.states and {s.time_usec % (STATE_DIVIDER * 1000) for s in ap.states} == {0}


def test_open_loop_hover_holds_one_metre(start_sim):
    sim = start_sim("--initial-position", "0", "0", "1")
    ap = Autopilot(sim.port)
    ap.run_steps(500, (HOVER_U,) * 4)
    zs = [o.z for o in ap.odometry]
    assert len(zs) >= 500
    assert max(abs(z + 1.0) for z in zs) < HOVER_TOL_M
    last = ap.sensors[-1]
    assert last.zacc == pytest.approx(-G, abs=FLOAT32_TOL)  # specific force up = FRD -z
    assert abs(last.xacc) < FLOAT32_TOL and abs(last.yacc) < FLOAT32_TOL
    assert last.pressure_alt == pytest.approx(489.0, abs=1e-3)  # 488 m home + 1 m
    assert ap.states and {s.time_usec % (STATE_DIVIDER * 1000) for s in ap.states} == {0}  # 50 Hz of the 1 kHz clock
    assert ap.states[-1].alt == pytest.approx(489_000, abs=1)  # mm
    assert ap.states[-1].zacc == -1000  # mG (9.81 / 9.80665 g, rounded)


#: The climbs below count on the rotors reaching full speed within a few milliseconds: a 5 ms motor
#: (the default is the published Crazyflie's 0.072 s, through which full speed takes ~0.2 s).
FAST_MOTORS = ("--set", "motor_time_constant_s=0.005")


def test_rests_on_the_floor_then_full_throttle_climbs(start_sim):
    sim = start_sim(*FAST_MOTORS)
    ap = Autopilot(sim.port)
    ap.run_steps(100, (0.0,) * 4)
    assert all(o.z == 0.0 and o.vz == 0.0 for o in ap.odometry)
    assert ap.sensors[-1].zacc == pytest.approx(-G, abs=FLOAT32_TOL)
    ap.run_steps(200, (1.0,) * 4)
    zs = [o.z for o in ap.odometry[-50:]]
    assert all(b < a for a, b in zip(zs, zs[1:]))  # climbing: NED z ever more negative
    # 4 k_f w_max^2 / m - g = 9.36 m/s^2 up, less the 5 ms motor spin-up: ~0.7 m after 0.4 s
    assert zs[-1] < -0.5


@pytest.mark.parametrize(("enu_yaw_deg", "ned_yaw_deg"), [(0.0, 90.0), (90.0, 0.0)])
def test_heading_enu_to_ned(start_sim, enu_yaw_deg, ned_yaw_deg):
    sim = start_sim("--initial-yaw-deg", str(enu_yaw_deg))
    ap = Autopilot(sim.port)
    ap.run_steps(5, (0.0,) * 4)
    _, _, yaw = quat_to_euler(tuple(ap.odometry[-1].q))
    assert yaw == pytest.approx(math.radians(ned_yaw_deg), abs=NED_YAW_TOL_RAD)
    assert ap.sensors[-1].xmag == pytest.approx(0.21 * math.cos(math.radians(ned_yaw_deg)), abs=FLOAT32_TOL)


def test_garbage_broken_frames_unknown_ids_and_nan_are_survived(start_sim):
    sim = start_sim()
    ap = Autopilot(sim.port)
    ap.heartbeat()  # a second heartbeat: logged only once
    ap.run_steps(10, (0.0,) * 4)
    ap.controls = None
    assert ap.pump()  # the pending step has arrived, unanswered
    junk = GARBAGE + crc_broken(actuator_frame(ap.mav, (1.0,) * 4)) + unknown_id_frame(ap.mav)
    junk += ap.mav.system_time_encode(0, 0).pack(ap.mav)  # a known message the simulator ignores
    ap.controls = (0.0,) * 4
    n = len(ap.sensors)
    ap.answer(prefix=junk)
    assert ap.pump() and len(ap.sensors) == n + 1  # the answer behind the junk was found
    ap.controls = (math.nan, math.inf, -math.inf, math.nan)
    ap.run_steps(3, ap.controls)
    ap.run_steps(10, (0.0,) * 4)
    assert _diffs(ap.sensors) == {STEP_US}
    assert ap.odometry[-1].z == 0.0  # non-finite controls are zero: still resting
    ap.close()
    assert sim.wait_for_output("autopilot disconnected")
    line = next(x for x in sim.lines if "autopilot disconnected" in x)
    assert " 0 bad frames" not in line and " 0 other messages" not in line
    assert "12 non-finite controls" in line
    assert sim.output.count("autopilot heartbeat") == 1
    assert sim.proc.poll() is None


def test_reconnect_keeps_the_plant_and_free_runs_again(start_sim):
    sim = start_sim(*FAST_MOTORS)
    ap = Autopilot(sim.port)
    ap.run_steps(150, (1.0,) * 4)
    z_up, t_up = ap.odometry[-1].z, ap.odometry[-1].time_usec
    assert z_up < -0.2
    ap.close()
    assert sim.wait_for_output("autopilot disconnected")
    time.sleep(0.8)  # rotors stopped: up ~0.4 m more at 2.7 m/s, down ~0.8 m: on the floor in ~0.7 s
    ap2 = Autopilot(sim.port)
    ap2.pump_for(0.3)
    first, last = ap2.odometry[0], ap2.odometry[-1]
    assert first.time_usec > t_up  # the clock runs on, the plant was not reset
    assert last.time_usec - first.time_usec > 100_000  # free-running again
    assert last.z == 0.0


def test_plant_exit_resets_the_vehicle_to_the_floor(start_sim):
    sim = start_sim("--initial-position", "1", "2", "99.5")
    ap = Autopilot(sim.port)
    ap.run_steps(300, (1.0,) * 4)  # through the 100 m fly-away radius within ~0.32 s
    assert sim.wait_for_output("plant stopped")
    assert "fly-away" in sim.output
    zs = [o.z for o in ap.odometry]
    k = next(i for i, z in enumerate(zs) if z == 0.0)
    assert zs[k - 1] < -99.0 and (ap.odometry[k].x, ap.odometry[k].y) == (2.0, 1.0)  # NED of ENU (1, 2)
    assert _diffs(ap.sensors) == {STEP_US}  # the clock kept going
    assert zs[-1] < 0.0  # still at full throttle: it lifted off again


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_promptly_and_frees_the_port(start_sim, sig):
    sim = start_sim()
    ap = Autopilot(sim.port)
    ap.run_steps(10, (0.0,) * 4)
    t0 = time.monotonic()
    sim.proc.send_signal(sig)
    assert sim.proc.wait(timeout=2.0) == 0
    assert time.monotonic() - t0 < 2.0
    ap.sock.settimeout(1.0)
    try:
        while ap.sock.recv(65536):  # a pending step, then end of stream
            pass
    except ConnectionResetError:
        pass
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", sim.port))  # as the next sim_bridge would


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "no_such_key=1"], "no_such_key"),
        (["--physics-rate", "0"], "--physics-rate"),
        (["--state-rate-hz", "30"], "--state-rate-hz"),
        (["--sensor-rate", "300"], "--sensor-rate"),
        (["--sensor-rate", "2000"], "--sensor-rate"),
        (["--sensor-rate", "200", "--state-rate-hz", "250"], "must divide --sensor-rate"),
        (["--airframe", "/nonexistent/airframe.yaml"], "/nonexistent/airframe.yaml"),
        (["--home", "47", "8", "50000"], "--home ALT"),  # above the ISA troposphere the barometer model ends
    ],
)
def test_bad_options_exit_2_with_one_line(args, needle):
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "--port", "0", *args],
                       capture_output=True, text=True, timeout=10)
    assert r.returncode == 2
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr and r.stdout == ""


class _ScriptedAutopilot(Autopilot):
    """Answers each HIL_SENSOR with controls that are a function of its sim time alone
    (zero until 0.4 s: the controls a free run holds, so two runs get the same inputs)."""

    def answer(self, prefix: bytes = b"") -> None:
        if self.controls is None or not self.unanswered:
            return
        frames = b""
        for sensor in self.sensors[len(self.sensors) - self.unanswered:]:
            t = sensor.time_usec * 1e-6  # stopped (as in a free run) until 0.4 s, then a climb
            u = [0.0] * 4 if t < 0.4 else [1.08 * HOVER_U + 0.01 * math.sin(3.0 * t + k) for k in range(4)]
            frames += actuator_frame(self.mav, u)
        self.sock.sendall(prefix + frames)
        self.actuators_sent += self.unanswered
        self.unanswered = 0


def test_lockstep_is_deterministic_with_noise_wind_and_gusts(start_sim):
    """The same answers at the same sim times give the same flight, byte for byte, however
    long the simulator free-ran on the wall clock before the first answer (the vehicle rests
    on the floor meanwhile; the gust follows sim time, and the noise draws the step's sim
    time: drawn in sequence, they followed the count of steps sent since the connection,
    whose timing moved them): two runs, every HIL_SENSOR, ODOMETRY and HIL_STATE_QUATERNION
    of the lockstep part equal."""
    args = ("--wind", "1.0", "0.5", "0.0", "--gust", "0.0", "2.0", "0.0", "0.5", "0.6",
            "--gyro-noise", "0.02", "--accel-noise", "0.1", "--seed", "7")
    runs = []
    for pause_s in (0.0, 0.15):  # the second free-runs ~75 steps longer before its first answer
        sim = start_sim(*args)
        ap = _ScriptedAutopilot(sim.port)
        ap.pump_for(pause_s) if pause_s else None
        ap.controls = ()  # answer from now on (the scripted controls)
        ap.run_steps(1500, ())
        runs.append(ap)
        ap.close()
    start_us = 300_000  # both in lockstep by then (the second engaged at ~0.15 s)
    end_us = min(ap.sensors[-1].time_usec for ap in runs)

    def flight(ap):  # each message's payload bytes (the sequence numbers differ: the second sent more)
        return [(m.get_type(), m.time_usec, bytes(m.get_payload())) for m in ap.sensors + ap.odometry + ap.states
                if start_us <= m.time_usec <= end_us]

    a, b = flight(runs[0]), flight(runs[1])
    assert len(a) > 1000 and a == b
    heights = [o.z for o in runs[0].odometry if o.time_usec >= start_us]
    assert min(heights) < -0.1  # it left the floor (NED z up is negative), into the gust
