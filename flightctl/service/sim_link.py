"""The simulator link: TCP client of the simulator (PX4's convention, port 4560).

Each physics step brings HIL_SENSOR and ODOMETRY (stamped with the sim time); the state goes
to the control loop (:meth:`~flightctl.service.control_loop.ControlLoop.on_sim_step`), which
answers each step through :meth:`SimulatorLink.send_actuators` with one
HIL_ACTUATOR_CONTROLS. A lockstep step's bytes take one compiled call to the state
(:func:`flightctl.service.edge.sim_step_state`); anything else goes through the parser. The
link reconnects whenever it drops; a simulator silent for ``timeout_s`` of wall time is
dropped, which runs the simulator-loss failsafe.
"""

from __future__ import annotations

import asyncio
import socket
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightctl.mavlink.framing import FrameReader
from flightctl.service import edge
from flightctl.service.clock import VehicleClock
from flightctl.service.commander import Commander
from flightctl.service.links import COMPONENT_ID, SYSTEM_ID
from flightctl.service.telemetry import Telemetry

#: The largest simulator read the compiled step path takes (a step is ~400 bytes).
SIM_STEP_BYTES_MAX = 4096
_ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY


class SimLink(asyncio.Protocol):
    """The TCP connection to the simulator. A protocol, not a stream: its bytes are handled in
    the event loop's read callback, with no reader task to wake (two fewer loop turns per
    lockstep exchange)."""

    def __init__(self, sim: SimulatorLink, reconnected: bool) -> None:
        self.sim = sim
        self.reconnected = reconnected
        self.frames = FrameReader(skip_ids=edge.SIM_IGNORED_IDS)
        self.closed: asyncio.Future = asyncio.get_running_loop().create_future()
        self.transport: asyncio.Transport | None = None
        self.last_data_s = time.monotonic()  # wall clock: a hung simulator stops sim time too

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport
        self.last_data_s = time.monotonic()
        self.sim.on_connected(transport, self.reconnected)

    def data_received(self, data: bytes) -> None:
        try:
            self.sim.on_data(self.frames, data)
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


