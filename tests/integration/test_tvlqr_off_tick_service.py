"""tvlqr's held-setpoint gains designed off the attitude tick, in the service: ``serve
--controller tvlqr`` in lockstep, circling, flies new grid cells without a slow tick (the
designer and the daemon in-process: tests/unit/test_tvlqr_off_tick.py)."""

from __future__ import annotations

import math

from tests.helpers.service import ARM, SET_MODE, TAKEOFF_CMD

#: SET_POSITION_TARGET_LOCAL_NED: position, velocity and acceleration set; yaw rate ignored.
POS_VEL_ACC = 0x0800
RADIUS_M, OMEGA_RAD_S, RAMP_S = 0.5, 3.0, 1.0  # 4.5 m/s^2 at full speed: a 25 deg tilt circling


def _circle_phase(t: float) -> tuple[float, float, float]:
    """Angle, rate and angular acceleration: a linear ramp to OMEGA over RAMP_S, then constant."""
    if t < RAMP_S:
        return 0.5 * OMEGA_RAD_S * t * t / RAMP_S, OMEGA_RAD_S * t / RAMP_S, OMEGA_RAD_S / RAMP_S
    return OMEGA_RAD_S * (t - 0.5 * RAMP_S), OMEGA_RAD_S, 0.0


def _circle_setpoint(api, t: float) -> None:
    """The circle (NED, 1 m up, about (0, 0)) as a position + velocity + acceleration sample."""
    th, w, dw = _circle_phase(t)
    c, s = math.cos(th), math.sin(th)
    r = RADIUS_M
    api.send(api.mav.set_position_target_local_ned_encode(
        api.sim_ms, 1, 1, 1, POS_VEL_ACC, r * c, r * s, -1.0, -r * w * s, r * w * c, 0.0,
        -r * dw * s - r * w * w * c, r * dw * c - r * w * w * s, 0.0, 0.0, 0.0))


def test_service_tvlqr_flies_new_cells_without_a_slow_tick(tmp_path):
    """`serve --controller tvlqr` in lockstep, circling at a 25 deg tilt: the tilt's direction
    turns through ~130 roll/pitch cells a revolution (tens of new cells a second, each a DARE),
    and still no tick computes for more than 1 ms. The log's /timing gives each second's p99
    tick compute (the slowest tick but five of 500), so with more than five new cells a second
    a tick that designed shows: before the designs moved off the tick it read 1.3-3 ms. The
    flight reaches its setpoints: it follows the circle and settles where it is told to."""
    from flightctl.launch import start_stack
    from flightctl.log.reader import read_log

    s = start_stack("tvlqr", serve_args=("--log-dir", str(tmp_path)))
    api = s.api
    try:
        assert api.command(ARM, 1).result == 0
        api.wait("HEARTBEAT", 10.0, lambda m: bool(m.base_mode & 128) and m.get_srcSystem() == 1)
        assert api.command(TAKEOFF_CMD).result == 0  # to MIS_TAKEOFF_ALT, 1 m
        api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.0) < 0.02 and abs(m.vz) < 0.05)
        api.position_ned(RADIUS_M, 0.0, -1.0)
        assert api.command(SET_MODE, 1, 6, 0).result == 0  # offboard
        api.fly_for(2.0, lambda: api.position_ned(RADIUS_M, 0.0, -1.0))
        start_ms = api.sim_ms
        errors = []

        def circle():
            t = (api.sim_ms - start_ms) * 1e-3
            _circle_setpoint(api, t)
            pos = api.local_position()
            if t > RAMP_S + 1.0:  # settled onto the circle
                th = _circle_phase(t)[0]
                errors.append(math.dist((pos.x, pos.y), (RADIUS_M * math.cos(th), RADIUS_M * math.sin(th))))

        api.fly_for(RAMP_S + 4.0, circle)
        api.fly_for(3.0, lambda: api.position_ned(0.0, 0.0, -1.0))
        pos = api.local_position()
        assert math.dist((pos.x, pos.y, pos.z), (0.0, 0.0, -1.0)) < 0.02
        assert errors and max(errors) < 0.1, max(errors)
    finally:
        s.stop()
    (path,) = tmp_path.glob("*.mcap")
    timing = [m for _, m in read_log(path, topics=("/timing",)).messages["/timing"]]
    assert len(timing) >= 10
    worst = max(m["compute_p99_us"] for m in timing)
    assert worst < 1000.0, [round(m["compute_p99_us"]) for m in timing]
