"""``flightctl demo``: fly the circle helix through the whole MAVLink path.

Starts ``sim_bridge`` and ``flightctl serve`` in lockstep, then a bundled pymavlink client
arms, takes off, goes to the helix start, streams the helix as offboard position,
velocity and acceleration setpoints (on a 50 Hz grid of sim time, each stamped with its time
and sent 100 ms ahead of it), holds, lands and disarms. The seed 001 figures are drawn from
the telemetry alone.

Ctrl-C stops the flight, the plant, the daemon and its log writer; ``flightctl demo`` then
exits 130 (see :mod:`flightctl.cli`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from flightctl.client import Client
from flightctl.figures import FlightArrays
from flightctl.launch import start_stack
from flightctl.trajectories import make_trajectory
from flightctl.core.frames import world_vector

ARM, TAKEOFF, LAND, SET_MODE = 400, 22, 21, 176
#: SET_POSITION_TARGET_LOCAL_NED: position, velocity, acceleration and yaw used; yaw rate ignored.
MASK_PVA_YAW = 0x800
ALTITUDE_M = 1.0  # the helix is flown 1 m above the floor (the seeds' z = 0 is in the air)
#: The helix is streamed as samples on a grid of vehicle time, one per LOCAL_POSITION_NED (50 Hz),
#: each stamped with the whole millisecond it describes...
SAMPLE_PERIOD_MS = 20
#: ...and sent this far ahead of it: the daemon holds it until then and flies it from then on
#: (commander: setpoint_lead_max_s, 0.2 s). Sent at the time it describes, a sample landed a
#: median 2 ms late in vehicle time, 1 in 130 by 10 ms or more, at worst 29 ms (a wall-clock client
#: on a lockstep stack); meanwhile the daemon flew the sample before, which is wrong across the
#: helix's velocity steps (t = 0 and T): one 18 ms late start cost +9 % RMSE. With two stacks
#: flying at once the client lagged the vehicle by up to 44 ms, and at 60 ms ahead one flight in
#: 50 still erred at T as a late sample does; 100 ms ahead (50 ms of wall time at --max-speed 2),
#: the least margin seen in 20 such flights was 56 ms.
LEAD_MS = 5 * SAMPLE_PERIOD_MS


@dataclass
class DemoResult(FlightArrays):
    """Histories from telemetry, in the internal frame (ENU), for the figures and metrics."""

    wall_s: float = 0.0
    helix_start_ms: float = float("nan")  # the vehicle time (time_boot_ms) helix time 0 was flown at

    @property
    def rmse_m(self) -> float:
        err = np.linalg.norm(self.position_m - self.ref_position_m, axis=1)
        return float(np.sqrt(np.mean(err**2)))


def _expect_ack(api: Client, command: int, *params: float) -> None:
    ack = api.command(command, *params)
    if ack.result != 0:
        raise RuntimeError(f"command {command} refused (MAV_RESULT {ack.result}): {api.statustexts[-1:]}")


def fly_helix(api: Client, controller: str, profile: str = "constant", max_rotor_speed_rad_s: float = 2500.0) -> DemoResult:
    """Fly the circle helix with ``api`` on a running stack and return what telemetry showed."""
    wall0 = time.monotonic()
    traj = make_trajectory("circle", profile)
    _expect_ack(api, ARM, 1)
    api.wait("HEARTBEAT", 10.0, lambda m: bool(m.base_mode & 128))
    _expect_ack(api, TAKEOFF)
    api.wait("LOCAL_POSITION_NED", 60.0, lambda m: abs(m.z + ALTITUDE_M) < 0.02 and abs(m.vz) < 0.05)

    def setpoint(t_s: float, stamp_ms: int) -> None:
        """Send the helix sample at helix time ``t_s``, stamped with the vehicle time it is for."""
        ref = traj.reference(t_s)
        p = world_vector((ref.position_m[0], ref.position_m[1], ref.position_m[2] + ALTITUDE_M))
        v = world_vector(ref.velocity_m_s)
        a = world_vector(ref.acceleration_m_s2)
        api.send(api.mav.set_position_target_local_ned_encode(
            stamp_ms, 1, 1, 1, MASK_PVA_YAW, *p, *v, *a, math.pi / 2, 0.0))

    # Settle at rest at the helix start (t < 0: the start point with zero derivatives; the
    # constant-rate helix's own t = 0 sample already carries its full speed).
    setpoint(-1.0, api.sim_ms)
    _expect_ack(api, SET_MODE, 1, 6, 0)  # OFFBOARD
    api.fly_for(5.0, lambda: setpoint(-1.0, api.sim_ms))
    # Helix time 0 is LEAD_MS after the next position sample's vehicle time (not "the newest
    # time seen": another stream's stamp would set the phase). Sample k is helix time k periods,
    # stamped t0 + k periods in whole ms; the telemetry of grid point k is the one whose stamp
    # is nearest it (time_boot_ms may read 1 ms low; the index then still comes out right).
    start_ms = api.sim_ms
    t0_ms: int | None = None
    lead = LEAD_MS // SAMPLE_PERIOD_MS
    n_samples = round((traj.duration_s + 2.0) * 1000.0) // SAMPLE_PERIOD_MS  # rows: helix time [0, T + 2 s)
    sent = 0  # samples 0 .. sent - 1 are out
    k = -1  # the grid point of the last row
    rows = []
    deadline = time.monotonic() + 120.0
    while k < n_samples - 1:
        if time.monotonic() > deadline:
            raise TimeoutError("the vehicle's clock stopped during the helix")
        for msg in api.poll():
            if msg.get_type() != "LOCAL_POSITION_NED" or msg.time_boot_ms <= start_ms:
                continue
            if t0_ms is None:
                t0_ms = msg.time_boot_ms + LEAD_MS
            now_k = round((msg.time_boot_ms - t0_ms) / SAMPLE_PERIOD_MS)
            while sent <= now_k + lead:  # normally one: the sample LEAD_MS ahead of this telemetry
                setpoint(sent * SAMPLE_PERIOD_MS / 1000.0, t0_ms + sent * SAMPLE_PERIOD_MS)
                sent += 1
            if now_k >= n_samples:  # past the end (the last rows' datagrams were lost)
                k = now_k
                break
            if now_k <= k:  # before helix time 0, or a grid point already recorded
                continue
            k = now_k
            t = k * SAMPLE_PERIOD_MS / 1000.0
            here = traj.reference(t)
            servo = api.last.get("SERVO_OUTPUT_RAW")
            motors = [(getattr(servo, f"servo{i}_raw", 1000) - 1000) / 1000.0 * max_rotor_speed_rad_s
                      for i in range(1, 5)] if servo else [0.0] * 4
            rows.append((t, world_vector((msg.x, msg.y, msg.z)), world_vector((msg.vx, msg.vy, msg.vz)),
                         (here.position_m[0], here.position_m[1], here.position_m[2] + ALTITUDE_M),
                         here.velocity_m_s, motors))
    _expect_ack(api, LAND)
    api.wait("HEARTBEAT", 60.0, lambda m: not m.base_mode & 128)
    return DemoResult(
        controller=controller,
        trajectory=f"circle-{profile} (MAVLink)",
        t_s=np.array([r[0] for r in rows]),
        position_m=np.array([r[1] for r in rows]),
        velocity_m_s=np.array([r[2] for r in rows]),
        ref_position_m=np.array([r[3] for r in rows]),
        ref_velocity_m_s=np.array([r[4] for r in rows]),
        rotor_speed_cmd_rad_s=np.array([r[5] for r in rows]),
        wall_s=time.monotonic() - wall0,
        helix_start_ms=t0_ms,
    )


def run_demo(controller: str = "lqr", out_dir: str | None = "out", profile: str = "constant") -> DemoResult:
    # Lockstep capped at 2x real time, so the bundled client, which lives on the wall clock,
    # keeps up with the vehicle and the flight is the same however busy the machine is.
    stack = start_stack(controller, sim_args=("--max-speed", "2"))
    print(f"demo: sim_bridge and flightctl serve are up (lockstep); flying the circle helix with {controller} "
          "(Ctrl-C stops)", flush=True)
    try:
        result = fly_helix(stack.api, controller, profile)
    finally:
        stack.stop()
    err = np.linalg.norm(result.position_m - result.ref_position_m, axis=1)
    print(f"demo: {controller} flew the circle helix through MAVLink (sim_bridge + flightctl serve, lockstep)")
    print(f"  position error: RMSE {result.rmse_m * 1000:.1f} mm, max {err.max() * 1000:.1f} mm, "
          f"{len(result.t_s)} telemetry samples, {result.wall_s:.1f} s wall for the whole flight")
    if out_dir:
        from flightctl.figures import plot_flight

        for path in plot_flight(result, out_dir, prefix=f"demo_{controller}_circle"):
            print(f"  wrote {path}")
    for line in stack.processes.output.get("flightctl", []):
        if "log closed:" in line:
            path = line.split("log closed: ", 1)[1].rsplit(" (", 1)[0]
            print(f"  flight log: {path} (flightctl log info / flightctl log plot, or open it in Foxglove)")
    return result
