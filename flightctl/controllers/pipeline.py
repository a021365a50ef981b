"""One control tick: controller -> mixer -> motor-lag compensation -> rotor speed commands.

The in-process runner and the MAVLink daemon both run exactly this, so a flight flown
either way uses the same math.
"""

from __future__ import annotations


from flightctl.controllers.base import Controller
from flightctl.controllers.motor_lag import MotorLagCompensator
from flightctl.controllers.mixer import Mixer
from flightctl.controllers.registry import make_controller
from flightctl.core.types import MotorCommand, Reference, VehicleState, Wrench, fast_new
from flightctl.core.airframe import Airframe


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

    def carry_state_from(self, old: ControlPipeline) -> None:
        """Take over from ``old`` without a bump (a pipeline built with new parameters and
        swapped in between ticks): the motor-lag estimate, the last wrench, and what the
        controller carries across a swap (``carry_state_from`` of its own: the integral)."""
        self.lag.carry_state_from(old.lag)
        self.last_wrench = old.last_wrench
        hook = getattr(self.controller, "carry_state_from", None)
        if hook is not None:
            hook(old.controller)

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


def build_pipeline(controller: str, airframe: Airframe, params, trajectory=None) -> ControlPipeline:
    """Controller, mixer and lag compensation designed against the airframe model. A
    controller that plans through the motor lag itself (``models_motor_lag``, the MPC)
    gets its commands passed through unchanged (compensator time constant 0)."""
    built = make_controller(controller, airframe, params, trajectory)
    tau_eff = 0.0 if getattr(built, "models_motor_lag", False) else params.motor_lag_effective_time_constant_s
    return ControlPipeline(built, Mixer(airframe), MotorLagCompensator(airframe, tau_eff, 1.0 / params.rates.attitude_hz))
