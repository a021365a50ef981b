"""One control tick: controller -> mixer -> motor-lag compensation -> rotor speed commands.

The in-process runner and the MAVLink daemon both run exactly this, so a flight flown
either way uses the same math.
"""

from __future__ import annotations

import math

from flightctl.controllers.base import Controller
from flightctl.mixer import Mixer
from flightctl.types import MotorCommand, Reference, VehicleState, Wrench, fast_new
from sim_bridge.airframe import Airframe


class MotorLagCompensator:
    """Lead on the rotor speed commands through an internal first-order motor model.

    The motors follow ``w' = (w_cmd - w) / tau`` (``tau`` = the airframe's motor time
    constant). The compensator runs that model on its own commands (an open-loop
    estimate ``w_hat``, exact under zero-order hold) and commands
    ``w_cmd = w_hat + (tau / tau_eff) (w_des - w_hat)``, clipped to the motor range, so the
    rotors approach ``w_des`` with the shorter time constant ``tau_eff`` until a limit is
    hit. With ``tau_eff >= tau`` (or 0) it passes commands through unchanged.
    """

    def __init__(self, airframe: Airframe, effective_time_constant_s: float, dt_s: float) -> None:
        tau = airframe.motor_time_constant_s
        self.gain = tau / effective_time_constant_s if effective_time_constant_s > 0.0 else 1.0
        self.enabled = self.gain > 1.0
        self._decay = math.exp(-dt_s / tau)
        self._w_max = airframe.max_rotor_speed_rad_s
        self._hover = airframe.hover_rotor_speed_rad_s
        self.reset()

    def reset(self, rotor_speed_rad_s: tuple[float, ...] | None = None) -> None:
        w1, w2, w3, w4 = rotor_speed_rad_s or (self._hover,) * 4
        self._w_hat = (w1, w2, w3, w4)

    def update(self, desired: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if not self.enabled:
            return desired
        gain, decay, w_max = self.gain, self._decay, self._w_max
        (h1, h2, h3, h4), (d1, d2, d3, d4) = self._w_hat, desired
        # Unrolled over the four rotors (this runs on every attitude tick).
        c1, c2, c3, c4 = h1 + gain * (d1 - h1), h2 + gain * (d2 - h2), h3 + gain * (d3 - h3), h4 + gain * (d4 - h4)
        c1 = 0.0 if c1 < 0.0 else w_max if c1 > w_max else c1
        c2 = 0.0 if c2 < 0.0 else w_max if c2 > w_max else c2
        c3 = 0.0 if c3 < 0.0 else w_max if c3 > w_max else c3
        c4 = 0.0 if c4 < 0.0 else w_max if c4 > w_max else c4
        self._w_hat = (c1 + (h1 - c1) * decay, c2 + (h2 - c2) * decay, c3 + (h3 - c3) * decay, c4 + (h4 - c4) * decay)
        return (c1, c2, c3, c4)


class ControlPipeline:
    """Controller, mixer and lag compensation for one vehicle, stepped at the attitude rate."""

    def __init__(self, controller: Controller, mixer: Mixer, lag: MotorLagCompensator) -> None:
        self.controller = controller
        self.mixer = mixer
        self.lag = lag
        self.last_wrench = Wrench(mixer.airframe.weight_n, (0.0, 0.0, 0.0))
        #: The controller part with design work its owner may do off the tick (a TVLQR flying
        #: held setpoints: TVLQR.pending_designs), or None: what the daemon checks once a tick.
        #: Read through wrappers (IntegralAction forwards attributes to the controller inside).
        self.designer = getattr(controller, "off_tick_designer", None)
        #: The schedule of a position loop slower than the tick (pd's 100 Hz), or None when the
        #: controller closes position and attitude in the one tick (lqr, tvlqr, luukkonen, ...).
        self.outer_divider = getattr(controller, "outer_loop_divider", None)

    def reset(self) -> None:
        self.controller.reset()
        self.lag.reset()

    def new_setpoint(self) -> None:
        """Tell a controller with a decimated outer loop that its reference just changed."""
        hook = getattr(self.controller, "new_setpoint", None)
        if hook is not None:
            hook()

    def step(self, t_s: float, state: VehicleState, reference: Reference) -> MotorCommand:
        wrench = self.controller.update(t_s, state, reference)
        self.last_wrench = wrench
        speeds, saturated = self.mixer.rotor_speeds_rad_s(wrench)
        return fast_new(MotorCommand, (self.lag.update(speeds), saturated))
