"""The MAVLink parameter protocol: one table of parameters, a pure store, thin plumbing.

* :data:`PARAMETERS` is the one table: MAVLink name (at most 16 characters, PX4's name where
  PX4 has one), the key in the params YAML (or ``service.<field>`` for the commander's
  :class:`ServiceParams`), MAVLink type, unit, declared range, description, and whether it
  is read-only while armed. A parameter's index is its position in the table, so indices
  are stable across runs and releases that only append.
* :class:`ParameterStore` holds the current values (initialised from the Setup and
  ServiceParams in force) and validates sets (range, type, armed, cross-checks) without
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

Encoding: INT32 values travel bytewise in the float's 4 bytes (PX4's
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE; MAVProxy decodes it that way for autopilot
PX4, as does MAVSDK). A PARAM_SET whose ``param_type`` is not the parameter's type is
refused. Refusals (range, type, read-only while armed) echo the unchanged value and send a
STATUSTEXT saying why. An unknown name (set or read) gets a STATUSTEXT and no PARAM_VALUE,
as PX4 does: an echo under a name that does not exist would make a ground station list it.
"""

from __future__ import annotations

import asyncio
import gc
import math
import struct
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from flightctl.controllers.registry import REGISTRY, by_ctrl_sel
from flightctl.params import FlightParams, Rates
from flightctl.service.commander import SEVERITY_INFO, SEVERITY_WARNING, ServiceParams

if TYPE_CHECKING:
    from flightctl.params import Setup

MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32 = 6, 9
TYPE_CODES = {"INT32": MAV_PARAM_TYPE_INT32, "REAL32": MAV_PARAM_TYPE_REAL32}
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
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


@dataclass(frozen=True)
class ParamSpec:
    name16: str  # MAVLink param_id
    yaml_key: str  # dotted key in the params YAML, [i] for a vector entry; service.<ServiceParams field>
    type: str  # 'REAL32' | 'INT32'
    unit: str
    minimum: float
    maximum: float
    description: str
    read_only_when_armed: bool = False


def _axes(prefix: str, key: str, axes: str, unit: str, lo: float, hi: float, what: str) -> tuple[ParamSpec, ...]:
    return tuple(
        ParamSpec(f"{prefix}_{a}", f"{key}[{i}]", "REAL32", unit, lo, hi, f"{what}, {a.lower()}")
        for i, a in enumerate(axes.split())
    )


_Q_NAMES = "X Y Z R P YW VX VY VZ WR WP WY".split()  # seed 000 order: x y z roll pitch yaw, rates
_R_NAMES = "T R P Y".split()  # thrust, roll, pitch, yaw torque

