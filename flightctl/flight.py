"""Assemble and fly one in-process flight: what ``flightctl fly`` and the tests call."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from flightctl.controllers import make_controller
from flightctl.mixer import Mixer
from flightctl.params import DEFAULT_GAINS_PATH, FlightParams, flight_params_from_mapping
from flightctl.pipeline import ControlPipeline, MotorLagCompensator
from flightctl.runner import FlightResult, simulate
from flightctl.trajectories import make_trajectory
from sim_bridge.airframe import DEFAULT_AIRFRAME_PATH, Airframe, airframe_from_mapping
from sim_bridge.paramfile import ParamError, apply_overrides, load_yaml_mapping
from sim_bridge.plant import Quadrotor, Wind
from sim_bridge.rotation import IDENTITY_Q, Quat, Vec3

#: Default run length per trajectory: the trajectory plus time to settle ("obstacles": the
#: 4 s horizon of params/obstacles.yaml plus 2 s).
DEFAULT_DURATION_S = {"hover": 10.0, "step": 5.0, "circle": 12.0, "diamond": 10.0, "obstacles": 6.0}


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


def build_pipeline(controller: str, airframe: Airframe, params: FlightParams, trajectory=None) -> ControlPipeline:
    """Controller, mixer and lag compensation designed against the airframe model. A
    controller that plans through the motor lag itself (``models_motor_lag``, the MPC)
    gets its commands passed through unchanged (compensator time constant 0)."""
    built = make_controller(controller, airframe, params, trajectory)
    tau_eff = 0.0 if getattr(built, "models_motor_lag", False) else params.motor_lag_effective_time_constant_s
    return ControlPipeline(built, Mixer(airframe), MotorLagCompensator(airframe, tau_eff, 1.0 / params.rates.attitude_hz))


def fly(
    controller: str,
    trajectory: str,
    *,
    setup: Setup | None = None,
    profile: str = "constant",
    duration_s: float | None = None,
    start_offset_m: Vec3 = (0.0, 0.0, 0.0),
    initial_attitude_q: Quat = IDENTITY_Q,
    plant_airframe: Airframe | None = None,
    wind: Wind | None = None,
    ground_z_m: float | None = None,
    time_ticks: bool = False,
    preview: bool = True,
) -> FlightResult:
    """Fly one trajectory in-process and return the histories.

    ``plant_airframe`` lets the plant differ from the controller's model (robustness
    studies: heavier vehicle, slower motors); by default they are the same.
    ``ground_z_m`` puts a floor in; by default there is none, because the seeds'
    trajectories start at z = 0 as a point in the air (MEAM 620's simulator has no floor).
    ``preview=False`` builds the controller without the trajectory, as the service builds
    it: each tick's reference is then all it knows (tvlqr, mpc and nmpc hold it).
    """
    setup = setup or load_setup()
    traj = make_trajectory(trajectory, profile)
    plant = Quadrotor(
        plant_airframe or setup.airframe,
        dt_s=1.0 / setup.params.rates.physics_hz,
        wind=wind,
        ground_z_m=ground_z_m,
    )
    pipeline = build_pipeline(controller, setup.airframe, setup.params, traj if preview else None)
    name = trajectory if trajectory != "circle" else f"circle-{profile}"
    return simulate(
        plant,
        pipeline,
        traj,
        duration_s=duration_s if duration_s is not None else DEFAULT_DURATION_S[trajectory],
        attitude_rate_hz=setup.params.rates.attitude_hz,
        start_offset_m=start_offset_m,
        initial_attitude_q=initial_attitude_q,
        controller_name=controller,
        trajectory_name=name,
        time_ticks=time_ticks,
    )
