"""The MAVLink parameter protocol: a table of parameters generated from their declarations, a
pure store, thin plumbing.

* :data:`PARAMETERS` is the MAVLink table: one :class:`ParamSpec` per MAVLink parameter (a
  vector's entries each), generated from the declarations (:mod:`flightctl.core.paramspec`)
  of the gains file's sections (:func:`flightctl.params.gains_sections`), the commander's
  ``service:`` section (:data:`~flightctl.service.commander.SERVICE_SECTION`) and the daemon's
  ``controller:`` key (:data:`CONTROLLER_PARAM`): MAVLink name, YAML key, type, unit, range,
  description and whether it is read-only while armed come from there. A parameter's index
  is its position, in the order of :data:`MAVLINK_ORDER`, so indices are stable across runs
  and releases that only append.
* :class:`ParameterStore` holds the current values (initialised from the Setup and
  ServiceParams in force) and validates sets (type, the declared range, read-only while
  armed, the value rule such as R > 0, and the rules across keys the file loader runs: rates
  that divide, the MPCs' solve rates) without
  touching anything else; :meth:`ParameterStore.flight_params` and
  :meth:`ParameterStore.service_params` turn the values back into new (frozen) parameter
  dataclasses with :func:`dataclasses.replace`.
* :class:`ParameterService` answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name or
  index) and PARAM_SET for the daemon, and applies accepted changes.

Applying a change, never mid-tick: the service runs inside ``Daemon.on_gcs_message``, in the
asyncio loop, which only runs between control ticks (lockstep ticks run in the simulator
frame handler, real-time ticks are handed to the same loop). Commander parameters replace
``commander.params`` whole. Flight parameters build a whole new pipeline with
:func:`flightctl.controllers.pipeline.build_pipeline` and swap ``daemon.pipeline`` in one assignment; the
motor-lag model state and the integral are carried over so the swap is bumpless. For the
LQR the build solves the Riccati equation (a few ms), so it runs in the loop's default
executor (off the tick) and the finished pipeline is swapped in by a done-callback that runs
in the loop thread, again between ticks; a generation counter drops a build that a newer one
has overtaken. The PD attitude fallback (attitude setpoints) is rebuilt alongside.

Encoding (:mod:`flightctl.mavlink.param_values`): INT32 values travel bytewise in the
float's 4 bytes. A PARAM_SET whose ``param_type`` is not the parameter's type is refused.
Refusals (range, type, read-only while armed, a rule) echo the unchanged value and send a
STATUSTEXT saying why. An unknown name (set or read) gets a STATUSTEXT and no PARAM_VALUE,
as PX4 does: an echo under a name that does not exist would make a ground station list it.
"""

from __future__ import annotations

import asyncio
import gc
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from flightctl.controllers.registry import REGISTRY, by_ctrl_sel
from flightctl.core.paramspec import CHOICE, INT, Param, SectionSpec, attributes_fed, build, declared, flatten, \
    float32, rule_violations
from flightctl.mavlink.param_values import (  # noqa: F401 - the protocol's encoding, re-exported for the service
    INT32_MAX,
    INT32_MIN,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    TYPE_CODES,
    decode_value,
    encode_value,
)
from flightctl.params import FlightParams, gains_sections
from flightctl.service.commander import SERVICE_SECTION, SEVERITY_INFO, SEVERITY_WARNING, ServiceParams

if TYPE_CHECKING:
    from flightctl.params import Setup

#: CTRL_SEL's values, in order, from the controller table (each row's ``ctrl_sel``).
CONTROLLER_CHOICES = tuple(by_ctrl_sel()[i] for i in sorted(by_ctrl_sel()))
if CONTROLLER_CHOICES != tuple(by_ctrl_sel()[i] for i in range(len(CONTROLLER_CHOICES))):
    raise RuntimeError(f"CTRL_SEL values must be 0..n-1 without gaps: {by_ctrl_sel()}")
#: Controllers whose build solves a design problem (Riccati, a QP's setup: milliseconds to
#: tens of them): built in the executor and swapped in whole when done, never on a tick.
DESIGNED_OFF_TICK = tuple(name for name, spec in REGISTRY.items() if spec.designed_off_tick)
#: Pipelines built from the ``lqr:`` weights (the MPCs' fallback is the hover LQR).
LQR_USERS = tuple(name for name, spec in REGISTRY.items() if spec.uses_lqr_weights)
#: Controllers the real-time loop cannot run: a solve longer than the attitude period would
#: stall it (lockstep is fine: the simulator waits for each answer).
LOCKSTEP_ONLY = {name: spec.lockstep_only for name, spec in REGISTRY.items() if spec.lockstep_only}

