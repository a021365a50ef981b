"""MAVProxy on the ground-station link, its output collected on a thread and commands fed on
its prompt (what bench_params drives; the tests keep their own in tests/helpers/mavproxy.py,
so a benchmark never puts tests/ on sys.path)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time

MAVPROXY = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")


def start_mavproxy(udp_port: int) -> Console:
    """MAVProxy on the ground-station link (its logs go to the temp directory)."""
    proc = subprocess.Popen(
        [sys.executable, MAVPROXY, f"--master=udp:127.0.0.1:{udp_port}", "--no-state"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=os.environ.get("TMPDIR", "/tmp"),
    )
    return Console(proc)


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