class SimulatorLink:
    """Connects to the simulator and keeps connecting; reads its steps; answers them."""

    def __init__(self, host: str, port: int, timeout_s: float, lockstep: bool, physics_hz: float, clock: VehicleClock,
                 commander: Commander, loop, telemetry: Telemetry, stopping: asyncio.Event) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s  # timeout: wall s of silence = lost
        self.lockstep = lockstep
        self.step_s = 1.0 / physics_hz  # a reconnected simulator's first step comes one step on
        self.clock = clock
        self.commander = commander
        self.loop = loop
        self.telemetry = telemetry
        self.stopping = stopping
        self.log = None  # the flight log while one is open (set by the daemon)
        self.writer: asyncio.Transport | None = None  # the connected simulator's transport; None: none
        self.mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)  # its seq counts our frames
        self.mav.robust_parsing = True
        self.bad_frames = 0
        self._buf = np.zeros(SIM_STEP_BYTES_MAX, dtype=np.uint8)  # a step's bytes, for edge.sim_step_state
        self._view = memoryview(self._buf)
        self._state = np.zeros(14)  # the state edge.odometry_state writes (out[1:14])
        self._time_usec = np.zeros(1, dtype=np.uint64)  # and edge.sim_step_state's step time
        self._actuator_values = edge.actuator_values()  # edge.actuator_frame's scratch, and its frame:
        self._actuator_out = np.zeros(edge.ACTUATOR_FRAME_BYTES, dtype=np.uint8)

    async def run(self) -> None:
        """Connect to the simulator, reconnecting whenever the link drops (a restarted
        simulator starts its clock again; the vehicle clock carries on from where it was)."""
        loop = asyncio.get_running_loop()
        warned = False
        connections = 0
        while not self.stopping.is_set():
            try:
                _, link = await loop.create_connection(
                    lambda: SimLink(self, reconnected=connections > 0), self.host, self.port)
            except OSError:
                if not warned:
                    print(f"flightctl: waiting for the simulator on {self.host}:{self.port}", file=sys.stderr,
                          flush=True)
                    warned = True
                await asyncio.sleep(0.2)
                continue
            connections += 1
            try:
                await self._watch(link)
            finally:
                self.writer = None
                self.loop.vehicle_lost()  # no stale state in telemetry; home is set again on reconnect
                self.commander.on_sim_link_lost()  # motors off, disarmed, announced
                self.telemetry.announce_changes()
                link.close()
            print("flightctl: simulator link lost; reconnecting", file=sys.stderr, flush=True)
            warned = False

    async def _watch(self, link: SimLink) -> None:
        """Until the link closes; a simulator that keeps its socket open but has sent nothing
        for ``timeout_s`` of wall time (hung, stopped) is dropped, which runs the
        simulator-loss failsafe. In lockstep the simulator only waits for our answer to its
        last message, and silence is counted from when that answer went out. A loop that was
        itself busy for a while (uvloop runs due timers before the reads of the same turn)
        gets one more short wait, so data already waiting is handled before the verdict."""
        timeout_s = self.timeout_s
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

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def on_connected(self, transport: asyncio.Transport, reconnected: bool) -> None:
        """The simulator link is up (called from :meth:`SimLink.connection_made`, before any data)."""
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.writer = transport
        self.loop.sensors_restarted()  # the sensor period is measured again on each link
        if reconnected:
            self.clock.carry_on(self.step_s)
        self.commander.on_sim_link_up(reconnected=reconnected)
        hb = self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                       mavlink.MAV_STATE_STANDBY)
        data = hb.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        transport.write(data)
        if self.log is not None:
            self.log.datagram(self.clock.log_time_ns(), "out", "sim", "", data)
        print(f"flightctl: simulator connected on {self.host}:{self.port}", flush=True)

    def on_data(self, frames: FrameReader, data: bytes) -> None:
        """Bytes from the simulator: each ODOMETRY is a sensor step (``loop.on_sim_step``).

        A lockstep step's bytes (its ODOMETRY among the frames skipped here, nothing held
        over) go through one compiled call, :func:`edge.sim_step_state`; anything else
        through the parser, which gives the same state (tests/unit/test_edge.py). A step whose
        quaternion cannot be normalised raises ValueError on either path before any of it is
        taken (the vehicle clock does not move)."""
        if self.log is not None:
            self.log.datagram(self.clock.log_time_ns(), "in", "sim", "", data)
        n = len(data)
        if n <= SIM_STEP_BYTES_MAX and frames.idle:
            self._view[:n] = data
            out = self._state
            t = self._time_usec
            found = edge.sim_step_state(self._buf, n, edge.SIM_SKIP_TABLE, edge.ODOMETRY_OFFSETS, out, t)
            if found < 0:
                raise ValueError("cannot normalise a zero or non-finite quaternion")
            if found:
                self.loop.on_sim_step(int(t[0]), edge.vehicle_state(out))
                return
        for msg in frames.feed(data):
            if msg.get_msgId() == _ODOMETRY:
                state = edge.state_from_odometry(msg.x, msg.y, msg.z, msg.q, (msg.vx, msg.vy, msg.vz),
                                                 (msg.rollspeed, msg.pitchspeed, msg.yawspeed), self._state)
                self.loop.on_sim_step(msg.time_usec, state)
        self.bad_frames = frames.bad

    def send_actuators(self, controls: list[float]) -> None:
        """HIL_ACTUATOR_CONTROLS for the step being answered: ``controls[0..3]``, the motors."""
        writer = self.writer
        if writer is None:
            return
        mav = self.mav  # its seq counts this link's frames
        out = self._actuator_out
        n = edge.actuator_frame(controls[0], controls[1], controls[2], controls[3], self.commander.armed,
                                self.lockstep, self.clock.sim_time_usec, mav.seq, SYSTEM_ID, COMPONENT_ID,
                                self._actuator_values, edge.ACTUATOR_LAYOUT, out)
        data = out[:n].tobytes()
        mav.seq = (mav.seq + 1) & 0xFF
        writer.write(data)
        if self.log is not None:
            self.log.datagram(self.clock.log_time_ns(), "out", "sim", "", data)
