"""Telemetry checked against the plant's truth, taken off the wire between the plant and the
daemon: a tap on the simulator link (TCP, both ways, byte for byte) reads every ODOMETRY (the
plant's exact state, float32, every sensor step) the simulator sends while the daemon flies,
and the telemetry the client receives is held to it, sample for sample, through conversions
of the test's own (body-FRD velocity to NED, NED to geodetic)."""

from __future__ import annotations

import math
import selectors
import socket
import threading

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightctl.client import free_port
from flightctl.launch import start_stack
from flightctl.core.rotation import quat_to_euler, rotate
from tests.helpers.service import SET_MODE, take_off


class SimLinkTap:
    """A TCP relay the daemon connects to instead of the simulator: it forwards both ways and
    parses what the simulator sends. ``truth[t_us]`` is the ODOMETRY of sim time ``t_us``
    (the vehicle clock of a daemon that has not reconnected)."""

    def __init__(self, sim_port: int) -> None:
        self.sim_port = sim_port
        self.port = free_port()
        self.truth: dict[int, object] = {}
        self._listener = socket.create_server(("127.0.0.1", self.port))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        daemon, _ = self._listener.accept()
        sim = socket.create_connection(("127.0.0.1", self.sim_port))
        for s in (daemon, sim):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        sel = selectors.DefaultSelector()
        sel.register(daemon, selectors.EVENT_READ, sim)
        sel.register(sim, selectors.EVENT_READ, daemon)
        while not self._stop.is_set():
            for key, _ in sel.select(0.2):
                data = key.fileobj.recv(65536)
                if not data:
                    return
                key.data.sendall(data)
                if key.fileobj is sim:
                    for msg in parser.parse_buffer(data) or ():
                        if msg.get_type() == "ODOMETRY":
                            self.truth[msg.time_usec] = msg

    def close(self) -> None:
        self._stop.set()
        self._listener.close()
        self._thread.join(2.0)


@pytest.fixture()
def tapped():
    sim_port = free_port()
    tap = SimLinkTap(sim_port)
    # the daemon's --sim (the last one given wins) points at the tap
    s = start_stack(sim_args=("--port", str(sim_port)), serve_args=("--sim", f"127.0.0.1:{tap.port}"))
    yield s, tap
    s.stop()
    tap.close()


def test_telemetry_is_the_plants_truth(tapped):
    """Fly position and velocity legs with a yaw, keep every ATTITUDE, LOCAL_POSITION_NED and
    GLOBAL_POSITION_INT, and hold each to the plant's ODOMETRY of the same vehicle time:
    attitude, position and velocity to float32 rounding, the geodetic position to its
    1e-7 deg and 1 mm (the plant's home and the daemon's are PX4's SITL home)."""
    s, tap = tapped
    api = s.api
    take_off(api, 1.0)
    received = []

    def keep(send):
        def go():
            send()
            received.extend(api.last[k] for k in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
                            if k in api.last)
        return go

    api.position_ned(0.5, -0.3, -1.2, yaw=0.6)
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(2.0, keep(lambda: api.position_ned(0.5, -0.3, -1.2, yaw=0.6)))
    api.fly_for(1.5, keep(lambda: api.velocity_ned(0.4, 0.3, -0.1, yaw=-0.4)))
    assert len(tap.truth) > 1000

    home_lat, home_lon, home_alt = 47.397742, 8.545594, 488.0
    r_earth = 6378137.0
    checked = {"ATTITUDE": 0, "LOCAL_POSITION_NED": 0, "GLOBAL_POSITION_INT": 0}
    moving = 0
    for m in {id(m): m for m in received}.values():
        t = tap.truth.get(m.time_boot_ms * 1000)
        if t is None:
            continue
        kind = m.get_type()
        checked[kind] += 1
        q = tuple(t.q)
        v_ned = rotate(q, (t.vx, t.vy, t.vz))  # ODOMETRY's velocity is body FRD
        if kind == "ATTITUDE":
            roll, pitch, yaw = quat_to_euler(q)
            assert (m.roll, m.pitch) == pytest.approx((roll, pitch), abs=1e-6)
            assert abs(math.remainder(m.yaw - yaw, math.tau)) < 1e-6
            assert (m.rollspeed, m.pitchspeed, m.yawspeed) == pytest.approx(
                (t.rollspeed, t.pitchspeed, t.yawspeed), abs=1e-6)
        elif kind == "LOCAL_POSITION_NED":
            assert (m.x, m.y, m.z) == pytest.approx((t.x, t.y, t.z), abs=1e-6)
            assert (m.vx, m.vy, m.vz) == pytest.approx(v_ned, abs=1e-5)
            moving += math.hypot(m.vx, m.vy) > 0.2
        else:
            lat = home_lat + math.degrees(t.x / r_earth)
            lon = home_lon + math.degrees(t.y / (r_earth * math.cos(math.radians(home_lat))))
            assert abs(m.lat - lat * 1e7) <= 1 and abs(m.lon - lon * 1e7) <= 1
            assert abs(m.alt - (home_alt - t.z) * 1000) <= 1 and abs(m.relative_alt + t.z * 1000) <= 1
            assert (m.vx, m.vy, m.vz) == pytest.approx(tuple(100 * c for c in v_ned), abs=1)
    # every stream compared many times (50, 50 and 10 Hz over 3.5 s), some of it moving fast
    assert checked["ATTITUDE"] > 100 and checked["LOCAL_POSITION_NED"] > 100 and checked["GLOBAL_POSITION_INT"] > 20, checked
    assert moving > 20