#: The daemon's ``controller:`` key: a name in a file, its CTRL_SEL value over MAVLink.
CONTROLLER_PARAM = Param(
    "controller", CHOICE, "", "The controller flightctl serve flies; over MAVLink its CTRL_SEL value: "
    + ", ".join(f"{i} {name}" for i, name in enumerate(CONTROLLER_CHOICES)),
    choices=CONTROLLER_CHOICES, mavlink=("CTRL_SEL",), read_only_when_armed=True)
#: The keys of a gains file that only ``flightctl serve`` reads (:mod:`flightctl.service.param_yaml`).
DAEMON_SECTIONS = (SectionSpec("", "The controller flightctl serve starts with (optional).", (CONTROLLER_PARAM,)),
                   SERVICE_SECTION)

#: MAVLink indices: a parameter's index is its position in this list (a vector's entries in
#: order). Append only: ground stations' saved parameter files, and scripts that read by
#: index, depend on it.
MAVLINK_ORDER = (
    "service.takeoff_alt_m", "service.offboard_loss_timeout_s", "service.offboard_loss_land_after_s",
    "service.disarm_after_land_s", "pd.position_kp", "pd.position_kd", "pd.attitude_kp", "pd.attitude_kd",
    "lqr.q_diag", "lqr.r_diag", "integral.ki", "controller", "rates_hz.attitude", "rates_hz.position",
    "tilt_max_deg", "service.geofence_max_hor_dist_m", "service.geofence_max_ver_dist_m",
    "luukkonen_pd.position_kp", "luukkonen_pd.position_kd", "luukkonen_pd.position_kdd",
    "luukkonen_pd.attitude_kp", "luukkonen_pd.attitude_kd", "se3.kx", "se3.kv", "se3.kR", "se3.kOmega",
    "service.datalink_loss_timeout_s", "service.datalink_loss_action", "service.geofence_action",
    "service.geofence_land_after_s", "service.disarm_preflight_s",
)


@dataclass(frozen=True)
class ParamSpec:
    """One MAVLink parameter: a row of the table, generated from its declaration ``param``."""

    name16: str  # MAVLink param_id
    yaml_key: str  # dotted key in the params YAML, [i] for a vector entry; service.<ServiceParams field>
    type: str  # 'REAL32' | 'INT32'
    unit: str
    minimum: float
    maximum: float
    description: str
    read_only_when_armed: bool = False
    param: Param | None = field(default=None, compare=False, repr=False)  # the declaration


def _declarations() -> dict[str, Param]:
    """The declared parameters a ground station sees, by dotted key."""
    return {key: p for key, p in declared((*gains_sections(), *DAEMON_SECTIONS)).items() if p.mavlink}


def _table(order: tuple[str, ...]) -> tuple[ParamSpec, ...]:
    exposed = _declarations()
    unlisted = sorted(set(exposed) - set(order))
    unknown = sorted(set(order) - set(exposed))
    if unlisted or unknown or len(set(order)) != len(order):
        raise RuntimeError(f"MAVLINK_ORDER must list each declared MAVLink parameter once: not listed {unlisted}, "
                           f"not declared {unknown}")
    rows = []
    for key in order:
        param = exposed[key]
        mavlink_range = param.mavlink_range
        type_name = "INT32" if param.type in (INT, CHOICE) else "REAL32"
        for i, name in enumerate(param.mavlink):
            rows.append(ParamSpec(
                name, f"{key}[{i}]" if param.length else key, type_name, param.unit, mavlink_range.minimum,
                mavlink_range.maximum, f"{param.description}, {param.entries[i]}" if param.entries else
                param.description, param.read_only_when_armed, param))
    return tuple(rows)


#: The parameter table. Index = position. Append only, so indices stay stable.
PARAMETERS: tuple[ParamSpec, ...] = _table(MAVLINK_ORDER)

_BY_NAME = {spec.name16: i for i, spec in enumerate(PARAMETERS)}
#: Dotted key -> MAVLink name, for a refusal's wording (a key no ground station sees keeps its key).
_NAME_OF_KEY = {spec.yaml_key: spec.name16 for spec in PARAMETERS}


