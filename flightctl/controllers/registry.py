"""The controller table: one row per controller, as the Crazyflie firmware's ``controllerFunctions[]``.

Everything that names a controller derives from :data:`REGISTRY`: the command line's
``--controller`` choices, the values of the ``CTRL_SEL`` parameter, which controllers the
MAVLink service builds off the tick or flies in lockstep only, and :func:`make_controller`.
Adding a controller is one module (its class and its settings) and one :func:`register` call
(:doc:`docs/architecture.md <architecture>` walks through it).

A row's ``build(airframe, params, trajectory)`` gets the airframe *model* (what the
controller believes), the flight parameters (the gains file, validated) and the trajectory
to plan along, or ``None`` when it flies setpoints (the service): it returns the bare
controller; :func:`make_controller` adds the integral action every controller shares.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from flightctl.controllers.base import Controller
from flightctl.controllers.feedback_linearization import FeedbackLinearization
from flightctl.controllers.geometric import GeometricSE3
from flightctl.controllers.integral import IntegralAction
from flightctl.controllers.lqr import LQR
from flightctl.controllers.luukkonen import LuukkonenPD
from flightctl.controllers.mpc import MPC
from flightctl.controllers.nmpc import NMPC
from flightctl.controllers.pd import CascadedPD
from flightctl.controllers.tvlqr import TVLQR
from flightctl.core.airframe import Airframe

#: ``build(airframe, params, trajectory) -> Controller``; ``params`` is a
#: :class:`flightctl.params.FlightParams` (not imported here: the parameters module reads
#: this table, not the other way round).
Builder = Callable[[Airframe, Any, Any], Controller]


@dataclass(frozen=True)
class ControllerSpec:
    """One controller: what it is called, how it is selected over MAVLink and how it is built."""

    name: str  #: the command line's and the gains file's name (``--controller lqr``)
    ctrl_sel: int  #: its value of the CTRL_SEL parameter: stable, never reused
    section: str  #: the gains-file section its own settings live in
    build: Builder
    summary: str  #: one line for ``--help`` and the docs
    #: its build solves a design problem (a Riccati equation, a QP's or NLP's set-up:
    #: milliseconds to seconds): the service builds it in the executor, never on a tick
    designed_off_tick: bool = False
    #: its design reads the ``lqr:`` weights (the MPCs' fallback is the hover LQR), so a
    #: change of those rebuilds it
    uses_lqr_weights: bool = False
    #: why the real-time loop cannot run it (a solve longer than the attitude period), or
    #: None; lockstep is always fine, the simulator waits for each answer
    lockstep_only: str | None = None


REGISTRY: dict[str, ControllerSpec] = {}


def register(spec: ControllerSpec) -> ControllerSpec:
    """Add a controller to the table. Its name and ``CTRL_SEL`` value must be new."""
    if spec.name in REGISTRY:
        raise ValueError(f"a controller named {spec.name!r} is registered already")
    taken = {s.ctrl_sel: s.name for s in REGISTRY.values()}
    if spec.ctrl_sel in taken:
        raise ValueError(f"CTRL_SEL {spec.ctrl_sel} is {taken[spec.ctrl_sel]!r}'s already")
    if spec.ctrl_sel < 0:
        raise ValueError(f"CTRL_SEL must be >= 0, got {spec.ctrl_sel}")
    REGISTRY[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    """Remove a controller added by :func:`register` (tests that register a toy one)."""
    del REGISTRY[name]


def controller_names() -> tuple[str, ...]:
    """Every controller, in table order (the command line's choices)."""
    return tuple(REGISTRY)


def by_ctrl_sel() -> dict[int, str]:
    """``CTRL_SEL`` value -> controller name."""
    return {spec.ctrl_sel: spec.name for spec in REGISTRY.values()}


def spec_of(name: str) -> ControllerSpec:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(REGISTRY)}") from None


def make_controller(name: str, airframe: Airframe, params, trajectory=None) -> Controller:
    """Build controller ``name`` for the airframe model, with gains and rates from ``params``,
    wrapped in integral action when any integral gain is non-zero. ``tvlqr``, ``mpc`` and
    ``nmpc`` plan along ``trajectory`` when given one (designed at start-up), and hold each
    setpoint as their reference without one (the service)."""
    controller = spec_of(name).build(airframe, params, trajectory)
    gains = params.integral
    if any(gains.ki):
        return IntegralAction(controller, gains.ki, limit_m_s2=gains.limit_m_s2, engage_error_m=gains.engage_error_m)
    return controller


