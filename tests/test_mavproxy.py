"""A real ground station: MAVProxy connects on the ground-station link, decodes the PX4
mode, sets a mode with ``long DO_SET_MODE`` (its ``mode NAME`` is broken for PX4) and arms.

MAVProxy keeps wall-clock timeouts, so the stack runs in real time. Its ``--cmd`` runs
before it has seen the vehicle, so commands are fed on its prompt once the vehicle shows up.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

import pytest

from flightctl.launch import Ports, start_processes

MAVPROXY = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
pytestmark = pytest.mark.skipif(not os.path.exists(MAVPROXY), reason="MAVProxy is not installed")


class Console:
    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.text = ""
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self.text += line

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]

    def wait_for(self, needle: str, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while needle not in self.text:
            if time.monotonic() > deadline:
                raise TimeoutError(f"MAVProxy never printed {needle!r}; output:\n{self.text[-2000:]}")
            time.sleep(0.05)


def test_mavproxy_sees_the_px4_mode_and_arms():
    ports = Ports.free()
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep",))
    proxy = subprocess.Popen(
        [sys.executable, MAVPROXY, f"--master=udp:127.0.0.1:{ports.gcs_remote}", "--no-state"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=os.environ.get("TMPDIR", "/tmp"),
    )
    console = Console(proxy)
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
