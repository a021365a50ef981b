"""Setpoint-to-motor latency, measured with the test as the simulator (hardware-in-the-loop
style): a fake plant on TCP feeds the real daemon one ODOMETRY per physics step and reads
its HIL_ACTUATOR_CONTROLS, so the count of physics steps from a setpoint's arrival to the
first changed motor command is exact.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightctl.client import Client, free_port  # noqa: E402
from flightctl.mavlink.framing import FrameReader  # noqa: E402

ATTITUDE_PERIOD_STEPS = 2  # 1 kHz physics, 500 Hz attitude loop


class FakePlant:
    """Holds the vehicle still at 1 m and answers nothing but ODOMETRY, step by step."""

    def __init__(self, controller: str) -> None:
        self.server = socket.socket()
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        sim_port = self.server.getsockname()[1]
        self.api_local = free_port(socket.SOCK_DGRAM)
        api_remote = free_port(socket.SOCK_DGRAM)
        self.client = Client(api_remote)
        self.client.peer = ("127.0.0.1", self.api_local)
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "flightctl.cli", "serve", "--controller", controller,
             "--sim", f"127.0.0.1:{sim_port}", "--api-port", str(self.api_local),
             "--api-remote", f"127.0.0.1:{api_remote}", "--gcs-port", str(free_port(socket.SOCK_DGRAM)),
             "--gcs-remote", f"127.0.0.1:{free_port(socket.SOCK_DGRAM)}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        self.server.settimeout(20.0)
        self.conn, _ = self.server.accept()
        self.conn.settimeout(5.0)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)
        self.frames = FrameReader()
        self.k = 0

    def step(self) -> list[float]:
        """One physics step: send the state, return the motor commands the daemon answers."""
        msg = self.mav.odometry_encode(
            self.k * 1000, 1, 12, 0.0, 0.0, -1.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20, 0, 6, 100,
        )
        self.conn.sendall(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.k += 1
        while True:
            for reply in self.frames.feed(self.conn.recv(4096)):
                if reply.get_msgId() == 93:
                    return list(reply.controls[:4])

    def idle(self) -> None:
        """Let the daemon read its UDP input while the plant holds time still."""
        time.sleep(0.1)

    def close(self) -> None:
        self.daemon.terminate()
        try:
            self.daemon.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.daemon.kill()
        self.conn.close()
        self.server.close()
        self.client.close()


@pytest.fixture()
def plant_for():
    plants = []

    def make(controller: str) -> FakePlant:
        plants.append(FakePlant(controller))
        return plants[-1]

    yield make
    for p in plants:
        p.close()


def steps_until_change(plant: FakePlant, before: list[float], limit: int = 40) -> int:
    for n in range(1, limit + 1):
        if max(abs(a - b) for a, b in zip(plant.step(), before)) > 1e-3:
            return n
    return limit + 1


def arm_in_offboard(plant: FakePlant, send_setpoint) -> list[float]:
    for _ in range(10):
        plant.step()
    c = plant.client
    send_setpoint()
    assert c.command(400, 1).result == 0
    assert c.command(176, 1, 6, 0).result == 0
    controls = None
    # Settle on the first setpoint: armed, the rotors spin up from rest through the model's 0.072 s
    # motor (the lag compensator commands full speed for the first ~90 ms), then hold at hover.
    for _ in range(300):
        controls = plant.step()
    # Without a new setpoint nothing changes: the measurement below can only see the setpoint.
    assert steps_until_change(plant, controls, limit=20) > 20
    return controls


def test_position_setpoint_reaches_the_motors_at_the_next_attitude_tick_with_lqr(plant_for):
    """LQR is one full-state loop at the attitude rate: a new position target acts at once."""
    plant = plant_for("lqr")
    c = plant.client
    before = arm_in_offboard(plant, lambda: c.position_ned(0.0, 0.0, -1.0))
    assert min(before) > 0.5  # flying, not idle
    c.position_ned(0.3, 0.0, -1.0)
    plant.idle()
    assert steps_until_change(plant, before) <= ATTITUDE_PERIOD_STEPS


def test_attitude_setpoint_reaches_the_motors_at_the_next_attitude_tick(plant_for):
    plant = plant_for("pd")
    c = plant.client

    def attitude(q):
        c.send(c.mav.set_attitude_target_encode(0, 1, 1, 0b111, q, 0, 0, 0, 0.52))

    before = arm_in_offboard(plant, lambda: attitude([1.0, 0.0, 0.0, 0.0]))
    attitude([math.cos(0.05), math.sin(0.05), 0.0, 0.0])  # roll 0.1 rad
    plant.idle()
    assert steps_until_change(plant, before) <= ATTITUDE_PERIOD_STEPS


@pytest.mark.parametrize("idle_steps", range(5))  # every phase of the 100 Hz position loop
def test_position_setpoint_reaches_the_motors_at_the_next_attitude_tick_with_pd(plant_for, idle_steps):
    """The cascaded PD's position loop runs at 100 Hz, and at once on a new setpoint (the
    daemon re-phases it), so a position target reaches the motors on the next attitude tick
    whatever the loop's phase; before that change it waited up to one position period."""
    plant = plant_for("pd")
    c = plant.client
    before = arm_in_offboard(plant, lambda: c.position_ned(0.0, 0.0, -1.0))
    for _ in range(2 * idle_steps):
        before = plant.step()
    c.position_ned(0.3, 0.0, -1.0)
    plant.idle()
    assert steps_until_change(plant, before) <= ATTITUDE_PERIOD_STEPS
