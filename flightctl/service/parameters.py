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
* The protocol itself (PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET, and applying
  accepted changes) is :mod:`flightctl.service.param_protocol`.

Encoding (:mod:`flightctl.mavlink.param_values`): INT32 values travel bytewise in the
float's 4 bytes. A PARAM_SET whose ``param_type`` is not the parameter's type is refused.
Refusals (range, type, read-only while armed, a rule) echo the unchanged value and send a
STATUSTEXT saying why. An unknown name (set or read) gets a STATUSTEXT and no PARAM_VALUE,
as PX4 does: an echo under a name that does not exist would make a ground station list it.
"""

from __future__ import annotations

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
from flightctl.service.commander import SERVICE_SECTION, ServiceParams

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
