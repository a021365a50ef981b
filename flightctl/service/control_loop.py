"""The control loop: when the attitude tick runs, what it flies, and its timing.

* Lockstep: the loop is driven by the simulator's sensor steps (:meth:`ControlLoop.on_sim_step`).
  The attitude loop ticks on its grid of the vehicle clock, every ``sensor / attitude``
  steps; the position loop on its own divider inside the controller. Each step is answered
  with one actuator message, sent before the bookkeeping (statistics, log, off-tick design,
  telemetry) so the simulator steps on meanwhile.
* Real time: a :class:`~flightctl.service.timing.PreciseTicker` on the wall clock runs the
  tick (:meth:`ControlLoop.on_realtime_tick`); sensor steps only bring the state.

A tick asks the commander for its target and flies it through the pipeline (or the PD
attitude loop of ``attitude_fallback`` for attitude setpoints). Parameter changes reach the
loop only through :meth:`ControlLoop.set_attitude_rate` and :meth:`ControlLoop.use_pipelines`,
both between ticks.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time

from flightctl.controllers.pipeline import ControlPipeline
from flightctl.core.types import AttitudeTarget, VehicleState
from flightctl.log.records import flat_tick_of
from flightctl.service.clock import VehicleClock
from flightctl.service.commander import SEVERITY_WARNING, Commander
from flightctl.service.timing import LoopStats, PreciseTicker, set_realtime_priority

_STOPPED = (0.0, 0.0, 0.0, 0.0)


class ControlLoop:
    """The attitude tick, lockstep or real time, and the loops' statistics.

    Outputs are wired once by :meth:`connect`: ``send_actuators(controls)`` answers the
    simulator, and ``telemetry`` (:class:`~flightctl.service.telemetry.Telemetry`) sends
    what is due after each step and announces the commander's changes."""

    def __init__(self, clock: VehicleClock, commander: Commander, pipeline: ControlPipeline,
                 attitude_fallback: ControlPipeline, max_rotor_speed_rad_s: float, rates, lockstep: bool) -> None:
        self.clock = clock
        self.commander = commander
        self.pipeline = pipeline
        self.attitude_fallback = attitude_fallback  # its attitude loop flies attitude setpoints
        self.max_rotor_speed_rad_s = max_rotor_speed_rad_s
        self.lockstep = lockstep
        self.attitude_hz = rates.attitude_hz  # the grid of the vehicle clock the lockstep loop ticks on
        self.state: VehicleState | None = None  # the last sensor step's (None: no simulator)
        self.controls = [0.0] * 16  # the actuator outputs, normalised
        self.rotor_cmd = _STOPPED
        self.attitude_stats = LoopStats("attitude", 1.0 / rates.attitude_hz)
        #: the position loop's runs, where it is slower than the tick (pd at 100 Hz; mpc's replans),
        #: at its own divider's period; started again with each pipeline (_record_position_run)
        self.position_stats = LoopStats("position", 1.0 / rates.position_hz, window=1000)
        self.log = None  # the flight log while one is open (set by the daemon)
        self.send_actuators = None  # connect()
        self.telemetry = None
        self._position_divider = None  # the outer_divider position_stats counts
        self._position_runs = 0  # its ``fired`` at the last recorded run
        self._last_tick_index: int | None = None
        self._prev_sensor_usec: int | None = None  # lockstep: the last sensor step's time_usec
        self._sensor_dt_us: int | None = None  # and the simulator's sensor period, as measured
        self._ticker: PreciseTicker | None = None
        self._design_in_flight: asyncio.Future | None = None  # design_off_tick's, in real time
        self._target = None  # what the last control tick flew, for the log
        self._wrench = None
        self._saturated = False
        self._logged_mode: tuple = (None, "", 0)  # (mode, its name, its custom mode) as last logged

    def connect(self, send_actuators, telemetry) -> None:
        self.send_actuators = send_actuators
        self.telemetry = telemetry

    # -- what parameter changes may do (between ticks) ---------------------------------------

    def set_attitude_rate(self, attitude_hz: float) -> None:
        """New loop rate (disarmed only): the lockstep tick grid, the loop statistics and, in
        real time, the ticker."""
        self.attitude_hz = attitude_hz
        self.check_loop_rate()
        self.attitude_stats = LoopStats("attitude", 1.0 / attitude_hz)
        if self._ticker is not None:
            self._ticker.stop()
            self._start_ticker(attitude_hz)

    def use_pipelines(self, pipeline: ControlPipeline, attitude_fallback: ControlPipeline) -> None:
        """Swap in pipelines built with new parameters, bumplessly (each carries on the state
        of the one it replaces: :meth:`ControlPipeline.carry_state_from`)."""
        attitude_fallback.carry_state_from(self.attitude_fallback)
        pipeline.carry_state_from(self.pipeline)
        self.attitude_fallback, self.pipeline = attitude_fallback, pipeline

    def loop_rate_problem(self, attitude_hz: float) -> str | None:
        """Lockstep: why ``attitude_hz`` cannot tick regularly on the simulator's sensor steps
        (it must be the sensor rate or divide it), or None. Unknown until sensors arrive."""
        dt_us = self._sensor_dt_us
        if not self.lockstep or dt_us is None:
            return None
        steps = 1e6 / attitude_hz / dt_us
        if round(steps) >= 1 and abs(steps - round(steps)) < 1e-6:
            return None
        return f"attitude rate {attitude_hz:g} Hz does not divide the {1e6 / dt_us:g} Hz sensor rate"

    def check_loop_rate(self) -> None:
        """Keep the commander's pre-arm verdict on the loop rate current, and say when it changes."""
        problem = self.loop_rate_problem(self.attitude_hz)
        if problem != self.commander.loop_rate_problem:
            self.commander.loop_rate_problem = problem
            if problem:
                print(f"flightctl: {problem}: arming refused (set RATE_ATT_HZ, or sim_bridge --sensor-rate)",
                      file=sys.stderr, flush=True)
                self.telemetry.statustext(SEVERITY_WARNING, problem)

    # -- the simulator's side ---------------------------------------------------------------------

    def sensors_restarted(self) -> None:
        """A new simulator link: its sensor period is measured again."""
        self._prev_sensor_usec = None

    def vehicle_lost(self) -> None:
        """The simulator link is gone: no state (none stale in telemetry), motors stopped."""
        self.state = None
        self.controls = [0.0] * 16
        self.rotor_cmd = _STOPPED

    def timing_values(self) -> tuple[tuple[str, float], ...]:
        """The loops' timing for NAMED_VALUE_FLOAT: attitude lateness p99 (us), misses, compute
        p99 (us); the position loop's period, lateness and misses where it runs on its own."""
        st = self.attitude_stats.summary()
        values = (("att_late99", st["lateness_p99_us"]), ("att_miss", st["misses"]),
                  ("att_cpu99", st["compute_p99_us"]))
        if self.pipeline.outer_divider is not None and self.position_stats.ticks:
            pos = self.position_stats.summary()
            values += (("pos_period", pos["period_mean_us"]), ("pos_late99", pos["lateness_p99_us"]),
                       ("pos_miss", pos["misses"]))
        return values

    # -- ticks --------------------------------------------------------------------------------------

    def on_sim_step(self, time_usec: int, state: VehicleState) -> None:
        """One sensor step of the simulator: state in, control tick if due, actuators out."""
        now_s = self.clock.advance(time_usec)
        self.state = state
        self.commander.on_state(now_s, state)
        if not self.lockstep:
            return  # real time: the precise ticker runs the loops and answers the simulator
        prev_us, self._prev_sensor_usec = self._prev_sensor_usec, time_usec
        if prev_us is not None and time_usec - prev_us != self._sensor_dt_us:
            self._sensor_period_changed(time_usec - prev_us)
        # The attitude loop ticks on its grid of the vehicle clock, whatever rate the simulator
        # sends sensors at (every other step of a 1 kHz stream, every step of a 500 Hz one).
        # (+250 us: a quarter of a 1 kHz step of tolerance, so a clock a microsecond short of
        # a grid point still ticks there)
        tick_index = math.floor((self.clock.boot_us + 250) * self.attitude_hz * 1e-6)
        ticked = tick_index != self._last_tick_index
        if ticked:
            self._last_tick_index = tick_index
            designer = self.pipeline.designer  # design work the tick defers (tvlqr's held gains); None: any other
            if designer is not None:
                designer.defer_held_designs = True  # (so a pipeline just swapped in never designs on its first tick)
            t0 = time.perf_counter()
            self.control_tick(now_s, state)
            compute_s = time.perf_counter() - t0
        self.send_actuators(self.controls)  # first: the simulator steps on while the bookkeeping below runs
        if ticked:
            self.attitude_stats.record(now_s, now_s, compute_s)
            divider = self.pipeline.outer_divider
            if divider is not None and divider.fired != self._position_runs:
                self._record_position_run(divider, now_s, now_s, compute_s)
            if self.log is not None:
                self.log_tick(state, compute_s, 0.0)
            if designer is not None:
                self.design_off_tick(designer)
        self.telemetry.send_due()

    def _sensor_period_changed(self, dt_us: int) -> None:
        if dt_us <= 0:
            return  # a restarted simulator clock, not a rate
        self._sensor_dt_us = dt_us
        self.check_loop_rate()

    def start_realtime(self, rt_priority: int) -> None:
        """Real time: the ticker on the wall clock runs the tick from now on."""
        # A thread holding the GIL when the timer fires (an off-tick design in the executor)
        # must hand it over within the ticker's spin lead (0.2 ms), not CPython's 5 ms.
        sys.setswitchinterval(0.00005)
        if rt_priority:
            # the loop's thread, which the timerfd wakes; threads started later inherit it
            set_realtime_priority(rt_priority)
        self._start_ticker(1.0 / self.attitude_stats.period_s)

    def _start_ticker(self, rate_hz: float) -> None:
        self._ticker = PreciseTicker(rate_hz, asyncio.get_running_loop(), self.on_realtime_tick, self.attitude_stats)
        self._ticker.start()

    def stop_realtime(self) -> None:
        if self._ticker is not None:
            self._ticker.stop()

    def on_realtime_tick(self, deadline_s: float) -> None:
        """Real-time mode: one attitude tick on the wall clock (from :class:`PreciseTicker`)."""
        started = time.perf_counter()
        state = self.state
        if state is None or not self.commander.sim_connected:
            return
        designer = self.pipeline.designer  # design work the tick defers (tvlqr's held gains); None: any other
        if designer is not None:
            designer.defer_held_designs = True  # (so a pipeline just swapped in never designs on its first tick)
        self.control_tick(self.clock.now_s, state)
        self.send_actuators(self.controls)
        compute_s = time.perf_counter() - started
        self.attitude_stats.record(deadline_s, started, compute_s)
        divider = self.pipeline.outer_divider
        if divider is not None and divider.fired != self._position_runs:
            self._record_position_run(divider, deadline_s, started, compute_s)
        if self.log is not None:
            self.log_tick(state, compute_s, max(started - deadline_s, 0.0))
        self.telemetry.send_due()  # after the actuators are out: telemetry never delays a motor command
        if designer is not None:
            self.design_off_tick(designer)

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

    def design_off_tick(self, designer) -> None:
        """The design work the last tick queued (tvlqr's held gains, ``designer.pending_designs()``),
        done off the tick. Lockstep: here, synchronously, right after the tick's actuator message
        (vehicle time stands still meanwhile, so flights stay deterministic; the next tick flies
        the new gain). Real time: one design at a time in the loop's default executor, stored by
        a done-callback in the loop's thread, between ticks (as ParameterService._build_off_tick
        builds a pipeline); the queued cell flies its stand-in until then."""
        pending = designer.pending_designs()
        if not pending:
            return
        if self.lockstep:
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

    def control_tick(self, now_s: float, state: VehicleState) -> None:
        commander = self.commander
        target = commander.target(now_s)
        if commander.setpoint_changed:  # arrived for now, or a sample stamped ahead came due
            commander.setpoint_changed = False
            self.pipeline.new_setpoint()  # a decimated position loop (pd's) runs at this tick
        if target is None:
            self.position_stats.pause()  # the position loop is off: no misses until it runs again
            self.pipeline.reset()
            self.pipeline.lag.reset(_STOPPED)  # the rotors are stopped
            self.attitude_fallback.reset()
            self.rotor_cmd = _STOPPED
            self._wrench, self._saturated = None, False
        elif isinstance(target, AttitudeTarget):
            self.position_stats.pause()  # (likewise)
            wrench = self.attitude_fallback.controller.attitude.update(now_s, state, target)  # type: ignore[attr-defined]
            speeds, self._saturated = self.pipeline.mixer.rotor_speeds_rad_s(wrench)
            self.rotor_cmd = self.pipeline.lag.update(speeds)
            self._wrench = wrench
        else:
            command = self.pipeline.step(now_s, state, target)
            self.rotor_cmd, self._saturated = command.rotor_speed_rad_s, command.saturated
            self._wrench = self.pipeline.last_wrench
        self._target = target
        # min(max(w / w_max, 0), 1) per rotor, as comparisons (NaN passes through, as it does
        # through the builtins; the simulator counts it): eight builtin calls cost ~3 us
        w_max, c = self.max_rotor_speed_rad_s, self.controls
        w1, w2, w3, w4 = self.rotor_cmd
        u1, u2, u3, u4 = w1 / w_max, w2 / w_max, w3 / w_max, w4 / w_max
        c[0] = 0.0 if 0.0 > u1 else 1.0 if 1.0 < u1 else u1
        c[1] = 0.0 if 0.0 > u2 else 1.0 if 1.0 < u2 else u2
        c[2] = 0.0 if 0.0 > u3 else 1.0 if 1.0 < u3 else u3
        c[3] = 0.0 if 0.0 > u4 else 1.0 if 1.0 < u4 else u4
        if commander.changed or commander.events:
            self.telemetry.announce_changes()

    def log_tick(self, state: VehicleState, compute_s: float, lateness_s: float) -> None:
        """The tick just flown, into the log: a :class:`~flightctl.log.records.Tick`'s fields,
        flattened as they are gathered (no Tick is built on this path)."""
        c = self.commander
        mode = c.mode
        if mode is not self._logged_mode[0]:  # (an Enum member's name and custom mode are properties)
            self._logged_mode = (mode, mode.name, mode.custom_mode)
        _, name, custom_mode = self._logged_mode
        self.log.tick_flat(flat_tick_of(  # type: ignore[union-attr]
            self.clock.log_time_ns(), state, self._target, self._wrench, self.rotor_cmd, tuple(self.controls[:4]),
            self._saturated, c.armed, name, custom_mode, c.landed, compute_s, lateness_s, self.attitude_stats.misses,
        ))
