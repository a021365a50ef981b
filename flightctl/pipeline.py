"""One control tick: controller -> mixer -> motor-lag compensation -> rotor speed commands.

The in-process runner and the MAVLink daemon both run exactly this, so a flight flown
either way uses the same math.
"""

from __future__ import annotations

import math

from flightctl.controllers.base import Controller
from flightctl.mixer import Mixer
from flightctl.types import MotorCommand, Reference, VehicleState, Wrench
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
        self._w_hat = list(rotor_speed_rad_s or (self._hover,) * 4)

    def update(self, desired: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if not self.enabled:
            return desired
        w_hat, gain, decay, w_max = self._w_hat, self.gain, self._decay, self._w_max
        out = []
        for i in range(4):
            cmd = w_hat[i] + gain * (desired[i] - w_hat[i])
            cmd = 0.0 if cmd < 0.0 else w_max if cmd > w_max else cmd
            w_hat[i] = cmd + (w_hat[i] - cmd) * decay
            out.append(cmd)
        return (out[0], out[1], out[2], out[3])


class ControlPipeline:
    """Controller, mixer and lag compensation for one vehicle, stepped at the attitude rate."""

    def __init__(self, controller: Controller, mixer: Mixer, lag: MotorLagCompensator) -> None:
        self.controller = controller
        self.mixer = mixer
        self.lag = lag
        self.last_wrench = Wrench(mixer.airframe.weight_n, (0.0, 0.0, 0.0))

    def reset(self) -> None:
        self.controller.reset()
        self.lag.reset()

    def step(self, t_s: float, state: VehicleState, reference: Reference) -> MotorCommand:
        wrench = self.controller.update(t_s, state, reference)
        self.last_wrench = wrench
        speeds, saturated = self.mixer.rotor_speeds_rad_s(wrench)
        return MotorCommand(self.lag.update(speeds), saturated)
