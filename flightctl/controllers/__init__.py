"""Controllers: each ``update(t_s, state, reference) -> Wrench`` plus ``reset()``.

The table of controllers is :mod:`flightctl.controllers.registry`; :func:`make_controller`
builds one by name from the airframe model and flight parameters.
"""

from __future__ import annotations

from flightctl.controllers.base import Controller
from flightctl.controllers.registry import REGISTRY, ControllerSpec, controller_names, make_controller, register

#: Every controller, in the table's order (the command line's ``--controller`` choices).
CONTROLLERS = controller_names()
#: Controllers that fly any setpoint (the service's, CTRL_SEL's): all of them. Without a
#: known trajectory tvlqr, mpc and nmpc hold the setpoint as their reference.
SETPOINT_CONTROLLERS = CONTROLLERS

__all__ = ["CONTROLLERS", "REGISTRY", "SETPOINT_CONTROLLERS", "Controller", "ControllerSpec", "make_controller",
           "register"]
