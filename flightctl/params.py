"""Flight parameters (gains, loop rates, limits) from YAML, validated once.

The schema is the one of ``params/gains.yaml``. Errors are :class:`ParamError` naming the
file, the dotted key and the rule.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightctl.controllers.feedback_linearization import FeedbackLinearizationSettings, PolePair
from flightctl.controllers.geometric import GeometricGains
from flightctl.controllers.luukkonen import LuukkonenGains
from flightctl.controllers.mpc import MPCSettings
from flightctl.controllers.nmpc import SOLVERS as NMPC_SOLVERS
from flightctl.controllers.nmpc import NMPCSettings
from flightctl.controllers.pd import AttitudeGains, PositionGains
from flightctl.core.paramfile import PARAMS_DIR
from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, Airframe, airframe_from_mapping
from flightctl.core.paramfile import ParamError, Section, apply_overrides, load_yaml_mapping

DEFAULT_GAINS_PATH = PARAMS_DIR / "gains.yaml"
#: Optional top-level keys of a gains file that only ``flightctl serve`` reads (``controller:``
#: and the commander's ``service:`` parameters, as ``flightctl params save`` writes them).
DAEMON_KEYS = ("controller", "service")
SEED001_GAINS_PATH = PARAMS_DIR / "gains_seed001.yaml"


@dataclass(frozen=True)
class Rates:
    """Loop rates (Hz). Attitude and position loops run on integer dividers of physics."""

    physics_hz: float
    attitude_hz: float
    position_hz: float

    @property
    def physics_per_attitude(self) -> int:
        return round(self.physics_hz / self.attitude_hz)


@dataclass(frozen=True)
class LQRWeights:
    q_diag: tuple[float, ...]  # 12 state weights, seed 000 order (x y z roll pitch yaw, then rates)
    r_diag: tuple[float, ...]  # 4 input weights: thrust (N), roll, pitch, yaw torque (N m)
    discrete: bool  # dlqr at the loop rate (seed 001) instead of the continuous CARE (seed 000)
    max_position_error_m: float


@dataclass(frozen=True)
class IntegralGains:
    """Integral action shared by every controller (:mod:`flightctl.controllers.integral`)."""

    ki: tuple[float, ...]  # per axis x y z, 1/s^3
    limit_m_s2: float
    engage_error_m: float


@dataclass(frozen=True)
class FlightParams:
    rates: Rates
    tilt_max_rad: float
    motor_lag_effective_time_constant_s: float
    pd_position: PositionGains
    pd_attitude: AttitudeGains
    luukkonen: LuukkonenGains
    lqr: LQRWeights
    integral: IntegralGains
    feedback_linearization: FeedbackLinearizationSettings
    se3: GeometricGains
    mpc: MPCSettings
    nmpc: NMPCSettings
    source: str


def _check_divides(section: Section, key: str, rate: float, base: float, base_name: str) -> None:
    ratio = base / rate
    if abs(ratio - round(ratio)) > 1e-9:
        raise section.error(key, f"must divide {base_name} ({base:g} Hz / {rate:g} Hz = {ratio:.4g} is not whole)")


def flight_params_from_mapping(data: dict, source: str) -> FlightParams:
    s = Section(source, data)
    rates_s = s.section("rates_hz")
    physics = rates_s.number("physics", gt=0.0, le=100000.0)
    attitude = rates_s.number("attitude", gt=0.0)
    position = rates_s.number("position", gt=0.0)
    _check_divides(rates_s, "attitude", attitude, physics, "rates_hz.physics")
    _check_divides(rates_s, "position", position, attitude, "rates_hz.attitude")
    rates_s.finish()

    tilt_deg = s.number("tilt_max_deg", gt=0.0, lt=90.0)
    lag = s.section("motor_lag_compensation")
    tau_eff = lag.number("effective_time_constant_s", ge=0.0, le=1.0)
    lag.finish()

    pd = s.section("pd")
    position_gains = PositionGains(
        kp=pd.vector("position_kp", 3, ge=0.0),
        kd=pd.vector("position_kd", 3, ge=0.0),
    )
    attitude_gains = AttitudeGains(kp=pd.vector("attitude_kp", 3, ge=0.0), kd=pd.vector("attitude_kd", 3, ge=0.0))
    pd.finish()

    it = s.section("integral")
    integral = IntegralGains(
        ki=it.vector("ki", 3, ge=0.0),
        limit_m_s2=it.number("limit_m_s2", ge=0.0),
        engage_error_m=it.number("engage_error_m", ge=0.0),
    )
    it.finish()

    lk = s.section("luukkonen_pd")
    luukkonen = LuukkonenGains(
        position_kp=lk.vector("position_kp", 3, ge=0.0),
        position_kd=lk.vector("position_kd", 3, ge=0.0),
        position_kdd=lk.vector("position_kdd", 3, ge=0.0),
        attitude_kp=lk.vector("attitude_kp", 3, ge=0.0),
        attitude_kd=lk.vector("attitude_kd", 3, ge=0.0),
    )
    lk.finish()

    feedback_linearization = _feedback_linearization_settings(s.section("feedback_linearization"))

    g = s.section("se3")
    se3 = GeometricGains(
        kx=g.vector("kx", 3, ge=0.0), kv=g.vector("kv", 3, ge=0.0),
        kR=g.vector("kR", 3, ge=0.0), kOmega=g.vector("kOmega", 3, ge=0.0),
    )
    g.finish()

    mpc = _mpc_settings(s.section("mpc"), attitude)
    nmpc = _nmpc_settings(s.section("nmpc"), attitude)

    lq = s.section("lqr")
    q_diag = lq.vector("q_diag", 12)
    r_diag = lq.vector("r_diag", 4)
    _check_definite(lq, "q_diag", q_diag, strict=False)
    _check_definite(lq, "r_diag", r_diag, strict=True)
    weights = LQRWeights(
        q_diag=q_diag,
        r_diag=r_diag,
        discrete=lq.boolean("discrete"),
        max_position_error_m=lq.number("max_position_error_m", gt=0.0),
    )
    lq.finish()
    for key in DAEMON_KEYS:  # the daemon's own sections, validated by flightctl.service.param_yaml
        if s.has(key):
            s.raw(key)
    s.finish()
    return FlightParams(
        rates=Rates(physics, attitude, position),
        tilt_max_rad=math.radians(tilt_deg),
        motor_lag_effective_time_constant_s=tau_eff,
        pd_position=position_gains,
        pd_attitude=attitude_gains,
        luukkonen=luukkonen,
        lqr=weights,
        integral=integral,
        feedback_linearization=feedback_linearization,
        se3=se3,
        mpc=mpc,
        nmpc=nmpc,
        source=source,
    )


def _mpc_settings(mp: Section, attitude_hz: float) -> MPCSettings:
    """The ``mpc:`` section (flightctl.controllers.mpc): Q >= 0, R > 0, a solve rate that
    divides the attitude rate, a positive time budget and solver tolerances."""
    rate = mp.number("rate_hz", gt=0.0)
    _check_divides(mp, "rate_hz", rate, attitude_hz, "rates_hz.attitude")
    state_weights = mp.vector("state_weights", 12)
    _check_definite(mp, "state_weights", state_weights, strict=False)
    rotor_weight = mp.number("rotor_thrust_weight")
    if not rotor_weight > 0.0:
        raise mp.error("rotor_thrust_weight", f"R must be positive definite (got {rotor_weight:g})")
    settings = MPCSettings(
        rate_hz=rate,
        horizon_steps=mp.integer("horizon_steps", ge=1),
        state_weights=state_weights,
        rotor_thrust_weight=rotor_weight,
        model_motor_lag=mp.boolean("model_motor_lag"),
        envelope_position_m=mp.number("envelope_position_m", gt=0.0),
        envelope_tilt_rad=math.radians(mp.number("envelope_tilt_deg", gt=0.0, lt=90.0)),
        solve_time_budget_s=mp.number("solve_time_budget_s", gt=0.0),
        max_iterations=mp.integer("max_iterations", ge=1),
        rho=mp.number("rho", gt=0.0),
        eps_abs=mp.number("eps_abs", gt=0.0),
        eps_rel=mp.number("eps_rel", ge=0.0),
        unconstrained_shortcut=mp.boolean("unconstrained_shortcut"),
    )
    mp.finish()
    return settings


def _nmpc_settings(mp: Section, attitude_hz: float) -> NMPCSettings:
    """The ``nmpc:`` section (flightctl.controllers.nmpc): as ``mpc:``, plus the integrator
    substeps and the solver (a CasADi nlpsol plugin)."""
    rate = mp.number("rate_hz", gt=0.0)
    _check_divides(mp, "rate_hz", rate, attitude_hz, "rates_hz.attitude")
    state_weights = mp.vector("state_weights", 12)
    _check_definite(mp, "state_weights", state_weights, strict=False)
    rotor_weight = mp.number("rotor_thrust_weight")
    if not rotor_weight > 0.0:
        raise mp.error("rotor_thrust_weight", f"R must be positive definite (got {rotor_weight:g})")
    solver = mp.raw("solver")
    if solver not in NMPC_SOLVERS:
        raise mp.error("solver", f"must be one of {', '.join(NMPC_SOLVERS)} (got {solver!r})")
    settings = NMPCSettings(
        rate_hz=rate,
        horizon_steps=mp.integer("horizon_steps", ge=1),
        rk4_substeps=mp.integer("rk4_substeps", ge=1),
        state_weights=state_weights,
        rotor_thrust_weight=rotor_weight,
        solver=solver,
        max_iterations=mp.integer("max_iterations", ge=1),
        envelope_position_m=mp.number("envelope_position_m", gt=0.0),
        envelope_tilt_rad=math.radians(mp.number("envelope_tilt_deg", gt=0.0, lt=90.0)),
        tolerance=mp.number("tolerance", gt=0.0),
        solve_time_budget_s=mp.number("solve_time_budget_s", gt=0.0),
    )
    mp.finish()
    return settings


def _pole_pair(section: Section, key: str) -> PolePair:
    """``[natural frequency rad/s, damping]``; both > 0 is exactly a Hurwitz pair."""
    w, zeta = section.vector(key, 2)
    if not w > 0.0:
        raise section.error(key, f"natural frequency must be > 0 rad/s (got {w:g})")
    if not zeta > 0.0:
        raise section.error(key, f"damping must be > 0, or the poles are not Hurwitz and the error does not converge (got {zeta:g})")
    return PolePair(w, zeta)


def _feedback_linearization_settings(fl: Section) -> FeedbackLinearizationSettings:
    """The ``feedback_linearization:`` section (flightctl.controllers.feedback_linearization):
    Hurwitz pole pairs, the outer (position) pair slower than the inner one, a thrust floor
    below the weight (the controller checks the cap against the airframe's rotors)."""
    outer = _pole_pair(fl, "position_outer_pole_pair")
    inner = _pole_pair(fl, "position_inner_pole_pair")
    if not outer.natural_frequency_rad_s < inner.natural_frequency_rad_s:
        raise fl.error("position_outer_pole_pair", "the outer (position) pair must be slower than the inner one "
                       f"({outer.natural_frequency_rad_s:g} >= {inner.natural_frequency_rad_s:g} rad/s)")
    settings = FeedbackLinearizationSettings(
        outer=outer,
        inner=inner,
        yaw=_pole_pair(fl, "yaw_pole_pair"),
        max_speed_m_s=fl.number("max_speed_m_s", gt=0.0),
        min_thrust_weight_fraction=fl.number("min_thrust_weight_fraction", gt=0.0, lt=1.0),
        max_thrust_rotor_fraction=fl.number("max_thrust_rotor_fraction", gt=0.0, le=1.0),
    )
    fl.finish()
    return settings


def _check_definite(section: Section, key: str, diag: tuple[float, ...], *, strict: bool) -> None:
    # A diagonal matrix's eigenvalues are its entries: the smallest one decides.
    worst = int(np.argmin(diag))
    if strict and not diag[worst] > 0.0:
        raise section.error(key, f"R must be positive definite (entry {worst} is {diag[worst]:g})")
    if not strict and diag[worst] < 0.0:
        raise section.error(key, f"Q must be positive semi-definite (entry {worst} is {diag[worst]:g})")


def load_flight_params(path: str | Path = DEFAULT_GAINS_PATH, overrides: Iterable[str] = ()) -> FlightParams:
    """Load and validate a gains file, with optional ``key=value`` overrides."""
    source = str(path)
    data = apply_overrides(load_yaml_mapping(path), overrides, source)
    return flight_params_from_mapping(data, source)


__all__ = ["FlightParams", "LQRWeights", "ParamError", "Rates", "load_flight_params"]


@dataclass(frozen=True)
class Setup:
    """Validated inputs of a flight: the airframe model, the flight parameters."""

    airframe: Airframe
    params: FlightParams


def load_setup(
    airframe_path: str | Path = DEFAULT_AIRFRAME_PATH,
    gains_path: str | Path = DEFAULT_GAINS_PATH,
    overrides: Iterable[str] = (),
) -> Setup:
    """Load both parameter files; each ``key=value`` override goes to the file that has the key."""
    airframe_data = load_yaml_mapping(airframe_path)
    gains_data = load_yaml_mapping(gains_path)
    airframe_overrides, gains_overrides = [], []
    for item in overrides:
        top = item.partition("=")[0].strip().split(".")[0]
        if top in airframe_data:
            airframe_overrides.append(item)
        elif top in gains_data:
            gains_overrides.append(item)
        else:
            known = ", ".join(sorted(map(str, [*airframe_data, *gains_data])))
            raise ParamError("--set", top, f"no such parameter in {airframe_path} or {gains_path} (known: {known})")
    airframe = airframe_from_mapping(apply_overrides(airframe_data, airframe_overrides, str(airframe_path)), str(airframe_path))
    params = flight_params_from_mapping(apply_overrides(gains_data, gains_overrides, str(gains_path)), str(gains_path))
    return Setup(airframe, params)
