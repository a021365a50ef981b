"""The failsafes: first the commander's logic alone (pure: fed times and states), then each
failsafe end to end with the real daemon and plant in lockstep, timed in sim time from the
heartbeat mode sequence the client sees.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import time

import pytest

from flightctl.client import NAN, param_value
from flightctl.launch import _wait_line, start_stack
from flightctl.service.commander import (
    ACCEPTED,
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_TAKEOFF,
    DENIED,
    EVENT_FAILSAFE,
    EVENT_INFO,
    Commander,
    Mode,
    ServiceParams,
)
from flightctl.service.parameters import ParameterStore
from flightctl.core.types import Reference, VehicleState

os.environ.setdefault("MAVLINK20", "1")

LEVEL_Q = (1.0, 0.0, 0.0, 0.0)
STILL = (0.0, 0.0, 0.0)


def state_at(x: float = 0.0, y: float = 0.0, z: float = 0.0, v=STILL) -> VehicleState:
    return VehicleState((x, y, z), v, LEVEL_Q, STILL)


def make(**params) -> Commander:
    c = Commander(ServiceParams(**params), max_collective_thrust_n=0.575)
    c.sim_connected = True
    c.on_state(0.0, state_at())
    return c


def arm(c: Commander, t: float = 0.0) -> None:
    c.on_state(t, state_at())
    assert c.command(CMD_COMPONENT_ARM_DISARM, (1.0, NAN, NAN, NAN, NAN, NAN, NAN)) == (ACCEPTED, None)


def fly_to(c: Commander, t: float, x: float = 0.0, y: float = 0.0, z: float = 1.0):
    """The vehicle is at (x, y, z) at time t (moving: not landed); one control tick."""
    c.on_state(t, state_at(x, y, z, v=(0.0, 0.0, 0.2) if z < 0.05 else STILL))
    return c.target(t)


def airborne(c: Commander, t: float = 0.0, **params) -> Commander:
    """Armed and hovering at 1 m over home in HOLD, events cleared."""
    arm(c, t)
    assert c.command(CMD_NAV_TAKEOFF, (NAN,) * 6 + (1.0,))[0] == ACCEPTED
    fly_to(c, t + 0.01, z=0.5)
    c.set_mode(Mode.HOLD)
    fly_to(c, t + 0.02)
    c.events.clear()
    return c


def failsafes(c: Commander) -> list[str]:
    return [e.text for e in c.events if e.kind == EVENT_FAILSAFE]


def set_mode_cmd(main: int, sub: int) -> tuple[float, ...]:
    return (1.0, float(main), float(sub), NAN, NAN, NAN, NAN)


# -- ground-station heartbeat loss (COM_DL_LOSS_T, NAV_DLL_ACT) -------------------------------------------


def test_datalink_loss_fires_after_the_timeout_only_once_a_ground_station_was_heard():
    c = airborne(make(datalink_loss_timeout_s=10, datalink_loss_action=3))
    for t in (1.0, 50.0, 100.0):  # never heard a ground station: nothing to lose (PX4)
        fly_to(c, t)
    assert c.mode is Mode.HOLD and not failsafes(c)
    c.on_gcs_heartbeat(100.0)
    fly_to(c, 110.0)  # exactly the timeout: not yet (PX4 fires when it is exceeded)
    assert c.mode is Mode.HOLD and not failsafes(c)
    fly_to(c, 110.002)
    assert c.mode is Mode.LAND
    assert failsafes(c) == ["ground station lost for 10 s: landing"]
    fly_to(c, 120.0)  # fires once per loss
    assert failsafes(c) == ["ground station lost for 10 s: landing"]
    c.on_gcs_heartbeat(121.0)
    assert failsafes(c)[-1] == "ground station link regained"
    assert c.mode is Mode.LAND  # regaining the link does not undo the action


@pytest.mark.parametrize("action, mode", [(1, Mode.HOLD), (2, Mode.RTL), (3, Mode.LAND)])
def test_datalink_loss_action_is_the_parameter(action, mode):
    c = airborne(make(datalink_loss_timeout_s=5, datalink_loss_action=action))
    c.on_gcs_heartbeat(0.0)
    c.set_mode(Mode.POSCTL)
    fly_to(c, 5.01, x=1.0)  # away from home: a return has somewhere to go
    assert c.mode is mode


def test_datalink_loss_is_ignored_while_disarmed_and_never_downgrades_a_landing():
    c = make(datalink_loss_timeout_s=5, datalink_loss_action=1)
    c.on_gcs_heartbeat(0.0)
    c.on_state(20.0, state_at())
    assert c.target(20.0) is None and not failsafes(c)  # disarmed: no failsafe
    assert c.prearm_failure() == "ground station link lost"  # but no arming without the link
    c.on_gcs_heartbeat(20.0)
    airborne(c, 20.0)
    assert c.command(CMD_NAV_LAND, (NAN,) * 7)[0] == ACCEPTED
    fly_to(c, 25.5)
    assert c.mode is Mode.LAND  # a hold would be less safe than the landing under way
    assert failsafes(c) == ["ground station lost for 5 s: landing"]


def test_datalink_loss_action_none_only_warns():
    c = airborne(make(datalink_loss_timeout_s=5, datalink_loss_action=0))
    c.on_gcs_heartbeat(0.0)
    fly_to(c, 6.0)
    assert c.mode is Mode.HOLD and failsafes(c) == ["ground station lost for 5 s: no action"]
    assert c.prearm_failure() is None or c.prearm_failure() == "not landed"


# -- simulator link ------------------------------------------------------------------------------------------


def test_sim_link_loss_disarms_and_a_reconnect_sets_home_again():
    c = airborne(make())
    c.on_sim_link_lost()
    assert not c.armed and c.target(1.0) is None
    assert [(e.kind, e.severity) for e in c.events] == [(EVENT_FAILSAFE, 2)]  # critical
    assert "simulator link lost" in c.events[0].text
    assert c.prearm_failure() == "no state estimate (simulator link down)"
    c.events.clear()
    c.on_sim_link_up(reconnected=True)
    assert failsafes(c) == ["simulator link regained"]
    c.on_state(2.0, state_at(3.0, 4.0, 0.0))  # the new plant starts elsewhere: home moves there
    assert c.home_m == (3.0, 4.0, 0.0) and c.prearm_failure() is None


# -- geofence (GF_MAX_HOR_DIST, GF_MAX_VER_DIST, GF_ACTION, GF_LAND_T) --------------------------------------


FENCE = dict(geofence_max_hor_dist_m=2.0, geofence_max_ver_dist_m=1.5, geofence_land_after_s=3.0)


def test_geofence_breach_holds_inside_the_fence_then_lands():
    c = airborne(make(**FENCE))
    c.set_mode(Mode.POSCTL)
    fly_to(c, 1.0, x=2.0)  # on the boundary: inside
    assert c.mode is Mode.POSCTL
    target = fly_to(c, 1.1, x=2.001, y=0.0)
    assert c.mode is Mode.HOLD
    assert failsafes(c) == ["geofence 2 m radius breached: holding"]
    assert target.position_m == pytest.approx((1.9, 0.0, 1.0))  # clamped 0.1 m inside
    fly_to(c, 4.09, x=2.05)
    assert c.mode is Mode.HOLD  # no second breach while the first is handled
    fly_to(c, 4.101, x=1.95)
    assert c.mode is Mode.LAND
    assert failsafes(c)[-1] == "geofence: held 3 s, landing"


def test_geofence_ceiling_and_a_diagonal_breach_clamp_radially():
    c = airborne(make(**FENCE))
    c.set_mode(Mode.POSCTL)
    target = fly_to(c, 1.0, x=0.5, z=1.6)
    assert failsafes(c) == ["geofence 1.5 m height breached: holding"]
    assert target.position_m == pytest.approx((0.5, 0.0, 1.4))
    c = airborne(make(**FENCE))
    c.set_mode(Mode.POSCTL)
    target = fly_to(c, 1.0, x=3.0, y=4.0)  # 5 m out at 53 deg: held on the same bearing
    assert target.position_m == pytest.approx((1.9 * 0.6, 1.9 * 0.8, 1.0))


def test_geofence_clamps_offboard_setpoints_and_refuses_a_takeoff_above_it():
    c = make(**FENCE)
    arm(c)
    result, reason = c.command(CMD_NAV_TAKEOFF, (NAN,) * 6 + (1.45,))
    assert result == DENIED and "above the 1.5 m geofence" in reason  # the margin counts
    airborne(c)
    c.offboard_reference(Reference((5.0, 0.0, 3.0), (1.0, 0.0, 0.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    target = fly_to(c, 0.1)
    assert target.position_m == pytest.approx((1.9, 0.0, 1.4)) and target.velocity_m_s == (0.0, 0.0, 0.0)
    c.offboard_reference(Reference((5.0, 0.0, 1.0)))  # still beyond: announced once
    assert failsafes(c) == ["setpoint beyond the geofence: clamped to it"]
    c.offboard_reference(Reference((1.0, 0.0, 1.0)))
    assert fly_to(c, 0.2).position_m == (1.0, 0.0, 1.0)  # inside: as given
    c.offboard_reference(Reference((0.0, 9.0, 1.0)))
    assert len(failsafes(c)) == 2  # a new excursion is announced again
    # a trajectory sample inside the fence whose extrapolation runs out of it is clamped too
    c.offboard_reference(Reference((1.95, 0.0, 1.0), (1.0, 0.0, 0.0)))
    assert fly_to(c, 0.4).position_m == pytest.approx((1.9, 0.0, 1.0))


def test_geofence_a_pilot_command_rearms_it_and_warn_only_keeps_the_mode():
    c = airborne(make(**FENCE))
    c.set_mode(Mode.POSCTL)
    fly_to(c, 1.0, x=2.1)
    assert c.mode is Mode.HOLD
    c.offboard_reference(Reference(None, (1.0, 0.0, 0.0)))  # velocity only: flies out again
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.5, x=2.2)
    assert c.mode is Mode.HOLD and len(failsafes(c)) == 2
    c = airborne(make(geofence_action=1, **FENCE))
    c.set_mode(Mode.POSCTL)
    fly_to(c, 1.0, x=2.1)
    fly_to(c, 2.0, x=2.2)
    assert c.mode is Mode.POSCTL and failsafes(c) == ["geofence 2 m radius breached: no action"]
    fly_to(c, 3.0, x=1.0)
    fly_to(c, 4.0, x=2.1)  # out again after coming back: warned again
    assert len(failsafes(c)) == 2


@pytest.mark.parametrize("action, mode", [(3, Mode.RTL), (5, Mode.LAND), (0, Mode.POSCTL)])
def test_geofence_action_is_the_parameter(action, mode):
    c = airborne(make(geofence_action=action, **FENCE))
    c.set_mode(Mode.POSCTL)
    fly_to(c, 1.0, x=2.5)
    assert c.mode is mode
    assert bool(failsafes(c)) == (action != 0)  # 0: no fence at all
    if action == 0:
        c.offboard_reference(Reference((9.0, 0.0, 1.0)))
        assert c._setpoint.reference.position_m == (9.0, 0.0, 1.0)


def test_geofence_negative_land_time_holds_until_told():
    c = airborne(make(**{**FENCE, "geofence_land_after_s": -1.0}))
    c.set_mode(Mode.POSCTL)
    fly_to(c, 1.0, x=2.5)
    fly_to(c, 500.0, x=1.9)
    assert c.mode is Mode.HOLD


def test_arming_outside_the_fence_is_refused():
    c = make(**FENCE)
    c.on_state(1.0, state_at(2.5, 0.0, 0.0))  # home stays at the first state
    assert c.prearm_failure() == "outside the geofence"


# -- no takeoff after arming (COM_DISARM_PRFLT) ----------------------------------------------------------------


def test_no_takeoff_after_arming_disarms_at_the_timeout():
    c = make()
    arm(c, 5.0)
    c.on_state(14.99, state_at())
    assert c.target(14.99) is None and c.armed
    c.on_state(15.0, state_at())
    c.target(15.0)
    assert not c.armed
    assert [(e.kind, e.text) for e in c.events][-1] == (EVENT_FAILSAFE, "no takeoff 10 s after arming: disarmed")


def test_a_takeoff_or_a_negative_timeout_keeps_it_armed():
    c = make()
    arm(c)
    assert c.command(CMD_NAV_TAKEOFF, (NAN,) * 7)[0] == ACCEPTED
    for t in (1.0, 12.0, 20.0):
        fly_to(c, t)
    assert c.armed
    c = make()
    arm(c)
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.0, z=0.02)  # lifting off in offboard counts as a takeoff
    c.offboard_reference(Reference((0.0, 0.0, 0.0)))
    c.on_state(30.0, state_at())
    c.target(30.0)
    assert c.armed
    c = make(disarm_preflight_s=-1.0)
    arm(c)
    c.on_state(60.0, state_at())
    c.target(60.0)
    assert c.armed


def test_offboard_loss_events_are_failsafes_and_ordinary_ones_are_not():
    c = airborne(make())
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.5)
    fly_to(c, 7.0)
    assert failsafes(c) == ["offboard setpoints lost for 1 s: holding", "offboard still lost after 5 s: landing"]
    assert [e.kind for e in c.events if e.text == "mode OFFBOARD"] == [EVENT_INFO]


def test_a_setpoint_arriving_in_the_offboard_loss_hold_does_not_call_off_the_landing():
    """The hold after offboard loss lands after its further timeout even if setpoints come
    back meanwhile (they are not flown: the mode is HOLD); it was called off by any one of
    them, so a client that came back without asking for OFFBOARD hovered for ever."""
    c = airborne(make())
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.5)
    assert c.mode is Mode.HOLD
    c.on_state(3.0, state_at(0.0, 0.0, 1.0))
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    fly_to(c, 7.0)
    assert c.mode is Mode.LAND


def test_an_offboard_loss_does_not_outlive_a_disarm():
    """Killed during the offboard-loss hold and armed again later, the old loss must not
    land the new flight (it did, at once, with a failsafe event)."""
    c = airborne(make())
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.5)
    assert c.mode is Mode.HOLD
    assert c.command(CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0, NAN, NAN, NAN, NAN, NAN))[0] == ACCEPTED  # kill
    c.on_state(8.0, state_at())
    c.events.clear()
    arm(c, 8.0)
    c.target(8.0)  # the first tick, armed in HOLD on the ground
    assert c.mode is Mode.HOLD and not failsafes(c)
    assert c.command(CMD_NAV_TAKEOFF, (NAN,) * 6 + (1.0,))[0] == ACCEPTED
    fly_to(c, 8.1, z=0.5)
    assert c.armed and c.mode is Mode.TAKEOFF and not failsafes(c)


def test_a_pilot_mode_command_takes_over_from_the_offboard_loss_hold():
    c = airborne(make())
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.5)
    c.on_state(3.0, state_at(0.0, 0.0, 1.0))
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED  # back to offboard
    c.on_state(3.5, state_at(0.0, 0.0, 1.0))
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(4, 3))[0] == ACCEPTED  # and to hold, by hand
    fly_to(c, 7.0)
    assert c.mode is Mode.HOLD  # the old loss no longer lands it


def test_landed_after_a_flight_disarms_in_any_mode_and_a_failsafe_says_critical():
    """COM_DISARM_LAND applies in every mode once the vehicle has flown (PX4's land detector
    does not ask the mode): an offboard descent to the ground disarms 2 s after touchdown.
    It was LAND only, so a vehicle set down in OFFBOARD or HOLD stayed armed."""
    c = airborne(make())
    c.offboard_reference(Reference((0.0, 0.0, 0.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    assert not c.failsafe_active
    c.on_state(0.5, state_at())  # on the ground, still
    c.offboard_reference(Reference((0.0, 0.0, 0.0)))
    c.target(0.5)
    c.on_state(2.4, state_at())
    c.offboard_reference(Reference((0.0, 0.0, 0.0)))
    c.target(2.4)
    assert c.armed
    c.on_state(2.6, state_at())
    c.offboard_reference(Reference((0.0, 0.0, 0.0)))
    c.target(2.6)
    assert not c.armed and c.mode is Mode.HOLD


def test_a_failsafe_mode_is_flagged_until_a_command_takes_over():
    c = airborne(make())
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    fly_to(c, 1.5)
    assert c.mode is Mode.HOLD and c.failsafe_active
    c.changed = False
    c.on_state(2.0, state_at(0.0, 0.0, 1.0))
    c.offboard_reference(Reference((0.0, 0.0, 1.0)))
    assert c.command(CMD_DO_SET_MODE, set_mode_cmd(6, 0))[0] == ACCEPTED
    assert not c.failsafe_active and c.changed  # a heartbeat goes out at once with the new status


# -- the parameters -------------------------------------------------------------------------------------------


def test_failsafe_parameters_have_px4_names_defaults_and_ranges():
    from flightctl.params import load_setup

    store = ParameterStore(load_setup(), ServiceParams(), "pd")
    assert {n: store.get(n) for n in ("COM_DL_LOSS_T", "NAV_DLL_ACT", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST",
                                      "GF_ACTION", "GF_LAND_T", "COM_DISARM_PRFLT")} == {
        "COM_DL_LOSS_T": 10, "NAV_DLL_ACT": 2, "GF_MAX_HOR_DIST": 0.0, "GF_MAX_VER_DIST": 0.0, "GF_ACTION": 2,
        "GF_LAND_T": 5.0, "COM_DISARM_PRFLT": 10.0}
    assert store.spec("NAV_DLL_ACT").type == store.spec("GF_ACTION").type == "INT32"
    assert store.set("COM_DL_LOSS_T", 4, armed=False)[0] is False  # PX4's minimum is 5 s
    assert store.set("NAV_DLL_ACT", 5, armed=False)[0] is False  # terminate: not offered
    assert store.set("GF_ACTION", 4, armed=False) == (False, "GF_ACTION 4 (terminate) is not supported")
    assert store.set("GF_ACTION", 5, armed=True, param_type="INT32") == (True, None)
    assert store.set("GF_MAX_HOR_DIST", 3.0, armed=True) == (True, None)
    service = store.service_params()
    assert service.geofence_action == 5 and isinstance(service.geofence_action, int)
    assert service.geofence_max_hor_dist_m == 3.0


# -- end to end: the real daemon and plant in lockstep -------------------------------------------------------

HOLD_MODE = (4 << 16) | (3 << 24)
OFFBOARD_MODE = 6 << 16
LAND_MODE = (4 << 16) | (6 << 24)
ARM, TAKEOFF_CMD, SET_MODE = 400, 22, 176
# The client reads sim time from telemetry stamps (50 Hz) and may lag the daemon by what sits in
# its socket buffer; a failsafe seen on the client's clock is therefore up to one telemetry period
# early, and late by that lag (measured below 0.1 s here; the bound allows a loaded machine).
EARLY_S, LATE_S = 0.03, 0.3


@pytest.fixture()
def stack():
    s = start_stack()
    yield s
    s.stop()


def gcs_beat(gcs) -> None:
    gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, as MAVProxy


def fly_until(api, stop, each=None, wall_timeout_s: float = 60.0):
    """Poll the vehicle until ``stop(msg)``; call ``each()`` once per telemetry batch (50 Hz of
    sim time). Returns the stopping message, with the client's sim time when it arrived, and
    the positions seen on the way as (sim ms, LOCAL_POSITION_NED)."""
    positions = []
    deadline = time.monotonic() + wall_timeout_s
    while time.monotonic() < deadline:
        msgs = api.poll()
        for msg in msgs:
            if msg.get_type() == "LOCAL_POSITION_NED":
                positions.append((api.sim_ms, msg))
            if stop(msg):
                return msg, api.sim_ms, positions
        if each is not None and any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
            each()
    raise TimeoutError(f"stop condition not met; sim time {api.sim_ms} ms")


def heartbeat(cond):
    return lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and cond(m)


def take_off(api, each=None) -> None:
    assert api.command(ARM, 1).result == 0
    assert api.command(TAKEOFF_CMD).result == 0
    fly_until(api, lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z + 1.0) < 0.02 and abs(m.vz) < 0.05,
              each)


def test_e2e_ground_station_loss_lands_at_the_timeout_and_regain_is_announced(stack):
    api, gcs = stack.api, stack.gcs
    assert param_value(api.param_set("NAV_DLL_ACT", 3)) == 3  # land
    assert param_value(api.param_set("COM_DL_LOSS_T", 5)) == 5
    last_beat = [-1e9]

    def beat_every_second():
        if api.sim_ms - last_beat[0] >= 1000:
            gcs_beat(gcs)
            last_beat[0] = api.sim_ms

    def setpoint():
        api.position_ned(0.0, 0.0, -1.0)

    beat_every_second()
    take_off(api, beat_every_second)
    setpoint()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(2.0, lambda: (setpoint(), beat_every_second()))
    t_last_beat = last_beat[0]
    # no more ground-station heartbeats; the offboard stream goes on
    hb, t_land, _ = fly_until(api, heartbeat(lambda m: m.custom_mode != OFFBOARD_MODE), setpoint)
    assert hb.custom_mode == LAND_MODE and hb.base_mode & 128
    assert 5.0 - EARLY_S <= (t_land - t_last_beat) / 1000.0 <= 5.0 + LATE_S
    api.said("ground station lost for 5 s: landing")
    fly_until(api, heartbeat(lambda m: not m.base_mode & 128), setpoint)  # landed, auto-disarmed
    pos = api.local_position()
    assert abs(pos.z) < 0.03 and math.hypot(pos.x, pos.y) < 0.05
    gcs_beat(gcs)
    api.said("ground station link regained")


def test_e2e_simulator_loss_disarms_and_a_restarted_simulator_flies_again(stack):
    api, procs = stack.api, stack.processes
    take_off(api)
    t_before_ms = api.sim_ms
    killed = time.monotonic()
    procs.sim.kill()  # kill -9: the TCP link drops mid-flight
    procs.sim.wait()
    api.wait("HEARTBEAT", 5.0, lambda m: m.get_srcSystem() == 1 and not m.base_mode & 128)
    assert time.monotonic() - killed < 1.0  # the disarm is sent at once, not with the next 1 Hz beat
    api.said("simulator link lost: motors off, disarmed")
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
    procs.sim = subprocess.Popen(procs.sim.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 env=env)
    _wait_line(procs.sim, procs.output["sim_bridge"], "listening", 20.0, False)
    api.said("simulator link regained")
    first = api.wait("LOCAL_POSITION_NED", 10.0)
    assert first.time_boot_ms > t_before_ms  # the vehicle clock carries on across the reconnect
    assert abs(first.z) < 0.05  # the new plant starts on the ground
    servo = api.wait("SERVO_OUTPUT_RAW", 5.0)
    assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == [900] * 4  # motors off
    take_off(api)  # the same daemon arms and flies on the new simulator
    assert abs(api.local_position().z + 1.0) < 0.02
    assert "simulator link lost; reconnecting" in "".join(procs.output["flightctl"])


def test_e2e_a_wall_clock_ground_station_on_a_lockstep_stack_is_told_why_it_will_look_lost(stack):
    """Lockstep runs many times faster than the wall clock, and its timeouts count vehicle
    time, so a ground station beating at 1 Hz of wall time (QGroundControl, MAVProxy) looks
    lost between beats. The daemon says so once, with the way out."""
    gcs = stack.gcs
    gcs_beat(gcs)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:  # 1 s of wall time: many seconds of vehicle time
        gcs.poll()
    gcs_beat(gcs)
    text = gcs.said("wall-clock ground stations need real time (flightctl sim)")
    assert text.startswith("system 255 beats every 1.0 s wall")


def test_e2e_a_hung_simulator_is_dropped_after_its_timeout_and_a_new_one_flies(stack):
    """A simulator that keeps its socket open but sends nothing (SIGSTOP: hung) stops sim time
    too, so the daemon times it on the wall clock (--sim-timeout, 1 s): after it, the link is
    dropped and the simulator-loss failsafe runs; not before."""
    api, procs = stack.api, stack.processes
    take_off(api)
    os.kill(procs.sim.pid, signal.SIGSTOP)
    stopped = time.monotonic()
    try:
        api.wait("HEARTBEAT", 5.0, lambda m: m.get_srcSystem() == 1 and not m.base_mode & 128)
        noticed_s = time.monotonic() - stopped
        api.said("simulator link lost: motors off, disarmed")
    finally:
        procs.sim.kill()  # a stopped process still dies of SIGKILL
        procs.sim.wait()
    assert 1.0 <= noticed_s < 2.0  # the 1 s limit, checked every 0.1 s; the disarm goes out at once
    assert "simulator silent for" in "".join(procs.output["flightctl"])
    env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
    procs.sim = subprocess.Popen(procs.sim.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 env=env)
    _wait_line(procs.sim, procs.output["sim_bridge"], "listening", 20.0, False)
    api.said("simulator link regained")
    assert abs(api.wait("LOCAL_POSITION_NED", 10.0).z) < 0.05  # the new plant, on the ground
    take_off(api)
    assert abs(api.local_position().z + 1.0) < 0.02


def test_e2e_geofence_clamps_setpoints_holds_at_the_boundary_then_lands(stack):
    api = stack.api
    radius_m, ceiling_m, margin_m = 1.0, 1.5, 0.1
    assert param_value(api.param_set("GF_MAX_HOR_DIST", radius_m)) == radius_m
    assert param_value(api.param_set("GF_MAX_VER_DIST", ceiling_m)) == ceiling_m
    assert param_value(api.param_set("GF_LAND_T", 2.0)) == 2.0
    assert api.command(ARM, 1).result == 0
    assert api.command(TAKEOFF_CMD, *([NAN] * 6), 1.45).result == 2  # above the fence less its margin
    api.said("above the 1.5 m geofence")
    take_off(api)
    home = api.wait("HOME_POSITION", 5.0)

    def distance(m):
        return math.hypot(m.x - home.x, m.y - home.y)

    def height(m):
        return -(m.z - home.z)

    # A position setpoint 3 m out is clamped to the fence less the margin: no breach.
    far = lambda: api.position_ned(3.0, 0.0, -1.0)  # noqa: E731
    far()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(4.0, far)
    api.said("setpoint beyond the geofence: clamped")
    pos = api.local_position()
    assert distance(pos) == pytest.approx(radius_m - margin_m, abs=0.02)
    assert api.last["HEARTBEAT"].custom_mode == OFFBOARD_MODE
    # Climbing at 0.5 m/s: the ceiling breach holds the moment it is crossed.
    up = lambda: api.velocity_ned(0.0, 0.0, -0.5)  # noqa: E731
    hb, _, climb = fly_until(api, heartbeat(lambda m: m.custom_mode != OFFBOARD_MODE), up)
    assert hb.custom_mode == HOLD_MODE
    # Telemetry is sent after each tick, so the last sample before the HOLD heartbeat is from
    # before the breach (inside), at most one 20 ms sample period earlier (0.5 m/s: 1 cm).
    assert ceiling_m - 0.015 <= height(climb[-1][1]) <= ceiling_m
    api.said("geofence 1.5 m height breached: holding")
    t_breach = climb[-1][0]
    _, _, held = fly_until(api, lambda m: api.sim_ms >= t_breach + 1500)
    # Measured: it brakes 3 cm above the ceiling, is back inside within 0.4 s, and dips to 16 cm
    # below it (the z integral wound up on the climb) on its way to the hold point 10 cm below.
    assert max(height(m) for _, m in held) < ceiling_m + 0.05
    assert all(ceiling_m - 0.2 < height(m) < ceiling_m for t, m in held if t >= t_breach + 500)
    # The pilot takes over (offboard again) and flies out horizontally: held, then landed.
    out = lambda: api.velocity_ned(0.5, 0.0, 0.0)  # noqa: E731
    out()
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    hb, t_hold, leg = fly_until(api, heartbeat(lambda m: m.custom_mode == HOLD_MODE), out)
    assert radius_m - 0.015 <= distance(leg[-1][1]) <= radius_m
    api.said("geofence 1 m radius breached: holding")
    hb, t_land, held = fly_until(api, heartbeat(lambda m: m.custom_mode != HOLD_MODE), out)
    assert hb.custom_mode == LAND_MODE
    assert 2.0 - EARLY_S <= (t_land - t_hold) / 1000.0 <= 2.0 + EARLY_S  # both on the client's clock
    assert max(distance(m) for _, m in held) < radius_m + 0.1
    fly_until(api, heartbeat(lambda m: not m.base_mode & 128))  # landed and auto-disarmed
    pos = api.local_position()
    assert abs(height(pos)) < 0.03 and distance(pos) <= radius_m  # down inside the fence


def test_e2e_no_takeoff_after_arming_disarms_at_ten_seconds(stack):
    api = stack.api
    ack = api.command(ARM, 1)
    assert ack.result == 0
    t_armed = api.sim_ms
    hb, t_disarmed, _ = fly_until(api, heartbeat(lambda m: not m.base_mode & 128))
    assert 10.0 - EARLY_S <= (t_disarmed - t_armed) / 1000.0 <= 10.0 + LATE_S  # COM_DISARM_PRFLT default
    api.said("no takeoff 10 s after arming: disarmed")
