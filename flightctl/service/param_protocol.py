"""The MAVLink parameter protocol: PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name or index)
and PARAM_SET, over the table and store of :mod:`flightctl.service.parameters`.

Applying a change, never mid-tick: the service runs inside the dispatcher, in the asyncio
loop, which only runs between control ticks (lockstep ticks run in the simulator frame
handler, real-time ticks are handed to the same loop). Commander parameters replace
``commander.params`` whole. Flight parameters build a whole new pipeline with
:func:`flightctl.controllers.pipeline.build_pipeline` and hand it to the control loop
(:meth:`~flightctl.service.control_loop.ControlLoop.use_pipelines`), which swaps it in whole,
carrying over the motor-lag model state and the integral so the swap is bumpless; new loop
rates go through :meth:`~flightctl.service.control_loop.ControlLoop.set_attitude_rate`. For
the LQR the build solves the Riccati equation (a few ms), so it runs in the loop's default
executor (off the tick) and the finished pipeline is swapped in by a done-callback that runs
in the loop thread, again between ticks; a generation counter drops a build that a newer one
has overtaken. The PD attitude fallback (attitude setpoints) is rebuilt alongside.
"""

from __future__ import annotations

import asyncio
import gc
from dataclasses import replace

from pymavlink.dialects.v20 import common as mavlink

from flightctl.controllers.pipeline import build_pipeline
from flightctl.params import FlightParams, Setup
from flightctl.service.commander import SEVERITY_INFO, SEVERITY_WARNING, Commander
from flightctl.service.links import for_us
from flightctl.service.parameters import (
    DESIGNED_OFF_TICK,
    LOCKSTEP_ONLY,
    LQR_USERS,
    PARAMETERS,
    TYPE_CODES,
    ParameterStore,
    ParamSpec,
    decode_value,
    encode_value,
)
from flightctl.service.telemetry import Telemetry

PARAM_REQUEST_READ = mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ
PARAM_REQUEST_LIST = mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST
PARAM_SET = mavlink.MAVLINK_MSG_ID_PARAM_SET
PARAM_MESSAGE_IDS = frozenset({PARAM_REQUEST_READ, PARAM_REQUEST_LIST, PARAM_SET})


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("utf-8", "replace")
    return raw.split("\x00", 1)[0].strip()


