"""The parameter set as a params YAML file, both ways: what ``flightctl params save`` writes,
and the daemon's own two sections that ``flightctl serve --gains FILE`` reads back.

A saved file is a gains file (the schema of ``params/gains.yaml``, so
:func:`flightctl.params.load_flight_params` and ``flightctl fly --gains`` take it too) with
two more top-level keys that only the daemon reads, both optional in any gains file:

* ``controller:`` the controller's name (``CTRL_SEL``);
* ``service:`` the commander's parameters under their :class:`ServiceParams` field names
  (``takeoff_alt_m`` is ``MIS_TAKEOFF_ALT``, ``geofence_action`` is ``GF_ACTION``, ...).

Where each value goes is the parameter table's ``yaml_key``. Keys the table does not cover
(the physics rate, the lag compensation, integral limits, ...) are not parameters a vehicle
can be asked for; a saved file takes them from a base gains file and says so on their line.
The base may be an overlay (a preset): its ``base:`` is resolved and the saved file is whole.
REAL32 values travel as float32: each is written as the shortest decimal that is the same
float32, so a value that came from a YAML file (``8.0e-4``) goes back as it was written.

Pure: text in, text out; :mod:`flightctl.params_save` does the MAVLink and the file.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flightctl.params import flight_params_from_mapping
from flightctl.service.parameters import CONTROLLER_CHOICES, CONTROLLER_PARAM, PARAMETERS, ParamSpec, check_value
from flightctl.core.paramfile import ParamError, Section, apply_overrides, load_layered_mapping, parse_yaml

CONTROLLER_KEY, SERVICE_KEY = "controller", "service"
_SERVICE_SPECS = {spec.yaml_key[len(SERVICE_KEY) + 1:]: spec for spec in PARAMETERS
                  if spec.yaml_key.startswith(SERVICE_KEY + ".")}


# -- reading: the daemon's sections of a gains file --------------------------------------------------------


def daemon_settings(data: Mapping[str, Any], source: str) -> tuple[str | None, dict[str, float | int]]:
    """The optional ``controller:`` and ``service:`` sections of a gains mapping, validated
    by the parameter table's types and ranges: ``(controller or None, ServiceParams fields)``."""
    top = Section(source, data)
    controller = CONTROLLER_PARAM.read(top) if top.has(CONTROLLER_KEY) else None
    fields: dict[str, float | int] = {}
    if top.has(SERVICE_KEY):
        section = top.section(SERVICE_KEY)
        for key, spec in _SERVICE_SPECS.items():
            if section.has(key):
                value, reason = check_value(spec, section.raw(key))
                if reason:
                    raise section.error(key, f"{reason} ({spec.name16})")
                fields[key] = value  # type: ignore[assignment]
        section.finish()
    return controller, fields


def daemon_settings_from_file(path: str | Path, overrides: Iterable[str] = ()) -> tuple[str | None, dict]:
    """:func:`daemon_settings` of a gains file, with the ``--set`` overrides of its
    ``controller`` and ``service.*`` keys applied (the others are the gains loader's). An
    overlay's sections merge into its base's."""
    source = str(path)
    mine = [o for o in overrides if o.partition("=")[0].strip().split(".")[0] in (CONTROLLER_KEY, SERVICE_KEY)]
    return daemon_settings(apply_overrides(load_layered_mapping(path)[0], mine, source), source)


# -- writing: a parameter set into a gains mapping, and the mapping as commented YAML ---------------------


def float32_decimal(value: float) -> float:
    """The shortest decimal that is the same float32 as ``value`` (``0.0008`` for the
    float32 nearest 8e-4, not ``0.0007999999797903001``)."""
    return float(str(np.float32(value)))


def _path(yaml_key: str) -> tuple[list[str], int | None]:
    base, _, rest = yaml_key.partition("[")
    return base.split("."), (int(rest[:-1]) if rest else None)


def _yaml_value(spec: ParamSpec, value: float | int):
    if spec.yaml_key == CONTROLLER_KEY:
        return CONTROLLER_CHOICES[int(value)]
    return int(value) if spec.type == "INT32" else float32_decimal(float(value))


def merge_parameters(values: Mapping[str, float | int], base: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``base`` (a gains mapping) with every table parameter's value from ``values`` (by
    MAVLink name) put where its ``yaml_key`` says. Every table parameter must be given."""
    missing = [spec.name16 for spec in PARAMETERS if spec.name16 not in values]
    if missing:
        raise ParamError(source, "", f"the vehicle did not send {', '.join(missing)}")
    data = copy.deepcopy(dict(base))
    for spec in PARAMETERS:
        keys, index = _path(spec.yaml_key)
        node = data
        for key in keys[:-1]:
            child = node.setdefault(key, {})
            if not isinstance(child, dict):
                raise ParamError(source, key, "must be a mapping in the base file")
            node = child
        value = _yaml_value(spec, values[spec.name16])
        if index is None:
            node[keys[-1]] = value
        else:
            vector = node.get(keys[-1])
            if not isinstance(vector, list) or index >= len(vector):
                raise ParamError(source, spec.yaml_key.partition("[")[0], "the base file lacks this vector")
            vector[index] = value
    return data


def _sources() -> dict[str, list[str]]:
    """Dotted YAML key -> the MAVLink names of the values on that line."""
    names: dict[str, list[str]] = {}
    for spec in PARAMETERS:
        names.setdefault(spec.yaml_key.partition("[")[0], []).append(spec.name16)
    return names


def _flow(value) -> str:
    """One value as YAML in flow style (a vector on one line), as PyYAML writes it."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9)
    return text.removesuffix("\n...\n").strip()


def render_yaml(data: Mapping[str, Any], header: Iterable[str]) -> str:
    """``data`` as block YAML (vectors in flow style), each leaf commented with where its value
    came from: the MAVLink parameters on that line, or the base file (the header names it)."""
    sources = _sources()
    lines = [f"# {line}" if line else "#" for line in header]

    def emit(node: Mapping[str, Any], depth: int, prefix: str) -> None:
        pad = "  " * depth
        for key, value in node.items():
            dotted = f"{prefix}{key}"
            if isinstance(value, dict):
                lines.append(f"{pad}{key}:")
                emit(value, depth + 1, dotted + ".")
                continue
            origin = " ".join(sources[dotted]) if dotted in sources else "not a parameter: from the base file"
            lines.append(f"{pad}{key}: {_flow(value)}  # {origin}")

    emit(data, 0, "")
    return "\n".join(lines) + "\n"


def saved_text(values: Mapping[str, float | int], base_path: str | Path, header: Iterable[str]) -> str:
    """The whole file ``flightctl params save`` writes, checked before it is returned: it
    parses, the gains loader and :func:`daemon_settings` accept it, and it reads back to
    ``values`` (as float32) exactly."""
    base_source = str(base_path)
    text = render_yaml(merge_parameters(values, load_layered_mapping(base_path)[0], base_source), header)
    try:
        data = parse_yaml(text)
    except yaml.YAMLError as exc:  # a bug, not bad input: say so instead of writing the file
        raise ParamError("saved parameters", "", f"rendered YAML does not parse ({exc})") from None
    flight_params_from_mapping(data, "saved parameters")
    daemon_settings(data, "saved parameters")
    for spec in PARAMETERS:
        keys, index = _path(spec.yaml_key)
        node: Any = data
        for key in keys:
            node = node[key]
        node = node[index] if index is not None else node
        if node != _yaml_value(spec, values[spec.name16]):
            raise ParamError("saved parameters", spec.yaml_key, f"reads back as {node!r}")  # a bug, not bad input
    return text
