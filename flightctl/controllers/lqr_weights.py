"""The ``lqr:`` weights: the settings of the hover LQR (``lqr``), of the time-varying LQR
(``tvlqr``) and of the hover LQR the MPCs hand a failed or late solve to. Four controllers
read them, so they live here rather than in one controller's module."""

from __future__ import annotations

from dataclasses import dataclass

from flightctl.core.paramspec import BOOL, REAL, STATES, Param, SectionSpec, above, closed, positive_definite, \
    positive_semidefinite


@dataclass(frozen=True)
class LQRWeights:
    q_diag: tuple[float, ...]  # 12 state weights, seed 000 order (x y z roll pitch yaw, then rates)
    r_diag: tuple[float, ...]  # 4 input weights: thrust (N), roll, pitch, yaw torque (N m)
    discrete: bool  # dlqr at the loop rate (seed 001) instead of the continuous CARE (seed 000)
    max_position_error_m: float


#: MAVLink names of the state weights (seed 000 order: x y z roll pitch yaw, then the rates).
_Q_NAMES = tuple(f"LQR_Q_{n}" for n in "X Y Z R P YW VX VY VZ WR WP WY".split())
_R_NAMES = tuple(f"LQR_R_{n}" for n in "T R P Y".split())  # thrust, roll, pitch, yaw torque

#: The ``lqr:`` section of the gains file (the registry's ``lqr`` and ``tvlqr`` rows).
LQR_SECTION = SectionSpec(
    "lqr", "LQR on the hover linearisation (seed 000 eq. 4): the weights of lqr and tvlqr, and of the hover LQR "
           "that mpc and nmpc fall back on.",
    params=(
        Param("q_diag", REAL, "", "State weights Q (diagonal), 1 / (unit of the state)^2", closed(0.0, 1.0e6),
              12, STATES, rule=positive_semidefinite, mavlink=_Q_NAMES),
        Param("r_diag", REAL, "", "Input weights R (diagonal), 1/N^2 on thrust and 1/(N m)^2 on the torques",
              closed(1.0e-6, 1.0e6), 4, ("thrust", "roll torque", "pitch torque", "yaw torque"),
              rule=positive_definite, mavlink=_R_NAMES),
        Param("discrete", BOOL, "", "Design by the discrete Riccati equation at the attitude rate (seed 001) "
              "instead of the continuous one (seed 000)"),
        Param("max_position_error_m", REAL, "m", "Position error clamp that keeps the linear model valid",
              above(0.0)),
    ),
    targets={"lqr": LQRWeights},
)