# -- the shipped controllers -------------------------------------------------------------------


def _pd(airframe: Airframe, params, trajectory) -> Controller:
    rates = params.rates
    return CascadedPD(airframe, params.pd_position, params.pd_attitude, tilt_max_rad=params.tilt_max_rad,
                      position_rate_hz=rates.position_hz, attitude_rate_hz=rates.attitude_hz)


def _luukkonen(airframe: Airframe, params, trajectory) -> Controller:
    return LuukkonenPD(airframe, params.luukkonen, tilt_max_rad=params.tilt_max_rad)


def _lqr(airframe: Airframe, params, trajectory) -> Controller:
    w = params.lqr
    return LQR(airframe, w.q_diag, w.r_diag, discrete=w.discrete, rate_hz=params.rates.attitude_hz,
               max_position_error_m=w.max_position_error_m, tilt_max_rad=params.tilt_max_rad)


def _se3(airframe: Airframe, params, trajectory) -> Controller:
    return GeometricSE3(airframe, params.se3, tilt_max_rad=params.tilt_max_rad)


def _tvlqr(airframe: Airframe, params, trajectory) -> Controller:
    w = params.lqr
    return TVLQR(airframe, trajectory, w.q_diag, w.r_diag, rate_hz=params.rates.position_hz,
                 tilt_max_rad=params.tilt_max_rad, max_position_error_m=w.max_position_error_m)


def _mpc(airframe: Airframe, params, trajectory) -> Controller:
    # The fallback a failed solve hands its tick to: the hover LQR, as "lqr" builds it.
    return MPC(airframe, params.mpc, _lqr(airframe, params, None), trajectory=trajectory,
               attitude_rate_hz=params.rates.attitude_hz,
               fallback_lag_time_constant_s=params.motor_lag_effective_time_constant_s)


def _nmpc(airframe: Airframe, params, trajectory) -> Controller:
    # CasADi, an optional extra, is imported when one is built (a clear error without it).
    return NMPC(airframe, params.nmpc, _lqr(airframe, params, None), trajectory,
                attitude_rate_hz=params.rates.attitude_hz,
                fallback_lag_time_constant_s=params.motor_lag_effective_time_constant_s)


def _feedback_linearization(airframe: Airframe, params, trajectory) -> Controller:
    fl = params.feedback_linearization
    return FeedbackLinearization(
        airframe, fl.gains, rate_hz=params.rates.attitude_hz, tilt_max_rad=params.tilt_max_rad,
        max_speed_m_s=fl.max_speed_m_s, min_thrust_n=fl.min_thrust_weight_fraction * airframe.weight_n,
        max_thrust_n=fl.max_thrust_rotor_fraction * 4.0 * airframe.max_rotor_thrust_n,
    )


# Table order is the command line's order; CTRL_SEL values are append-only (a ground
# station's saved parameters must select the same controller in every release).
register(ControllerSpec("pd", 0, "pd", _pd, "cascaded PD, position 100 Hz over attitude 500 Hz (seed 001)"))
register(ControllerSpec("luukkonen-pd", 1, "luukkonen_pd", _luukkonen,
                        "PD on Euler angles with tilt-compensated thrust (seed 000, after Luukkonen 2011)"))
register(ControllerSpec("lqr", 2, "lqr", _lqr, "LQR on the hover linearisation, continuous (seed 000) or discrete (seed 001)",
                        designed_off_tick=True, uses_lqr_weights=True))
register(ControllerSpec("se3", 3, "se3", _se3, "geometric tracking control on SE(3) (Lee, Leok and McClamroch 2010)"))
register(ControllerSpec("tvlqr", 6, "lqr", _tvlqr, "time-varying LQR along the flat reference (seed 000)",
                        designed_off_tick=True, uses_lqr_weights=True))
register(ControllerSpec("mpc", 4, "mpc", _mpc, "linear time-varying MPC, an OSQP solve per step (seed 000)",
                        designed_off_tick=True, uses_lqr_weights=True))
register(ControllerSpec("nmpc", 7, "nmpc", _nmpc, "nonlinear MPC by multiple shooting (seed 000's MPC; CasADi, Fatrop or IPOPT)",
                        designed_off_tick=True, uses_lqr_weights=True,
                        lockstep_only="nmpc's solves take 8-22 ms, longer than a 2 ms attitude period: "
                                      "it flies in lockstep only"))
register(ControllerSpec("feedback-linearization", 5, "feedback_linearization", _feedback_linearization,
                        "exact feedback linearisation with a dynamic extension on thrust (seed 002)"))
