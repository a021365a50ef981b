"""The airframe's yaw torque ratio and motor lag, read from the shipped file with their sources (issue 16).

Each value is read twice from ``params/crazyflie.yaml``: parsed (the loaded default airframe)
and as its comment (the inline comment of its line and the comment lines directly above it).
The tests hold the comment to the value: the cited source, the number it cites, the published
range. Only the issue's kappa is written here; the motor lag's default is not (it is chosen
with the controllers), only that it sits in the range its comment states.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe

AIRFRAME_FILE = Path(DEFAULT_AIRFRAME_PATH)

#: Issue 16: crazyflie-firmware's thrustToTorque (power_distribution_quadrotor.c).
KAPPA_M = 0.005964552


def entry(key: str) -> tuple[float, str]:
    """A top-level key's parsed value and its comment: the comment lines directly above its
    line and the comment on the line itself, joined with spaces."""
    lines = AIRFRAME_FILE.read_text(encoding="utf-8").splitlines()
    (index,) = [i for i, line in enumerate(lines) if line.startswith(f"{key}:")]
    above = []
    for line in reversed(lines[:index]):
        if not line.startswith("#"):
            break
        above.insert(0, line.lstrip("#").strip())
    _, _, inline = lines[index].partition("#")
    value = yaml.safe_load(AIRFRAME_FILE.read_text(encoding="utf-8"))[key]
    return value, " ".join([*above, inline.strip()])


@pytest.fixture(scope="module")
def airframe():
    return load_airframe(AIRFRAME_FILE)


def test_kappa_is_the_firmware_thrust_to_torque_and_its_line_cites_it(airframe):
    value, comment = entry("torque_per_thrust_m")
    assert airframe.torque_per_thrust_m == value == KAPPA_M
    assert "src/modules/src/power_distribution_quadrotor.c" in comment
    cited = re.search(r"thrustToTorque = ([0-9.]+)f", comment)
    assert cited is not None, comment
    assert float(cited.group(1)) == value


def test_kappa_line_names_the_firmware_values_that_disagree():
    """The firmware's later THRUST2TORQUE (0.0069929 for the 2.1+ propellers) is a different
    value, not the source of this one: the line says so beside the value."""
    value, comment = entry("torque_per_thrust_m")
    _, disagree = comment.split("Disagree:")
    others = [float(x) for x in re.findall(r"THRUST2TORQUE is ([0-9.]+)", disagree)]
    assert others and all(abs(x - value) / value > 0.1 for x in others)
    assert "platform_defaults_cf2.h" in disagree


def test_motor_lag_line_cites_the_published_identification_and_states_the_range(airframe):
    value, comment = entry("motor_time_constant_s")
    assert airframe.motor_time_constant_s == value
    assert "arXiv 2404.07837" in comment and "Eschmann" in comment
    identified = re.search(r"motors: ([0-9.]+) s \(Eschmann", comment)
    span = re.search(r"range ([0-9.]+) s to ([0-9.]+) s", comment)
    assert identified is not None and span is not None, comment
    low, high = float(span.group(1)), float(span.group(2))
    assert low <= float(identified.group(1)) <= high
    assert low <= value <= high


def test_motor_lag_line_gives_rotorpy_crazyflie_and_hummingbird_values_apart():
    """rotorpy 3.0.0's crazyflie_params.py has tau_m 0.072 s; 0.005 s is its Hummingbird's."""
    _, comment = entry("motor_time_constant_s")
    crazyflie = re.search(r"crazyflie_params\.py tau_m ([0-9.]+)", comment)
    hummingbird = re.search(r"hummingbird_params\.py has ([0-9.]+)", comment)
    identified = re.search(r"motors: ([0-9.]+) s \(Eschmann", comment)
    assert crazyflie and hummingbird and identified, comment
    assert float(crazyflie.group(1)) == float(identified.group(1))
    assert float(hummingbird.group(1)) != float(crazyflie.group(1))
    assert "rotorpy's" not in comment
    value, _ = entry("motor_time_constant_s")
    assert float(value) == float(identified.group(1))  # the default is the published identification
