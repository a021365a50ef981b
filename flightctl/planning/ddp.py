"""Trajectory generation by Differential Dynamic Programming with soft obstacle costs (seed 002).

Seed 002 plans with DDP on its 12-state Euler-angle model, minimising "the cost of controls
and a terminal cost term", with no running cost on the states ("we did not want to penalize
the system for travelling through intermediary states"), and handles spherical obstacles
"by augmenting the cost function with a scalar value to model the softness of the
constraint and by modifying the accompanying gradients". This module does that for the
stack's quadrotor and returns a plan every controller here can fly.

**The model we plan over, and why.** The plan has to be flown by controllers that take a
flat-output reference (position, velocity, acceleration, jerk, snap, yaw), so it must carry
those quantities exactly and consistently with the planned thrust and torques. Seed 002's
own tracking section gives the way: with the thrust and its rate as extra states (its
dynamic compensator ``xi = (u1, u1')``), the quadrotor (seed 000 eq. 3, the 12-state model of
:mod:`flightctl.controllers.tvlqr`) is exactly linearised to ``y'''' = v`` for the outputs
``y = (x, y, z)`` (and ``yaw'' = v4``). So we plan in those linearising coordinates: the
state is ``x = [p, v, a, j]`` (12, world frame, z up) and the input the snap ``s``
(3), held constant over each step ``h``. The step is integrated exactly, so the plan is a
C3 piecewise quartic whose position .. snap are exact at every instant (no fitting), and
the quadrotor state and input (Euler angles and rates, thrust, torques) follow from it by
differential flatness (:func:`flightctl.controllers.tvlqr.flat_reference`) - the same map the
TVLQR uses, so the plan is dynamically feasible by construction for the 12-state model;
:func:`resimulate` checks it by integrating the planned thrust and torques through
:func:`flightctl.controllers.tvlqr.dynamics`. The diffeomorphism is valid while the thrust
is positive and the pitch below 90 deg; :func:`plan` refuses a plan that leaves that
domain or needs a rotor thrust outside ``[0, k_f w_max^2]``. Yaw is held at the scenario's
``yaw_rad`` (seed 002 drives yaw to 0; no cost here depends on it).

Because the dynamics are linear in these coordinates, their second derivatives vanish and
DDP and iLQR coincide: all second-order information comes from the cost, whose derivatives
are analytic. The obstacle term's exact Hessian is ``w_o h (n n^T - depth (I - n n^T) / rho)``;
its tangential part is concave, so far inside a sphere ``Q_uu`` turns indefinite and needs
Levenberg-Marquardt regularisation (Tassa, Erez and Todorov 2012: ``mu`` on ``Q_uu``, adapted
per iteration). By default that part is dropped (Gauss-Newton on the penalty's residual):
``Q_uu`` then stays positive definite, and at the converged plan, a few mm inside the
activation shell, the dropped term is ~1e-2 of the kept one. Measured on the default
scenario: 40 iterations without a single rejected backward pass, against 46 iterations
and 41 rejected passes with the exact Hessian (1.9x the time), to the same plan within
0.03 mm (``tests/unit/test_ddp.py``). ``solve_ddp(..., exact_hessian=True)`` runs the exact one.

**The cost.** Over ``k = 0 .. N-1`` (``N = horizon / h``)::

    J = sum_k [ 1/2 int_0^h (w_a |a(t)|^2 + w_j |j(t)|^2 + w_s |s_k|^2) dt  +  h sum_i phi_i(p_k) ]
        + 1/2 (x_N - x_goal)^T Q_f (x_N - x_goal) + h sum_i phi_i(p_N)

* Control effort, in the linearising coordinates (each integral exact over the step, a
  constant quadratic form): ``m a = T b3 - m g e3`` is the thrust vector's deviation from
  hover, ``|m a|^2 = (T - m g)^2 + 2 T m g (1 - cos tilt)``; jerk is ``T/m`` times the body
  rate normal to the thrust (plus the thrust rate); snap is ``T/m`` times the angular
  acceleration, i.e. the torque divided by ``J T/m``. No running cost on position or
  velocity, as in the seed. The weights are ours (``params/obstacles.yaml``): the seed's
  ``R`` is for its 0.2 kg model, and on a 30 g Crazyflie a torque weight of 1 (N m)^-2
  is ~1e-8 of the thrust term, which leaves the snap free and the plan unflyable.
* Terminal cost ``Q_f``: the goal position, at rest (``v = a = j = 0``). It is soft, as in
  the seed; the residual is reported (``Plan.terminal_error``) and the trajectory then
  holds the planned final position, so the reference never jumps in position.
* Soft obstacle cost: with ``c_i(p) = |p - centre_i| - radius_i - r_vehicle`` the gap between
  the vehicle's bounding sphere and obstacle ``i``, and ``d_act = safety_margin + buffer``::

      phi_i(p) = 1/2 w_o max(0, d_act - c_i(p))^2

  (C1, zero outside the activation shell, its gradient pushing along the surface normal).
  A soft cost gives no guarantee by itself, so after convergence the clearance is checked on
  the continuous path (every ``CLEARANCE_CHECK_DT_S``); if it is below the stated
  ``safety_margin`` anywhere, ``w_o`` is multiplied by ``PENALTY_GROWTH`` and the problem is
  solved again from the current plan, up to ``solver.max_penalty_rounds`` times; if it still
  fails, :class:`PlanningError`. Each round's cost history is kept.

Where seed 002 is vague or inconsistent (all recorded in ``params/obstacles.yaml``): it gives
no numbers for the two-obstacle case (start, obstacle centres and radii, horizon), only that
the trajectory ends at the origin; ours are chosen so that the straight line from the start
to the goal passes through both spheres off-centre, at Crazyflie scale. Its model writes z
down (``+g`` in the z row, thrust entering with a minus sign), and its hover linearisation
puts ``I_6`` at ``A_{7:12,7:12}`` (it belongs at ``A_{1:6,7:12}``) and ``-49.05 = -g/m`` at
``A_{7,5}`` (dimensionally wrong: that entry is ``+-g``; ``A_{8,4}`` prints -49): none of it is
used here, the model is the stack's, world z up.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from flightctl.models.dynamics import dynamics
from flightctl.models.flatness import FlatReference, flat_reference
from flightctl.core.types import ZERO3, Reference
from flightctl.core.airframe import Airframe
from flightctl.core.rotation import Vec3

__all__ = [
    "CLEARANCE_CHECK_DT_S",
    "CostWeights",
    "DDPResult",
    "Obstacle",
    "Plan",
    "PlannedTrajectory",
    "PlanningError",
    "Scenario",
    "SolverOptions",
    "clearance_m",
    "plan",
    "resimulate",
    "solve_ddp",
]

#: The plan's clearance is checked on the continuous path at this spacing (the planner's
#: cost only sees the knots).
CLEARANCE_CHECK_DT_S = 0.001
#: Factor on the obstacle weight between penalty rounds.
PENALTY_GROWTH = 10.0
#: Line-search step lengths tried in order (Tassa et al. 2012: 10^linspace(0, -3, 11)).
LINE_SEARCH_STEPS = tuple(10.0 ** (-3.0 * i / 10.0) for i in range(11))
#: A step is accepted when it achieves this fraction of the predicted reduction.
ARMIJO_FRACTION = 1e-4
_MU_MIN, _MU_MAX, _MU_FACTOR = 1e-6, 1e10, 1.6

_P, _V, _A, _J = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


class PlanningError(ValueError):
    """The planner could not produce a plan that meets the scenario's requirements."""


