"""Writing a plan to disk: what ``flightctl plan`` produces.

* ``plan.npz``: ``t`` (N+1,) knots (s); ``state`` (N+1, 12) and ``input`` (N+1, 4), the
  quadrotor's by flatness (``state_names``, ``input_names``: the order of
  :data:`flightctl.models.dynamics.STATE_NAMES`, thrust N and torques N m); ``flat`` (N+1, 18) the
  flat outputs ``[p v a j s, yaw, yaw', yaw'']`` at the knots; ``chain`` (N+1, 12) and
  ``snap`` (N, 3), the planner's own variables (enough to rebuild the exact path).
* ``plan_summary.json``: :meth:`~flightctl.planning.ddp.Plan.summary` plus the open-loop
  re-simulation error (:func:`~flightctl.planning.ddp.resimulate`).
* ``plan_path3d.png``: :func:`~flightctl.planning.plot.plot_plan`.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from flightctl.models.dynamics import INPUT_NAMES, STATE_NAMES
from flightctl.planning.ddp import Plan, resimulate

__all__ = ["write_plan"]

_INPUT_NAMES = ("thrust_n", *(f"{name}_n_m" for name in INPUT_NAMES[1:]))


def write_plan(plan: Plan, out_dir) -> list[pathlib.Path]:
    """Write the three files into ``out_dir`` (created with its parents); returns their paths."""
    from flightctl.planning.plot import plot_plan

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    npz = out / "plan.npz"
    np.savez(
        npz,
        t=plan.t,
        state=plan.state,
        input=plan.input,
        flat=plan.flat(plan.t),
        chain=plan.chain,
        snap=plan.snap,
        state_names=np.array(STATE_NAMES),
        input_names=np.array(_INPUT_NAMES),
    )
    summary = plan.summary()
    error = resimulate(plan) - plan.state
    summary["resimulation"] = {
        "method": "RK4, 10 substeps per knot, planned thrust and torques open loop through the 12-state model",
        "max_position_error_m": float(np.abs(error[:, 0:3]).max()),
        "max_angle_error_rad": float(np.abs(error[:, 3:6]).max()),
        "max_velocity_error_m_s": float(np.abs(error[:, 6:9]).max()),
    }
    js = out / "plan_summary.json"
    js.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return [npz, js, *plot_plan(plan, out)]
