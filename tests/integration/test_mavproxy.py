"""A real ground station: MAVProxy connects on the ground-station link, decodes the PX4
mode, sets a mode with ``long DO_SET_MODE`` (its ``mode NAME`` is broken for PX4) and arms.

MAVProxy keeps wall-clock timeouts, so the stack runs in real time. Its ``--cmd`` runs
before it has seen the vehicle, so commands are fed on its prompt once the vehicle shows up.
"""

from __future__ import annotations

import os
import subprocess

import pytest
from tests.helpers.mavproxy import MAVPROXY, start_mavproxy

from flightctl.launch import Ports, start_processes

pytestmark = pytest.mark.skipif(not os.path.exists(MAVPROXY), reason="MAVProxy is not installed")


def test_mavproxy_sees_the_px4_mode_and_arms():
    ports = Ports.free()
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep",))
    console = start_mavproxy(ports.gcs_remote)
    proxy = console.proc
    try:
        console.wait_for("Mode LOITER")  # PX4 AUTO_LOITER (hold) decoded from custom_mode
        console.send("long DO_SET_MODE 29 4 3")
        console.wait_for("DO_SET_MODE: ACCEPTED")
        console.send("arm throttle")
        console.wait_for("COMPONENT_ARM_DISARM: ACCEPTED")
        console.wait_for("ARMED")
        console.send("disarm")
        console.wait_for("DISARMED")
    finally:
        try:
            console.send("exit")
        except (BrokenPipeError, OSError):
            pass
        try:
            proxy.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proxy.kill()
        procs.stop()