# --- the problem ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Obstacle:
    """A sphere to keep clear of: centre (m, world frame z up) and radius (m)."""

    centre_m: Vec3
    radius_m: float


@dataclass(frozen=True)
class CostWeights:
    """Weights of the cost in the module docstring (SI units throughout).

    ``acceleration``, ``jerk``, ``snap``: on ``int |a|^2``, ``int |j|^2``, ``int |s|^2``
    (``1/2`` in front). ``terminal_position`` on ``|p_N - goal|^2``, ``terminal_rate`` on
    ``|v_N|^2 + |a_N|^2 + |j_N|^2``. ``obstacle`` is ``w_o`` of ``phi_i`` (per m^2 per s) and
    ``obstacle_buffer_m`` the width of the activation shell beyond the safety margin.
    """

    acceleration: float
    jerk: float
    snap: float
    terminal_position: float
    terminal_rate: float
    obstacle: float
    obstacle_buffer_m: float


@dataclass(frozen=True)
class SolverOptions:
    """DDP iteration limit, relative-cost convergence tolerance, penalty rounds."""

    max_iterations: int = 200
    tolerance: float = 1e-9
    max_penalty_rounds: int = 3


@dataclass(frozen=True)
class Scenario:
    """Everything one planning problem needs (validated by :mod:`flightctl.planning.scenario`).

    ``vehicle_radius_m`` is the radius of a sphere around the vehicle's centre that holds the
    whole vehicle; the stated clearance is ``safety_margin_m`` between that sphere and every
    obstacle's surface, i.e. the vehicle's centre stays at least
    ``radius_m + vehicle_radius_m + safety_margin_m`` from each obstacle's centre.
    """

    start_m: Vec3
    goal_m: Vec3
    horizon_s: float
    step_s: float
    obstacles: tuple[Obstacle, ...]
    vehicle_radius_m: float
    safety_margin_m: float
    weights: CostWeights
    yaw_rad: float = 0.0
    solver: SolverOptions = SolverOptions()
    source: str = "<code>"

    @property
    def steps(self) -> int:
        return round(self.horizon_s / self.step_s)

    def required_centre_distance_m(self) -> np.ndarray:
        """Per obstacle, the closest the vehicle's centre may come to the obstacle's centre."""
        return np.array([o.radius_m + self.vehicle_radius_m + self.safety_margin_m for o in self.obstacles])


