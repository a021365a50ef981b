"""``flightctl fly`` as a real process: the module entry point and the installed console script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.cli import METRIC_KEYS

REPO_ROOT = Path(__file__).resolve().parents[2]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def test_module_entry_point_subprocess():
    proc = subprocess.run(
        [sys.executable, "-m", "flightctl.cli", "fly", "--controller", "pd", "--trajectory", "hover",
         "--duration", "1", "--json"],
        cwd=REPO_ROOT, env=_env(), capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout.strip().splitlines()[-1])
    assert METRIC_KEYS <= set(metrics)
    assert abs(metrics["sim_s"] - 1.0) < 1e-9
    assert metrics["rmse_m"] < 0.01


def _console_script() -> Path | None:
    script = Path(sys.executable).parent / "flightctl"
    return script if script.exists() else None


@pytest.mark.skipif(_console_script() is None, reason="flightctl console script not installed next to python")
def test_console_script_bad_input_subprocess():
    proc = subprocess.run(
        [str(_console_script()), "fly", "--trajectory", "hover", "--duration", "0.5", "--set", "mass_kg=-1"],
        cwd=REPO_ROOT, env=_env(), capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "mass_kg" in proc.stderr and "must be > 0" in proc.stderr
    assert proc.stdout == ""