def _split(yaml_key: str) -> tuple[str, int | None]:
    base, _, rest = yaml_key.partition("[")
    return base, (int(rest[:-1]) if rest else None)


_float32 = float32


def check_value(spec: ParamSpec, value) -> tuple[float | int | None, str | None]:
    """``value`` as ``spec`` stores it (REAL32 rounded to float32), or ``(None, reason)``:
    type, finiteness, declared range (the declaration's own check, which the file loader makes
    too), and the values the declaration refuses within its range (GF_ACTION 4)."""
    name = spec.name16
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None, f"{name}: not a number"
    if spec.type == "INT32":
        if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            return None, f"{name}: must be an integer"
        value = int(value)
    else:
        value = _float32(float(value))
        if not math.isfinite(value):
            return None, f"{name}: not finite"
    param = spec.param
    if param is None:  # a row made by hand: its own bounds
        outside = not spec.minimum <= value <= spec.maximum
        unsupported = None
    else:
        outside = (param.mavlink_range.violation(value) if param.type == CHOICE else param.range_violation(value))
        unsupported = param.unsupported_violation(value)
    if outside:
        return None, f"{name} {value:g} outside {spec.minimum:g}..{spec.maximum:g}"
    if unsupported:
        return None, f"{name} {unsupported}"
    return value, None


def mavlink_name(key: str) -> str:
    """How a refusal calls the parameter at dotted ``key``: its MAVLink name if it has one."""
    return _NAME_OF_KEY.get(key, key)


class ParameterStore:
    """Current parameter values and the rules for changing them. Pure: no I/O."""

    def __init__(self, setup: Setup, service: ServiceParams, controller: str = "pd") -> None:
        self.setup = setup
        self.base_service = service
        #: every gains, service and controller value by dotted key, as the files write them
        self._initial_values = {
            **flatten(gains_sections(), setup.params),
            **flatten((SERVICE_SECTION,), service),
            "controller": CONTROLLER_CHOICES.index(controller) if controller in CONTROLLER_CHOICES else 0,
        }
        self.values: list[float | int] = [self._initial(spec) for spec in PARAMETERS]

    def _initial(self, spec: ParamSpec) -> float | int:
        base, i = _split(spec.yaml_key)
        value = self._initial_values[base]
        value = value[i] if i is not None else value
        return int(value) if spec.type == "INT32" else float(value)

    def document(self, change: tuple[int, float | int] | None = None) -> dict[str, object]:
        """Every value by dotted key: the initial ones with the store's values (and ``change``,
        ``(index, value)``, if given) put where their ``yaml_key`` says."""
        doc = dict(self._initial_values)
        values = list(self.values)
        if change is not None:
            values[change[0]] = change[1]
        for spec, value in zip(PARAMETERS, values):
            base, i = _split(spec.yaml_key)
            if i is None:
                doc[base] = value
            else:
                vector = list(doc[base])  # type: ignore[arg-type]
                vector[i] = value
                doc[base] = tuple(vector)
        return doc

    # -- lookup ----------------------------------------------------------------------------------

    @staticmethod
    def index_of(name: str) -> int | None:
        return _BY_NAME.get(name)

    @staticmethod
    def spec(name: str) -> ParamSpec:
        return PARAMETERS[_BY_NAME[name]]

    def get(self, name: str) -> float | int:
        return self.values[_BY_NAME[name]]

    def __len__(self) -> int:
        return len(PARAMETERS)

    @property
    def controller(self) -> str:
        return CONTROLLER_CHOICES[int(self.get("CTRL_SEL"))]

    # -- changing ----------------------------------------------------------------------------------

    def check(self, name: str, value, armed: bool, param_type: str | None = None) -> tuple[float | int | None, str | None]:
        """The value as it would be stored, or ``(None, reason)`` if the set is refused."""
        index = _BY_NAME.get(name)
        if index is None:
            return None, f"unknown parameter {name}"
        spec = PARAMETERS[index]
        if param_type is not None and param_type != spec.type:
            return None, f"{name}: wrong type {param_type}, is {spec.type}"
        value, reason = check_value(spec, value)
        if reason:
            return None, reason
        if spec.read_only_when_armed and armed:
            return None, f"{name} is read-only while armed"
        reason = self._rules(index, value)
        if reason:
            return None, reason
        return value, None

    def _rules(self, index: int, value) -> str | None:
        """The declared rules the set would break: the parameter's value rule (on the whole
        vector it is an entry of), then every rule across keys that reads it, the file loader's."""
        spec = PARAMETERS[index]
        key = _split(spec.yaml_key)[0]
        doc = self.document((index, value))
        if spec.param is not None and spec.param.rule is not None:
            message = spec.param.rule(doc[key])
            if message:
                return f"{spec.name16}: {message}"
        rules = [r for s in gains_sections() for r in s.rules if key in r.keys]
        for at, message in rule_violations(rules, doc, mavlink_name):
            return f"{mavlink_name(at)} {message}"
        return None

    def set(self, name: str, value, armed: bool, param_type: str | None = None) -> tuple[bool, str | None]:
        """Set ``name`` if the range, type (``param_type`` as sent, if given), armed state
        and rules allow it: ``(accepted, reason refused)``."""
        stored, reason = self.check(name, value, armed, param_type)
        if reason is not None:
            return False, reason
        self.values[_BY_NAME[name]] = stored  # type: ignore[assignment]
        return True, None

    # -- parameter dataclasses from the values ------------------------------------------------------

    def flight_params(self) -> FlightParams:
        """The setup's flight parameters with the store's values: each settings object that a
        changed value feeds is built anew from the declarations, the others are kept as they are."""
        doc = self.document()
        changed = [k for k, v in doc.items() if v != self._initial_values[k]]
        sections = gains_sections()
        return replace(self.setup.params, **build(sections, doc, only=attributes_fed(sections, changed)))

    def service_params(self) -> ServiceParams:
        fields = {spec.yaml_key[8:]: (int(v) if spec.type == "INT32" else float(v))
                  for spec, v in zip(PARAMETERS, self.values) if spec.yaml_key.startswith("service.")}
        return replace(self.base_service, **fields)


