"""Assemble and fly one in-process flight: what ``flightctl fly`` and the tests call."""

from __future__ import annotations


from flightctl.controllers.pipeline import build_pipeline
from flightctl.params import Setup, load_setup
from flightctl.sim.runner import FlightResult, simulate
from flightctl.trajectories import make_trajectory
from flightctl.core.airframe import Airframe
from sim_bridge.plant import Quadrotor, Wind
from flightctl.core.rotation import IDENTITY_Q, Quat, Vec3

#: Default run length per trajectory: the trajectory plus time to settle ("obstacles": the
#: 4 s horizon of params/obstacles.yaml plus 2 s).
DEFAULT_DURATION_S = {"hover": 10.0, "step": 5.0, "circle": 12.0, "diamond": 10.0, "obstacles": 6.0}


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
