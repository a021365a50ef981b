"""Driving the real daemon over MAVLink as a user does: PX4's mode numbers, the command ids,
and the arm-and-take-off sequence the service and command tests start their flights with."""

from __future__ import annotations

# HEARTBEAT.custom_mode, PX4's: main << 16 | sub << 24
HOLD = (4 << 16) | (3 << 24)
OFFBOARD = 6 << 16
LAND = (4 << 16) | (6 << 24)
TAKEOFF = (4 << 16) | (2 << 24)
ARM, TAKEOFF_CMD, LAND_CMD, SET_MODE = 400, 22, 21, 176


def wait_armed(client, armed: bool, timeout_s: float = 10.0):
    return client.wait("HEARTBEAT", timeout_s, lambda m: bool(m.base_mode & 128) == armed and m.get_srcSystem() == 1)


def take_off(api, height_m: float = 1.0) -> None:
    assert api.command(ARM, 1).result == 0
    wait_armed(api, True)
    assert api.command(TAKEOFF_CMD).result == 0  # all NaN: MIS_TAKEOFF_ALT
    api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + height_m) < 0.02 and abs(m.vz) < 0.05)
