"""A regular install flies: build the wheel, install it into a fresh virtual environment and run
``flightctl fly`` and ``sim_bridge --help`` from a folder that is not the checkout.

The fresh environment gets this environment's dependencies through a ``.pth`` line (their
installs, not flightctl's: the editable install's own ``.pth`` is not read from there), so the
test costs a wheel build and one flight, not a download of numpy and scipy. The installed
copy runs its kernels interpreted (``NUMBA_DISABLE_JIT=1``): what is under test is what the
wheel holds and finds, and compiling every kernel afresh for a new install path costs minutes
on a loaded machine."""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(command: list[str], cwd: Path, timeout: float = 600.0) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["NUMBA_DISABLE_JIT"] = "1"
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{command}: {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


def test_the_wheel_installs_and_flies_from_another_folder(tmp_path):
    # Built from a copy of the sources: setuptools reuses a build/ folder in the tree it builds,
    # and a module deleted since an earlier build would still be packed from there.
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "out", "logs", ".pytest_cache"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(source)], cwd=tmp_path)
    (wheel,) = wheels.glob("flightctl-*.whl")

    env_dir = tmp_path / "env"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    env_site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         cwd=tmp_path).stdout.strip())
    (env_site / "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n", encoding="utf-8")
    _run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], cwd=tmp_path)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = _run([str(python), "-c", "import flightctl, flightctl.defaults as d; print(flightctl.__file__); "
                  "print(sorted(p.name for p in __import__('importlib.resources').resources.files(d).iterdir()))"],
                 cwd=elsewhere).stdout.splitlines()
    assert where[0].startswith(str(env_site)), where  # the installed copy, not the checkout
    assert "gains.yaml" in where[1] and "crazyflie.yaml" in where[1]

    flown = _run([str(env_dir / "bin" / "flightctl"), "fly", "--controller", "lqr", "--trajectory", "hover",
                  "--duration", "2", "--json"], cwd=elsewhere)
    record = json.loads(flown.stdout.strip().splitlines()[-1])
    assert record["exit_status"] == "complete" and record["controller"] == "lqr"
    assert record["max_err_m"] < 0.01  # hover at the reference: it stays there

    helped = _run([str(env_dir / "bin" / "sim_bridge"), "--help"], cwd=elsewhere)
    assert "--port" in helped.stdout
    with zipfile.ZipFile(wheel) as packed:  # what is shipped is the tree's modules, no more
        modules = {n for n in packed.namelist() if n.endswith(".py")}
    expected = {str(p.relative_to(ROOT)) for top in ("flightctl", "sim_bridge") for p in (ROOT / top).rglob("*.py")}
    expected |= {"flightctl/defaults/__init__.py"}
    assert modules == expected