def clearance_m(scenario: Scenario, positions_m: np.ndarray) -> np.ndarray:
    """Gap between the vehicle's bounding sphere and each obstacle, (n, n_obstacles), m.

    ``|p - centre| - radius - vehicle_radius``: the stated clearance requires it to stay at
    or above ``safety_margin_m``; negative means contact.
    """
    p = np.atleast_2d(np.asarray(positions_m, dtype=float))
    if not scenario.obstacles:
        return np.zeros((p.shape[0], 0))
    centres = np.array([o.centre_m for o in scenario.obstacles])
    radii = np.array([o.radius_m for o in scenario.obstacles])
    return np.linalg.norm(p[:, None, :] - centres[None], axis=-1) - radii - scenario.vehicle_radius_m


def chain_matrices(step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``p'''' = s`` per axis, state ``[p v a j]``, snap held."""
    h = step_s
    phi = np.array(
        [[1.0, h, h * h / 2.0, h**3 / 6.0], [0.0, 1.0, h, h * h / 2.0], [0.0, 0.0, 1.0, h], [0.0, 0.0, 0.0, 1.0]]
    )
    gamma = np.array([[h**4 / 24.0], [h**3 / 6.0], [h * h / 2.0], [h]])
    eye = np.eye(3)
    return np.kron(phi, eye), np.kron(gamma, eye)


def effort_hessian(weights: CostWeights, step_s: float) -> np.ndarray:
    """``H`` (15 x 15, variables ``[x (12), u (3)]``) with ``1/2 z^T H z`` the exact effort
    integral over one step: ``a(t) = a + j t + s t^2/2``, ``j(t) = j + s t``, ``s`` constant."""
    h = step_s
    m_a = np.array([[h, h**2 / 2, h**3 / 6], [h**2 / 2, h**3 / 3, h**4 / 8], [h**3 / 6, h**4 / 8, h**5 / 20]])
    m_j = np.array([[0.0, 0.0, 0.0], [0.0, h, h**2 / 2], [0.0, h**2 / 2, h**3 / 3]])
    m_s = np.diag([0.0, 0.0, h])
    per_axis = weights.acceleration * m_a + weights.jerk * m_j + weights.snap * m_s  # over (a, j, s)
    full = np.zeros((15, 15))
    idx = (6, 9, 12)  # first column of a, j and u (= s) in [x, u]
    for r in range(3):
        for c in range(3):
            full[idx[r] : idx[r] + 3, idx[c] : idx[c] + 3] = per_axis[r, c] * np.eye(3)
    return full


class _Cost:
    """The cost's value and exact derivatives, vectorised over the knots."""

    def __init__(self, scenario: Scenario, obstacle_weight: float, exact_hessian: bool = False) -> None:
        s = scenario
        self.h = s.step_s
        self.hess = effort_hessian(s.weights, s.step_s)
        self.x_goal = np.concatenate((np.asarray(s.goal_m, dtype=float), np.zeros(9)))
        w = s.weights
        self.q_final = np.diag(np.r_[np.full(3, w.terminal_position), np.full(9, w.terminal_rate)])
        self.centres = np.array([o.centre_m for o in s.obstacles]).reshape(-1, 3)
        # Penalty starts where the vehicle-sphere gap drops below d_act; as a centre distance:
        self.activation = np.array(
            [o.radius_m + s.vehicle_radius_m + s.safety_margin_m + w.obstacle_buffer_m for o in s.obstacles]
        )
        self.weight = obstacle_weight
        self.exact_hessian = exact_hessian

    def obstacle(self, p: np.ndarray, *, derivatives: bool):
        """``h sum_i phi_i`` at positions ``p`` (n, 3): value (n,), gradient (n, 3), Hessian (n, 3, 3)."""
        n = p.shape[0]
        value = np.zeros(n)
        grad = np.zeros((n, 3))
        hess = np.zeros((n, 3, 3)) if derivatives else None
        if not len(self.centres):
            return value, grad, hess
        diff = p[:, None, :] - self.centres[None]  # (n, m, 3)
        rho = np.linalg.norm(diff, axis=-1)
        depth = self.activation[None] - rho  # = d_act - c_i(p)
        active = depth > 0.0
        if not active.any():
            return value, grad, hess
        wh = self.weight * self.h
        value = 0.5 * wh * np.sum(np.where(active, depth, 0.0) ** 2, axis=1)
        if not derivatives:
            return value, grad, hess
        ks, js = np.nonzero(active)
        r = np.maximum(rho[ks, js], 1e-9)
        nrm = diff[ks, js] / r[:, None]
        d = depth[ks, js]
        # phi = 1/2 w h depth^2, d(depth)/dp = -n, d2(depth)/dp2 = -(I - n n^T)/rho.
        np.add.at(grad, ks, -(wh * d)[:, None] * nrm)
        outer = nrm[:, :, None] * nrm[:, None, :]
        if self.exact_hessian:
            np.add.at(hess, ks, wh * (outer - (d / r)[:, None, None] * (np.eye(3)[None] - outer)))
        else:
            np.add.at(hess, ks, wh * outer)
        return value, grad, hess

    def total(self, x: np.ndarray, u: np.ndarray) -> float:
        z = np.concatenate((x[:-1], u), axis=1)
        effort = 0.5 * np.einsum("ki,ij,kj->", z, self.hess, z)
        obstacle = self.obstacle(x[:, _P], derivatives=False)[0].sum()
        e = x[-1] - self.x_goal
        return float(effort + obstacle + 0.5 * e @ self.q_final @ e)

    def derivatives(self, x: np.ndarray, u: np.ndarray):
        """Running ``l_x (N,12), l_u (N,3), l_xx, l_uu, l_ux`` and terminal ``V_x, V_xx``."""
        n = u.shape[0]
        z = np.concatenate((x[:-1], u), axis=1)
        grad = z @ self.hess
        _, og, oh = self.obstacle(x[:, _P], derivatives=True)
        lx = grad[:, :12].copy()
        lx[:, _P] += og[:-1]
        lxx = np.broadcast_to(self.hess[:12, :12], (n, 12, 12)).copy()
        lxx[:, _P, _P] += oh[:-1]
        lu = grad[:, 12:]
        luu = self.hess[12:, 12:]
        lux = self.hess[12:, :12]
        e = x[-1] - self.x_goal
        vx = self.q_final @ e
        vx[_P] += og[-1]
        vxx = self.q_final.copy()
        vxx[_P, _P] += oh[-1]
        return lx, lu, lxx, luu, lux, vx, vxx


# --- DDP -----------------------------------------------------------------------------------


@dataclass
class DDPResult:
    """One DDP solve: the knots, the cost after each accepted iteration (``cost[0]`` is the
    initial guess's), and how it ended."""

    x: np.ndarray  # (N+1, 12): [p v a j]
    u: np.ndarray  # (N, 3): snap
    cost: list[float]
    iterations: int
    converged: bool
    final_step_norm: float  # max |k_ff| of the last backward pass (m/s^4); 0 at a stationary point
    obstacle_weight: float


def _rollout(a_mat, b_mat, x0, u) -> np.ndarray:
    x = np.empty((u.shape[0] + 1, x0.shape[0]))
    x[0] = x0
    for k in range(u.shape[0]):
        x[k + 1] = a_mat @ x[k] + b_mat @ u[k]
    return x


def _backward(a_mat, b_mat, derivs, mu):
    """Backward pass with ``Q_uu + mu I``; returns ``(k_ff, K, dV)`` or ``None`` if not PD.

    ``Q_uu^-1 [Q_u, Q_ux]`` is one LAPACK ``?posv`` (Cholesky) call, whose ``info`` is the
    positive-definiteness test (as :func:`flightctl.controllers.tvlqr.riccati_recursion`).
    """
    lx, lu, lxx, luu, lux, vx, vxx = derivs
    n, nu = lu.shape
    a_t, b_t = a_mat.T, b_mat.T
    k_ff = np.empty((n, nu))
    gains = np.empty((n, nu, a_mat.shape[0]))
    reg = mu * np.eye(nu)
    rhs = np.empty((nu, 1 + a_mat.shape[0]))
    (posv,) = scipy.linalg.get_lapack_funcs(("posv",), (rhs,))
    dv1 = dv2 = 0.0
    for k in range(n - 1, -1, -1):
        vxx_a = vxx @ a_mat
        vxx_b = vxx @ b_mat
        qx = lx[k] + a_t @ vx
        qu = lu[k] + b_t @ vx
        qxx = lxx[k] + a_t @ vxx_a
        quu = luu + b_t @ vxx_b
        qux = lux + b_t @ vxx_a
        rhs[:, 0] = qu
        rhs[:, 1:] = qux
        _, sol, info = posv(quu + reg, rhs)
        if info != 0:  # not positive definite: more regularisation
            return None
        kk = -sol[:, 0]
        kg = -sol[:, 1:]
        k_ff[k] = kk
        gains[k] = kg
        dv1 += kk @ qu
        dv2 += 0.5 * kk @ quu @ kk
        kq = kg.T @ quu
        vx = qx + kq @ kk + kg.T @ qu + qux.T @ kk
        vxx = qxx + kq @ kg + kg.T @ qux + qux.T @ kg
        vxx = 0.5 * (vxx + vxx.T)
    return k_ff, gains, (dv1, dv2)


def _forward(a_mat, b_mat, x_bar, u_bar, k_ff, gains, alpha):
    x = np.empty_like(x_bar)
    u = np.empty_like(u_bar)
    x[0] = x_bar[0]
    for k in range(u_bar.shape[0]):
        u[k] = u_bar[k] + alpha * k_ff[k] + gains[k] @ (x[k] - x_bar[k])
        x[k + 1] = a_mat @ x[k] + b_mat @ u[k]
    return x, u


def solve_ddp(
    scenario: Scenario, u_init: np.ndarray, obstacle_weight: float | None = None, *, exact_hessian: bool = False
) -> DDPResult:
    """DDP from the open-loop snap ``u_init`` (N, 3), the start at rest.

    Each iteration: a backward pass on the exact cost derivatives (``Q_uu`` regularised by
    ``mu I``, ``mu`` adapted as in Tassa et al. 2012, scaled to ``l_uu``), then a forward pass
    with line search over :data:`LINE_SEARCH_STEPS`, accepted only if the cost drops by at
    least ``ARMIJO_FRACTION`` of the predicted reduction - so the cost history is strictly
    decreasing. Converged when the relative decrease falls below ``solver.tolerance``.
    """
    s = scenario
    weight = s.weights.obstacle if obstacle_weight is None else float(obstacle_weight)
    cost_fn = _Cost(s, weight, exact_hessian)
    a_mat, b_mat = chain_matrices(s.step_s)
    x0 = np.concatenate((np.asarray(s.start_m, dtype=float), np.zeros(9)))
    u = np.array(u_init, dtype=float)
    x = _rollout(a_mat, b_mat, x0, u)
    cost = cost_fn.total(x, u)
    history = [cost]
    mu_scale = float(np.trace(cost_fn.hess[12:, 12:])) / 3.0
    mu, delta = 0.0, 1.0
    converged = False
    step_norm = math.inf
    iterations = 0
    for _ in range(s.solver.max_iterations):
        derivs = cost_fn.derivatives(x, u)
        while True:
            back = _backward(a_mat, b_mat, derivs, mu * mu_scale)
            if back is not None:
                break
            delta = max(_MU_FACTOR, delta * _MU_FACTOR)
            mu = max(_MU_MIN, mu * delta)
            if mu > _MU_MAX:
                raise PlanningError("DDP backward pass: Q_uu stays indefinite at the largest regularisation")
        k_ff, gains, (dv1, dv2) = back
        step_norm = float(np.abs(k_ff).max())
        accepted = False
        for alpha in LINE_SEARCH_STEPS:
            expected = -(alpha * dv1 + alpha * alpha * dv2)
            if expected <= 0.0:
                continue
            x_new, u_new = _forward(a_mat, b_mat, x, u, k_ff, gains, alpha)
            cost_new = cost_fn.total(x_new, u_new)
            if cost_new < cost and (cost - cost_new) >= ARMIJO_FRACTION * expected:
                accepted = True
                break
        iterations += 1
        if not accepted:
            # No descent along this step: at a stationary point if the predicted gain is
            # negligible, otherwise regularise more and try again.
            if -(dv1 + dv2) <= s.solver.tolerance * abs(cost):
                converged = True
                break
            delta = max(_MU_FACTOR, delta * _MU_FACTOR)
            mu = max(_MU_MIN, mu * delta)
            if mu > _MU_MAX:
                break
            continue
        improvement = (cost - cost_new) / max(abs(cost), 1e-300)
        x, u, cost = x_new, u_new, cost_new
        history.append(cost)
        delta = min(delta / _MU_FACTOR, 1.0 / _MU_FACTOR)
        mu = mu * delta if mu * delta > _MU_MIN else 0.0
        if improvement < s.solver.tolerance:
            converged = True
            break
    return DDPResult(x, u, history, iterations, converged, step_norm, weight)


# --- the plan ------------------------------------------------------------------------------


def flat_outputs(scenario: Scenario, x: np.ndarray, u: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Rows ``[p v a j s (3 each), yaw, yaw', yaw'']`` (n, 18) of the plan at times ``t_s``.

    Segment ``k`` covers ``[k h, (k+1) h)``; before 0 and from ``N h`` on the start and the
    final hold (the trajectory's conventions). Exact piecewise-quartic evaluation.
    """
    t = np.asarray(t_s, dtype=float)
    h, n = scenario.step_s, u.shape[0]
    k = np.clip(np.floor(t / h + 1e-9).astype(int), 0, n - 1)
    tau = np.clip(t - k * h, 0.0, h)[:, None]
    p, v, a, j, s = x[k, _P], x[k, _V], x[k, _A], x[k, _J], u[k]
    out = np.empty((t.shape[0], 18))
    out[:, 0:3] = p + tau * (v + tau * (a / 2.0 + tau * (j / 6.0 + tau * s / 24.0)))
    out[:, 3:6] = v + tau * (a + tau * (j / 2.0 + tau * s / 6.0))
    out[:, 6:9] = a + tau * (j + tau * s / 2.0)
    out[:, 9:12] = j + tau * s
    out[:, 12:15] = s
    out[:, 15] = scenario.yaw_rad
    out[:, 16:18] = 0.0
    after = t >= n * h
    out[after, 0:3] = x[-1, _P]
    out[after, 3:15] = 0.0
    before = t < 0.0
    out[before, 0:3] = x[0, _P]
    out[before, 3:15] = 0.0
    return out


@dataclass
class Plan:
    """A converged, checked plan.

    ``t`` (N+1,) knots; ``chain`` (N+1, 12) ``[p v a j]`` and ``snap`` (N, 3): the planner's
    variables. ``state`` (N+1, 12) and ``input`` (N+1, 4): the quadrotor's by flatness, in
    the order of :data:`flightctl.models.dynamics.STATE_NAMES` (Euler angles and Euler-angle rates)
    and ``[thrust N, tau_roll, tau_pitch, tau_yaw N m]``; at knot ``k < N`` the input is the
    one at the start of segment ``k``, at ``N`` the final hold's (hover). ``rounds``: one
    :class:`DDPResult` per penalty round.
    """

    scenario: Scenario
    airframe: Airframe
    t: np.ndarray
    chain: np.ndarray
    snap: np.ndarray
    state: np.ndarray
    input: np.ndarray
    rounds: list[DDPResult]
    min_clearance_m: np.ndarray  # per obstacle, on the continuous path (every CLEARANCE_CHECK_DT_S)
    min_clearance_time_s: np.ndarray
    rotor_thrust_range_n: tuple[float, float]
    max_tilt_rad: float
    plan_time_s: float

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    @property
    def iterations(self) -> int:
        return sum(r.iterations for r in self.rounds)

    @property
    def cost(self) -> float:
        return self.rounds[-1].cost[-1]

    @property
    def terminal_error(self) -> dict[str, float]:
        """Norms of the final knot's residual against the goal at rest (SI units)."""
        x = self.chain[-1]
        goal = np.asarray(self.scenario.goal_m, dtype=float)
        return {
            "position_m": float(np.linalg.norm(x[_P] - goal)),
            "velocity_m_s": float(np.linalg.norm(x[_V])),
            "acceleration_m_s2": float(np.linalg.norm(x[_A])),
            "jerk_m_s3": float(np.linalg.norm(x[_J])),
        }

    def flat(self, t_s: np.ndarray) -> np.ndarray:
        """Flat outputs at any times (see :func:`flat_outputs`)."""
        return flat_outputs(self.scenario, self.chain, self.snap, t_s)

    def trajectory(self) -> PlannedTrajectory:
        return PlannedTrajectory.from_plan(self)

    def summary(self) -> dict:
        """What ``flightctl plan`` writes as JSON (plain floats and lists)."""
        s = self.scenario
        return {
            "scenario": s.source,
            "start_m": list(s.start_m),
            "goal_m": list(s.goal_m),
            "horizon_s": s.horizon_s,
            "step_s": s.step_s,
            "vehicle_radius_m": s.vehicle_radius_m,
            "safety_margin_m": s.safety_margin_m,
            "obstacles": [
                {
                    "centre_m": list(o.centre_m),
                    "radius_m": o.radius_m,
                    "min_clearance_m": float(self.min_clearance_m[i]),
                    "at_time_s": float(self.min_clearance_time_s[i]),
                    "clearance_ok": bool(self.min_clearance_m[i] >= s.safety_margin_m),
                }
                for i, o in enumerate(s.obstacles)
            ],
            "cost": self.cost,
            "iterations": self.iterations,
            "penalty_rounds": [
                {
                    "obstacle_weight": r.obstacle_weight,
                    "iterations": r.iterations,
                    "converged": r.converged,
                    "initial_cost": r.cost[0],
                    "final_cost": r.cost[-1],
                    "final_step_norm_m_s4": r.final_step_norm,
                }
                for r in self.rounds
            ],
            "terminal_error": self.terminal_error,
            "max_tilt_deg": math.degrees(self.max_tilt_rad),
            "rotor_thrust_range_n": list(self.rotor_thrust_range_n),
            "max_rotor_thrust_n": self.airframe.max_rotor_thrust_n,
            "plan_time_s": self.plan_time_s,
        }


def _initial_snap(scenario: Scenario) -> np.ndarray:
    """Hover at the start (zero snap): the terminal cost alone pulls the first iteration."""
    return np.zeros((scenario.steps, 3))


def _dense_times(scenario: Scenario) -> np.ndarray:
    n = math.ceil(scenario.horizon_s / CLEARANCE_CHECK_DT_S)
    return np.linspace(0.0, scenario.horizon_s, n + 1)


def _quadrotor(airframe: Airframe, flat: np.ndarray, t: np.ndarray) -> FlatReference:
    try:
        return flat_reference(airframe, flat, t)
    except ValueError as exc:
        raise PlanningError(f"the plan leaves the quadrotor model's domain: {exc}") from None


def plan(scenario: Scenario, airframe: Airframe) -> Plan:
    """Solve the scenario (DDP, penalty rounds), check it, and map it to the quadrotor.

    Raises :class:`PlanningError` if the clearance cannot be met within the penalty rounds,
    if the solve does not converge, or if the plan needs thrust at or below zero, a pitch
    beyond 80 deg, or a rotor thrust outside ``[0, k_f w_max^2]``.
    """
    clock = time.perf_counter
    t_start = clock()
    s = scenario
    u = _initial_snap(s)
    weight = s.weights.obstacle
    rounds: list[DDPResult] = []
    dense_t = _dense_times(s)
    for _ in range(s.solver.max_penalty_rounds + 1):
        result = solve_ddp(s, u, weight)
        rounds.append(result)
        if not result.converged:
            raise PlanningError(
                f"DDP did not converge in {s.solver.max_iterations} iterations "
                f"(cost {result.cost[-1]:.6g}); raise solver.max_iterations or the horizon"
            )
        clearance = clearance_m(s, flat_outputs(s, result.x, result.u, dense_t)[:, 0:3])
        if not clearance.size or clearance.min() >= s.safety_margin_m:
            break
        u = result.u
        weight *= PENALTY_GROWTH
    else:
        worst = int(np.argmin(clearance.min(axis=0)))
        gap = float(clearance[:, worst].min())
        raise PlanningError(
            f"the plan's clearance from obstacles[{worst}] is {gap:.4f} m"
            f"{' (it passes through it)' if gap < 0.0 else ''}, below the stated {s.safety_margin_m:g} m, "
            f"after {s.solver.max_penalty_rounds} penalty round(s) raising weights.obstacle to "
            f"{result.obstacle_weight:g}; "
            "raise weights.obstacle or the horizon, or move the obstacle"
        )
    x, snap = result.x, result.u
    t = np.arange(s.steps + 1) * s.step_s
    knot_flat = np.concatenate((x, np.vstack((snap, np.zeros((1, 3))))), axis=1)
    knot_flat = np.concatenate((knot_flat, np.tile([s.yaw_rad, 0.0, 0.0], (len(t), 1))), axis=1)
    quad = _quadrotor(airframe, knot_flat, t)
    state, inputs = quad.x0.copy(), quad.u0.copy()
    # The final knot is the hold: at rest, hover thrust (the residual is terminal_error).
    hold = flat_outputs(s, x, snap, t[-1:])
    inputs[-1] = _quadrotor(airframe, hold, t[-1:]).u0[0]
    dense = _quadrotor(airframe, flat_outputs(s, x, snap, dense_t[:-1]), dense_t[:-1])
    rotor = np.linalg.solve(airframe.allocation_matrix(), dense.u0.T).T
    lo, hi = float(rotor.min()), float(rotor.max())
    if lo < 0.0 or hi > airframe.max_rotor_thrust_n:
        raise PlanningError(
            f"the plan needs rotor thrusts from {lo:.4g} N to {hi:.4g} N, "
            f"outside [0, {airframe.max_rotor_thrust_n:.4g}] N; "
            "lengthen the horizon or raise the effort weights"
        )
    b3z = np.cos(dense.x0[:, 3]) * np.cos(dense.x0[:, 4])
    if clearance.size:
        min_c = clearance.min(axis=0)
        min_t = dense_t[np.argmin(clearance, axis=0)]
    else:
        min_c = min_t = np.zeros(0)
    return Plan(
        scenario=s,
        airframe=airframe,
        t=t,
        chain=x,
        snap=snap,
        state=state,
        input=inputs,
        rounds=rounds,
        min_clearance_m=min_c,
        min_clearance_time_s=min_t,
        rotor_thrust_range_n=(lo, hi),
        max_tilt_rad=float(np.arccos(np.clip(b3z.min(), -1.0, 1.0))),
        plan_time_s=clock() - t_start,
    )


def resimulate(plan_: Plan, substeps: int = 10) -> np.ndarray:
    """Integrate the planned thrust and torques open loop through the 12-state model.

    RK4 (:func:`flightctl.controllers.tvlqr.dynamics`) with ``substeps`` steps per planning
    step, from the planned start state; the input at every RK4 stage time is the plan's, by
    flatness, taken on the segment being integrated (so the snap steps at the knots are
    honoured). Returns the simulated states at the knots, (N+1, 12), to compare with
    ``plan_.state``.
    """
    s, af = plan_.scenario, plan_.airframe
    n, h = s.steps, s.step_s / substeps
    # Stage times 0, h/2, h per substep, each evaluated on its own segment.
    seg = np.repeat(np.arange(n), substeps)
    local = np.tile(np.arange(substeps) * h, n)
    stages = np.stack((local, local + h / 2.0, local + h), axis=1)  # (n*substeps, 3)
    x, snap = plan_.chain, plan_.snap
    tau = stages.reshape(-1)[:, None]
    k = np.repeat(seg, 3)
    p, v, a, j, sn = x[k, _P], x[k, _V], x[k, _A], x[k, _J], snap[k]
    flat = np.empty((tau.shape[0], 18))
    flat[:, 0:3] = p + tau * (v + tau * (a / 2.0 + tau * (j / 6.0 + tau * sn / 24.0)))
    flat[:, 3:6] = v + tau * (a + tau * (j / 2.0 + tau * sn / 6.0))
    flat[:, 6:9] = a + tau * (j + tau * sn / 2.0)
    flat[:, 9:12] = j + tau * sn
    flat[:, 12:15] = sn
    flat[:, 15] = s.yaw_rad
    flat[:, 16:18] = 0.0
    u_stage = _quadrotor(af, flat, k * s.step_s + tau[:, 0]).u0.reshape(-1, 3, 4)
    out = np.empty((n + 1, 12))
    state = plan_.state[0].copy()
    out[0] = state
    for i in range(n * substeps):
        u0, um, u1 = u_stage[i]
        k1 = dynamics(af, state, u0)
        k2 = dynamics(af, state + 0.5 * h * k1, um)
        k3 = dynamics(af, state + 0.5 * h * k2, um)
        k4 = dynamics(af, state + h * k3, u1)
        state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        if (i + 1) % substeps == 0:
            out[(i + 1) // substeps] = state
    return out


# --- the trajectory ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlannedTrajectory:
    """A :class:`~flightctl.trajectories.Trajectory` over a plan: exact piecewise quartic.

    Plain Python floats on every call (:mod:`flightctl.trajectories` conventions): for
    ``t < 0`` the start at rest; on ``[k h, (k+1) h)`` segment ``k``'s polynomial (its
    one-sided snap at a knot); from ``duration_s`` on, the planned final position at rest.
    Yaw is the scenario's, constant.
    """

    step_s: float
    duration_s: float
    yaw_rad: float
    segments: tuple[tuple[float, ...], ...] = field(repr=False)  # per segment: p v a j s (15 floats)
    _start: Reference = field(repr=False, compare=False)
    _end: Reference = field(repr=False, compare=False)

    @classmethod
    def from_plan(cls, plan_: Plan) -> PlannedTrajectory:
        rows = np.concatenate((plan_.chain[:-1], plan_.snap), axis=1)
        segments = tuple(tuple(float(v) for v in row) for row in rows)
        yaw = float(plan_.scenario.yaw_rad)

        def hold(p) -> Reference:
            return Reference((float(p[0]), float(p[1]), float(p[2])), ZERO3, ZERO3, ZERO3, ZERO3, yaw, 0.0, 0.0)

        return cls(
            step_s=float(plan_.scenario.step_s),
            duration_s=float(plan_.duration_s),
            yaw_rad=yaw,
            segments=segments,
            _start=hold(plan_.chain[0, _P]),
            _end=hold(plan_.chain[-1, _P]),
        )

    def reference(self, t_s: float) -> Reference:
        if t_s < 0.0:
            return self._start
        if t_s >= self.duration_s:
            return self._end
        k = int(t_s / self.step_s + 1e-9)  # a knot's time (k h, rounded) starts segment k
        n = len(self.segments)
        if k >= n:
            k = n - 1
        tau = t_s - k * self.step_s
        tau = max(tau, 0.0)  # rounding just below a knot
        px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz, sx, sy, sz = self.segments[k]
        t2 = tau * tau * 0.5
        t3 = t2 * tau / 3.0
        t4 = t3 * tau * 0.25
        return Reference(
            (px + vx * tau + ax * t2 + jx * t3 + sx * t4,
             py + vy * tau + ay * t2 + jy * t3 + sy * t4,
             pz + vz * tau + az * t2 + jz * t3 + sz * t4),
            (vx + ax * tau + jx * t2 + sx * t3, vy + ay * tau + jy * t2 + sy * t3, vz + az * tau + jz * t2 + sz * t3),
            (ax + jx * tau + sx * t2, ay + jy * tau + sy * t2, az + jz * tau + sz * t2),
            (jx + sx * tau, jy + sy * tau, jz + sz * tau),
            (sx, sy, sz),
            self.yaw_rad,
            0.0,
            0.0,
        )
