"""Trajectory planners. :mod:`flightctl.planning.ddp`: DDP with soft obstacle costs (seed 002).

:func:`obstacle_course` is what ``make_trajectory("obstacles")`` returns: the default
scenario (``params/obstacles.yaml``) planned for the default airframe
(``params/crazyflie.yaml``) on first use and cached for the process, so importing stays
cheap and every flight of it shares one plan.
"""

from __future__ import annotations

import functools
from pathlib import Path

from flightctl.planning.ddp import Plan, PlannedTrajectory, PlanningError, Scenario, plan, resimulate
from flightctl.planning.scenario import DEFAULT_SCENARIO_PATH, load_scenario

__all__ = [
    "DEFAULT_SCENARIO_PATH",
    "Plan",
    "PlannedTrajectory",
    "PlanningError",
    "Scenario",
    "default_plan",
    "load_scenario",
    "obstacle_course",
    "plan",
    "resimulate",
]


@functools.cache
def _cached(path: str, airframe_path: str) -> tuple[Plan, PlannedTrajectory]:
    from flightctl.core.airframe import load_airframe

    airframe = load_airframe(airframe_path)
    result = plan(load_scenario(path, airframe), airframe)
    return result, result.trajectory()


def _key(path: str | Path) -> tuple[str, str]:
    from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH

    return str(Path(path).resolve()), str(Path(DEFAULT_AIRFRAME_PATH).resolve())


def default_plan(path: str | Path = DEFAULT_SCENARIO_PATH) -> Plan:
    """The plan of scenario ``path`` for ``params/crazyflie.yaml``, solved once per process."""
    return _cached(*_key(path))[0]


def obstacle_course(path: str | Path = DEFAULT_SCENARIO_PATH) -> PlannedTrajectory:
    """The trajectory of :func:`default_plan` (the flight reference ``"obstacles"``)."""
    return _cached(*_key(path))[1]