#: The parameter table. Index = position. Append only, so indices stay stable.
PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("MIS_TAKEOFF_ALT", "service.takeoff_alt_m", "REAL32", "m", 0.2, 10.0,
              "Takeoff altitude used when NAV_TAKEOFF gives NaN (MAVSDK)"),
    ParamSpec("COM_OF_LOSS_T", "service.offboard_loss_timeout_s", "REAL32", "s", 0.1, 10.0,
              "Offboard setpoint loss timeout before HOLD"),
    ParamSpec("COM_OBL_LAND_T", "service.offboard_loss_land_after_s", "REAL32", "s", 0.0, 60.0,
              "After offboard loss, hold this long, then LAND"),
    ParamSpec("COM_DISARM_LAND", "service.disarm_after_land_s", "REAL32", "s", 0.0, 10.0,
              "Auto-disarm this long after landing"),
    *_axes("PD_POS_KP", "pd.position_kp", "X Y Z", "1/s^2", 0.0, 100.0, "PD position P gain"),
    *_axes("PD_POS_KD", "pd.position_kd", "X Y Z", "1/s", 0.0, 50.0, "PD position D gain"),
    *_axes("PD_ATT_KP", "pd.attitude_kp", "R P Y", "1/s^2", 0.0, 5000.0, "PD attitude P gain"),
    *_axes("PD_ATT_KD", "pd.attitude_kd", "R P Y", "1/s", 0.0, 500.0, "PD attitude D gain"),
    *(ParamSpec(f"LQR_Q_{n}", f"lqr.q_diag[{i}]", "REAL32", "", 0.0, 1.0e6, f"LQR state weight Q[{i}]")
      for i, n in enumerate(_Q_NAMES)),
    *(ParamSpec(f"LQR_R_{n}", f"lqr.r_diag[{i}]", "REAL32", "", 1.0e-6, 1.0e6, f"LQR input weight R[{i}]")
      for i, n in enumerate(_R_NAMES)),
    *_axes("INT_KI", "integral.ki", "X Y Z", "1/s^3", 0.0, 100.0, "Integral gain (every controller)"),
    ParamSpec("CTRL_SEL", "controller", "INT32", "", 0, len(CONTROLLER_CHOICES) - 1,
              "Controller: " + ", ".join(f"{i} {name}" for i, name in enumerate(CONTROLLER_CHOICES)),
              read_only_when_armed=True),
    ParamSpec("RATE_ATT_HZ", "rates_hz.attitude", "INT32", "Hz", 50, 1000,
              "Attitude loop rate; divides physics, multiple of position", read_only_when_armed=True),
    ParamSpec("RATE_POS_HZ", "rates_hz.position", "INT32", "Hz", 10, 1000,
              "Position loop rate; divides the attitude rate", read_only_when_armed=True),
    ParamSpec("TILT_MAX_DEG", "tilt_max_deg", "REAL32", "deg", 5.0, 80.0, "Tilt cone of the position loops"),
    ParamSpec("GF_MAX_HOR_DIST", "service.geofence_max_hor_dist_m", "REAL32", "m", 0.0, 10000.0,
              "Geofence radius around home, 0 off"),
    ParamSpec("GF_MAX_VER_DIST", "service.geofence_max_ver_dist_m", "REAL32", "m", 0.0, 10000.0,
              "Geofence height above home, 0 off"),
    *_axes("LK_POS_KP", "luukkonen_pd.position_kp", "X Y Z", "1/s^2", 0.0, 100.0, "Luukkonen position P"),
    *_axes("LK_POS_KD", "luukkonen_pd.position_kd", "X Y Z", "1/s", 0.0, 50.0, "Luukkonen position D"),
    *_axes("LK_POS_KDD", "luukkonen_pd.position_kdd", "X Y Z", "", 0.0, 2.0, "Luukkonen accel feed-forward"),
    *_axes("LK_ATT_KP", "luukkonen_pd.attitude_kp", "R P Y", "1/s^2", 0.0, 5000.0, "Luukkonen attitude P"),
    *_axes("LK_ATT_KD", "luukkonen_pd.attitude_kd", "R P Y", "1/s", 0.0, 500.0, "Luukkonen attitude D"),
    *_axes("SE3_KX", "se3.kx", "X Y Z", "1/s^2", 0.0, 200.0, "SE(3) position gain"),
    *_axes("SE3_KV", "se3.kv", "X Y Z", "1/s", 0.0, 100.0, "SE(3) velocity gain"),
    *_axes("SE3_KR", "se3.kR", "R P Y", "1/s^2", 0.0, 5000.0, "SE(3) attitude gain"),
    *_axes("SE3_KW", "se3.kOmega", "R P Y", "1/s", 0.0, 500.0, "SE(3) body-rate gain"),
    ParamSpec("COM_DL_LOSS_T", "service.datalink_loss_timeout_s", "INT32", "s", 5, 300,
              "Ground-station heartbeat loss time before NAV_DLL_ACT (PX4: int, 5..300)"),
    ParamSpec("NAV_DLL_ACT", "service.datalink_loss_action", "INT32", "", 0, 3,
              "Ground-station loss action: 0 none, 1 hold, 2 return, 3 land"),
    ParamSpec("GF_ACTION", "service.geofence_action", "INT32", "", 0, 5,
              "Geofence breach: 0 none, 1 warn, 2 hold then land, 3 return, 5 land"),
    ParamSpec("GF_LAND_T", "service.geofence_land_after_s", "REAL32", "s", -1.0, 600.0,
              "After a geofence hold, land after this long; negative holds"),
    ParamSpec("COM_DISARM_PRFLT", "service.disarm_preflight_s", "REAL32", "s", -1.0, 600.0,
              "Disarm if no takeoff this long after arming; <= 0 off"),
)

#: YAML vector key -> (FlightParams field, field of that sub-dataclass).
_VECTORS = {
    "pd.position_kp": ("pd_position", "kp"), "pd.position_kd": ("pd_position", "kd"),
    "pd.attitude_kp": ("pd_attitude", "kp"), "pd.attitude_kd": ("pd_attitude", "kd"),
    "lqr.q_diag": ("lqr", "q_diag"), "lqr.r_diag": ("lqr", "r_diag"), "integral.ki": ("integral", "ki"),
    "luukkonen_pd.position_kp": ("luukkonen", "position_kp"), "luukkonen_pd.position_kd": ("luukkonen", "position_kd"),
    "luukkonen_pd.position_kdd": ("luukkonen", "position_kdd"),
    "luukkonen_pd.attitude_kp": ("luukkonen", "attitude_kp"), "luukkonen_pd.attitude_kd": ("luukkonen", "attitude_kd"),
    "se3.kx": ("se3", "kx"), "se3.kv": ("se3", "kv"), "se3.kR": ("se3", "kR"), "se3.kOmega": ("se3", "kOmega"),
}

_BY_NAME = {spec.name16: i for i, spec in enumerate(PARAMETERS)}


def _split(yaml_key: str) -> tuple[str, int]:
    base, _, rest = yaml_key.partition("[")
    return base, int(rest[:-1])


