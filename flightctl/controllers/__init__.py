"""Controllers: each ``update(t_s, state, reference) -> Wrench`` plus ``reset()``.

:func:`make_controller` builds one by name from the airframe model and flight parameters.
"""

from __future__ import annotations

from flightctl.controllers.base import Controller
from flightctl.controllers.feedback_linearization import FeedbackLinearization
from flightctl.controllers.geometric import GeometricSE3
from flightctl.controllers.tvlqr import TVLQR
from flightctl.controllers.integral import IntegralAction
from flightctl.controllers.lqr import LQR
from flightctl.controllers.luukkonen import LuukkonenPD
from flightctl.controllers.mpc import MPC
from flightctl.controllers.nmpc import NMPC
from flightctl.controllers.pd import CascadedPD
from typing import TYPE_CHECKING

from sim_bridge.airframe import Airframe

if TYPE_CHECKING:
    from flightctl.params import FlightParams
    from flightctl.trajectories import Trajectory

CONTROLLERS = ("pd", "luukkonen-pd", "lqr", "se3", "tvlqr", "mpc", "nmpc", "feedback-linearization")
#: Controllers that fly any setpoint (the service's, CTRL_SEL's). Without a known trajectory
#: tvlqr, mpc and nmpc hold the setpoint as their reference (tvlqr's gain scheduled on it).
SETPOINT_CONTROLLERS = ("pd", "luukkonen-pd", "lqr", "se3", "tvlqr", "mpc", "nmpc", "feedback-linearization")


def make_controller(
    name: str, airframe: Airframe, params: "FlightParams", trajectory: "Trajectory | None" = None
) -> Controller:
    """Build controller ``name`` for the airframe model, with gains and rates from ``params``,
    wrapped in integral action when any integral gain is non-zero. ``tvlqr``, ``mpc`` and
    ``nmpc`` plan along ``trajectory`` when given one (designed at start-up), and hold each
    setpoint as their reference without one (the service)."""
    controller = _make_bare(name, airframe, params, trajectory)
    gains = params.integral
    if any(gains.ki):
        return IntegralAction(controller, gains.ki, limit_m_s2=gains.limit_m_s2, engage_error_m=gains.engage_error_m)
    return controller


def _make_bare(name: str, airframe: Airframe, params: "FlightParams", trajectory) -> Controller:
    rates = params.rates
    if name == "pd":
        return CascadedPD(
            airframe,
            params.pd_position,
            params.pd_attitude,
            tilt_max_rad=params.tilt_max_rad,
            position_rate_hz=rates.position_hz,
            attitude_rate_hz=rates.attitude_hz,
        )
    if name == "luukkonen-pd":
        return LuukkonenPD(airframe, params.luukkonen, tilt_max_rad=params.tilt_max_rad)
    if name == "lqr":
        w = params.lqr
        return LQR(
            airframe,
            w.q_diag,
            w.r_diag,
            discrete=w.discrete,
            rate_hz=rates.attitude_hz,
            max_position_error_m=w.max_position_error_m,
            tilt_max_rad=params.tilt_max_rad,
        )
    if name == "tvlqr":
        w = params.lqr
        return TVLQR(airframe, trajectory, w.q_diag, w.r_diag, rate_hz=rates.position_hz,
                     tilt_max_rad=params.tilt_max_rad, max_position_error_m=w.max_position_error_m)
    if name == "mpc":
        # The fallback a failed solve hands its tick to: the hover LQR, as "lqr" builds it.
        fallback = _make_bare("lqr", airframe, params, None)
        return MPC(airframe, params.mpc, fallback, trajectory=trajectory, attitude_rate_hz=rates.attitude_hz,
                   fallback_lag_time_constant_s=params.motor_lag_effective_time_constant_s)
    if name == "nmpc":  # CasADi, an optional extra, is imported when one is built (a clear error without it)
        fallback = _make_bare("lqr", airframe, params, None)
        return NMPC(airframe, params.nmpc, fallback, trajectory, attitude_rate_hz=rates.attitude_hz,
                    fallback_lag_time_constant_s=params.motor_lag_effective_time_constant_s)
    if name == "se3":
        return GeometricSE3(airframe, params.se3, tilt_max_rad=params.tilt_max_rad)
    if name == "feedback-linearization":
        fl = params.feedback_linearization
        return FeedbackLinearization(
            airframe, fl.gains, rate_hz=rates.attitude_hz, tilt_max_rad=params.tilt_max_rad,
            max_speed_m_s=fl.max_speed_m_s, min_thrust_n=fl.min_thrust_weight_fraction * airframe.weight_n,
            max_thrust_n=fl.max_thrust_rotor_fraction * 4.0 * airframe.max_rotor_thrust_n,
        )
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


__all__ = ["CONTROLLERS", "SETPOINT_CONTROLLERS", "Controller", "make_controller"]