assert all(len(s.name16) <= 16 for s in PARAMETERS) and len(_BY_NAME) == len(PARAMETERS)


# -- MAVLink plumbing -------------------------------------------------------------------------------

PARAM_REQUEST_READ, PARAM_REQUEST_LIST, PARAM_SET = 20, 21, 23
PARAM_MESSAGE_IDS = frozenset({PARAM_REQUEST_READ, PARAM_REQUEST_LIST, PARAM_SET})


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("utf-8", "replace")
    return raw.split("\x00", 1)[0].strip()


class ParameterService:
    """The parameter protocol for one :class:`~flightctl.service.daemon.Daemon`."""

    def __init__(self, daemon) -> None:
        self.daemon = daemon
        self.store = ParameterStore(daemon.setup, daemon.commander.params, daemon.options.controller)
        self.generation = 0  # pipeline builds started; only the newest may swap in
        self.pending: asyncio.Future | None = None

    # -- messages ------------------------------------------------------------------------------------

    def handle(self, link, msg) -> bool:
        """Answer a parameter message; False if ``msg`` is not one."""
        mid = msg.get_msgId()
        if mid not in PARAM_MESSAGE_IDS:
            return False
        if not self.daemon._for_us(msg):
            return True
        if mid == PARAM_REQUEST_LIST:
            link.send_many(self.value_message(link, index) for index in range(len(PARAMETERS)))
        elif mid == PARAM_REQUEST_READ:
            if msg.param_index >= 0:
                if msg.param_index < len(PARAMETERS):
                    self.send_value(link, msg.param_index)
                else:
                    self.daemon.statustext(SEVERITY_WARNING, f"no parameter index {msg.param_index}", link=link)
            else:
                name = _param_id(msg.param_id)
                index = self.store.index_of(name)
                if index is None:
                    self.daemon.statustext(SEVERITY_WARNING, f"unknown parameter {name}", link=link)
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
            self.daemon.statustext(SEVERITY_WARNING, f"unknown parameter {name}", link=link)
            return
        type_name = {v: k for k, v in TYPE_CODES.items()}.get(param_type, f"type {param_type}")
        old_values = list(self.store.values)
        accepted, reason = self.store.set(name, decode_value(param_type, raw), self.daemon.commander.armed, type_name)
        if accepted and name == "RATE_ATT_HZ":  # lockstep: it must also tick on the simulator's sensor steps
            reason = self.daemon.loop_rate_problem(self.store.values[index])
            if reason:
                accepted, self.store.values[index] = False, old_values[index]
        if accepted and name == "CTRL_SEL" and not self.daemon.options.lockstep:
            reason = LOCKSTEP_ONLY.get(self.store.controller)
            if reason:
                accepted, self.store.values[index] = False, old_values[index]
        if accepted and self.store.values != old_values:
            reason = self.apply(PARAMETERS[index], old_values[index])
            if reason:
                self.store.values[index] = old_values[index]
        if reason:
            self.daemon.statustext(SEVERITY_WARNING, f"param refused: {reason}", link=link)
        self.send_value(link, index)

    # -- applying ------------------------------------------------------------------------------------

    def apply(self, spec: ParamSpec, old_value) -> str | None:
        """Make the stored values take effect (between ticks); a reason if that failed.

        A design built off the tick (DESIGNED_OFF_TICK) commits nothing until it has built:
        if it fails, only this parameter goes back to ``old_value``, and the loop rates, the
        setup and the pipelines stay as they were."""
        d = self.daemon
        if spec.yaml_key.startswith("service."):
            d.commander.params = self.store.service_params()
            return None
        if spec.yaml_key.startswith("lqr.") and self.store.controller not in LQR_USERS:
            return None  # only these pipelines use them; one is built when CTRL_SEL selects it
        params = self.store.flight_params()
        controller = self.store.controller
        rates_changed = spec.yaml_key.startswith("rates_hz.")
        from flightctl.controllers.pipeline import build_pipeline

        try:
            fallback = build_pipeline("pd", d.airframe, params)
            if controller not in DESIGNED_OFF_TICK:
                pipeline = build_pipeline(controller, d.airframe, params)
        except Exception as exc:  # noqa: BLE001 - a design that does not build is refused
            return f"{spec.name16}: {exc}"
        self.generation += 1

        def commit(new_pipeline) -> None:
            d.setup = replace(d.setup, params=params)
            d.attitude_fallback = self._carry_over(d.attitude_fallback, fallback)
            if rates_changed:
                self._apply_rates(params)
            d.pipeline = self._carry_over(d.pipeline, new_pipeline)
            d.options.controller = controller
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
        from flightctl.controllers.pipeline import build_pipeline

        d = self.daemon
        generation = self.generation
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(None, build_pipeline, controller, d.airframe, params)

        def done(fut: asyncio.Future) -> None:  # in the loop thread, between ticks
            if generation != self.generation:
                return  # a newer build overtook this one
            exc = fut.exception()
            index = PARAMETERS.index(spec)
            if exc is not None:
                self.store.values[index] = old_value  # sets made meanwhile stay
                d.statustext(SEVERITY_WARNING, f"param refused: {spec.name16}: {controller} design failed: {exc}")
                for link in d.links:
                    self.send_value(link, index)
                return
            commit(fut.result())
            d.statustext(SEVERITY_INFO, f"{controller} gains recomputed" if controller == "lqr" else f"{controller} ready")

        future.add_done_callback(done)
        self.pending = future

    @staticmethod
    def _carry_over(old, new):
        """Bumpless swap: keep the motor-lag model state and the integral of ``old``."""
        if type(old.lag) is type(new.lag) and old.lag._decay == new.lag._decay:
            new.lag._w_hat = list(old.lag._w_hat)
        new.last_wrench = old.last_wrench
        if hasattr(old.controller, "acceleration_m_s2") and "acceleration_m_s2" in vars(new.controller):
            new.controller.acceleration_m_s2 = old.controller.acceleration_m_s2
            new.controller._t_prev = old.controller._t_prev
        return new

    def _apply_rates(self, params: FlightParams) -> None:
        """New loop rates (disarmed only): the lockstep tick grid, the loop statistics and, in
        real time, the ticker."""
        from flightctl.service.timing import LoopStats, PreciseTicker

        d = self.daemon
        d._attitude_hz = params.rates.attitude_hz  # the grid of the vehicle clock the lockstep loop ticks on
        d.check_loop_rate()
        d.attitude_stats = LoopStats("attitude", 1.0 / params.rates.attitude_hz)
        if d._ticker is not None:
            d._ticker.stop()
            d._ticker = PreciseTicker(params.rates.attitude_hz, asyncio.get_running_loop(), d.on_realtime_tick,
                                      d.attitude_stats)
            d._ticker.start()
