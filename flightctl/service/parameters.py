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
* The protocol itself (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET, and applying
  accepted changes) is :mod:`flightctl.service.param_protocol`.

Encoding: INT32 values travel bytewise in the float's 4 bytes (PX4's
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE; MAVProxy decodes it that way for autopilot
PX4, as does MAVSDK). A PARAM_SET whose ``param_type`` is not the parameter's type is
refused. Refusals (range, type, read-only while armed) echo the unchanged value and send a
STATUSTEXT saying why. An unknown name (set or read) gets a STATUSTEXT and no PARAM_VALUE,
as PX4 does: an echo under a name that does not exist would make a ground station list it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from flightctl.controllers.registry import REGISTRY, by_ctrl_sel
from flightctl.params import FlightParams, Rates
from flightctl.service.commander import ServiceParams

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