class ParameterService:
    """The parameter protocol, and the parameters in force (``setup``, ``controller``)."""

    def __init__(self, setup: Setup, controller: str, commander: Commander, loop, telemetry: Telemetry,
                 lockstep: bool) -> None:
        self.setup = setup  # as the last committed change left it
        self.controller = controller  # the controller flying (a CTRL_SEL build commits it)
        self.commander = commander
        self.loop = loop  # the control loop the changes are handed to
        self.telemetry = telemetry
        self.lockstep = lockstep
        self.store = ParameterStore(setup, commander.params, controller)
        self.generation = 0  # pipeline builds started; only the newest may swap in
        self.pending: asyncio.Future | None = None

    # -- messages ------------------------------------------------------------------------------------

    def handle(self, link, msg) -> bool:
        """Answer a parameter message; False if ``msg`` is not one."""
        mid = msg.get_msgId()
        if mid not in PARAM_MESSAGE_IDS:
            return False
        if not for_us(msg):
            return True
        if mid == PARAM_REQUEST_LIST:
            link.send_many(self.value_message(link, index) for index in range(len(PARAMETERS)))
        elif mid == PARAM_REQUEST_READ:
            if msg.param_index >= 0:
                if msg.param_index < len(PARAMETERS):
                    self.send_value(link, msg.param_index)
                else:
                    self.telemetry.statustext(SEVERITY_WARNING, f"no parameter index {msg.param_index}", link=link)
            else:
                name = _param_id(msg.param_id)
                index = self.store.index_of(name)
                if index is None:
                    self.telemetry.statustext(SEVERITY_WARNING, f"unknown parameter {name}", link=link)
                else:
                    self.send_value(link, index)
        else:
            self.on_set(link, _param_id(msg.param_id), msg.param_value, msg.param_type)
        return True

    def send_value(self, link, index: int) -> None:
        link.send(self.value_message(link, index))

    def value_message(self, link, index: int):
        spec = PARAMETERS[index]
        return link.mav.param_value_encode(
            spec.name16.encode("ascii"), encode_value(spec, self.store.values[index]),
            TYPE_CODES[spec.type], len(PARAMETERS), index,
        )

    def on_set(self, link, name: str, raw: float, param_type: int) -> None:
        index = self.store.index_of(name)
        if index is None:
            self.telemetry.statustext(SEVERITY_WARNING, f"unknown parameter {name}", link=link)
            return
        type_name = {v: k for k, v in TYPE_CODES.items()}.get(param_type, f"type {param_type}")
        old_values = list(self.store.values)
        accepted, reason = self.store.set(name, decode_value(param_type, raw), self.commander.armed, type_name)
        if accepted and name == "RATE_ATT_HZ":  # lockstep: it must also tick on the simulator's sensor steps
            reason = self.loop.loop_rate_problem(self.store.values[index])
            if reason:
                accepted, self.store.values[index] = False, old_values[index]
        if accepted and name == "CTRL_SEL" and not self.lockstep:
            reason = LOCKSTEP_ONLY.get(self.store.controller)
            if reason:
                accepted, self.store.values[index] = False, old_values[index]
        if accepted and self.store.values != old_values:
            reason = self.apply(PARAMETERS[index], old_values[index])
            if reason:
                self.store.values[index] = old_values[index]
        if reason:
            self.telemetry.statustext(SEVERITY_WARNING, f"param refused: {reason}", link=link)
        self.send_value(link, index)

    # -- applying ------------------------------------------------------------------------------------

    def apply(self, spec: ParamSpec, old_value) -> str | None:
        """Make the stored values take effect (between ticks); a reason if that failed.

        A design built off the tick (DESIGNED_OFF_TICK) commits nothing until it has built:
        if it fails, only this parameter goes back to ``old_value``, and the loop rates, the
        setup and the pipelines stay as they were."""
        if spec.yaml_key.startswith("service."):
            self.commander.params = self.store.service_params()
            return None
        if spec.yaml_key.startswith("lqr.") and self.store.controller not in LQR_USERS:
            return None  # only these pipelines use them; one is built when CTRL_SEL selects it
        params = self.store.flight_params()
        controller = self.store.controller
        rates_changed = spec.yaml_key.startswith("rates_hz.")
        airframe = self.setup.airframe
        try:
            fallback = build_pipeline("pd", airframe, params)
            if controller not in DESIGNED_OFF_TICK:
                pipeline = build_pipeline(controller, airframe, params)
        except Exception as exc:  # noqa: BLE001 - a design that does not build is refused
            return f"{spec.name16}: {exc}"
        self.generation += 1

        def commit(new_pipeline) -> None:
            self.setup = replace(self.setup, params=params)
            if rates_changed:
                self.loop.set_attitude_rate(params.rates.attitude_hz)
            self.loop.use_pipelines(new_pipeline, fallback)
            self.controller = controller
            # What the new design built (and any solver it imported) joins the start-up heap
            # out of the collector's reach (flightctl.mavlink.eventloop.freeze_startup_heap); no
            # collection here, on the loop's thread.
            gc.freeze()

        if controller not in DESIGNED_OFF_TICK:
            commit(pipeline)
            return None
        self._build_off_tick(controller, params, spec, old_value, commit)
        return None

    def _build_off_tick(self, controller: str, params: FlightParams, spec: ParamSpec, old_value, commit) -> None:
        generation = self.generation
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(None, build_pipeline, controller, self.setup.airframe, params)

        def done(fut: asyncio.Future) -> None:  # in the loop thread, between ticks
            if generation != self.generation:
                return  # a newer build overtook this one
            exc = fut.exception()
            index = PARAMETERS.index(spec)
            t = self.telemetry
            if exc is not None:
                self.store.values[index] = old_value  # sets made meanwhile stay
                t.statustext(SEVERITY_WARNING, f"param refused: {spec.name16}: {controller} design failed: {exc}")
                for link in t.links:
                    self.send_value(link, index)
                return
            commit(fut.result())
            t.statustext(SEVERITY_INFO,
                         f"{controller} gains recomputed" if controller == "lqr" else f"{controller} ready")

        future.add_done_callback(done)
        self.pending = future