def encode_value(spec: ParamSpec, value: float | int) -> float:
    """The PARAM_VALUE/PARAM_SET float: REAL32 as is, INT32 bytewise (PX4)."""
    if spec.type == "INT32":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(param_type: int, raw: float) -> float | int:
    """A PARAM_SET's value as its declared ``param_type`` says (INT32 bytewise)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", raw))[0]
    return raw


def _float32(value: float) -> float:
    try:
        return struct.unpack("<f", struct.pack("<f", value))[0]
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def check_value(spec: ParamSpec, value) -> tuple[float | int | None, str | None]:
    """``value`` as ``spec`` stores it (REAL32 rounded to float32), or ``(None, reason)``:
    type, finiteness, declared range, and the rules that concern this value alone."""
    name = spec.name16
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None, f"{name}: not a number"
    if spec.type == "INT32":
        if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            return None, f"{name}: must be an integer"
        value = int(value)
        low, high = spec.minimum, spec.maximum
    else:
        value = _float32(float(value))
        if not math.isfinite(value):
            return None, f"{name}: not finite"
        # the bounds as a ground station sees them: float32(1e-6) is a hair under 1e-6
        low, high = _float32(spec.minimum), _float32(spec.maximum)
    if not low <= value <= high:
        return None, f"{name} {value:g} outside {spec.minimum:g}..{spec.maximum:g}"
    if name == "GF_ACTION" and value == 4:
        return None, "GF_ACTION 4 (terminate) is not supported"
    return value, None


class ParameterStore:
    """Current parameter values and the rules for changing them. Pure: no I/O."""

    def __init__(self, setup: Setup, service: ServiceParams, controller: str = "pd") -> None:
        self.setup = setup
        self.base_service = service
        self.values: list[float | int] = [self._initial(spec, setup.params, service, controller) for spec in PARAMETERS]

    @staticmethod
    def _initial(spec: ParamSpec, p: FlightParams, service: ServiceParams, controller: str) -> float | int:
        key = spec.yaml_key
        if key.startswith("service."):
            value = getattr(service, key[8:])
            return int(value) if spec.type == "INT32" else float(value)
        if key == "controller":
            return CONTROLLER_CHOICES.index(controller) if controller in CONTROLLER_CHOICES else 0
        if key == "rates_hz.attitude":
            return int(round(p.rates.attitude_hz))
        if key == "rates_hz.position":
            return int(round(p.rates.position_hz))
        if key == "tilt_max_deg":
            return math.degrees(p.tilt_max_rad)
        base, i = _split(key)
        section, field = _VECTORS[base]
        return float(getattr(getattr(p, section), field)[i])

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
        reason = self._cross_check(name, value)
        if reason:
            return None, reason
        return value, None

    def _cross_check(self, name: str, value) -> str | None:
        physics = self.setup.params.rates.physics_hz
        if name == "RATE_ATT_HZ":
            if abs(physics / value - round(physics / value)) > 1e-9:
                return f"RATE_ATT_HZ must divide physics {physics:g} Hz"
            position = self.get("RATE_POS_HZ")
            if position > value or value % position:
                return f"RATE_ATT_HZ must be a multiple of RATE_POS_HZ {position}"
        if name == "RATE_POS_HZ":
            attitude = self.get("RATE_ATT_HZ")
            if value > attitude or attitude % value:
                return f"RATE_POS_HZ must divide RATE_ATT_HZ {attitude}"
        return None

    def set(self, name: str, value, armed: bool, param_type: str | None = None) -> tuple[bool, str | None]:
        """Set ``name`` if the range, type (``param_type`` as sent, if given), armed state
        and cross-checks allow it: ``(accepted, reason refused)``."""
        stored, reason = self.check(name, value, armed, param_type)
        if reason is not None:
            return False, reason
        self.values[_BY_NAME[name]] = stored  # type: ignore[assignment]
        return True, None

    # -- parameter dataclasses from the values ------------------------------------------------------

    def flight_params(self) -> FlightParams:
        p = self.setup.params
        vectors: dict[str, list[float]] = {}
        for spec, value in zip(PARAMETERS, self.values):
            base = spec.yaml_key.partition("[")[0]
            if base in _VECTORS:
                section, field = _VECTORS[base]
                vec = vectors.setdefault(base, list(getattr(getattr(p, section), field)))
                vec[_split(spec.yaml_key)[1]] = float(value)
        sections: dict[str, dict[str, tuple[float, ...]]] = {}
        for base, vec in vectors.items():
            section, field = _VECTORS[base]
            sections.setdefault(section, {})[field] = tuple(vec)
        changes = {section: replace(getattr(p, section), **fields) for section, fields in sections.items()}
        return replace(
            p,
            rates=Rates(p.rates.physics_hz, float(self.get("RATE_ATT_HZ")), float(self.get("RATE_POS_HZ"))),
            tilt_max_rad=math.radians(float(self.get("TILT_MAX_DEG"))),
            **changes,
        )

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
        """Bumpless swap: ``new`` continues the motor-lag model state and the integral of ``old``."""
        new.carry_state_from(old)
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
