"""``docs/parameters.md`` is generated from the parameter declarations: it must be what the
generator writes now (regenerate with ``python -m flightctl.parameter_docs docs/parameters.md``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from flightctl.core.airframe import AIRFRAME_SECTIONS
from flightctl.params import gains_sections
from flightctl.parameter_docs import COMMAND, main, render
from flightctl.service.parameters import DAEMON_SECTIONS, PARAMETERS

ROOT = next(p for p in Path(__file__).resolve().parents if (p / "pyproject.toml").is_file())
DOC = ROOT / "docs" / "parameters.md"


def test_the_parameter_docs_are_fresh():
    assert DOC.read_text(encoding="utf-8") == render(), f"docs/parameters.md is stale: regenerate it with `{COMMAND}`"


def test_every_declared_parameter_and_mavlink_name_is_in_the_docs():
    text = render()
    for spec in (*gains_sections(), *DAEMON_SECTIONS, *AIRFRAME_SECTIONS):
        for param in spec.params:
            assert f"| `{spec.dotted(param)}` |" in text, spec.dotted(param)
    for index, spec in enumerate(PARAMETERS):
        assert f"| {index} | `{spec.name16}` | {spec.type} | `{spec.yaml_key}` |" in text


def test_check_says_when_the_docs_are_stale(tmp_path, capsys):
    path = tmp_path / "parameters.md"
    assert main(["--check", str(path)]) == 1 and "stale" in capsys.readouterr().err
    assert main([str(path)]) == 0 and main(["--check", str(path)]) == 0
    path.write_text(path.read_text().replace("[5, 80]", "(0, 90)"))
    assert main(["--check", str(path)]) == 1


def test_the_generator_runs_as_a_module_and_is_deterministic():
    out = subprocess.run([sys.executable, "-m", "flightctl.parameter_docs"], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out == render()
