"""Obstacle-course scenarios from YAML (schema: ``params/obstacles.yaml``), validated once.

Every problem is a :class:`~flightctl.core.paramfile.ParamError` naming the file, the dotted key
(``obstacles[1].radius_m``) and the rule, e.g.::

    params/obstacles.yaml: obstacles[0].radius_m: must be > 0 (got -0.3)
    params/obstacles.yaml: start_m: inside obstacles[0] (gap -0.196 m between the vehicle's
        0.046 m sphere and its surface; the stated clearance needs >= 0.05 m)

Beyond the types and ranges, the checks are the ones that make a plan impossible or
meaningless before any solving: the start or the goal closer to an obstacle than the stated
clearance, a step that does not divide the horizon, a start equal to the goal.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flightctl.planning.ddp import CostWeights, Obstacle, Scenario, SolverOptions
from flightctl.core.paramfile import PARAMS_DIR
from flightctl.core.airframe import Airframe
from flightctl.core.paramfile import Section, apply_overrides, load_yaml_mapping

DEFAULT_SCENARIO_PATH = PARAMS_DIR / "obstacles.yaml"
#: More knots than this would take minutes to plan (the default has 300).
MAX_STEPS = 5000

__all__ = ["DEFAULT_SCENARIO_PATH", "MAX_STEPS", "load_scenario", "scenario_from_mapping"]


def scenario_from_mapping(data: dict, source: str, airframe: Airframe) -> Scenario:
    """Validate a scenario mapping; the vehicle radius is ``airframe.arm_length_m``."""
    s = Section(source, data)
    start = s.vector("start_m", 3)
    goal = s.vector("goal_m", 3)
    yaw = s.number("yaw_rad", ge=-math.pi, le=math.pi)
    horizon = s.number("horizon_s", gt=0.0)
    step = s.number("step_s", gt=0.0)
    steps = horizon / step
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        raise s.error("step_s", f"must divide horizon_s ({horizon:g} s / {step:g} s = {steps:.6g} is not whole)")
    if round(steps) < 4:
        raise s.error("step_s", f"must give at least 4 steps over horizon_s (got {round(steps)})")
    if round(steps) > MAX_STEPS:
        raise s.error("step_s", f"gives {round(steps)} steps over horizon_s; at most {MAX_STEPS} are allowed")
    margin = s.number("safety_margin_m", ge=0.0)

    raw = s.raw("obstacles")
    if raw is None:
        raw = []
    if not isinstance(raw, list):
        raise s.error("obstacles", f"must be a list of obstacles (got {type(raw).__name__})")
    obstacles = []
    for i, item in enumerate(raw):
        key = f"obstacles[{i}]"
        if not isinstance(item, dict):
            raise s.error(key, f"must be a mapping with centre_m and radius_m (got {type(item).__name__})")
        o = Section(source, item, f"{key}.")
        obstacles.append(Obstacle(centre_m=o.vector("centre_m", 3), radius_m=o.number("radius_m", gt=0.0)))
        o.finish()

    w = s.section("weights")
    weights = CostWeights(
        acceleration=w.number("acceleration", ge=0.0),
        jerk=w.number("jerk", ge=0.0),
        snap=w.number("snap", gt=0.0),  # the only input weight: keeps Q_uu positive definite
        terminal_position=w.number("terminal_position", gt=0.0),
        terminal_rate=w.number("terminal_rate", gt=0.0),
        obstacle=w.number("obstacle", gt=0.0),
        obstacle_buffer_m=w.number("obstacle_buffer_m", gt=0.0),
    )
    w.finish()
    sv = s.section("solver")
    solver = SolverOptions(
        max_iterations=sv.integer("max_iterations", ge=1),
        tolerance=sv.number("tolerance", gt=0.0, lt=1.0),
        max_penalty_rounds=sv.integer("max_penalty_rounds", ge=0),
    )
    sv.finish()
    s.finish()

    scenario = Scenario(
        start_m=start,
        goal_m=goal,
        horizon_s=horizon,
        step_s=step,
        obstacles=tuple(obstacles),
        vehicle_radius_m=airframe.arm_length_m,
        safety_margin_m=margin,
        weights=weights,
        yaw_rad=yaw,
        solver=solver,
        source=source,
    )
    if np.linalg.norm(np.subtract(start, goal)) == 0.0:
        raise s.error("goal_m", "must differ from start_m")
    for key, point in (("start_m", start), ("goal_m", goal)):
        _check_clear(s, scenario, key, point)
    return scenario


def _check_clear(s: Section, scenario: Scenario, key: str, point) -> None:
    for i, o in enumerate(scenario.obstacles):
        gap = float(np.linalg.norm(np.subtract(point, o.centre_m))) - o.radius_m - scenario.vehicle_radius_m
        if gap < scenario.safety_margin_m:
            where = "inside" if gap < 0.0 else "too close to"
            raise s.error(
                key,
                f"{where} obstacles[{i}] (gap {gap:.4g} m between the vehicle's {scenario.vehicle_radius_m:g} m "
                f"sphere and its surface; the stated clearance needs >= {scenario.safety_margin_m:g} m)",
            )


def load_scenario(
    path: str | Path = DEFAULT_SCENARIO_PATH, airframe: Airframe | None = None, overrides=()
) -> Scenario:
    """Load and validate a scenario file (``airframe`` defaults to ``params/crazyflie.yaml``)."""
    if airframe is None:
        from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe

        airframe = load_airframe(DEFAULT_AIRFRAME_PATH)
    source = str(path)
    data = apply_overrides(load_yaml_mapping(path), overrides, source)
    return scenario_from_mapping(data, source, airframe)
