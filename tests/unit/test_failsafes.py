"""The failsafes: the commander's logic alone (pure: fed times and states); each failsafe end
to end with the real daemon and plant: tests/integration/test_failsafes_e2e.py.
"""

from __future__ import annotations

import os

import pytest

from flightctl.client import NAN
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
