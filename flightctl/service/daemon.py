"""``flightctl serve``: the asyncio daemon. Thin plumbing around the commander and pipeline.

* Simulator link: TCP client of the simulator (PX4's convention, port 4560). Each physics
  step brings HIL_SENSOR and ODOMETRY (stamped with the sim time); the daemon answers each
  step with one HIL_ACTUATOR_CONTROLS. In lockstep the loops are driven by that sim time:
  the attitude loop ticks every ``physics / attitude`` steps, the position loop on its own
  divider inside the controller.
* Ground-station links: UDP, PX4 SITL defaults (offboard API local 14580 -> 14540, ground
  station local 18570 -> 14550); each sends and receives on one socket and answers
  whoever spoke last. System 1, component 1.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightctl.params import Setup  # noqa: E402
from flightctl.controllers.pipeline import build_pipeline  # noqa: E402
from flightctl.log.process import FlightLog  # noqa: E402
from flightctl.log.records import flat_tick_of  # noqa: E402
from flightctl.log.writer import log_file_name  # noqa: E402
from flightctl.service import edge, ftp  # noqa: E402
from flightctl.service.commander import (  # noqa: E402
    ACCEPTED,
    DENIED,
    SEVERITY_WARNING,
    UNSUPPORTED,
    Commander,
    ServiceParams,
)
from flightctl.service.parameters import ParameterService  # noqa: E402
from flightctl.service.timing import LoopStats, PreciseTicker  # noqa: E402
from flightctl.core.types import AttitudeTarget, VehicleState  # noqa: E402
from flightctl.mavlink import eventloop, wire  # noqa: E402
from flightctl.core.frames import world_vector  # noqa: E402
from flightctl.core.rotation import IDENTITY_Q, quat_to_euler  # noqa: E402
from flightctl.mavlink.framing import FrameReader  # noqa: E402

SYSTEM_ID, COMPONENT_ID = 1, 1
#: The largest simulator read the compiled step path takes (a step is ~400 bytes).
SIM_STEP_BYTES_MAX = 4096
MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, MAV_TYPE_GCS = 2, 12, 6
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED = 1, 128
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512
# SYS_STATUS sensor bits: 3D gyro, accel, mag, absolute pressure, vision position, motor outputs,
# AHRS, pre-arm check. The position source bit keeps MAVSDK's "local position ok" steady.
SENSORS_PRESENT = 0x1 | 0x2 | 0x4 | 0x8 | 0x80 | 0x8000 | 0x200000
PREARM_CHECK = 0x10000000
#: AUTOPILOT_VERSION.capabilities: what is served, no more (no missions, no global setpoints,
#: no MAVLink FTP: ftp.py only refuses). INT32 parameters travel bytewise, as PX4's do.
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

#: Default telemetry streams: message id -> interval (s). SET_MESSAGE_INTERVAL changes them.
DEFAULT_STREAMS = {
    0: 1.0,  # HEARTBEAT
    1: 1.0,  # SYS_STATUS
    30: 0.02,  # ATTITUDE
    31: 0.02,  # ATTITUDE_QUATERNION
    32: 0.02,  # LOCAL_POSITION_NED
    33: 0.1,  # GLOBAL_POSITION_INT
    36: 0.1,  # SERVO_OUTPUT_RAW
    242: 2.0,  # HOME_POSITION
    245: 1.0,  # EXTENDED_SYS_STATE
    251: 1.0,  # NAMED_VALUE_FLOAT: loop timing (att_late99 us, att_miss, att_cpu99 us)
}
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0  # PX4's default SITL home
EARTH_RADIUS_M = 6378137.0
STATUSTEXT_MAX_BYTES = 199  # longer texts go out in 50-byte chunks (MAVLink 2 id/chunk_seq): 4 at most
DATAGRAM_BYTES = 1200  # frames packed per UDP datagram in a burst: below any path MTU (MAVProxy batches FTP to 1200)


@dataclass
class ServeOptions:
    controller: str = "pd"
    sim_host: str = "127.0.0.1"
    sim_port: int = 4560
    sim_timeout_s: float = 1.0  # wall seconds of silence after which a connected simulator counts as lost
    api_local_port: int = 14580
    api_remote: tuple[str, int] = ("127.0.0.1", 14540)
    gcs_local_port: int = 18570
    gcs_remote: tuple[str, int] = ("127.0.0.1", 14550)
    lockstep: bool = True
    rt_priority: int = 0  # real time: SCHED_FIFO priority of the daemon's threads (0: the normal scheduler)
    service: ServiceParams = field(default_factory=ServiceParams)
    log_dir: str | None = "logs"  # one MCAP flight log per run in here; None: no log
    log_write_delay_s: float = 0.0  # emulate a slow disk (tests, benchmarks)
    log_queue_limit: int = 100_000  # items the writer may fall behind by before it drops


class Link(asyncio.DatagramProtocol):
    """One UDP MAVLink link: own socket, own parser, answers the peer that spoke last."""

    def __init__(self, name: str, daemon: Daemon, remote: tuple[str, int]) -> None:
        self.name = name
        self.daemon = daemon
        self.remote = remote
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        self.transport: asyncio.DatagramTransport | None = None
        self.bad_frames = 0
        #: this link's telemetry: message id -> [interval s, last sent s]. SET_MESSAGE_INTERVAL
        #: changes the link it came on only (MAVLink's rule, as PX4 keeps a stream list per link)
        self.streams = {mid: [interval, 0.0] for mid, interval in DEFAULT_STREAMS.items()}

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.remote = (addr[0], addr[1])
        log = self.daemon.log
        if log is not None:
            log.datagram(self.daemon.log_time_ns(), "in", self.name, f"{addr[0]}:{addr[1]}", data)
        try:
            messages = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - malformed input must never stop the loop
            self.bad_frames += 1
            return
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            try:
                self.daemon.on_gcs_message(self, msg)
            except Exception as exc:  # noqa: BLE001
                self.bad_frames += 1
                self.daemon.statustext(SEVERITY_WARNING, f"rejected {msg.get_type()}: {exc}", link=self)

    def send(self, msg) -> None:
        if self.transport is not None:
            self._send_bytes(self._frame(msg))

    def _frame(self, msg) -> bytes:
        """``msg`` packed with this link's next sequence number (pymavlink's ``pack`` does not
        advance it; a ground station counts lost frames by it)."""
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return data

    def send_many(self, msgs, frames: wire.FrameBatch | None = None, mask: int = 0) -> None:
        """Send a burst of messages packed several frames to a datagram (as PX4's UDP link does):
        first the messages of ``frames`` that ``mask`` selects, then ``msgs`` (pymavlink's).

        A ground station reads one datagram per turn of its loop (MAVProxy's turn is ~13 ms),
        so a parameter list sent a frame per datagram takes about a second to be read.
        """
        if self.transport is None:
            return
        batch = b""
        if mask:
            mav = self.mav
            batch = frames.pack(mask, mav.seq, mav.srcSystem, mav.srcComponent)  # type: ignore[union-attr]
            mav.seq = (mav.seq + mask.bit_count()) & 0xFF
        for msg in msgs:
            data = self._frame(msg)
            if batch and len(batch) + len(data) > DATAGRAM_BYTES:
                self._send_bytes(batch)
                batch = b""
            batch += data
        if batch:
            self._send_bytes(batch)

    def _send_bytes(self, data: bytes) -> None:
        self.transport.sendto(data, self.remote)
        log = self.daemon.log
        if log is not None:
            log.datagram(self.daemon.log_time_ns(), "out", self.name, f"{self.remote[0]}:{self.remote[1]}", data)


class SimLink(asyncio.Protocol):
    """The TCP link to the simulator. A protocol, not a stream: its bytes are handled in the
    event loop's read callback, with no reader task to wake (two fewer loop turns per
    lockstep exchange)."""

    def __init__(self, daemon: Daemon, reconnected: bool) -> None:
        self.daemon = daemon
        self.reconnected = reconnected
        self.frames = FrameReader(skip_ids=edge.SIM_IGNORED_IDS)
        self.closed: asyncio.Future = asyncio.get_running_loop().create_future()
        self.transport: asyncio.Transport | None = None
        self.last_data_s = time.monotonic()  # wall clock: a hung simulator stops sim time too

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport
        self.last_data_s = time.monotonic()
        self.daemon.on_sim_connected(transport, self.reconnected)

    def data_received(self, data: bytes) -> None:
        try:
            self.daemon.on_sim_data(self.frames, data)
        except (ConnectionError, OSError):
            self.close()
        finally:
            # stamped once handled: in lockstep our answer is out by now, so time the daemon
            # spent blocked in here (a stalled log writer's backpressure) is not the simulator's
            self.last_data_s = time.monotonic()

    def connection_lost(self, exc) -> None:  # type: ignore[override]
        if not self.closed.done():
            self.closed.set_result(None)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class Daemon:
    def __init__(self, setup: Setup, options: ServeOptions) -> None:
        self.setup = setup
        self.options = options
        self.airframe = setup.airframe
        self.pipeline = build_pipeline(options.controller, setup.airframe, setup.params)
        self.attitude_fallback = build_pipeline("pd", setup.airframe, setup.params)  # for attitude setpoints
        self.commander = Commander(options.service, 4.0 * setup.airframe.max_rotor_thrust_n)
        rates = setup.params.rates
        self.sim_mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self.sim_mav.robust_parsing = True
        self.links: list[Link] = []
        # The 50 Hz and 10 Hz streams are packed together by one compiled call per link
        # (flightctl.mavlink.wire.FrameBatch: Codec.pack's bytes; pymavlink's encoders took ~50 us a
        # burst); their fields come from telemetry_fields.
        self.telemetry_frames = wire.FrameBatch(wire.TELEMETRY)
        self._ned_of: tuple = (None, None)  # (state, its NED/FRD attitude and position): once per state
        self._telemetry_due_s = -math.inf  # telemetry(): no stream can be due before this (vehicle s)
        self._design_in_flight: asyncio.Future | None = None  # _design_off_tick's, in real time
        self.state: VehicleState | None = None
        self.now_s = 0.0
        self.boot_us = 0  # the vehicle clock (us): monotonic across simulator reconnects
        self.sim_time_usec = 0  # the simulator's own clock, echoed in HIL_ACTUATOR_CONTROLS
        self._clock: tuple[float, int | None] = (0.0, 0)  # now_s = offset + (sim us - base) * 1e-6
        self._attitude_hz = rates.attitude_hz
        self._last_tick_index: int | None = None
        self._statustext_id = 0  # the last chunked STATUSTEXT's id
        self._gcs_beats: dict[int, tuple[float, float]] = {}  # lockstep: each GCS's last beat (vehicle s, wall s)
        self._warned_gcs_pacing = False
        self._prev_sensor_usec: int | None = None  # lockstep: the last sensor step's time_usec
        self._sensor_dt_us: int | None = None  # and the simulator's sensor period, as measured
        self.controls = [0.0] * 16
        self.rotor_cmd = (0.0, 0.0, 0.0, 0.0)
        self._sim_buf = np.zeros(SIM_STEP_BYTES_MAX, dtype=np.uint8)  # a step's bytes, for edge.sim_step_state
        self._sim_view = memoryview(self._sim_buf)
        self._sim_state = np.zeros(14)  # the state edge.odometry_state writes (out[1:14])
        self._sim_time_usec = np.zeros(1, dtype=np.uint64)  # and edge.sim_step_state's step time
        self._actuator_values = edge.actuator_values()  # edge.actuator_frame's scratch, and its frame:
        self._actuator_out = np.zeros(edge.ACTUATOR_FRAME_BYTES, dtype=np.uint8)
        self._sim_writer: asyncio.Transport | None = None
        self.stopping = asyncio.Event()
        self.sim_steps = 0
        self.bad_sim_frames = 0
        self.attitude_stats = LoopStats("attitude", 1.0 / rates.attitude_hz)
        #: the position loop's runs, where it is slower than the tick (pd at 100 Hz; mpc's replans),
        #: at its own divider's period; started again with each pipeline (_record_position_run)
        self.position_stats = LoopStats("position", 1.0 / rates.position_hz, window=1000)
        self._position_divider = None  # the outer_divider position_stats counts
        self._position_runs = 0  # its ``fired`` at the last recorded run
        self._ticker: PreciseTicker | None = None
        self.parameters = ParameterService(self)  # PARAM_* messages (flightctl.service.parameters)
        self.log: FlightLog | None = None  # opened by run()
        self._target = None  # what the last control tick flew, for the log
        self._logged_mode: tuple = (None, "", 0)  # (mode, its name, its custom mode) as last logged
        self._wrench = None
        self._saturated = False

    # -- time and state ------------------------------------------------------------------------

    def time_boot_ms(self) -> int:
        # from the integer vehicle clock: int(now_s * 1000) read 1 ms low for ~29 % of
        # milliseconds (a float clock), which moved a client's samples across the helix's
        # velocity step at T (the bimodal MAVLink-vs-in-process agreement)
        return self.boot_us // 1000

    def log_time_ns(self) -> int:
        """The flight log's clock: sim time in lockstep, wall time in real time."""
        return self.boot_us * 1000 if self.options.lockstep else time.time_ns()

    def on_odometry(self, msg) -> None:
        """An ODOMETRY decoded by the simulator link's parser: :meth:`on_sim_step`."""
        q, out = msg.q, self._sim_state
        if not edge.odometry_state(msg.x, msg.y, msg.z, q[0], q[1], q[2], q[3], msg.vx, msg.vy, msg.vz,
                                   msg.rollspeed, msg.pitchspeed, msg.yawspeed, out):
            raise ValueError("cannot normalise a zero or non-finite quaternion")
        self.on_sim_step(msg.time_usec, edge.vehicle_state(out))

    def on_sim_step(self, time_usec: int, state: VehicleState) -> None:
        """One sensor step of the simulator: state in, control tick if due, actuators out."""
        offset_s, base_us = self._clock
        if base_us is None:  # the first step after a reconnect: the vehicle clock carries on
            base_us = time_usec
            self._clock = (offset_s, base_us)
        self.sim_time_usec = time_usec
        self.now_s = offset_s + (time_usec - base_us) * 1e-6
        self.boot_us = round(self.now_s * 1e6)
        self.state = state
        self.commander.on_state(self.now_s, state)
        if not self.options.lockstep:
            return  # real time: the precise ticker runs the loops and answers the simulator
        prev_us, self._prev_sensor_usec = self._prev_sensor_usec, time_usec
        if prev_us is not None and time_usec - prev_us != self._sensor_dt_us:
            self._sensor_period_changed(time_usec - prev_us)
        # The attitude loop ticks on its grid of the vehicle clock, whatever rate the simulator
        # sends sensors at (every other step of a 1 kHz stream, every step of a 500 Hz one).
        # (+250 us: a quarter of a 1 kHz step of tolerance, so a clock a microsecond short of
        # a grid point still ticks there)
        tick_index = math.floor((self.boot_us + 250) * self._attitude_hz * 1e-6)
        ticked = tick_index != self._last_tick_index
        if ticked:
            self._last_tick_index = tick_index
            designer = self.pipeline.designer  # design work the tick defers (tvlqr's held gains); None: any other
            if designer is not None:
                designer.defer_held_designs = True  # (so a pipeline just swapped in never designs on its first tick)
            t0 = time.perf_counter()
            self.control_tick(state)
            compute_s = time.perf_counter() - t0
        self.send_actuators()  # first: the simulator steps on while the bookkeeping below runs
        if ticked:
            self.attitude_stats.record(self.now_s, self.now_s, compute_s)
            divider = self.pipeline.outer_divider
            if divider is not None and divider.fired != self._position_runs:
                self._record_position_run(divider, self.now_s, self.now_s, compute_s)
            if self.log is not None:
                self.log_tick(state, compute_s, 0.0)
            if designer is not None:
                self._design_off_tick(designer)
        self.telemetry()

    def _sensor_period_changed(self, dt_us: int) -> None:
        if dt_us <= 0:
            return  # a restarted simulator clock, not a rate
        self._sensor_dt_us = dt_us
        self.check_loop_rate()

    def loop_rate_problem(self, attitude_hz: float) -> str | None:
        """Lockstep: why ``attitude_hz`` cannot tick regularly on the simulator's sensor steps
        (it must be the sensor rate or divide it), or None. Unknown until sensors arrive."""
        dt_us = self._sensor_dt_us
        if not self.options.lockstep or dt_us is None:
            return None
        steps = 1e6 / attitude_hz / dt_us
        if round(steps) >= 1 and abs(steps - round(steps)) < 1e-6:
            return None
        return f"attitude rate {attitude_hz:g} Hz does not divide the {1e6 / dt_us:g} Hz sensor rate"

    def check_loop_rate(self) -> None:
        """Keep the commander's pre-arm verdict on the loop rate current, and say when it changes."""
        problem = self.loop_rate_problem(self._attitude_hz)
        if problem != self.commander.loop_rate_problem:
            self.commander.loop_rate_problem = problem
            if problem:
                print(f"flightctl: {problem}: arming refused (set RATE_ATT_HZ, or sim_bridge --sensor-rate)",
                      file=sys.stderr, flush=True)
                self.statustext(SEVERITY_WARNING, problem)

    def on_realtime_tick(self, deadline_s: float) -> None:
        """Real-time mode: one attitude tick on the wall clock (from :class:`PreciseTicker`)."""
        started = time.perf_counter()
        if self.state is None or self._sim_writer is None:
            return
        designer = self.pipeline.designer  # design work the tick defers (tvlqr's held gains); None: any other
        if designer is not None:
            designer.defer_held_designs = True  # (so a pipeline just swapped in never designs on its first tick)
        self.control_tick(self.state)
        self.send_actuators()
        compute_s = time.perf_counter() - started
        self.attitude_stats.record(deadline_s, started, compute_s)
        divider = self.pipeline.outer_divider
        if divider is not None and divider.fired != self._position_runs:
            self._record_position_run(divider, deadline_s, started, compute_s)
        if self.log is not None:
            self.log_tick(self.state, compute_s, max(started - deadline_s, 0.0))
        self.telemetry()  # after the actuators are out: telemetry never delays a motor command
        if designer is not None:
            self._design_off_tick(designer)

    def _record_position_run(self, divider, deadline_s: float, started_s: float, compute_s: float) -> None:
        """The tick just flown ran the position loop too: its statistics (lateness and compute
        are the tick's, which carried it; a gap of more than 1.5 of its periods since its last
        run counts the runs it missed)."""
        if divider is not self._position_divider:  # a new pipeline (controller, rates): its own period
            self._position_divider = divider
            self.position_stats = LoopStats("position", divider.period_s, window=1000)
        self._position_runs = divider.fired
        stats = self.position_stats
        last = stats.last_started_s
        if last is not None and started_s - last > 1.5 * stats.period_s:
            stats.miss(round((started_s - last) / stats.period_s) - 1)
        stats.record(deadline_s, started_s, compute_s)

    def _design_off_tick(self, designer) -> None:
        """The design work the last tick queued (tvlqr's held gains, ``designer.pending_designs()``),
        done off the tick. Lockstep: here, synchronously, right after the tick's actuator message
        (vehicle time stands still meanwhile, so flights stay deterministic; the next tick flies
        the new gain). Real time: one design at a time in the loop's default executor, stored by
        a done-callback in the loop's thread, between ticks (as ParameterService._build_off_tick
        builds a pipeline); the queued cell flies its stand-in until then."""
        pending = designer.pending_designs()
        if not pending:
            return
        if self.options.lockstep:
            for cell in pending:
                designer.store_held(cell, designer.design_held(cell))
            return
        if self._design_in_flight is not None:  # at most one at a time, across pipeline swaps
            return
        cell = pending[0]
        future = asyncio.get_running_loop().run_in_executor(None, designer.design_held, cell)
        self._design_in_flight = future

        def done(fut: asyncio.Future) -> None:  # in the loop thread, between ticks
            self._design_in_flight = None
            if fut.cancelled():
                return
            exc = fut.exception()
            if exc is not None:  # a bug, not "no solution" (design_held returns None for that): hover LQR there
                print(f"flightctl: tvlqr gain design for cell {cell} failed: {exc!r}", file=sys.stderr, flush=True)
            designer.store_held(cell, None if exc is not None else fut.result())

        future.add_done_callback(done)

    def control_tick(self, state: VehicleState) -> None:
        target = self.commander.target(self.now_s)
        if self.commander.setpoint_changed:  # arrived for now, or a sample stamped ahead came due
            self.commander.setpoint_changed = False
            self.pipeline.new_setpoint()  # a decimated position loop (pd's) runs at this tick
        if target is None:
            self.position_stats.pause()  # the position loop is off: no misses until it runs again
            self.pipeline.reset()
            self.pipeline.lag.reset((0.0, 0.0, 0.0, 0.0))  # the rotors are stopped
            self.attitude_fallback.reset()
            self.rotor_cmd = (0.0, 0.0, 0.0, 0.0)
            self._wrench, self._saturated = None, False
        elif isinstance(target, AttitudeTarget):
            self.position_stats.pause()  # (likewise)
            wrench = self.attitude_fallback.controller.attitude.update(self.now_s, state, target)  # type: ignore[attr-defined]
            speeds, self._saturated = self.pipeline.mixer.rotor_speeds_rad_s(wrench)
            self.rotor_cmd = self.pipeline.lag.update(speeds)
            self._wrench = wrench
        else:
            command = self.pipeline.step(self.now_s, state, target)
            self.rotor_cmd, self._saturated = command.rotor_speed_rad_s, command.saturated
            self._wrench = self.pipeline.last_wrench
        self._target = target
        # min(max(w / w_max, 0), 1) per rotor, as comparisons (NaN passes through, as it does
        # through the builtins; the simulator counts it): eight builtin calls cost ~3 us
        w_max, c = self.airframe.max_rotor_speed_rad_s, self.controls
        w1, w2, w3, w4 = self.rotor_cmd
        u1, u2, u3, u4 = w1 / w_max, w2 / w_max, w3 / w_max, w4 / w_max
        c[0] = 0.0 if 0.0 > u1 else 1.0 if 1.0 < u1 else u1
        c[1] = 0.0 if 0.0 > u2 else 1.0 if 1.0 < u2 else u2
        c[2] = 0.0 if 0.0 > u3 else 1.0 if 1.0 < u3 else u3
        c[3] = 0.0 if 0.0 > u4 else 1.0 if 1.0 < u4 else u4
        commander = self.commander
        if commander.changed:
            commander.changed = False
            self.send_heartbeat()
        if commander.events:
            self.flush_events()

    def send_actuators(self) -> None:
        writer = self._sim_writer
        if writer is None:
            return
        mav = self.sim_mav  # its seq counts this link's frames
        c, out = self.controls, self._actuator_out
        n = edge.actuator_frame(c[0], c[1], c[2], c[3], self.commander.armed, self.options.lockstep,
                                self.sim_time_usec, mav.seq, SYSTEM_ID, COMPONENT_ID, self._actuator_values,
                                edge.ACTUATOR_LAYOUT, out)
        data = out[:n].tobytes()
        mav.seq = (mav.seq + 1) & 0xFF
        writer.write(data)
        if self.log is not None:
            self.log.datagram(self.log_time_ns(), "out", "sim", "", data)

    def log_tick(self, state: VehicleState, compute_s: float, lateness_s: float) -> None:
        """The tick just flown, into the log: a :class:`~flightctl.log.records.Tick`'s fields,
        flattened as they are gathered (no Tick is built on this path)."""
        c = self.commander
        mode = c.mode
        if mode is not self._logged_mode[0]:  # (an Enum member's name and custom mode are properties)
            self._logged_mode = (mode, mode.name, mode.custom_mode)
        _, name, custom_mode = self._logged_mode
        self.log.tick_flat(flat_tick_of(  # type: ignore[union-attr]
            self.log_time_ns(), state, self._target, self._wrench, self.rotor_cmd, tuple(self.controls[:4]),
            self._saturated, c.armed, name, custom_mode, c.landed, compute_s, lateness_s, self.attitude_stats.misses,
        ))

    # -- simulator link ------------------------------------------------------------------------

    async def sim_link(self) -> None:
        """Connect to the simulator, reconnecting whenever the link drops (a restarted
        simulator starts its clock again; the vehicle clock carries on from where it was)."""
        loop = asyncio.get_running_loop()
        warned = False
        connections = 0
        while not self.stopping.is_set():
            try:
                _, link = await loop.create_connection(
                    lambda: SimLink(self, reconnected=connections > 0), self.options.sim_host, self.options.sim_port)
            except OSError:
                if not warned:
                    print(f"flightctl: waiting for the simulator on {self.options.sim_host}:{self.options.sim_port}",
                          file=sys.stderr, flush=True)
                    warned = True
                await asyncio.sleep(0.2)
                continue
            connections += 1
            try:
                await self._watch_sim(link)
            finally:
                self._sim_writer = None
                self.state = None  # no stale state in telemetry; home is set again on reconnect
                self.commander.on_sim_link_lost()  # motors off, disarmed, announced
                self.controls = [0.0] * 16
                self.rotor_cmd = (0.0, 0.0, 0.0, 0.0)
                if self.commander.changed:
                    self.commander.changed = False
                    self.send_heartbeat()
                self.flush_events()
                link.close()
            print("flightctl: simulator link lost; reconnecting", file=sys.stderr, flush=True)
            warned = False

    async def _watch_sim(self, link: SimLink) -> None:
        """Until the link closes; a simulator that keeps its socket open but has sent nothing
        for ``sim_timeout_s`` of wall time (hung, stopped) is dropped, which runs the
        simulator-loss failsafe. In lockstep the simulator only waits for our answer to its
        last message, and silence is counted from when that answer went out. A loop that was
        itself busy for a while (uvloop runs due timers before the reads of the same turn)
        gets one more short wait, so data already waiting is handled before the verdict."""
        timeout_s = self.options.sim_timeout_s
        while not link.closed.done():
            await asyncio.wait([link.closed], timeout=min(0.1, timeout_s / 4))
            if time.monotonic() - link.last_data_s > timeout_s and not link.closed.done():
                await asyncio.sleep(0.01)  # let any waiting reads run first
            silent_s = time.monotonic() - link.last_data_s
            if not link.closed.done() and silent_s > timeout_s:
                print(f"flightctl: simulator silent for {silent_s:.1f} s (limit {timeout_s:g} s): dropping its link",
                      file=sys.stderr, flush=True)
                if link.transport is not None:
                    link.transport.abort()
                await link.closed

    def on_sim_connected(self, transport: asyncio.Transport, reconnected: bool) -> None:
        """The simulator link is up (called from :meth:`SimLink.connection_made`, before any data)."""
        sock = transport.get_extra_info("socket")
        if sock is not None:
            import socket

            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sim_writer = transport
        self._prev_sensor_usec = None  # the sensor period is measured again on each link
        if reconnected:
            self._clock = (self.now_s + 1.0 / self.setup.params.rates.physics_hz, None)
        self.commander.on_sim_link_up(reconnected=reconnected)
        hb = self.sim_mav.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, 0, 0, MAV_STATE_STANDBY)
        data = hb.pack(self.sim_mav)
        self.sim_mav.seq = (self.sim_mav.seq + 1) & 0xFF
        transport.write(data)
        if self.log is not None:
            self.log.datagram(self.log_time_ns(), "out", "sim", "", data)
        print(f"flightctl: simulator connected on {self.options.sim_host}:{self.options.sim_port}", flush=True)

    def on_sim_data(self, frames: FrameReader, data: bytes) -> None:
        """Bytes from the simulator: each ODOMETRY is a sensor step (:meth:`on_sim_step`).

        A lockstep step's bytes (its ODOMETRY among the frames skipped here, nothing held
        over) go through one compiled call, :func:`edge.sim_step_state`; anything else
        through the parser, which gives the same state (tests/test_edge.py). A step whose
        quaternion cannot be normalised raises ValueError on either path before any of it is
        taken (the vehicle clock does not move)."""
        if self.log is not None:
            self.log.datagram(self.log_time_ns(), "in", "sim", "", data)
        n = len(data)
        if n <= SIM_STEP_BYTES_MAX and frames.idle:
            self._sim_view[:n] = data
            out = self._sim_state
            t = self._sim_time_usec
            found = edge.sim_step_state(self._sim_buf, n, edge.SIM_SKIP_TABLE, edge.ODOMETRY_OFFSETS, out, t)
            if found < 0:
                raise ValueError("cannot normalise a zero or non-finite quaternion")
            if found:
                self.on_sim_step(int(t[0]), edge.vehicle_state(out))
                return
        for msg in frames.feed(data):
            if msg.get_msgId() == 331:
                self.on_odometry(msg)
        self.bad_sim_frames = frames.bad

    # -- ground-station messages ----------------------------------------------------------------

    def _for_us(self, msg) -> bool:
        return getattr(msg, "target_system", 0) in (0, SYSTEM_ID) and getattr(msg, "target_component", 0) in (
            0,
            COMPONENT_ID,
        )

    def on_gcs_message(self, link: Link, msg) -> None:
        if self.parameters.handle(link, msg):  # between ticks: changes apply before the next one
            return
        mid = msg.get_msgId()
        if mid == 76 or mid == 75:  # COMMAND_LONG, COMMAND_INT
            if not self._for_us(msg):
                return
            if mid == 76:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            self.on_command(link, msg, msg.command, params)
        elif mid == 84:  # SET_POSITION_TARGET_LOCAL_NED
            if self._for_us(msg):
                self.on_position_target(link, msg)
        elif mid == 82:  # SET_ATTITUDE_TARGET
            if self._for_us(msg):
                self.on_attitude_target(link, msg)
        elif mid == 0:  # HEARTBEAT: a ground station's (not our own echo) keeps the datalink failsafe quiet
            if msg.type == MAV_TYPE_GCS and msg.get_srcSystem() != SYSTEM_ID:
                self.commander.on_gcs_heartbeat(self.now_s)
                if self.options.lockstep:
                    self._check_gcs_pacing(msg.get_srcSystem())
        elif mid == 4:  # PING
            if msg.target_system == 0:
                link.send(link.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
        elif mid == 110:  # FILE_TRANSFER_PROTOCOL: no files here, so ground stations fall back at once
            answer = ftp.reply(bytes(msg.payload)) if self._for_us(msg) else None
            if answer is not None:
                link.send(link.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(), answer))

    def _check_gcs_pacing(self, sysid: int) -> None:
        """Lockstep: say once if a ground station beats on the wall clock while the vehicle
        clock runs much faster (QGroundControl, MAVProxy against a lockstep stack): every
        timeout here is in vehicle time, so its link and its setpoints look lost."""
        wall = time.monotonic()
        previous = self._gcs_beats.get(sysid)
        self._gcs_beats[sysid] = (self.now_s, wall)
        if previous is None or self._warned_gcs_pacing:
            return
        sim_gap, wall_gap = self.now_s - previous[0], wall - previous[1]
        if wall_gap > 0.5 and sim_gap > 2.0 * wall_gap:  # sim-paced clients beat every ~1 s of vehicle time
            self._warned_gcs_pacing = True
            text = (f"system {sysid} beats every {wall_gap:.1f} s wall = {sim_gap:.0f} s vehicle time: lockstep runs "
                    f"{sim_gap / wall_gap:.0f}x; wall-clock ground stations need real time (flightctl sim)")
            print(f"flightctl: {text}", file=sys.stderr, flush=True)
            self.statustext(SEVERITY_WARNING, text)

    def on_command(self, link: Link, msg, command: int, params: tuple[float, ...]) -> None:
        if command == CMD_SET_MESSAGE_INTERVAL:
            result = self.set_message_interval(link, params[0], params[1])
            reason = None if result == ACCEPTED else f"message interval refused for id {params[0]}"
        elif command == CMD_REQUEST_MESSAGE:
            result = ACCEPTED if self.send_message(int(params[0]) if math.isfinite(params[0]) else -1, link) else UNSUPPORTED
            reason = None if result == ACCEPTED else f"cannot send message id {params[0]}"
        else:
            result, reason = self.commander.command(int(command), params)
        link.send(
            link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )
        if reason:
            self.statustext(SEVERITY_WARNING, reason, link=link)
        if self.commander.changed:
            self.commander.changed = False
            self.send_heartbeat()
        self.flush_events()

    def set_message_interval(self, link: Link, msg_id: float, interval_us: float) -> int:
        """SET_MESSAGE_INTERVAL on ``link``: 0 the default rate, -1 off."""
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)) or int(msg_id) not in link.streams:
            return DENIED
        stream = link.streams[int(msg_id)]
        self._telemetry_due_s = -math.inf  # the streams' schedule is looked at again at the next step
        if interval_us == 0:
            stream[0] = DEFAULT_STREAMS[int(msg_id)]
        elif interval_us < 0:
            stream[0] = math.inf
        else:
            stream[0] = max(interval_us * 1e-6, 0.001)
        return ACCEPTED

    def _vehicle_yaw(self) -> float:
        return quat_to_euler(self.state.attitude_q)[2] if self.state else 0.0

    def on_position_target(self, link: Link, msg) -> None:
        p = self.commander.params
        try:
            sp = edge.position_setpoint_from_message(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate, self._vehicle_yaw(),
                (p.max_position_m, p.max_speed_m_s, p.max_acceleration_m_s2),
            )
        except edge.SetpointError as exc:
            self.statustext(SEVERITY_WARNING, str(exc), link=link)
            return
        self.commander.offboard_reference(sp.reference, msg.time_boot_ms * 1e-3, yaw_set=sp.yaw_set,
                                          free_position=sp.free_position, free_velocity=sp.free_velocity)

    def on_attitude_target(self, link: Link, msg) -> None:
        try:
            target = edge.attitude_target_from_message(
                msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
                self.state.attitude_q if self.state else IDENTITY_Q, self.commander.max_collective_thrust_n,
            )
        except edge.SetpointError as exc:
            self.statustext(SEVERITY_WARNING, str(exc), link=link)
            return
        self.commander.offboard_attitude(target, rates_only=bool(msg.type_mask & edge.IGNORE_ATTITUDE))

    # -- telemetry ---------------------------------------------------------------------------------

    def broadcast(self, build) -> None:
        """Build the message(s) once and send them on every link (a message is packed with
        each link's own sequence and ids as it is sent)."""
        if not self.links:
            return
        built = build(self.links[0].mav)
        for link in self.links:
            for msg in built if isinstance(built, list) else (built,):
                link.send(msg)

    def statustext(self, severity: int, text: str, link: Link | None = None, failsafe: bool = False) -> None:
        if self.log is not None:
            self.log.text(self.log_time_ns(), severity, text, failsafe=failsafe,
                          name=f"statustext to {link.name}" if link is not None else "statustext")
        raw = text.encode("utf-8")[:STATUSTEXT_MAX_BYTES]
        if len(raw) <= 50:
            chunks, text_id = [raw], 0  # id 0: the only chunk
        else:
            # MAVLink 2 chunking: one id, chunk_seq from 0; a chunk with a null in it is the
            # last, so a text of exactly n*50 bytes gets an empty closing chunk
            self._statustext_id = self._statustext_id % 65535 + 1
            chunks, text_id = [raw[i:i + 50] for i in range(0, len(raw), 50)], self._statustext_id
            if len(raw) % 50 == 0:
                chunks.append(b"")
        targets = [link] if link is not None else self.links
        for target in targets:
            for seq, chunk in enumerate(chunks):
                target.send(target.mav.statustext_encode(severity, chunk, text_id, seq))

    def flush_events(self) -> None:
        events, self.commander.events = self.commander.events, []
        for event in events:
            self.statustext(event.severity, event.text, failsafe=getattr(event, "kind", "") == "failsafe")

    def send_heartbeat(self) -> None:
        self.broadcast(self._heartbeat)

    def _heartbeat(self, m):
        """HEARTBEAT: system_status STANDBY disarmed, ACTIVE armed, CRITICAL armed in a failsafe
        (MAV_STATE_CRITICAL: "a non-normal flight mode (failsafe); it can still navigate")."""
        c = self.commander
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        if not c.armed:
            status = MAV_STATE_STANDBY
        elif c.failsafe_active or not c.sim_connected:
            status = MAV_STATE_CRITICAL
        else:
            status = MAV_STATE_ACTIVE
        return m.heartbeat_encode(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, c.mode.custom_mode, status)

    def telemetry(self) -> None:
        now = self.now_s
        if now < self._telemetry_due_s or not self.links:  # no stream is due (9 sensor steps in 10 at 50 Hz)
            return
        builders = None
        frames = self.telemetry_frames
        slots = frames.slots
        bits: dict[int, int] = {}  # the streams packed by self.telemetry_frames this step: each once
        built: dict[int, list] = {}  # the others' messages: each built once (pymavlink), sent per link
        due = math.inf
        for link in self.links:  # each link its own streams; the due ones in one datagram (as PX4 packs them)
            mask = 0
            messages: list = []
            for mid, stream in link.streams.items():
                interval, last = stream
                if now - last >= interval - 1e-9:
                    stream[1] = last = now
                    if self._nothing_to_say(mid):
                        pass
                    elif mid in slots:
                        bit = bits.get(mid)
                        if bit is None:
                            bits[mid] = bit = frames.set(mid, self.telemetry_fields(mid))
                        mask |= bit
                    else:
                        msgs = built.get(mid)
                        if msgs is None:
                            if builders is None:
                                builders = self._builders()
                            b = builders[mid](self.links[0].mav)
                            built[mid] = msgs = b if isinstance(b, list) else [b]
                        messages.extend(msgs)
                next_s = last + interval
                if next_s < due:
                    due = next_s
            if mask or messages:
                link.send_many(messages, frames, mask)
        # the earliest time a stream can be due, less a microsecond: the test above decides
        self._telemetry_due_s = due - 1e-6

    def _nothing_to_say(self, mid: int) -> bool:
        """Before the first state, only HEARTBEAT and AUTOPILOT_VERSION have contents."""
        return mid != 0 and mid != 148 and self.state is None

    def send_message(self, mid: int, link: Link | None = None, builders=None) -> bool:
        """Send message ``mid`` now (to one link or all); False if it is not one we send."""
        batched = mid in self.telemetry_frames.slots
        build = None if batched else (builders or self._builders()).get(mid)
        if build is None and not batched:
            return False
        if self._nothing_to_say(mid):
            return True  # nothing to say yet; the request itself is fine
        if batched:
            mask = self.telemetry_frames.set(mid, self.telemetry_fields(mid))
            for target in self.links if link is None else (link,):
                target.send_many((), self.telemetry_frames, mask)
        elif link is None:
            self.broadcast(build)
        else:
            built = build(link.mav)
            for msg in built if isinstance(built, list) else (built,):
                link.send(msg)
        return True

    def _builders(self):
        c = self.commander
        t_ms = self.time_boot_ms()

        def sys_status(m):
            health = SENSORS_PRESENT | (PREARM_CHECK if c.prearm_failure() is None else 0)
            present = SENSORS_PRESENT | PREARM_CHECK
            return m.sys_status_encode(present, present, health, 0, 4200, -1, -1, 0, 0, 0, 0, 0, 0)

        def home(m):
            hx, hy, hz = world_vector(c.home_m)
            return m.home_position_encode(
                int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7), int(HOME_ALT_M * 1000), hx, hy, hz,
                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.boot_us,
            )

        def extended_sys_state(m):
            return m.extended_sys_state_encode(0, c.landed_state)

        def named_values(m):
            st = self.attitude_stats.summary()
            values = (("att_late99", st["lateness_p99_us"]), ("att_miss", st["misses"]), ("att_cpu99", st["compute_p99_us"]))
            if self.pipeline.outer_divider is not None and self.position_stats.ticks:
                pos = self.position_stats.summary()
                values += (("pos_period", pos["period_mean_us"]), ("pos_late99", pos["lateness_p99_us"]),
                           ("pos_miss", pos["misses"]))
            return [m.named_value_float_encode(t_ms, name.encode(), float(v) if math.isfinite(v) else -1.0)
                    for name, v in values]

        def autopilot_version(m):
            return m.autopilot_version_encode(
                CAPABILITIES, 0x01000000, 0, 0, 0,
                [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18,
            )

        return {0: self._heartbeat, 1: sys_status, 242: home, 245: extended_sys_state, 148: autopilot_version,
                251: named_values}

    def telemetry_fields(self, mid: int) -> tuple:
        """The fields of stream ``mid`` (one of ``telemetry_frames``') in declared order,
        arrays flattened, integers as exact floats: what its codec packs."""
        s = self.state
        ned_state, ned = self._ned_of
        if ned_state is not s:
            ned = (edge.attitude_ned(s), edge.local_position_ned(s))
            self._ned_of = (s, ned)
        (q, (roll, pitch, yaw), (p, qr, r)), ((x, y, z), (vx, vy, vz)) = ned
        t_ms = self.time_boot_ms()
        if mid == 30:  # ATTITUDE
            return (t_ms, roll, pitch, yaw, p, qr, r)
        if mid == 31:  # ATTITUDE_QUATERNION (repr_offset_q: none)
            return (t_ms, q[0], q[1], q[2], q[3], p, qr, r, 0.0, 0.0, 0.0, 0.0)
        if mid == 32:  # LOCAL_POSITION_NED
            return (t_ms, x, y, z, vx, vy, vz)
        if mid == 33:  # GLOBAL_POSITION_INT, from the configured home
            lat = HOME_LAT_DEG + math.degrees(x / EARTH_RADIUS_M)
            lon = HOME_LON_DEG + math.degrees(y / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
            hdg = int(math.degrees(yaw) % 360.0 * 100)
            return (t_ms, int(lat * 1e7), int(lon * 1e7), int((HOME_ALT_M - z) * 1000), int(-z * 1000),
                    int(vx * 100), int(vy * 100), int(vz * 100), hdg)
        if mid == 36:  # SERVO_OUTPUT_RAW: the eight first outputs in PWM us (900 disarmed)
            armed = self.commander.armed
            # (a NaN command is a stopped motor at the simulator: PWM 1000, not a ValueError here)
            pwm = [(int(1000 + 1000 * u) if u == u else 1000) if armed else 900 for u in self.controls[:8]]
            return (self.boot_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0, 0, 0, 0, 0)
        raise KeyError(mid)

    # -- lifecycle ---------------------------------------------------------------------------------

    def open_log(self) -> None:
        o = self.options
        if o.log_dir is None:
            return
        import datetime as dt

        started = dt.datetime.now(dt.timezone.utc)
        path = os.path.join(o.log_dir, log_file_name(started))
        store = self.parameters.store
        from flightctl.service.parameters import PARAMETERS

        metadata = {
            "flightctl": {
                "time_base": "sim" if o.lockstep else "wall",
                "lockstep": str(o.lockstep).lower(),
                "controller": o.controller,
                "started_utc": started.isoformat(),
                "gains": self.setup.params.source,
                "frames": "world ENU (z up), body FLU; /mavlink frames as on the wire (NED, FRD)",
                "attitude_hz": f"{self.setup.params.rates.attitude_hz:g}",
            },
            "flightctl.params": {spec.name16: repr(store.values[i]) for i, spec in enumerate(PARAMETERS)},
        }
        self.log = FlightLog(path, metadata, write_delay_s=o.log_write_delay_s, queue_limit=o.log_queue_limit,
                             backpressure_s=5.0 if o.lockstep else 0.0)
        print(f"flightctl: logging to {path} (writer pid {self.log.pid})", flush=True)

    def close_log(self) -> None:
        log, self.log = self.log, None
        if log is None:
            return
        final = {f"attitude_{k}": f"{v:g}" for k, v in self.attitude_stats.summary().items()}
        final["attitude_loop"] = self.attitude_stats.line()
        if self.position_stats.ticks:
            final["position_loop"] = self.position_stats.line()
        counts = log.close(final)
        if log.error is not None:
            print(f"flightctl: {log.error}", file=sys.stderr, flush=True)
        if counts.get("dropped"):
            print(f"flightctl: log dropped {counts['dropped']} records (writer too slow)", file=sys.stderr, flush=True)
        print(f"flightctl: log closed: {log.path} ({counts.get('written', '?')} records)", flush=True)

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        o = self.options
        self.open_log()
        for name, port, remote in (("api", o.api_local_port, o.api_remote), ("gcs", o.gcs_local_port, o.gcs_remote)):
            link = Link(name, self, remote)
            await loop.create_datagram_endpoint(lambda link=link: link, local_addr=("127.0.0.1", port))
            self.links.append(link)
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stopping.set)
            except (NotImplementedError, RuntimeError):
                pass
        print(f"flightctl: serving {o.controller}; MAVLink api udp {o.api_local_port}->{o.api_remote[1]}, "
              f"gcs udp {o.gcs_local_port}->{o.gcs_remote[1]}", flush=True)
        sim = asyncio.create_task(self.sim_link())
        beat = asyncio.create_task(self.wall_heartbeat())
        if not o.lockstep:
            # A thread holding the GIL when the timer fires (an off-tick design in the executor)
            # must hand it over within the ticker's spin lead (0.2 ms), not CPython's 5 ms.
            sys.setswitchinterval(0.00005)
            if o.rt_priority:
                set_realtime_priority(o.rt_priority)  # the loop's thread, which the timerfd wakes; threads started later inherit it
            self._ticker = PreciseTicker(1.0 / self.attitude_stats.period_s, loop, self.on_realtime_tick,
                                         self.attitude_stats)
            self._ticker.start()
        await self.stopping.wait()
        if self._ticker is not None:
            self._ticker.stop()
        print(f"flightctl: {self.attitude_stats.line()}", flush=True)
        if self.position_stats.ticks:
            print(f"flightctl: {self.position_stats.line()}", flush=True)
        for task in (sim, beat):
            task.cancel()
        for link in self.links:
            if link.transport is not None:
                link.transport.close()
        if self._sim_writer is not None:
            self._sim_writer.close()
        self.close_log()

    async def wall_heartbeat(self) -> None:
        """1 Hz heartbeats on the wall clock while no simulator drives the sim clock; the log's
        batch is shipped meanwhile too (ticks ship it while they run)."""
        beat = 0
        while True:
            await asyncio.sleep(0.1)
            if self.log is not None:
                self.log.ship()
            beat += 1
            if beat % 10 == 0 and self._sim_writer is None:
                self.send_heartbeat()


def set_realtime_priority(priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread (and the threads it starts after).

    What bounds the real-time loop's lateness tail on a shared machine is the scheduler, not
    the tick: with both cores loaded, the daemon's loop measured p99 1.2 ms and 1.5 % missed
    at the normal priority, and p99 34 us with none missed at SCHED_FIFO 10
    (``benchmarks/bench_realtime.py``, load 4-5). The kernel's real-time
    throttling (95 % of each second by default) still bounds what a runaway loop can take.
    The log writer sets itself SCHED_IDLE, as before. Returns False (and says so) if the
    system refuses."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        print(f"flightctl: --rt-priority {priority} refused ({exc}); running at the normal priority",
              file=sys.stderr, flush=True)
        return False
    print(f"flightctl: real-time loop at SCHED_FIFO priority {priority}", flush=True)
    return True


def serve(setup: Setup, options: ServeOptions) -> int:
    daemon = Daemon(setup, options)
    eventloop.freeze_startup_heap()  # a full GC pass during flight would otherwise stall the loop ~0.1 s
    try:
        eventloop.run(daemon.run())
    except KeyboardInterrupt:
        pass
    finally:
        daemon.close_log()  # whatever stopped the loop, the file gets its summary and index
    return 0
