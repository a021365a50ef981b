"""``flightctl serve``: the asyncio daemon, wired from its parts.

* :mod:`~flightctl.service.clock`: the vehicle clock, driven by the simulator's stamps.
* :mod:`~flightctl.service.control_loop`: the attitude tick (lockstep on sim time, or the
  real-time ticker), commander -> pipeline -> actuator outputs, and the loops' statistics.
* :mod:`~flightctl.service.sim_link`: the TCP client of the simulator (PX4's port 4560):
  sensor steps in, HIL_ACTUATOR_CONTROLS out.
* :mod:`~flightctl.service.links` and :mod:`~flightctl.service.dispatch`: the UDP links
  (offboard API local 14580 -> 14540, ground station local 18570 -> 14550, PX4 SITL's
  defaults) and what their messages go to.
* :mod:`~flightctl.service.telemetry`: the streams, HEARTBEAT, STATUSTEXT.
* :mod:`~flightctl.service.commander`, :mod:`~flightctl.service.param_protocol`,
  :mod:`~flightctl.service.ftp`: modes and failsafes, parameters, MAVLink FTP.

Each part is handed the others it talks to here, once; none reaches into another.
"""

from __future__ import annotations

import asyncio
import os
import signal
import sys
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flightctl.params import Setup  # noqa: E402
from flightctl.controllers.pipeline import build_pipeline  # noqa: E402
from flightctl.log.process import FlightLog  # noqa: E402
from flightctl.log.writer import log_file_name  # noqa: E402
from flightctl.mavlink import eventloop  # noqa: E402
from flightctl.service.clock import VehicleClock  # noqa: E402
from flightctl.service.commander import Commander, ServiceParams  # noqa: E402
from flightctl.service.control_loop import ControlLoop  # noqa: E402
from flightctl.service.dispatch import Dispatcher  # noqa: E402
from flightctl.service.links import Link  # noqa: E402
from flightctl.service.param_protocol import ParameterService  # noqa: E402
from flightctl.service.parameters import PARAMETERS  # noqa: E402
from flightctl.service.sim_link import SimulatorLink  # noqa: E402
from flightctl.service.telemetry import DEFAULT_STREAMS, Telemetry  # noqa: E402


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


class Daemon:
    """The service's parts, each handed the ones it talks to."""

    def __init__(self, setup: Setup, options: ServeOptions) -> None:
        self.options = o = options
        airframe, rates = setup.airframe, setup.params.rates
        self.commander = Commander(o.service, 4.0 * airframe.max_rotor_thrust_n)
        self.clock = VehicleClock(o.lockstep)
        self.loop = ControlLoop(
            self.clock, self.commander, build_pipeline(o.controller, airframe, setup.params),
            build_pipeline("pd", airframe, setup.params),  # its attitude loop flies attitude setpoints
            airframe.max_rotor_speed_rad_s, rates, o.lockstep,
        )
        self.telemetry = Telemetry(self.clock, self.commander, self.loop)
        self.links: list[Link] = self.telemetry.links  # one list: telemetry, parameters and the daemon's
        self.stopping = asyncio.Event()
        self.sim = SimulatorLink(o.sim_host, o.sim_port, o.sim_timeout_s, o.lockstep, rates.physics_hz, self.clock,
                                 self.commander, self.loop, self.telemetry, self.stopping)
        self.loop.connect(self.sim.send_actuators, self.telemetry)
        self.parameters = ParameterService(setup, o.controller, self.commander, self.loop, self.telemetry, o.lockstep)
        self.dispatcher = Dispatcher(self.clock, self.commander, self.loop, self.telemetry, self.parameters,
                                     o.lockstep)
        self.log: FlightLog | None = None  # opened by run()

    def _use_log(self, log: FlightLog | None) -> None:
        """The flight log (or None) for every part that records to it."""
        self.log = log
        for part in (self.loop, self.telemetry, self.sim, *self.links):
            part.log = log

    # -- lifecycle ---------------------------------------------------------------------------------

    def open_log(self) -> None:
        o = self.options
        if o.log_dir is None:
            return
        import datetime as dt

        started = dt.datetime.now(dt.timezone.utc)
        path = os.path.join(o.log_dir, log_file_name(started))
        store = self.parameters.store
        metadata = {
            "flightctl": {
                "time_base": "sim" if o.lockstep else "wall",
                "lockstep": str(o.lockstep).lower(),
                "controller": o.controller,
                "started_utc": started.isoformat(),
                "gains": self.parameters.setup.params.source,
                "frames": "world ENU (z up), body FLU; /mavlink frames as on the wire (NED, FRD)",
                "attitude_hz": f"{self.parameters.setup.params.rates.attitude_hz:g}",
            },
            "flightctl.params": {spec.name16: repr(store.values[i]) for i, spec in enumerate(PARAMETERS)},
        }
        self._use_log(FlightLog(path, metadata, write_delay_s=o.log_write_delay_s, queue_limit=o.log_queue_limit,
                                backpressure_s=5.0 if o.lockstep else 0.0))
        print(f"flightctl: logging to {path} (writer pid {self.log.pid})", flush=True)

    def close_log(self) -> None:
        log = self.log
        if log is None:
            return
        self._use_log(None)
        stats = self.loop
        final = {f"attitude_{k}": f"{v:g}" for k, v in stats.attitude_stats.summary().items()}
        final["attitude_loop"] = stats.attitude_stats.line()
        if stats.position_stats.ticks:
            final["position_loop"] = stats.position_stats.line()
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
            link = Link(name, remote, self.dispatcher, self.clock, DEFAULT_STREAMS)
            link.log = self.log
            await loop.create_datagram_endpoint(lambda link=link: link, local_addr=("127.0.0.1", port))
            self.links.append(link)
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.stopping.set)
            except (NotImplementedError, RuntimeError):
                pass
        print(f"flightctl: serving {o.controller}; MAVLink api udp {o.api_local_port}->{o.api_remote[1]}, "
              f"gcs udp {o.gcs_local_port}->{o.gcs_remote[1]}", flush=True)
        sim = asyncio.create_task(self.sim.run())
        beat = asyncio.create_task(self.wall_heartbeat())
        if not o.lockstep:
            self.loop.start_realtime(o.rt_priority)
        await self.stopping.wait()
        self.loop.stop_realtime()
        print(f"flightctl: {self.loop.attitude_stats.line()}", flush=True)
        if self.loop.position_stats.ticks:
            print(f"flightctl: {self.loop.position_stats.line()}", flush=True)
        for task in (sim, beat):
            task.cancel()
        for link in self.links:
            if link.transport is not None:
                link.transport.close()
        self.sim.close()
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
            if beat % 10 == 0 and self.sim.writer is None:
                self.telemetry.send_heartbeat()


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
