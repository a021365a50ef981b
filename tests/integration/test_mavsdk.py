"""A real third-party client: MAVSDK-Python 4.x (the native binding) flies the stack.

MAVSDK lives on the wall clock (its timeouts are in wall seconds), so the stack runs in
real time here: ``sim_bridge --no-lockstep`` and ``flightctl serve --no-lockstep`` on free
ports, MAVSDK listening with ``udpin://`` as it does for PX4 SITL on 14540.
"""

from __future__ import annotations

import asyncio
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration  # noqa: E402
from mavsdk.asyncio import Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode  # noqa: E402

from flightctl.launch import Ports, start_processes  # noqa: E402

TOL_M = 0.05


async def _fly(port: int) -> dict:
    seen: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        action, offboard, tel = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        deadline = time.monotonic() + 15.0
        while True:
            health = await tel.health()
            if health.is_armable and health.is_local_position_ok and health.is_home_position_ok:
                break
            assert time.monotonic() < deadline, f"never healthy: {health}"
            await asyncio.sleep(0.2)
        euler = await tel.attitude_euler()
        seen["attitude_euler"] = (euler.roll_deg, euler.pitch_deg)
        await action.arm()
        await action.takeoff()
        await asyncio.sleep(5.0)
        seen["after_takeoff"] = (await tel.position_velocity_ned()).position
        seen["in_air"] = await tel.in_air()
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.0, 0.0))
        seen["mode_before"] = int(await tel.flight_mode())
        await offboard.start()
        deadline = time.monotonic() + 3.0  # MAVSDK reads the mode from the next heartbeat
        while int(await tel.flight_mode()) != int(FlightMode.OFFBOARD) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        seen["flight_mode"] = int(await tel.flight_mode())
        await offboard.set_position_ned(PositionNedYaw(1.0, 0.0, -1.0, 0.0))
        await asyncio.sleep(5.0)
        seen["north_1m"] = (await tel.position_velocity_ned()).position
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.5, 0.0, 0.0))
        await asyncio.sleep(2.0)
        pv = await tel.position_velocity_ned()
        seen["east_leg"] = (pv.position, pv.velocity)
        await offboard.stop()
        await action.land()
        deadline = time.monotonic() + 30.0
        async for armed in tel.subscribe_armed():
            if not armed:
                break
            assert time.monotonic() < deadline, "never disarmed after landing"
        seen["landed"] = (await tel.position_velocity_ned()).position
    return seen


def test_mavsdk_flies_offboard_position_and_velocity_then_lands():
    ports = Ports.free()
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep",))
    try:
        seen = asyncio.run(_fly(ports.api_remote))
    finally:
        procs.stop()
    assert all(abs(a) < 1.0 for a in seen["attitude_euler"])  # ATTITUDE reaches MAVSDK's euler
    assert abs(seen["after_takeoff"].down_m + 1.0) < TOL_M and seen["in_air"]
    assert seen["mode_before"] == int(FlightMode.HOLD)  # PX4 switches to hold after takeoff
    assert seen["flight_mode"] == int(FlightMode.OFFBOARD)
    p = seen["north_1m"]
    assert abs(p.north_m - 1.0) < TOL_M and abs(p.east_m) < TOL_M and abs(p.down_m + 1.0) < TOL_M
    position, velocity = seen["east_leg"]
    assert velocity.east_m_s == pytest.approx(0.5, abs=0.05)
    assert position.east_m == pytest.approx(1.0, abs=0.2)
    assert abs(seen["landed"].down_m) < 0.03
