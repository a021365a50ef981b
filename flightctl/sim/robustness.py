"""Model mismatch: the box of plants every controller must fly, and the search for its worst point (issue 16).

The controllers are built from the default model (``params/crazyflie.yaml`` and the default gains) and fly a
plant that differs from it anywhere in :data:`BOX`; the model itself is never changed. This module is the one
place the box is written down. Its parts:

- the box as data (:class:`Dimension`, :data:`BOX`), :func:`plant_at` (a point of the unit cube to a plant
  airframe), :func:`unit_point` (its inverse) and :func:`plant_with` (plant-only overrides by value, the
  ``plant_set`` of ``flightctl compare``'s scenarios);
- :func:`judge`: one flight's figure, whether the vehicle was lost, whether the target was met;
- :func:`search_box`: a scrambled Sobol sample of the box, then Nelder-Mead from the worst few flights;
- :func:`lag_onset`: the motor lag alone beyond the box, and the smallest lag at which each controller is lost.

The box (issue 16): motor time constant 0.005-0.08 s, mass ±20 %, inertia ±30 %, yaw torque per thrust ×0.5-×6,
thrust coefficient ±15 %, arm length ±10 %. The motor time constant is absolute and sampled log-uniformly (equal
ratios get equal room: 0.005-0.02 s is as likely as 0.02-0.08 s); so is the yaw torque coefficient, whose range is a
factor of 12 (linearly, 91 % of the sample would lie above the model's value). The others are linear factors of the
model's value. The three inertia moments share one factor: the model's moments sit at the limit of the triangle
inequality (Izz = 2.89e-5 against Ixx + Iyy = 2.86e-5 kg m², a flat body), so scaling them independently by ±30 %
would put much of the box at bodies that cannot exist (Izz 1.3x with Ixx, Iyy 0.7x is 1.9 times Ixx + Iyy); one
factor keeps the shape and changes the size.

The search and the sweep take the flight as a parameter (``flight(controller, scenario, plant) -> Judgement``):
:func:`fly_case` flies the real plant in-process; a test passes a cheap function with a known worst point. A
scenario is anything with ``name``, ``trajectory``, ``profile``, ``duration_s`` and ``start_offset_m``
(``flightctl.sim.compare.Scenario``); only those are flown, since the box sets the plant.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import itertools
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flightctl.core.airframe import Airframe
from flightctl.core.rotation import Vec3


@dataclass(frozen=True)
class Dimension:
    """One dimension of the box: which airframe field it sets on the plant, and over what range."""

    key: str  # the Airframe field
    low: float
    high: float
    relative: bool  # low and high are factors of the model's value; else values in the field's unit
    log: bool  # the unit interval maps log-uniformly (equal ratios, equal room); else linearly
    label: str  # short name for tables

    def value(self, model_value: float, u: float) -> float:
        """The plant's value at ``u`` in [0, 1]: ``low`` at 0 and ``high`` at 1 exactly (times the model's value
        if relative). ``low ** (1 - u) * high ** u`` and ``low * (1 - u) + high * u`` are exact at both ends."""
        if not 0.0 <= u <= 1.0:
            raise ValueError(f"{self.key}: a point of the unit cube must be in [0, 1] (got {u})")
        x = self.low ** (1.0 - u) * self.high**u if self.log else self.low * (1.0 - u) + self.high * u
        return model_value * x if self.relative else x

    def unit(self, model_value: float, plant_value: float) -> float:
        """The inverse of :meth:`value`: where ``plant_value`` lies in [0, 1] (outside it if beyond the box)."""
        x = plant_value / model_value if self.relative else plant_value
        if self.log:
            return math.log(x / self.low) / math.log(self.high / self.low)
        return (x - self.low) / (self.high - self.low)


#: The box of issue 16, one row per dimension (the module docstring says why each is sampled as it is).
BOX: tuple[Dimension, ...] = (
    Dimension("motor_time_constant_s", 0.005, 0.08, relative=False, log=True, label="τ"),
    Dimension("mass_kg", 0.8, 1.2, relative=True, log=False, label="m"),
    Dimension("inertia_kg_m2", 0.7, 1.3, relative=True, log=False, label="I"),  # one factor for all three
    Dimension("torque_per_thrust_m", 0.5, 6.0, relative=True, log=True, label="κ"),
    Dimension("thrust_coefficient_n_s2", 0.85, 1.15, relative=True, log=False, label="k_f"),
    Dimension("arm_length_m", 0.9, 1.1, relative=True, log=False, label="l"),
)
#: The scenarios of ``flightctl compare`` that issue 16 flies over the box.
BOX_SCENARIOS = ("circle-constant", "circle-quintic", "diamond", "hover-2m")
#: The motor lags of the sweep beyond the box (s), the model's left at its default.
BEYOND_LAGS_S = tuple(float(x) for x in np.round(np.linspace(0.08, 0.15, 8), 6))

#: A tracking flight further than this from its reference at any time is lost (issue 16); a hover from an offset
#: is lost when it gets this much further from its target than it started.
LOST_ERROR_M = 0.5
#: The objective of a lost flight in the search: larger than any figure of a flight not lost (whose error never
#: exceeds 0.5 m plus a start offset of 2 m), and finite, so that the optimiser sees it as the maximum.
LOST_PENALTY_M = 10.0
#: Hover from an offset: its figure is the largest error from this time on (issue 16: within 2 cm by 4 s).
HOVER_BY_S = 4.0
#: The accuracy targets of issue 16 for every controller at every point of the box (m), by scenario; the diamond
#: has none (it must only never be lost).
TARGETS_M = {"circle-constant": 0.040, "circle-quintic": 0.005, "hover-2m": 0.02}
#: The target for the best controller at every point of the box (m).
BEST_TARGETS_M = {"circle-constant": 0.025}


def _field(airframe: Airframe, key: str) -> float:
    value = getattr(airframe, key)
    return value[0] if isinstance(value, tuple) else value


def plant_at(model: Airframe, u: Sequence[float], box: Sequence[Dimension] = BOX) -> Airframe:
    """The plant at ``u`` (one coordinate in [0, 1] per dimension of ``box``): ``model`` with each field of the
    box replaced (``dataclasses.replace``; ``model`` itself is unchanged). A tuple field (the inertia) has each
    of its entries scaled by the same factor."""
    if len(u) != len(box):
        raise ValueError(f"a point of the box has {len(box)} coordinates (got {len(u)})")
    changes: dict[str, object] = {}
    for dim, x in zip(box, u):
        current = getattr(model, dim.key)
        if isinstance(current, tuple):
            if not dim.relative:
                raise ValueError(f"{dim.key}: a tuple field can only be scaled (relative=True)")
            factor = dim.value(1.0, float(x))
            changes[dim.key] = tuple(v * factor for v in current)
        else:
            changes[dim.key] = dim.value(current, float(x))
    return dataclasses.replace(model, **changes)


def unit_point(model: Airframe, plant: Airframe, box: Sequence[Dimension] = BOX) -> tuple[float, ...]:
    """Where ``plant`` lies in the unit cube of ``box`` around ``model`` (the inverse of :func:`plant_at`; a
    tuple field is read by its first entry). The model's own point: τ at 0.96 (its 0.072 s is near the box's upper
    end), κ at 0.28, the rest at 0.5."""
    return tuple(dim.unit(_field(model, dim.key), _field(plant, dim.key)) for dim in box)


def plant_with(model: Airframe, overrides: Mapping[str, object]) -> Airframe:
    """``model`` with some fields set to new values, for the plant only (``flightctl compare``'s ``plant_set``).
    A key that is not an airframe field is refused with the list of those that are."""
    names = {f.name for f in dataclasses.fields(Airframe)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"plant_set: {unknown[0]!r} is not an airframe field (fields: {', '.join(sorted(names))})")
    return dataclasses.replace(model, **overrides)


def plant_values(plant: Airframe, box: Sequence[Dimension] = BOX) -> dict[str, object]:
    """The plant's values of the box's fields, in their physical units (the inertia as its three moments)."""
    return {dim.key: getattr(plant, dim.key) for dim in box}


def describe(values: Mapping[str, object], model: Airframe, box: Sequence[Dimension] = BOX) -> str:
    """A plant point for a table: absolute dimensions in their unit, relative ones as factors of the model's
    value, e.g. ``τ 0.080 s, m ×1.20, I ×0.70, κ ×6.00, k_f ×0.85, l ×1.10``."""
    parts = []
    for dim in box:
        v = values[dim.key]
        v = v[0] if isinstance(v, (tuple, list)) else v
        if dim.relative:
            parts.append(f"{dim.label} ×{v / _field(model, dim.key):.2f}")
        else:
            parts.append(f"{dim.label} {v:.3f} s" if dim.key.endswith("_s") else f"{dim.label} {v:.4g}")
    return ", ".join(parts)


# -- judging one flight ---------------------------------------------------------------------------------


class FlightCase(Protocol):
    """What the search flies of a scenario (``flightctl.sim.compare.Scenario`` is one)."""

    name: str
    trajectory: str
    profile: str
    duration_s: float | None
    start_offset_m: Vec3


@dataclass(frozen=True)
class Judgement:
    """One flight, judged. ``value_m`` is the scenario's figure: the position RMSE over the whole flight, or,
    for a hover, the largest error from :data:`HOVER_BY_S` on. ``lost`` says why the vehicle was lost (None: it
    was not). ``target_met`` is None where the scenario has no target, or the flight was lost."""

    value_m: float
    lost: str | None
    exit_status: str
    rmse_m: float
    max_err_m: float
    target_met: bool | None = None
    wall_s: float = field(default=math.nan, compare=False)  # the flight's compute time: the machine's, unlike the rest

    @property
    def objective_m(self) -> float:
        """What the search maximises: the figure, or :data:`LOST_PENALTY_M` for a lost flight."""
        return LOST_PENALTY_M if self.lost is not None or not math.isfinite(self.value_m) else self.value_m


def is_hover(case: FlightCase) -> bool:
    return case.trajectory == "hover"


def figure_name(case: FlightCase) -> str:
    """What :attr:`Judgement.value_m` is for this scenario, for table headers."""
    return f"max error after {HOVER_BY_S:g} s" if is_hover(case) else "RMSE"


def lost_reason(result, case: FlightCase) -> str | None:
    """Why the flight ``result`` (a ``flightctl.sim.runner.FlightResult``) lost the vehicle, or None.

    Lost: the plant stopped the flight (its exit status is not ``complete``: fly-away, non-finite state,
    over-spin), or the vehicle got more than :data:`LOST_ERROR_M` from its reference (beyond its start offset:
    a hover from 2 m is lost at 2.5 m). A hover that has not settled by 4 s misses its target but is not lost.
    """
    status = getattr(result.exit_status, "value", str(result.exit_status))
    if status != "complete":
        return status
    err = result.position_error_m
    err = err[np.isfinite(err)]
    if err.size == 0:
        return "no reference position"
    limit = LOST_ERROR_M + math.dist(case.start_offset_m, (0.0, 0.0, 0.0))
    worst = float(err.max())
    return f"off the reference ({worst:.2f} m)" if worst > limit else None


def reason_kind(reason: str) -> str:
    """A lost flight's reason without its figures (``off the reference (0.63 m)`` -> ``off the reference``)."""
    return reason.split(" (")[0].split(":")[0]


def judge(result, case: FlightCase) -> Judgement:
    """The figure, the lost criterion (:func:`lost_reason`) and the target of one flight of ``case``."""
    err = result.position_error_m
    valid = np.isfinite(err)
    rmse = float(np.sqrt(np.mean(err[valid] ** 2))) if valid.any() else math.nan
    max_err = float(err[valid].max()) if valid.any() else math.nan
    if is_hover(case):
        late = valid & (result.t_s >= HOVER_BY_S)
        value = float(err[late].max()) if late.any() else math.nan
    else:
        value = rmse
    lost = lost_reason(result, case)
    target = TARGETS_M.get(case.name)
    met = None if target is None or lost is not None or not math.isfinite(value) else value <= target
    return Judgement(value, lost, getattr(result.exit_status, "value", str(result.exit_status)), rmse, max_err, met,
                     float(getattr(result, "wall_s", math.nan)))


@functools.lru_cache(maxsize=4)
def _setup(gains_path: str | None):
    from flightctl.params import load_setup

    return load_setup(gains_path=gains_path) if gains_path else load_setup()


def default_model(gains_path: str | None = None) -> Airframe:
    """The airframe model the controllers are built from (the default airframe file)."""
    return _setup(gains_path).airframe


def fly_case(controller: str, case: FlightCase, plant: Airframe, gains_path: str | None = None) -> Judgement:
    """Fly ``controller``, built from the default model (and ``gains_path``), on ``case`` against ``plant``,
    in-process; judge it. A controller that raises mid-flight has lost the vehicle (``lost`` says what it
    raised)."""
    from flightctl.sim.flight import fly

    setup = _setup(gains_path)
    try:
        result = fly(controller, case.trajectory, setup=setup, profile=case.profile, plant_airframe=plant,
                     start_offset_m=case.start_offset_m, duration_s=case.duration_s)
    except Exception as exc:  # noqa: BLE001 - a controller failing at one plant is a result of the search
        return Judgement(math.nan, f"error: {type(exc).__name__}: {exc}"[:200], "error", math.nan, math.nan)
    return judge(result, case)


# -- the search -----------------------------------------------------------------------------------------

#: ``flight(controller, scenario, plant) -> Judgement``; it must be picklable for ``jobs`` > 1.
Flight = Callable[[str, FlightCase, Airframe], Judgement]


@dataclass(frozen=True)
class Evaluation:
    """One flight of the search: where in the box (``u``, None for the model itself), the plant's values of
    the box's fields in physical units, how it was found (``nominal``, ``sobol``, ``corner``, ``refine``), and its
    judgement."""

    u: tuple[float, ...] | None
    plant: dict
    stage: str
    judgement: Judgement


@dataclass
class WorstCase:
    """What the search found for one controller on one scenario."""

    controller: str
    scenario: str
    figure: str  # what the values are (RMSE, max error after 4 s)
    target_m: float | None
    nominal: Evaluation  # the plant equal to the model
    worst: Evaluation  # the largest objective found: a lost flight if any was
    worst_flown: Evaluation | None  # the largest figure among flights not lost
    flights: list[Evaluation]  # every flight over the box (the nominal one not included): the sample, then refinements
    mildest_lost: Evaluation | None = None  # the lost flight nearest the model's own point in the unit cube

    @property
    def lost(self) -> list[Evaluation]:
        """Every flight over the box in which the vehicle was lost, in the order of :attr:`flights`."""
        return [e for e in self.flights if e.judgement.lost is not None]

    @property
    def evaluations(self) -> int:
        return len(self.flights)

    @property
    def target_met_everywhere(self) -> bool | None:
        """Whether every flight met the scenario's target (None: it has none). The worst flight has the largest
        objective, so it decides, with the nominal one."""
        if self.target_m is None:
            return None
        return self.nominal.judgement.target_met is True and self.worst.judgement.target_met is True


def _wall(j: Judgement) -> float:
    return j.wall_s if math.isfinite(j.wall_s) else 0.0


def _power_of_two(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


def sobol_points(points: int, dimensions: int, seed: int) -> np.ndarray:
    """``points`` (a power of two) scrambled Sobol points of the unit cube, the same for a given seed."""
    from scipy.stats import qmc

    if not _power_of_two(points):
        raise ValueError(f"the Sobol sample needs a power of two points (got {points})")
    return qmc.Sobol(d=dimensions, scramble=True, rng=seed).random_base2(int(math.log2(points)))


def _point_job(args: tuple) -> tuple:
    key, flight, controller, case, model, box, u = args
    plant = model if u is None else plant_at(model, u, box)
    return key, flight(controller, case, plant), plant_values(plant, box)


def _refine_job(args: tuple) -> tuple:
    """Nelder-Mead inside the unit cube from ``x0``, on the negated objective: every flight it made."""
    from scipy.optimize import minimize

    key, flight, controller, case, model, box, x0, max_flights, step = args
    flown: list[tuple[tuple[float, ...], Judgement, dict]] = []

    def negated(u: np.ndarray) -> float:
        u = tuple(float(min(1.0, max(0.0, x))) for x in u)
        plant = plant_at(model, u, box)
        j = flight(controller, case, plant)
        flown.append((u, j, plant_values(plant, box)))
        return -j.objective_m

    x0 = np.asarray(x0, dtype=float)
    simplex = [x0]
    for i in range(len(x0)):  # a simplex of side `step` that stays inside the cube
        x = x0.copy()
        x[i] = x[i] + step if x[i] + step <= 1.0 else x[i] - step
        simplex.append(x)
    minimize(negated, x0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(x0),
             options={"maxfev": max_flights, "initial_simplex": np.array(simplex), "xatol": 1e-3, "fatol": 1e-4})
    return key, flown


def _run(fn: Callable, tasks: list, jobs: int, progress: bool, desc: str) -> list:
    """``fn`` over ``tasks``, in ``jobs`` processes (in this one for 1); results in completion order."""
    from tqdm import tqdm

    with tqdm(total=len(tasks), desc=desc, unit="job", disable=not progress, leave=True) as bar:
        if jobs <= 1:
            out = []
            for t in tasks:
                out.append(fn(t))
                bar.update()
            return out
        out = []
        with cf.ProcessPoolExecutor(max_workers=jobs) as pool:
            for future in cf.as_completed([pool.submit(fn, t) for t in tasks]):
                out.append(future.result())
                bar.update()
        return out


def search_box(
    controllers: Sequence[str],
    scenarios: Sequence[FlightCase],
    *,
    points: int = 64,
    refine: int = 3,
    refine_flights: int = 24,
    refine_step: float = 0.1,
    corners: bool = False,
    seed: int = 16,
    model: Airframe | None = None,
    flight: Flight | None = None,
    gains_path: str | None = None,
    box: Sequence[Dimension] = BOX,
    jobs: int | None = None,
    progress: bool = False,
) -> dict[tuple[str, str], WorstCase]:
    """The worst plant of the box for each controller on each scenario, found by search.

    Every pair flies the model's own plant (the nominal figure) and the same ``points`` scrambled Sobol points
    of the box (``seed`` fixed: the same plants for every controller and every run), and with ``corners`` the
    box's 2^d vertices as well: a flight's error grows with the mismatch, so its maximum over the box is often at a
    vertex (the heaviest plant with the weakest, slowest rotors on the constant-rate circle), which neither the
    sample nor a climb from an inner point reaches. Then, from each of the ``refine`` worst points whose flights
    were not lost, Nelder-Mead (``scipy.optimize.minimize``, bounded to
    the cube, first simplex of side ``refine_step``) climbs the objective for at most ``refine_flights`` flights;
    a lost flight counts :data:`LOST_PENALTY_M`, so the climb walks into a region where the vehicle is lost when
    there is one nearby. Lost points are not refined from: their objective is already the largest there is.

    ``flight`` flies one plant (default :func:`fly_case` with ``gains_path``); ``model`` is the airframe the
    box is built around (default: the one the controllers are built from). Flights run in ``jobs`` processes
    (default: the CPU count; 1 runs them in this process); the result does not depend on ``jobs``. Returns a
    :class:`WorstCase` per ``(controller, scenario name)``.
    """
    if flight is None:
        flight = functools.partial(fly_case, gains_path=gains_path)
    model = model if model is not None else default_model(gains_path)
    jobs = max(1, jobs or os.cpu_count() or 1)
    if refine < 0 or (refine > 0 and refine_flights < len(box) + 1):
        raise ValueError(f"refine must be >= 0 and refine_flights at least {len(box) + 1} (one simplex)")
    sample = [tuple(map(float, u)) for u in sobol_points(points, len(box), seed)]
    stages = ["sobol"] * len(sample)
    if corners:
        vertices = list(itertools.product((0.0, 1.0), repeat=len(box)))
        sample += vertices
        stages += ["corner"] * len(vertices)
    tasks = []
    for c in controllers:
        for s in scenarios:
            tasks.append(((c, s.name, -1), flight, c, s, model, box, None))
            tasks += [((c, s.name, i), flight, c, s, model, box, u) for i, u in enumerate(sample)]
    flown = {key: (j, values) for key, j, values in _run(_point_job, tasks, jobs, progress, "mismatch sample")}
    evals: dict[tuple[str, str], list[Evaluation]] = {}
    nominal: dict[tuple[str, str], Evaluation] = {}
    for c in controllers:
        for s in scenarios:
            j, values = flown[(c, s.name, -1)]
            nominal[(c, s.name)] = Evaluation(None, values, "nominal", j)
            evals[(c, s.name)] = [Evaluation(sample[i], flown[(c, s.name, i)][1], stages[i], flown[(c, s.name, i)][0])
                                  for i in range(len(sample))]
    refine_tasks, cost = [], {}
    for c in controllers:
        for s in scenarios:
            kept = [e for e in evals[(c, s.name)] if e.judgement.lost is None]
            kept.sort(key=lambda e: -e.judgement.objective_m)  # stable: ties keep the sample's order
            cost[(c, s.name)] = sum(_wall(e.judgement) for e in evals[(c, s.name)])
            for k, e in enumerate(kept[:refine]):
                refine_tasks.append(((c, s.name, k), flight, c, s, model, box, e.u, refine_flights, refine_step))
    # the costliest pairs' climbs first (by their sample's flight time), so that none is left to run alone at the end
    refine_tasks.sort(key=lambda t: -cost[t[0][:2]])
    refined = sorted(_run(_refine_job, refine_tasks, jobs, progress, "mismatch refine") if refine_tasks else [],
                     key=lambda kv: kv[0])
    for (c, name, _), flights in refined:
        evals[(c, name)] += [Evaluation(u, values, "refine", j) for u, j, values in flights]
    out = {}
    for c in controllers:
        for s in scenarios:
            all_e = evals[(c, s.name)]
            worst = max(all_e, key=lambda e: e.judgement.objective_m)  # the first of equals
            not_lost = [e for e in all_e if e.judgement.lost is None and math.isfinite(e.judgement.value_m)]
            lost = [e for e in all_e if e.judgement.lost is not None]
            home = np.asarray(unit_point(model, model, box))
            mildest = min(lost, key=lambda e: float(np.linalg.norm(np.asarray(e.u) - home))) if lost else None
            out[(c, s.name)] = WorstCase(
                c, s.name, figure_name(s), TARGETS_M.get(s.name), nominal[(c, s.name)], worst,
                max(not_lost, key=lambda e: e.judgement.value_m) if not_lost else None, all_e, mildest)
    return out


# -- beyond the box: the motor lag alone ----------------------------------------------------------------


@dataclass
class LagOnset:
    """Where a controller is lost as the plant's motors slow down, the model's left at its default."""

    controller: str
    scenario: str
    first_lost_s: float | None  # the smallest lag of the grid at which it was lost (None: never on the grid)
    onset_s: float | None  # the smallest lag found lost, refined by bisection below first_lost_s
    last_kept_s: float | None  # the largest lag below onset_s flown without losing it
    reason: str | None  # why it was lost at onset_s
    flights: list[tuple[float, Judgement]] = field(default_factory=list)  # (lag, judgement), in lag order


def _lag_job(args: tuple) -> tuple:
    key, flight, controller, case, model, lag = args
    return key, flight(controller, case, dataclasses.replace(model, motor_time_constant_s=lag))


def _bisect_job(args: tuple) -> tuple:
    """Bisect between a lag not lost (``low``) and a lost one (``high``) to ``tol_s``."""
    key, flight, controller, case, model, low, high, high_judgement, tol_s = args
    flown = []
    while high - low > tol_s:
        mid = 0.5 * (low + high)
        j = flight(controller, case, dataclasses.replace(model, motor_time_constant_s=mid))
        flown.append((mid, j))
        if j.lost is not None:
            high, high_judgement = mid, j
        else:
            low = mid
    return key, low, high, high_judgement, flown


def lag_onset(
    controllers: Sequence[str],
    scenarios: Sequence[FlightCase],
    *,
    lags_s: Iterable[float] = BEYOND_LAGS_S,
    tol_s: float = 0.002,
    model: Airframe | None = None,
    flight: Flight | None = None,
    gains_path: str | None = None,
    jobs: int | None = None,
    progress: bool = False,
) -> dict[tuple[str, str], LagOnset]:
    """The smallest plant motor lag at which each controller is lost on each scenario, the model's lag left at
    its default: every lag of ``lags_s`` (default 0.08-0.15 s, beyond the box), then a bisection to ``tol_s``
    between the first lost lag and the one below it (the model's own lag if the first of the grid is lost, so
    that a controller lost already inside the box gets its onset too). The bisection assumes that a slower motor
    never makes it easier, and says where it was lost, not that every slower motor loses it."""
    if flight is None:
        flight = functools.partial(fly_case, gains_path=gains_path)
    model = model if model is not None else default_model(gains_path)
    jobs = max(1, jobs or os.cpu_count() or 1)
    grid = sorted(float(x) for x in lags_s)
    tasks = [((c, s.name, i), flight, c, s, model, lag) for c in controllers for s in scenarios
             for i, lag in enumerate(grid)]
    flown = dict(_run(_lag_job, tasks, jobs, progress, "motor lag"))
    bisect_tasks, out = [], {}
    for c in controllers:
        for s in scenarios:
            flights = [(lag, flown[(c, s.name, i)]) for i, lag in enumerate(grid)]
            first = next((i for i, (_, j) in enumerate(flights) if j.lost is not None), None)
            out[(c, s.name)] = LagOnset(c, s.name, None if first is None else grid[first], None, None, None, flights)
            if first is not None:
                low = grid[first - 1] if first > 0 else model.motor_time_constant_s
                bisect_tasks.append(((c, s.name), flight, c, s, model, low, grid[first], flights[first][1], tol_s))
    bisect_tasks.sort(key=lambda t: -sum(_wall(j) for _, j in out[t[0]].flights))  # the costliest first
    for key, low, high, judgement, more in _run(_bisect_job, bisect_tasks, jobs, progress, "lag bisection"):
        onset = out[key]
        onset.onset_s, onset.last_kept_s, onset.reason = high, low, judgement.lost
        onset.flights = sorted(onset.flights + more, key=lambda f: f[0])
    return out


def jsonable(obj):
    """Dataclasses, tuples and non-finite floats as JSON has them (None for NaN and infinity)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


# -- tables ---------------------------------------------------------------------------------------------


def _mm(v: float | None) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v * 1000:.1f}"


def box_table(model: Airframe, box: Sequence[Dimension] = BOX) -> list[str]:
    """The box, one row per dimension (Markdown)."""
    lines = ["| dimension | airframe field | model | plant range | sampled |", "|---|---|---|---|---|"]
    for d in box:
        rng = f"×{d.low:g} to ×{d.high:g}" if d.relative else f"{d.low:g} to {d.high:g}"
        lines.append(f"| {d.label} | `{d.key}` | {getattr(model, d.key)} | {rng} | "
                     f"{'log-uniformly' if d.log else 'uniformly'} |")
    return lines


def worst_case_table(results: Mapping[tuple[str, str], WorstCase], controllers: Sequence[str], scenario: str,
                     model: Airframe, box: Sequence[Dimension] = BOX) -> list[str]:
    """One scenario's search (Markdown): per controller the nominal figure, the worst over the box (``lost`` if
    any flight was; its plant is then the lost one nearest the model) and where, the worst of the flights not
    lost and where, the lost count and the target."""
    header = ("controller", "nominal (mm)", "worst over the box (mm)", "at", "worst not lost (mm)", "at",
              "lost", "target met everywhere")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for c in controllers:
        r = results[(c, scenario)]
        nominal = _mm(r.nominal.judgement.value_m) + (f" (lost: {r.nominal.judgement.lost})"
                                                      if r.nominal.judgement.lost else "")
        where = r.mildest_lost if r.lost else r.worst
        worst = "lost" if r.lost else _mm(r.worst.judgement.value_m)
        flown = r.worst_flown
        met = r.target_met_everywhere
        target = "–" if met is None else f"{'yes' if met else 'no'} (≤ {r.target_m * 1000:g} mm)"
        lines.append("| " + " | ".join((
            f"`{c}`", nominal, worst, describe(where.plant, model, box),
            "–" if flown is None else _mm(flown.judgement.value_m),
            "–" if flown is None else describe(flown.plant, model, box),
            f"{len(r.lost)} of {r.evaluations}", target)) + " |")
    return lines


def lost_table(results: Mapping[tuple[str, str], WorstCase], controllers: Sequence[str],
               scenarios: Sequence[str], model: Airframe, box: Sequence[Dimension] = BOX) -> list[str]:
    """The lost flights (Markdown): per controller and scenario how many, why, and the mildest (the lost plant
    nearest the model's own point of the unit cube)."""
    lines = ["| controller | scenario | lost | why | nearest the model |", "|---|---|---|---|---|"]
    for c in controllers:
        for s in scenarios:
            r = results[(c, s)]
            if not r.lost:
                continue
            kinds: dict[str, int] = {}
            for e in r.lost:
                kinds[reason_kind(e.judgement.lost)] = kinds.get(reason_kind(e.judgement.lost), 0) + 1
            why = ", ".join(f"{k} {n}" for k, n in sorted(kinds.items(), key=lambda kv: -kv[1]))
            lines.append(f"| `{c}` | {s} | {len(r.lost)} of {r.evaluations} | {why} | "
                         f"{describe(r.mildest_lost.plant, model, box)} |")
    if len(lines) == 2:
        lines.append("| (none) | | | | |")
    return lines


def lag_table(onsets: Mapping[tuple[str, str], LagOnset], controllers: Sequence[str],
              scenarios: Sequence[str]) -> list[str]:
    """The motor-lag sweep (Markdown): per controller and scenario the smallest lag found lost."""
    lines = ["| controller | " + " | ".join(scenarios) + " |", "|" + "---|" * (len(scenarios) + 1)]
    for c in controllers:
        cells = []
        for s in scenarios:
            o = onsets[(c, s)]
            top = max(lag for lag, _ in o.flights) if o.flights else math.nan
            cells.append(f"not lost up to {top:g} s" if o.onset_s is None else
                         f"lost from {o.onset_s:.3f} s ({reason_kind(o.reason)}; kept at {o.last_kept_s:.3f} s)")
        lines.append(f"| `{c}` | " + " | ".join(cells) + " |")
    return lines
