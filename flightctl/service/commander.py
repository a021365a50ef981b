"""The commander: arming, flight modes, commands, offboard setpoints and the offboard-loss
failsafe, as PX4 does them. Pure logic, no I/O: it is fed times, states and decoded
commands, and answers with MAV_RESULT codes, STATUSTEXT events and, each control tick, the
target the controllers should fly (a :class:`Reference`, an :class:`AttitudeTarget`, or
``None`` for motors off).

Frames are internal (ENU / FLU); the MAVLink edge converts before calling in.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from flightctl.types import AttitudeTarget, Reference, VehicleState
from sim_bridge.rotation import Vec3, quat_to_euler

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
    max_position_m: float = 100.0  # setpoints beyond this are absurd for this vehicle
    max_speed_m_s: float = 5.0
    max_acceleration_m_s2: float = 15.0
    landed_height_m: float = 0.03
    landed_speed_m_s: float = 0.15


@dataclass
class Event:
    severity: int
    text: str


@dataclass
class _Setpoint:
    reference: Reference | None
    attitude: AttitudeTarget | None
    received_s: float
    sample_s: float  # the vehicle time the setpoint describes (its stamp, or its arrival)


@dataclass
class Commander:
    params: ServiceParams
    max_collective_thrust_n: float
    armed: bool = False
    mode: Mode = Mode.HOLD
    landed: bool = True
    events: list[Event] = field(default_factory=list)
    changed: bool = False  # an arming or mode change since the last heartbeat
    sim_connected: bool = False
    _setpoint: _Setpoint | None = None
    _hold: Reference | None = None
    _mode_entered_s: float = 0.0
    _path_start: Vec3 = (0.0, 0.0, 0.0)
    _takeoff_target_z: float = 0.0
    _landed_since_s: float | None = None
    _state: VehicleState | None = None
    _now_s: float = 0.0
    _offboard_lost_s: float | None = None
    home_m: Vec3 = (0.0, 0.0, 0.0)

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

    def announce(self, severity: int, text: str) -> None:
        self.events.append(Event(severity, text))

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
            return self._takeoff(p)
        if command == CMD_NAV_LAND:
            if not self.armed:
                return DENIED, "land refused: not armed"
            self.set_mode(Mode.LAND, "landing")
            return ACCEPTED, None
        if command == CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                return DENIED, "return refused: not armed"
            self.set_mode(Mode.RTL, "returning to launch")
            return ACCEPTED, None
        if command == CMD_DO_SET_MODE:
            return self._do_set_mode(p)
        return UNSUPPORTED, None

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

    def disarm(self, reason: str) -> None:
        self.armed = False
        self.changed = True
        self._setpoint = None
        if self.mode is not Mode.HOLD:
            self.mode = Mode.HOLD
        self.announce(SEVERITY_INFO, reason)

    def prearm_failure(self) -> str | None:
        """Why the vehicle may not arm now (``None`` when it may)."""
        if not self.sim_connected or self._state is None:
            return "no state estimate (simulator link down)"
        if not self.landed:
            return "not landed"
        if self.mode is Mode.OFFBOARD and not self._setpoint_fresh():
            return "offboard mode without a recent setpoint"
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
        self._takeoff_target_z = self.home_m[2] + height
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

    def offboard_reference(self, reference: Reference, stamp_s: float | None = None) -> None:
        """A position-target setpoint. ``stamp_s`` is its ``time_boot_ms`` (vehicle time):
        when it is plausible (not in the future, not older than the extrapolation window),
        the setpoint is taken as a trajectory sample at that time, so how late a client's
        packet lands does not matter; otherwise the arrival time is used."""
        now = self._now_s
        sample = now
        if stamp_s is not None and now - self.params.setpoint_extrapolation_s <= stamp_s <= now:
            sample = stamp_s
        self._setpoint = _Setpoint(reference, None, now, sample)
        self._offboard_lost_s = None

    def offboard_attitude(self, target: AttitudeTarget) -> None:
        self._setpoint = _Setpoint(None, target, self._now_s, self._now_s)
        self._offboard_lost_s = None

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
        sp = self._setpoint
        return sp is not None and self._now_s - sp.received_s <= self.params.offboard_loss_timeout_s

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
        mode = self.mode
        if mode is Mode.OFFBOARD:
            sp = self._setpoint
            if sp is None:
                return self._hold
            if sp.reference is None:
                return sp.attitude
            return self._extrapolated(sp.reference, now_s - sp.sample_s)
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
        a, j = reference.acceleration_m_s2, reference.jerk_m_s3
        h2, h3 = 0.5 * dt * dt, dt * dt * dt / 6.0
        return reference._replace(
            position_m=tuple(p[i] + v[i] * dt + a[i] * h2 + j[i] * h3 for i in range(3)),
            velocity_m_s=tuple(v[i] + a[i] * dt + j[i] * h2 for i in range(3)),
            acceleration_m_s2=tuple(a[i] + j[i] * dt for i in range(3)),
        )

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
            self.set_mode(Mode.HOLD)
            self._hold = self._hold_here()
            self.announce(SEVERITY_WARNING, f"offboard setpoints lost for {p.offboard_loss_timeout_s:g} s: holding")
        if (
            self._offboard_lost_s is not None
            and self.mode is Mode.HOLD
            and now_s - self._offboard_lost_s >= p.offboard_loss_land_after_s
        ):
            self._offboard_lost_s = None
            self.set_mode(Mode.LAND)
            self.announce(SEVERITY_WARNING, f"offboard still lost after {p.offboard_loss_land_after_s:g} s: landing")
        if self.landed and self._landed_since_s is not None and self.mode is Mode.LAND:
            if now_s - self._landed_since_s >= p.disarm_after_land_s:
                self.disarm("landed: auto-disarmed")

    # -- telemetry helpers -------------------------------------------------------------------

    @property
    def landed_state(self) -> int:
        if self.mode is Mode.TAKEOFF:
            return LANDED_TAKEOFF
        if self.mode is Mode.LAND and not self.landed:
            return LANDED_LANDING
        return LANDED_ON_GROUND if self.landed else LANDED_IN_AIR

