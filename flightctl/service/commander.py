"""The commander: arming, flight modes, commands, offboard setpoints and the failsafes, as
PX4 does them. Pure logic, no I/O: it is fed times, states, decoded commands and link
events, and answers with MAV_RESULT codes, :class:`Event` s (STATUSTEXT, and the flight
log's failsafe list) and, each control tick, the target the controllers should fly (a
:class:`Reference`, an :class:`AttitudeTarget`, or ``None`` for motors off).

Failsafes (each a parameter of :class:`ServiceParams`, PX4's name in brackets):

* offboard setpoints lost (COM_OF_LOSS_T): hold, then land after COM_OBL_LAND_T;
* ground-station heartbeats lost while armed (COM_DL_LOSS_T, NAV_DLL_ACT): hold, return
  or land; only once a ground station has been heard, as PX4 does;
* simulator link lost: motors off, disarmed (:meth:`Commander.on_sim_link_lost`);
* geofence, a cylinder around home (GF_MAX_HOR_DIST, GF_MAX_VER_DIST, GF_ACTION): hold at a
  point clamped inside the fence, then land after GF_LAND_T; position setpoints beyond the
  fence are clamped to it, a takeoff above it is refused;
* armed on the ground without taking off (COM_DISARM_PRFLT): disarmed.

A failsafe never downgrades what the vehicle already does: it does not turn a landing into
a hold or a return (PX4's failsafe state machine takes the more severe action too).

Frames are internal (ENU / FLU); the MAVLink edge converts before calling in.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from flightctl.core.types import ZERO3, AttitudeTarget, Reference, VehicleState, fast_new
from flightctl.core.rotation import Vec3, quat_multiply, quat_to_euler
from flightctl.core.paramspec import INT, REAL, Param, SectionSpec, closed

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_CMD
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM: skip checks (arm) / kill (disarm)
# MAV_SEVERITY
SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 2, 4, 5, 6
# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
# Event kinds: the flight log lists the failsafe ones
EVENT_INFO, EVENT_FAILSAFE = "info", "failsafe"
#: time_boot_ms is whole milliseconds and the vehicle clock a float sum: a stamp this close to
#: a time counts as that time (else a sample due now could wait a tick on a rounding error).
STAMP_TOLERANCE_S = 0.0005


class Mode(enum.Enum):
    """PX4 flight modes as (main mode, sub mode); ``custom_mode = main << 16 | sub << 24``."""

    POSCTL = (3, 0)
    OFFBOARD = (6, 0)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)
    RTL = (4, 5)
    LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> Mode | None:
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        return None


#: NAV_DLL_ACT (PX4's values; 5 terminate and 6 disarm are not offered) -> failsafe mode.
DATALINK_LOSS_ACTIONS: dict[int, Mode | None] = {0: None, 1: Mode.HOLD, 2: Mode.RTL, 3: Mode.LAND}
#: GF_ACTION (PX4's values; 4 terminate is not offered) -> failsafe mode; 0 and 1 only warn.
GEOFENCE_ACTIONS: dict[int, Mode | None] = {0: None, 1: None, 2: Mode.HOLD, 3: Mode.RTL, 5: Mode.LAND}
#: How severe a failsafe mode is: a failsafe only ever moves up this order.
_SEVERITY = {Mode.HOLD: 1, Mode.RTL: 2, Mode.LAND: 3}
_DOING = {Mode.HOLD: "holding", Mode.RTL: "returning", Mode.LAND: "landing", None: "no action"}


@dataclass(frozen=True)
class ServiceParams:
    """Commander parameters (PX4 names where PX4 has one)."""

    takeoff_alt_m: float = 1.0  # MIS_TAKEOFF_ALT (PX4 default 2.5 m; a 30 g vehicle in a lab: 1 m)
    takeoff_speed_m_s: float = 0.5  # MPC_TKO_SPEED-like average climb rate
    land_speed_m_s: float = 0.3  # MPC_LAND_SPEED-like
    offboard_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T
    offboard_loss_land_after_s: float = 5.0  # then land after holding this long (COM_FAIL_ACT_T-like)
    disarm_after_land_s: float = 2.0  # COM_DISARM_LAND
    setpoint_extrapolation_s: float = 0.2  # how far a position+velocity setpoint is followed between samples
    setpoint_lead_max_s: float = 0.2  # a position setpoint stamped up to this far ahead is held until its time
    max_position_m: float = 100.0  # setpoints beyond this are absurd for this vehicle
    max_speed_m_s: float = 5.0
    max_acceleration_m_s2: float = 15.0
    landed_height_m: float = 0.03
    landed_speed_m_s: float = 0.15
    datalink_loss_timeout_s: float = 10.0  # COM_DL_LOSS_T (PX4 default 10 s)
    datalink_loss_action: int = 2  # NAV_DLL_ACT: 0 none, 1 hold, 2 return, 3 land (PX4's SITL quads: 2)
    geofence_max_hor_dist_m: float = 0.0  # GF_MAX_HOR_DIST from home, 0 off (PX4 default)
    geofence_max_ver_dist_m: float = 0.0  # GF_MAX_VER_DIST above home, 0 off (PX4 default)
    geofence_action: int = 2  # GF_ACTION: 0 none, 1 warn, 2 hold then land, 3 return, 5 land (PX4 default 2)
    geofence_land_after_s: float = 5.0  # GF_LAND_T: hold this long after a breach, then land; < 0 holds
    geofence_margin_m: float = 0.1  # hold points and clamped setpoints sit this far inside the fence
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT: disarm if no takeoff this long after arming; <= 0 off


def _service(key: str, type_: str, unit: str, name16: str, low: float, high: float, what: str, **extra) -> Param:
    return Param(key, type_, unit, what, closed(low, high), mavlink=(name16,), **extra)


#: The ``service:`` section of a gains file (optional, and each key in it: ``flightctl serve``
#: takes the rest from the :class:`ServiceParams` defaults), and these parameters over MAVLink.
#: The other ServiceParams fields are settings of the code, not parameters.
SERVICE_SECTION = SectionSpec(
    "service", "The commander's parameters (flightctl serve only; optional, each key defaulting to ServiceParams'). "
               "PX4's names and meanings.",
    params=(
        _service("takeoff_alt_m", REAL, "m", "MIS_TAKEOFF_ALT", 0.2, 10.0,
                 "Takeoff altitude used when NAV_TAKEOFF gives NaN (MAVSDK)"),
        _service("offboard_loss_timeout_s", REAL, "s", "COM_OF_LOSS_T", 0.1, 10.0,
                 "Offboard setpoint loss timeout before HOLD"),
        _service("offboard_loss_land_after_s", REAL, "s", "COM_OBL_LAND_T", 0.0, 60.0,
                 "After offboard loss, hold this long, then LAND"),
        _service("disarm_after_land_s", REAL, "s", "COM_DISARM_LAND", 0.0, 10.0, "Auto-disarm this long after landing"),
        _service("geofence_max_hor_dist_m", REAL, "m", "GF_MAX_HOR_DIST", 0.0, 10000.0,
                 "Geofence radius around home, 0 off"),
        _service("geofence_max_ver_dist_m", REAL, "m", "GF_MAX_VER_DIST", 0.0, 10000.0,
                 "Geofence height above home, 0 off"),
        _service("datalink_loss_timeout_s", INT, "s", "COM_DL_LOSS_T", 5, 300,
                 "Ground-station heartbeat loss time before NAV_DLL_ACT (PX4: an integer, 5..300)"),
        _service("datalink_loss_action", INT, "", "NAV_DLL_ACT", 0, 3,
                 "Ground-station loss action: 0 none, 1 hold, 2 return, 3 land"),
        _service("geofence_action", INT, "", "GF_ACTION", 0, 5,
                 "Geofence breach: 0 none, 1 warn, 2 hold then land, 3 return, 5 land (PX4's 4, terminate, is "
                 "not supported)", unsupported={4: "terminate"}),
        _service("geofence_land_after_s", REAL, "s", "GF_LAND_T", -1.0, 600.0,
                 "After a geofence hold, land after this long; negative holds"),
        _service("disarm_preflight_s", REAL, "s", "COM_DISARM_PRFLT", -1.0, 600.0,
                 "Disarm if no takeoff this long after arming; <= 0 off"),
    ),
)


@dataclass
class Event:
    severity: int  # MAV_SEVERITY
    text: str  # STATUSTEXT (50 bytes go on the wire)
    kind: str = EVENT_INFO  # EVENT_FAILSAFE for failsafes firing, escalating and clearing


@dataclass
class _Setpoint:
    reference: Reference | None
    attitude: AttitudeTarget | None
    sample_s: float  # the vehicle time the setpoint describes (its stamp, or its arrival)
    yaw_set: bool = True  # False: the reference's yaw is the vehicle's at arrival, turning at its yaw rate
    free_position: tuple[bool, bool, bool] | None = None  # axes flown from the vehicle's own position
    free_velocity: tuple[bool, bool, bool] | None = None  # ... and velocity (acceleration only)
    rates_only: bool = False  # an attitude target of body rates: its attitude turns at them
    arrival_s: float | None = None  # when it arrived (vehicle time), if not its sample time


@dataclass
class Commander:
    params: ServiceParams
    max_collective_thrust_n: float
    armed: bool = False
    mode: Mode = Mode.HOLD
    landed: bool = True
    events: list[Event] = field(default_factory=list)
    changed: bool = False  # an arming or mode change since the last heartbeat
    setpoint_changed: bool = False  # a setpoint took force (arrived for now, or came due) since the daemon looked
    sim_connected: bool = False
    loop_rate_problem: str | None = None  # set by the daemon: the attitude rate cannot tick here
    _setpoint: _Setpoint | None = None
    _pending: list[_Setpoint] = field(default_factory=list)  # samples stamped ahead, by stamp, not yet due
    _setpoint_rx_s: float | None = None  # when the last setpoint (in force or pending) arrived
    _hold: Reference | None = None
    _mode_entered_s: float = 0.0
    _path_start: Vec3 = (0.0, 0.0, 0.0)
    _takeoff_target_z: float = 0.0
    _landed_since_s: float | None = None
    _state: VehicleState | None = None
    _now_s: float = 0.0
    _offboard_lost_s: float | None = None
    home_m: Vec3 = (0.0, 0.0, 0.0)
    _armed_s: float = 0.0
    _taken_off: bool = False  # since arming
    _gcs_heartbeat_s: float | None = None  # the last ground-station heartbeat (None: never heard)
    _gcs_lost: bool = False
    _fence_breach_s: float | None = None  # a breach being handled (no new one until a command)
    _fence_hold: bool = False  # the breach is held and lands after GF_LAND_T
    _fence_clamping: bool = False  # setpoints are being clamped (announced once)
    #: a failsafe has taken the mode (HEARTBEAT says CRITICAL) until a command takes over, or disarm
    failsafe_active: bool = False

    # -- inputs ---------------------------------------------------------------------------

    def on_state(self, now_s: float, state: VehicleState) -> None:
        """A new state estimate (every physics step)."""
        self._now_s = now_s
        if self._state is None:
            self.home_m = state.position_m
        self._state = state
        height = state.position_m[2] - self.home_m[2]
        vx, vy, vz = state.velocity_m_s
        still = height < self.params.landed_height_m and math.sqrt(vx * vx + vy * vy + vz * vz) < self.params.landed_speed_m_s
        if still and self.mode is not Mode.TAKEOFF:
            if self._landed_since_s is None:
                self._landed_since_s = now_s
            self.landed = True
        elif not still:
            self._landed_since_s = None
            self.landed = False
            if self.armed:
                self._taken_off = True

    def announce(self, severity: int, text: str, kind: str = EVENT_INFO) -> None:
        self.events.append(Event(severity, text, kind))

    # -- links ------------------------------------------------------------------------------------

    def on_gcs_heartbeat(self, now_s: float) -> None:
        """A ground station's HEARTBEAT arrived (MAV_TYPE_GCS, another system than ours)."""
        self._gcs_heartbeat_s = now_s
        if self._gcs_lost:
            self._gcs_lost = False
            self.announce(SEVERITY_NOTICE, "ground station link regained", EVENT_FAILSAFE)

    def _gcs_link_lost(self, now_s: float) -> bool:
        last = self._gcs_heartbeat_s
        return last is not None and now_s - last > self.params.datalink_loss_timeout_s

    def on_sim_link_lost(self) -> None:
        """The simulator (the state feed and the motors) is gone: motors off, disarm. The next
        state after a reconnect sets home again."""
        self.sim_connected = False
        self._state = None
        if self.armed:
            self.disarm("simulator link lost: motors off, disarmed", EVENT_FAILSAFE, SEVERITY_CRITICAL)
        else:
            self.announce(SEVERITY_CRITICAL, "simulator link lost", EVENT_FAILSAFE)

    def on_sim_link_up(self, reconnected: bool) -> None:
        self.sim_connected = True
        if reconnected:
            self.announce(SEVERITY_NOTICE, "simulator link regained", EVENT_FAILSAFE)

    def set_mode(self, mode: Mode, reason: str | None = None) -> None:
        if mode is self.mode:
            return
        self.mode = mode
        self.changed = True
        self._mode_entered_s = self._now_s
        state = self._state
        if state is not None:
            self._path_start = state.position_m
            if mode is Mode.HOLD or mode is Mode.POSCTL:
                self._hold = Reference(state.position_m, (0.0, 0.0, 0.0), yaw_rad=quat_to_euler(state.attitude_q)[2])
            if mode is Mode.TAKEOFF:
                self._hold = Reference(state.position_m, (0.0, 0.0, 0.0), yaw_rad=quat_to_euler(state.attitude_q)[2])
        if reason:
            self.announce(SEVERITY_INFO, reason)

    # -- commands -------------------------------------------------------------------------

    def command(self, command: int, p: tuple[float, ...]) -> tuple[int, str | None]:
        """Handle COMMAND_LONG / COMMAND_INT ``command`` with params ``p`` (7 values).

        Returns ``(MAV_RESULT, reason)``; the reason goes out as STATUSTEXT on refusal.
        """
        if command == CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p)
        if command == CMD_NAV_TAKEOFF:
            result = self._takeoff(p)
        elif command == CMD_NAV_LAND:
            if not self.armed:
                return DENIED, "land refused: not armed"
            self.set_mode(Mode.LAND, "landing")
            result = ACCEPTED, None
        elif command == CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                return DENIED, "return refused: not armed"
            self.set_mode(Mode.RTL, "returning to launch")
            result = ACCEPTED, None
        elif command == CMD_DO_SET_MODE:
            result = self._do_set_mode(p)
        else:
            return UNSUPPORTED, None
        if result[0] == ACCEPTED:
            # The pilot has taken over from a failsafe action: a new breach is handled anew,
            # and an offboard-loss hold no longer lands on its own.
            self._fence_breach_s = None
            self._fence_hold = False
            self._offboard_lost_s = None
            if self.failsafe_active:
                self.failsafe_active = False
                self.changed = True  # the HEARTBEAT's system_status changes at once
        return result

    def _arm_disarm(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        arm, force = p[0], p[1] == FORCE_MAGIC
        if not math.isfinite(arm) or arm not in (0.0, 1.0):
            return DENIED, f"arm/disarm refused: param1 must be 0 or 1 (got {arm})"
        if arm == 1.0:
            if self.armed:
                return ACCEPTED, None
            if not force:
                reason = self.prearm_failure()
                if reason:
                    return DENIED, f"arming refused: {reason}"
            self.armed = True
            self.changed = True
            self._landed_since_s = self._now_s if self.landed else None
            self._armed_s = self._now_s
            self._taken_off = not self.landed
            self._fence_breach_s, self._fence_hold = None, False
            if self.mode is not Mode.OFFBOARD:
                self.set_mode(Mode.HOLD)
            self._hold = self._hold_here()
            self.announce(SEVERITY_INFO, "armed")
            return ACCEPTED, None
        if not self.armed:
            return ACCEPTED, None
        if not self.landed and not force:
            return DENIED, "disarm refused: in the air (land first, or force with 21196)"
        self.disarm("disarmed" if not force else "killed: motors off")
        return ACCEPTED, None

    def disarm(self, reason: str, kind: str = EVENT_INFO, severity: int = SEVERITY_INFO) -> None:
        self.armed = False
        self.changed = True
        self.failsafe_active = False
        self._offboard_lost_s = None  # (an old loss must not land the next flight)
        self._setpoint = None
        self._pending = []
        self._setpoint_rx_s = None
        self._fence_breach_s, self._fence_hold = None, False
        if self.mode is not Mode.HOLD:
            self.mode = Mode.HOLD
        self.announce(severity, reason, kind)

    def prearm_failure(self) -> str | None:
        """Why the vehicle may not arm now (``None`` when it may)."""
        if not self.sim_connected or self._state is None:
            return "no state estimate (simulator link down)"
        if self.loop_rate_problem:
            return self.loop_rate_problem
        if not self.landed:
            return "not landed"
        if self.mode is Mode.OFFBOARD and not self._setpoint_fresh():
            return "offboard mode without a recent setpoint"
        if self.fence_breach(self._state.position_m):
            return "outside the geofence"
        if self.params.datalink_loss_action and self._gcs_link_lost(self._now_s):
            return "ground station link lost"
        return None

    def _takeoff(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        if not self.armed:
            return DENIED, "takeoff refused: not armed"
        if not self.landed and self.mode is not Mode.HOLD:
            return TEMPORARILY_REJECTED, "takeoff refused: already flying"
        alt = p[6]
        if math.isnan(alt):
            height = self.params.takeoff_alt_m  # MAVSDK sends NaN: use MIS_TAKEOFF_ALT
        elif not math.isfinite(alt) or not 0.0 < alt < 100.0:
            return DENIED, f"takeoff refused: altitude {alt} m out of range (0, 100)"
        else:
            height = alt
        ceiling = self.params.geofence_max_ver_dist_m
        if ceiling > 0.0 and height > ceiling - self._fence_inset(ceiling):
            return DENIED, f"takeoff refused: {height:g} m above the {ceiling:g} m geofence"
        self._takeoff_target_z = self.home_m[2] + height
        self._taken_off = True
        self.set_mode(Mode.TAKEOFF, f"taking off to {height:.2f} m")
        self.landed = False
        self._landed_since_s = None
        return ACCEPTED, None

    def _do_set_mode(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        base, main, sub = p[0], p[1], p[2]
        if not (math.isfinite(base) and math.isfinite(main) and math.isfinite(sub)):
            return DENIED, "set mode refused: non-finite parameters"
        if not int(base) & 1:
            return UNSUPPORTED, "set mode refused: only custom (PX4) modes are supported"
        mode = Mode.from_main_sub(int(main), int(sub))
        if mode is None:
            return UNSUPPORTED, f"set mode refused: unknown PX4 mode {int(main)}/{int(sub)}"
        if mode is Mode.OFFBOARD and not self._setpoint_fresh():
            return TEMPORARILY_REJECTED, "offboard refused: no setpoint in the last %.1f s" % (
                self.params.offboard_loss_timeout_s
            )
        if mode in (Mode.LAND, Mode.RTL, Mode.TAKEOFF) and not self.armed:
            return DENIED, f"{mode.name.lower()} refused: not armed"
        if mode is Mode.TAKEOFF:
            return self._takeoff((math.nan,) * 7)
        self.set_mode(mode, f"mode {mode.name}")
        return ACCEPTED, None

    # -- offboard setpoints -----------------------------------------------------------------

    def offboard_reference(self, reference: Reference, stamp_s: float | None = None, *, yaw_set: bool = True,
                           free_position: tuple[bool, bool, bool] | None = None,
                           free_velocity: tuple[bool, bool, bool] | None = None) -> None:
        """A position-target setpoint. ``stamp_s`` is its ``time_boot_ms`` (vehicle time);
        ``yaw_set``, ``free_position`` and ``free_velocity`` as in
        :class:`~flightctl.service.edge.PositionSetpoint`.

        * Stamped within the extrapolation window before the vehicle clock: a trajectory
          sample at that time, so how late a client's packet lands does not matter.
        * A position setpoint stamped up to ``setpoint_lead_max_s`` ahead: held until the
          clock reaches its stamp, then flown from there. A client that streams a trajectory
          a little ahead so has each sample in force at its own time, across a step in
          velocity too, however late within the lead its packet lands.
        * Otherwise (PX4 ignores the field; MAVSDK sends its own clock, MAVProxy 0), and for
          velocity-only setpoints: the arrival time, and the setpoint is flown at once.

        A setpoint revises the trajectory from its time on: samples pending at or after it
        are dropped. Stamps are compared within :data:`STAMP_TOLERANCE_S`."""
        now = self._now_s
        p = self.params
        sample = now
        ahead = False
        if stamp_s is not None:
            if now - p.setpoint_extrapolation_s <= stamp_s <= now + STAMP_TOLERANCE_S:
                sample = stamp_s
            elif reference.position_m is not None and now + STAMP_TOLERANCE_S < stamp_s <= now + p.setpoint_lead_max_s:
                sample, ahead = stamp_s, True
        # (a setpoint with free axes holds placeholders there until each tick puts the vehicle's
        # own values in: the fence then clamps that, in target())
        free = free_position is not None or free_velocity is not None
        clamped = reference if free else self._fence_clamp_reference(reference)
        if clamped is not reference and not self._fence_clamping:
            self.announce(SEVERITY_WARNING, "setpoint beyond the geofence: clamped to it", EVENT_FAILSAFE)
        self._fence_clamping = clamped is not reference
        self._promote_due(now)
        pending = self._pending
        if pending and pending[-1].sample_s >= sample:
            self._pending = pending = [q for q in pending if q.sample_s < sample]
        setpoint = _Setpoint(clamped, None, sample, yaw_set, free_position, free_velocity, arrival_s=now)
        if ahead:
            pending.append(setpoint)  # in stamp order: every later one was just dropped
        else:
            self._setpoint = setpoint
            self.setpoint_changed = True
        self._setpoint_rx_s = now

    def offboard_attitude(self, target: AttitudeTarget, rates_only: bool = False) -> None:
        """A SET_ATTITUDE_TARGET. ``rates_only`` (its attitude ignored): ``target``'s attitude
        is the vehicle's at arrival, and from there it turns at the target's body rates
        (:meth:`_turned`), so the attitude loop flies the rates rather than pull back to it."""
        self._setpoint = _Setpoint(None, target, self._now_s, rates_only=rates_only)
        self.setpoint_changed = True
        self._pending = []
        self._setpoint_rx_s = self._now_s

    def _promote_due(self, now_s: float) -> None:
        """The newest pending sample whose stamp the clock has reached is put in force."""
        pending = self._pending
        due_s = now_s + STAMP_TOLERANCE_S
        if not pending or pending[0].sample_s > due_s:
            return
        k = 1
        while k < len(pending) and pending[k].sample_s <= due_s:
            k += 1
        self._setpoint = pending[k - 1]
        self.setpoint_changed = True
        del pending[:k]

    def check_setpoint(self, position: Vec3 | None, velocity: Vec3 | None, acceleration: Vec3 | None) -> str | None:
        """Why a position-target setpoint is refused (``None`` if it is acceptable)."""
        for name, vec, limit in (
            ("position", position, self.params.max_position_m),
            ("velocity", velocity, self.params.max_speed_m_s),
            ("acceleration", acceleration, self.params.max_acceleration_m_s2),
        ):
            if vec is None:
                continue
            if not all(math.isfinite(c) for c in vec):
                return f"setpoint refused: non-finite {name}"
            if math.sqrt(sum(c * c for c in vec)) > limit:
                return f"setpoint refused: {name} beyond {limit:g}"
        return None

    def _setpoint_fresh(self) -> bool:
        rx = self._setpoint_rx_s
        return rx is not None and self._now_s - rx <= self.params.offboard_loss_timeout_s

    # -- the control target ----------------------------------------------------------------

    def _hold_here(self) -> Reference | None:
        state = self._state
        if state is None:
            return None
        return Reference(state.position_m, (0.0, 0.0, 0.0), yaw_rad=quat_to_euler(state.attitude_q)[2])

    def target(self, now_s: float) -> Reference | AttitudeTarget | None:
        """What the controllers fly this tick; ``None`` means motors off."""
        self._now_s = now_s
        if not self.armed or self._state is None:
            return None
        self._failsafes(now_s)
        if not self.armed:
            return None
        if self._pending and self._pending[0].sample_s <= now_s + STAMP_TOLERANCE_S:
            self._promote_due(now_s)
        mode = self.mode
        if mode is Mode.OFFBOARD:
            sp = self._setpoint
            if sp is None:
                return self._hold
            if sp.reference is None:
                return self._turned(sp.attitude, now_s - sp.sample_s) if sp.rates_only else sp.attitude
            reference = self._extrapolated(sp.reference, now_s - sp.sample_s)
            if reference[6]:  # yaw_rate_rad_s
                reference = self._yaw_turned(reference, sp, now_s)
            if sp.free_position is not None or sp.free_velocity is not None:
                reference = self._vehicle_axes(reference, sp)
            return self._fence_clamp_reference(reference)
        if self.landed and mode in (Mode.HOLD, Mode.POSCTL, Mode.LAND):
            return None  # armed and idle on the ground
        if mode is Mode.TAKEOFF:
            return self._vertical_path(self._takeoff_target_z, self.params.takeoff_speed_m_s, then=Mode.HOLD)
        if mode is Mode.LAND:
            return self._descent()
        if mode is Mode.RTL:
            return self._return()
        return self._hold

    def _extrapolated(self, reference: Reference, age_s: float) -> Reference:
        """A position setpoint that also carries velocity (and acceleration) is a sample of a
        trajectory: between samples the target moves along it, for at most
        ``setpoint_extrapolation_s``, so the flight does not depend on when exactly a 20-50 Hz
        setpoint stream arrives. Position-only setpoints (zero velocity) are held as given."""
        p, v = reference.position_m, reference.velocity_m_s
        if p is None or v is None or age_s <= 0.0:
            return reference
        dt = min(age_s, self.params.setpoint_extrapolation_s)
        # (written out: it runs on every offboard tick, where three generator expressions and
        # NamedTuple._replace cost 7 % of a whole lockstep exchange)
        (px, py, pz), (vx, vy, vz) = p, v
        (ax, ay, az), (jx, jy, jz) = reference.acceleration_m_s2, reference.jerk_m_s3
        h2, h3 = 0.5 * dt * dt, dt * dt * dt / 6.0
        return fast_new(Reference, (
            (px + vx * dt + ax * h2 + jx * h3, py + vy * dt + ay * h2 + jy * h3, pz + vz * dt + az * h2 + jz * h3),
            (vx + ax * dt + jx * h2, vy + ay * dt + jy * h2, vz + az * dt + jz * h2),
            (ax + jx * dt, ay + jy * dt, az + jz * dt),
            *reference[3:],
        ))

    def _yaw_turned(self, reference: Reference, sp: _Setpoint, now_s: float) -> Reference:
        """The reference's yaw advanced at its yaw rate up to ``now_s``: from the setpoint's
        arrival when it gave a yaw rate and no yaw (a rate command, as PX4 flies it: its yaw is
        the heading at arrival; without this the yaw loop pulls back to it, 1 rad/s flew 0.89
        rad/s at 20 Hz re-sends), from its sample time and within ``setpoint_extrapolation_s``
        when it gave both (a trajectory sample, as :meth:`_extrapolated`)."""
        if not sp.yaw_set:
            dt = now_s - (sp.sample_s if sp.arrival_s is None else sp.arrival_s)
        else:
            dt = min(now_s - sp.sample_s, self.params.setpoint_extrapolation_s)
        if dt <= 0.0:
            return reference
        yaw = math.remainder(reference[5] + reference[6] * dt, math.tau)
        return fast_new(Reference, (*reference[:5], yaw, *reference[6:]))

    def _vehicle_axes(self, reference: Reference, sp: _Setpoint) -> Reference:
        """The vehicle's own position (and velocity) on the axes the setpoint leaves free, so
        that no controller pulls them: a velocity or acceleration command on those axes."""
        state = self._state
        p, v = reference[0], reference[1]
        fp, fv = sp.free_position, sp.free_velocity
        if fp is not None:
            p = tuple(state.position_m[i] if fp[i] else p[i] for i in range(3))
        if fv is not None:
            v = tuple(state.velocity_m_s[i] if fv[i] else v[i] for i in range(3))
        return fast_new(Reference, (p, v, *reference[2:]))

    def _turned(self, target: AttitudeTarget, age_s: float) -> AttitudeTarget:
        """A body-rate attitude target's attitude turned at its rates (body frame) over
        ``age_s`` from the vehicle's attitude at arrival: the attitude loop then holds the
        rates, where a fixed attitude would pull the vehicle back to where it was."""
        if age_s <= 0.0:
            return target
        wx, wy, wz = target.body_rate_rad_s
        rate = math.sqrt(wx * wx + wy * wy + wz * wz)
        if rate == 0.0:
            return target
        half = 0.5 * rate * age_s
        k = math.sin(half) / rate
        turned = quat_multiply(target.attitude_q, (math.cos(half), wx * k, wy * k, wz * k))
        return target._replace(attitude_q=turned)

    def _vertical_path(self, target_z: float, speed_m_s: float, then: Mode) -> Reference:
        """A rest-to-rest quintic climb from where the mode began to ``target_z``."""
        sx, sy, sz = self._path_start
        yaw = self._hold.yaw_rad if self._hold else 0.0
        distance = target_z - sz
        duration = max(abs(distance) / speed_m_s * 1.875, 0.5)  # quintic peak speed = 1.875 * mean
        u = (self._now_s - self._mode_entered_s) / duration
        if u >= 1.0:
            self.set_mode(then)
            self._hold = Reference((sx, sy, target_z), (0.0, 0.0, 0.0), yaw_rad=yaw)
            return self._hold
        s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
        ds = 30.0 * u * u * (1.0 - u) * (1.0 - u) / duration
        dds = 60.0 * u * (1.0 - 3.0 * u + 2.0 * u * u) / (duration * duration)
        return Reference((sx, sy, sz + distance * s), (0.0, 0.0, distance * ds), (0.0, 0.0, distance * dds), yaw_rad=yaw)

    def _descent(self) -> Reference:
        sx, sy, sz = self._path_start
        yaw = self._hold.yaw_rad if self._hold else 0.0
        v = self.params.land_speed_m_s
        z = max(sz - v * (self._now_s - self._mode_entered_s), self.home_m[2] - 0.2)
        return Reference((sx, sy, z), (0.0, 0.0, -v if z > self.home_m[2] - 0.2 else 0.0), yaw_rad=yaw)

    def _return(self) -> Reference:
        hx, hy, _ = self.home_m
        sx, sy, sz = self._path_start
        dx, dy = hx - sx, hy - sy
        distance = math.hypot(dx, dy)
        speed = 0.5
        elapsed = self._now_s - self._mode_entered_s
        if distance < 1e-6 or elapsed * speed >= distance:
            self._path_start = (hx, hy, sz)
            self.set_mode(Mode.LAND, "over home: landing")
            return Reference((hx, hy, sz), (0.0, 0.0, 0.0))
        f = elapsed * speed / distance
        return Reference((sx + dx * f, sy + dy * f, sz), (dx / distance * speed, dy / distance * speed, 0.0))

    def _failsafes(self, now_s: float) -> None:
        p = self.params
        if self.mode is Mode.OFFBOARD and not self._setpoint_fresh():
            self._offboard_lost_s = now_s
            self._failsafe_mode(Mode.HOLD)
            self._hold = self._hold_here()
            self.announce(SEVERITY_WARNING, f"offboard setpoints lost for {p.offboard_loss_timeout_s:g} s: holding",
                          EVENT_FAILSAFE)
        if (
            self._offboard_lost_s is not None
            and self.mode is Mode.HOLD
            and now_s - self._offboard_lost_s >= p.offboard_loss_land_after_s
        ):
            self._offboard_lost_s = None
            self._failsafe_mode(Mode.LAND)
            self.announce(SEVERITY_WARNING, f"offboard still lost after {p.offboard_loss_land_after_s:g} s: landing",
                          EVENT_FAILSAFE)
        if not self._gcs_lost and self._gcs_link_lost(now_s):
            self._gcs_lost = True
            action = DATALINK_LOSS_ACTIONS.get(int(p.datalink_loss_action))
            self._enter_failsafe(action, f"ground station lost for {p.datalink_loss_timeout_s:g} s")
        self._geofence(now_s)
        # Landed after a flight, in any mode (as PX4's COM_DISARM_LAND), or landed in LAND.
        if self.landed and self._landed_since_s is not None and (self._taken_off or self.mode is Mode.LAND):
            if now_s - self._landed_since_s >= p.disarm_after_land_s:
                self.disarm("landed: auto-disarmed")
        if (
            self.armed
            and p.disarm_preflight_s > 0.0
            and not self._taken_off
            and self.landed
            and now_s - self._armed_s >= p.disarm_preflight_s
        ):
            self.disarm(f"no takeoff {p.disarm_preflight_s:g} s after arming: disarmed", EVENT_FAILSAFE,
                        SEVERITY_WARNING)

    def _failsafe_mode(self, mode: Mode) -> None:
        """A failsafe takes ``mode``: HEARTBEAT reports CRITICAL until a command takes over."""
        if not self.failsafe_active:
            self.failsafe_active = True
            self.changed = True
        self.set_mode(mode)

    def _enter_failsafe(self, mode: Mode | None, text: str, hold_at: Vec3 | None = None) -> Mode | None:
        """Take failsafe ``mode`` (``None``: warn only) unless the vehicle already does something
        more severe; announce what it does. A hold holds at ``hold_at`` (default: here)."""
        if mode is not None and _SEVERITY.get(self.mode, 0) <= _SEVERITY[mode]:
            was_holding = self.mode is Mode.HOLD
            self._failsafe_mode(mode)
            if mode is Mode.HOLD and (hold_at is not None or not was_holding):
                here = self._hold_here()
                if hold_at is not None and here is not None:
                    here = here._replace(position_m=hold_at)
                self._hold = here
        acting = self.mode if mode is not None else None
        self.announce(SEVERITY_WARNING, f"{text}: {_DOING[acting]}", EVENT_FAILSAFE)
        return acting

    # -- geofence -------------------------------------------------------------------------------------

    @property
    def fence_enabled(self) -> bool:
        p = self.params
        return int(p.geofence_action) != 0 and (p.geofence_max_hor_dist_m > 0.0 or p.geofence_max_ver_dist_m > 0.0)

    def _fence_inset(self, limit_m: float) -> float:
        return min(self.params.geofence_margin_m, 0.5 * limit_m)

    def fence_breach(self, position: Vec3) -> str | None:
        """Which limit of the fence around home ``position`` is beyond (``None``: inside, or no fence)."""
        if not self.fence_enabled:
            return None
        p = self.params
        hx, hy, hz = self.home_m
        radius, ceiling = p.geofence_max_hor_dist_m, p.geofence_max_ver_dist_m
        if radius > 0.0 and math.hypot(position[0] - hx, position[1] - hy) > radius:
            return f"{radius:g} m radius"
        if ceiling > 0.0 and position[2] - hz > ceiling:
            return f"{ceiling:g} m height"
        return None

    def fence_clamp(self, position: Vec3) -> Vec3:
        """``position`` brought inside the fence: a limit it is beyond is replaced by the limit
        less the margin (radially for the radius). Inside, it is returned unchanged."""
        p = self.params
        hx, hy, hz = self.home_m
        x, y, z = position
        radius, ceiling = p.geofence_max_hor_dist_m, p.geofence_max_ver_dist_m
        if radius > 0.0:
            distance = math.hypot(x - hx, y - hy)
            if distance > radius:
                f = (radius - self._fence_inset(radius)) / distance
                x, y = hx + (x - hx) * f, hy + (y - hy) * f
        if ceiling > 0.0 and z - hz > ceiling:
            z = hz + ceiling - self._fence_inset(ceiling)
        return (x, y, z)

    def _fence_clamp_reference(self, reference: Reference) -> Reference:
        """A position reference beyond the fence becomes a hold at the clamped point (its
        velocity would carry it out again); inside, the same object is returned."""
        position = reference.position_m
        if position is None or self.fence_breach(position) is None:
            return reference
        return Reference(self.fence_clamp(position), ZERO3, yaw_rad=reference.yaw_rad)

    def _geofence(self, now_s: float) -> None:
        p = self.params
        state = self._state
        if self._fence_breach_s is None:
            breach = None if self.landed else self.fence_breach(state.position_m)
            if breach is not None:
                self._fence_breach_s = now_s
                action = GEOFENCE_ACTIONS.get(int(p.geofence_action))
                acting = self._enter_failsafe(action, f"geofence {breach} breached",
                                              hold_at=self.fence_clamp(state.position_m))
                self._fence_hold = acting is Mode.HOLD and p.geofence_land_after_s >= 0.0
            return
        if GEOFENCE_ACTIONS.get(int(p.geofence_action)) is None and self.fence_breach(state.position_m) is None:
            self._fence_breach_s = None  # warn-only: back inside, the next breach warns again
        if self._fence_hold and self.mode is Mode.HOLD and now_s - self._fence_breach_s >= p.geofence_land_after_s:
            self._fence_hold = False
            self._failsafe_mode(Mode.LAND)
            self.announce(SEVERITY_WARNING, f"geofence: held {p.geofence_land_after_s:g} s, landing", EVENT_FAILSAFE)

    # -- telemetry helpers -------------------------------------------------------------------

    @property
    def landed_state(self) -> int:
        if self.mode is Mode.TAKEOFF:
            return LANDED_TAKEOFF
        if self.mode is Mode.LAND and not self.landed:
            return LANDED_LANDING
        return LANDED_ON_GROUND if self.landed else LANDED_IN_AIR

