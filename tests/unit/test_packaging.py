"""What a regular install ships: every package of the source tree is listed in pyproject.toml
(it lists them, to map params/ to flightctl.defaults), and the default parameter files are
package data."""

from __future__ import annotations

import importlib.resources
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_package_is_listed_for_the_wheel():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    listed = set(config["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in ("flightctl", "sim_bridge")
             for p in (ROOT / top).rglob("__init__.py")}
    assert found | {"flightctl.defaults"} == listed
    assert config["package-dir"] == {"flightctl.defaults": "params"}


def test_the_default_parameter_files_are_package_data():
    folder = importlib.resources.files("flightctl.defaults")
    shipped = {p.name for p in folder.iterdir() if p.name.endswith(".yaml")}
    assert shipped == {p.name for p in (ROOT / "params").glob("*.yaml")}
    assert {"crazyflie.yaml", "gains.yaml", "obstacles.yaml"} <= shipped
