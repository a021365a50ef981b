"""``flightctl compare``: every controller on every scenario, one report.

Scenarios (:data:`SCENARIOS`): hover from 0.5 m and 2 m initial offsets (seed 002's
perturbations, along the (1, -1, 1) diagonal), the circle helix with the constant-rate and
the quintic profile and the diamond helix (seed 001), the DDP obstacle course (seed 002),
and the robustness cases the seeds leave as future work, each on the constant-rate circle:
a plant 20 % heavier than the controllers' model, plant motors with a 0.005 s time constant
that the model does not know (it keeps the published 0.072 s), and a 1-cosine gust.

The model-mismatch section (issue 16): every controller, built from the default model, on
plants anywhere in the box of :mod:`flightctl.sim.robustness`, found by a search over the box
(:func:`~flightctl.sim.robustness.search_box`): per controller and scenario the worst figure and
where in the box it occurs, and the flights in which the vehicle was lost.

Each flight is an in-process lockstep simulation (:func:`flightctl.sim.flight.fly`), so the
tracking numbers are deterministic: the same on every run and machine, whatever the number
of parallel workers. Only the compute-time columns are measurements of the machine.

Outputs in ``--out``: ``report.md`` (a table per scenario), ``report.json`` (the same numbers
plus each controller's own diagnostics, e.g. the MPC's solve and fallback counts) and
figures: per scenario the 3-D paths of all controllers side by side and their position
errors against time (:func:`flightctl.figures.plot_comparison`), and seed 001's per-flight
figures (3-D path, position, velocity, motor commands) for PD and LQR on the circle and
the diamond, as seed 001 compares them.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from sim_bridge.plant import Wind
from flightctl.core.airframe import Airframe
from flightctl.core.rotation import Vec3
from flightctl.sim import robustness

_DIAGONAL = (1.0 / math.sqrt(3.0), -1.0 / math.sqrt(3.0), 1.0 / math.sqrt(3.0))


def _offset(distance_m: float) -> Vec3:
    return (distance_m * _DIAGONAL[0], distance_m * _DIAGONAL[1], distance_m * _DIAGONAL[2])


@dataclass(frozen=True)
class Scenario:
    """One flight condition: a trajectory and what differs from the nominal plant."""

    name: str
    title: str
    trajectory: str
    profile: str = "constant"
    duration_s: float | None = None
    start_offset_m: Vec3 = (0.0, 0.0, 0.0)
    plant_mass_scale: float = 1.0  # the plant's mass over the model's
    motor_time_constant_s: float | None = None  # set on the airframe (model and plant)
    wind: Wind | None = None
    plant_drag_n_s_m: float | None = None  # the plant's linear drag (the model has none)
    #: Airframe fields set on the plant only, by value (``{"motor_time_constant_s": 0.072}``): the model the
    #: controllers are built from keeps its own (:func:`flightctl.sim.robustness.plant_with`).
    plant_set: dict = field(default_factory=dict)

    def plant_airframe(self, model: Airframe) -> Airframe:
        """The plant this scenario flies, given the controllers' model (which it leaves unchanged)."""
        plant = robustness.plant_with(model, self.plant_set)
        if self.plant_mass_scale != 1.0:
            plant = replace(plant, mass_kg=plant.mass_kg * self.plant_mass_scale)
        if self.plant_drag_n_s_m is not None:
            plant = replace(plant, drag_coefficient_n_s_m=self.plant_drag_n_s_m)
        return plant


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("hover-0.5m", "Hover, 0.5 m initial offset (seed 002)", "hover", duration_s=5.0,
             start_offset_m=_offset(0.5)),
    Scenario("hover-2m", "Hover, 2 m initial offset (seed 002)", "hover", duration_s=5.0, start_offset_m=_offset(2.0)),
    Scenario("circle-constant", "Circle helix, constant rate (seed 001)", "circle"),
    Scenario("circle-quintic", "Circle helix, quintic profile (seed 001)", "circle", profile="quintic"),
    Scenario("diamond", "Diamond helix (seed 001)", "diamond"),
    Scenario("obstacles", "DDP obstacle course (seed 002)", "obstacles"),
    Scenario("circle-mass+20%", "Circle helix, plant 20 % heavier than the model", "circle", plant_mass_scale=1.2),
    # The motor lag the model does not know: the model has the published Crazyflie's 0.072 s, the plant the
    # 5 ms of a fast (Hummingbird-class) motor, the other end of the box. (Until issue 16 the scenario was
    # "circle-tau0.072", setting 0.072 s on the model and the plant alike while the default was 0.005 s.)
    Scenario("circle-tau0.005", "Circle helix, plant motor time constant 0.005 s, unknown to the model (0.072 s)",
             "circle", plant_set={"motor_time_constant_s": 0.005}),
    # The default plant has no drag (the seeds model none), so wind needs some: 0.005 N per m/s,
    # the drag-study value of params/crazyflie.yaml; a 3 m/s gust then pushes with 5 % of the weight.
    Scenario("circle-gust", "Circle helix, 3 m/s 1-cosine gust along x at t = 3 s for 1 s, plant drag 0.005 N s/m",
             "circle", wind=Wind(gust_peak_m_s=(3.0, 0.0, 0.0), gust_start_s=3.0, gust_duration_s=1.0),
             plant_drag_n_s_m=0.005),
)
SCENARIO_NAMES = tuple(s.name for s in SCENARIOS)
SETTLE_BAND_M = 0.02
#: The model-mismatch section's search: its Sobol seed (issue 16) and, by default, its size (see
#: ``flightctl compare --mismatch-points``; ``benchmarks/bench_robustness.py`` searches the box more thoroughly).
MISMATCH_SEED = 16
#: Measured (docs/results.md): 4 points of the four box scenarios for the eight controllers added about 3 minutes
#: on the 2-core machine, nearly all of it nmpc's flights (5-25 s each off the model); 8 points and one
#: refinement took 30.
DEFAULT_MISMATCH_POINTS = 4
DEFAULT_MISMATCH_REFINE = 0
#: Seed 001's figures are drawn for these controllers on these scenarios.
SEED001_FIGURES = (("pd", "lqr"), ("circle-constant", "diamond"))


@dataclass
class Outcome:
    """The measured numbers of one controller on one scenario."""

    controller: str
    scenario: str
    exit_status: str = "error"
    rmse_m: float = math.nan
    max_err_m: float = math.nan
    final_err_m: float = math.nan
    settle_s: float = math.nan  # last time the position error was above SETTLE_BAND_M (0 if never)
    effort_n: float = math.nan  # RMS over the flight of the rotor thrusts' deviation from hover
    saturated_fraction: float = math.nan
    tick_p50_us: float = math.nan
    tick_p99_us: float = math.nan
    solver_failures: int | None = None  # solves that failed or were late (controllers with a solver)
    min_clearance_m: float | None = None  # obstacle course: closest approach of the vehicle's sphere
    diagnostics: dict = field(default_factory=dict)
    error: str | None = None


def _effort_n(result, airframe) -> float:
    """RMS over time of the four rotor thrusts' deviation from the hover thrust (N)."""
    rotor_thrust = airframe.thrust_coefficient_n_s2 * np.asarray(result.rotor_speed_rad_s) ** 2
    if rotor_thrust.size == 0:
        return math.nan
    hover = airframe.weight_n / 4.0
    return float(np.sqrt(np.mean(np.sum((rotor_thrust - hover) ** 2, axis=1))))


def _solver_failures(diagnostics: dict) -> int | None:
    counts = [v for k, v in diagnostics.items() if k.endswith(("failures", "fallbacks")) and isinstance(v, (int, float))]
    return int(max(counts)) if counts else None


def fly_scenario(controller: str, scenario: Scenario, gains_path: str | None = None, keep_arrays: bool = False):
    """Fly ``controller`` on ``scenario``; return ``(Outcome, FlightResult or None)``."""
    from flightctl.sim.flight import fly
    from flightctl.params import load_setup

    outcome = Outcome(controller, scenario.name)
    try:
        overrides = []
        if scenario.motor_time_constant_s is not None:
            overrides.append(f"motor_time_constant_s={scenario.motor_time_constant_s}")
        setup = load_setup(gains_path=gains_path, overrides=overrides) if gains_path else load_setup(overrides=overrides)
        plant = scenario.plant_airframe(setup.airframe)
        result = fly(controller, scenario.trajectory, setup=setup, profile=scenario.profile,
                     duration_s=scenario.duration_s, start_offset_m=scenario.start_offset_m,
                     plant_airframe=plant, wind=scenario.wind, time_ticks=True)
    except Exception as exc:  # noqa: BLE001 - one controller failing a scenario is a result, not a crash
        outcome.error = f"{type(exc).__name__}: {exc}"
        return outcome, None
    m = result.metrics()
    ticks = np.asarray(result.tick_s) * 1e6
    outcome.exit_status = str(m["exit_status"])
    outcome.rmse_m, outcome.max_err_m, outcome.final_err_m = m["rmse_m"], m["max_err_m"], m["final_err_m"]
    outcome.saturated_fraction = m["saturated_fraction"]
    err = result.position_error_m
    above = np.nonzero(np.isfinite(err) & (err > SETTLE_BAND_M))[0]
    outcome.settle_s = float(result.t_s[above[-1]]) if above.size else 0.0
    if above.size and above[-1] == len(err) - 1:
        outcome.settle_s = math.inf  # never settled
    outcome.effort_n = _effort_n(result, plant)
    if ticks.size:
        outcome.tick_p50_us = float(np.percentile(ticks, 50))
        outcome.tick_p99_us = float(np.percentile(ticks, 99))
    diagnostics = getattr(result, "diagnostics", {})  # the controller's own report, if it keeps one
    outcome.diagnostics = {k: v for k, v in diagnostics.items() if isinstance(v, (int, float, str, bool))}
    outcome.solver_failures = _solver_failures(diagnostics)
    if scenario.trajectory == "obstacles":
        from flightctl.planning import default_plan
        from flightctl.planning.ddp import clearance_m

        gaps = clearance_m(default_plan().scenario, result.position_m)
        outcome.min_clearance_m = float(gaps.min()) if gaps.size else None
    return outcome, (result if keep_arrays else None)


def _job(args: tuple) -> tuple:
    controller, scenario, gains_path, keep = args
    outcome, result = fly_scenario(controller, scenario, gains_path, keep)
    if result is not None:
        result = _lean(result)
    return outcome, result


def _lean(result):
    """What the figures need, downsampled: results cross a process boundary."""
    from flightctl.figures import MAX_POINTS, FlightArrays

    n = len(result.t_s)
    idx = np.unique(np.linspace(0, n - 1, min(n, MAX_POINTS)).round().astype(int)) if n else np.arange(0)
    return FlightArrays(result.controller, result.trajectory, result.t_s[idx], result.position_m[idx],
                        result.velocity_m_s[idx], result.ref_position_m[idx], result.ref_velocity_m_s[idx],
                        result.rotor_speed_cmd_rad_s[idx])


def _figures_job(args: tuple) -> list[str]:
    kind, scenario_name, results, out_dir = args
    from flightctl.figures import plot_comparison, plot_flight

    if kind == "compare":
        return [str(p) for p in plot_comparison(results, out_dir, name=scenario_name)]
    written = []
    for r in results:
        written += [str(p) for p in plot_flight(r, out_dir, prefix=f"{scenario_name}_{r.controller}")]
    return written


# -- the report -----------------------------------------------------------------------------------------


def _mm(v: float | None) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v * 1000:.1f}"


def _num(v: float | None, fmt: str) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def scenario_table(outcomes: Sequence[Outcome]) -> list[str]:
    header = ("controller", "RMSE (mm)", "max error (mm)", "final error (mm)", "settled to 2 cm (s)", "effort (mN)",
              "saturated (%)",
              "tick p50 (µs)", "tick p99 (µs)", "solver failures", "outcome")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for o in outcomes:
        status = o.exit_status if o.error is None else f"error: {o.error[:80]}"
        if o.min_clearance_m is not None:
            status += f"; min clearance {o.min_clearance_m * 100:.1f} cm"
        lines.append("| " + " | ".join((
            f"`{o.controller}`", _mm(o.rmse_m), _mm(o.max_err_m), _mm(o.final_err_m),
            "never" if o.settle_s == math.inf else _num(o.settle_s, ".2f"), _mm(o.effort_n),
            _num(o.saturated_fraction * 100 if math.isfinite(o.saturated_fraction) else math.nan, ".1f"),
            _num(o.tick_p50_us, ".1f"), _num(o.tick_p99_us, ".1f"),
            "–" if o.solver_failures is None else str(o.solver_failures), status,
        )) + " |")
    return lines


def _off_the_reference(o: Outcome, s: Scenario) -> bool:
    """A complete flight that still lost the vehicle: further from the reference than issue 16 allows
    (:data:`flightctl.sim.robustness.LOST_ERROR_M` beyond the start offset)."""
    return o.max_err_m > robustness.LOST_ERROR_M + math.dist(s.start_offset_m, (0.0, 0.0, 0.0))


def summary_table(scenarios: Sequence[Scenario], controllers: Sequence[str], outcomes: dict) -> list[str]:
    """RMSE (mm) of every controller (rows) on every scenario (columns), best per column in bold; a flight
    that lost the vehicle is marked and never the best."""
    header = ["controller"] + [s.name for s in scenarios]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    best = {}
    for s in scenarios:
        values = [outcomes[(s.name, c)].rmse_m for c in controllers
                  if outcomes[(s.name, c)].error is None and outcomes[(s.name, c)].exit_status == "complete"
                  and not _off_the_reference(outcomes[(s.name, c)], s)]
        values = [v for v in values if math.isfinite(v)]
        best[s.name] = min(values) if values else None
    for c in controllers:
        cells = [f"`{c}`"]
        for s in scenarios:
            o = outcomes[(s.name, c)]
            if o.error is not None:
                cells.append("error")
                continue
            text = _mm(o.rmse_m)
            if o.exit_status != "complete":
                text += f" ({o.exit_status})"
            elif _off_the_reference(o, s):
                text += f" (lost: {o.max_err_m:.1f} m off)"
            elif best[s.name] is not None and o.rmse_m == best[s.name]:
                text = f"**{text}**"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def mismatch_section(mismatch: dict, controllers: Sequence[str], model: Airframe) -> list[str]:
    """The model-mismatch section of report.md, from :func:`flightctl.sim.robustness.search_box`'s result."""
    results, names = mismatch["results"], mismatch["scenarios"]
    points, refine, flights = mismatch["points"], mismatch["refine"], mismatch["refine_flights"]
    md = ["## Model mismatch", "",
          "Every controller built from the default model and flown on plants anywhere in the box below, the model "
          f"unchanged (issue 16). The worst case was searched for: {points} scrambled Sobol points of the box "
          f"(seed {mismatch['seed']}, the same plants for every controller)"
          + (f", then Nelder-Mead from the {refine} worst flights not lost, up to {flights} flights each"
             if refine else ", no refinement") + ". "
          f"Lost: the plant stopped the flight (fly-away, non-finite state, over-spin), the controller raised, or "
          f"the vehicle got more than {robustness.LOST_ERROR_M:g} m from its reference (for a hover, beyond its "
          "start offset). A lost flight's plant is shown as the lost one nearest the model. Relative dimensions "
          "are factors of the model's value.", ""]
    md += robustness.box_table(model)
    for name in names:
        some = results[(controllers[0], name)]
        md += ["", f"### {name}: {some.figure}", ""]
        md += robustness.worst_case_table(results, controllers, name, model)
    md += ["", "### Lost", ""]
    md += robustness.lost_table(results, controllers, names, model)
    md.append("")
    return md


def mismatch_json(mismatch: dict, model: Airframe) -> dict:
    """The model-mismatch section of report.json: the box, the search's settings, every result (each flight's
    plant in physical units, with its description as in report.md)."""
    def evaluation(e):
        return None if e is None else {**robustness.jsonable(e), "where": robustness.describe(e.plant, model)}

    rows = []
    for r in mismatch["results"].values():
        rows.append({"controller": r.controller, "scenario": r.scenario, "figure": r.figure, "target_m": r.target_m,
                     "target_met_everywhere": r.target_met_everywhere, "evaluations": r.evaluations,
                     "nominal": evaluation(r.nominal), "worst": evaluation(r.worst),
                     "worst_flown": evaluation(r.worst_flown), "mildest_lost": evaluation(r.mildest_lost),
                     "lost": len(r.lost), "flights": [evaluation(e) for e in r.flights]})
    return {"box": robustness.jsonable(list(robustness.BOX)), "model": robustness.jsonable(model),
            **{k: mismatch[k] for k in ("points", "refine", "refine_flights", "seed", "scenarios")},
            "lost_error_m": robustness.LOST_ERROR_M, "results": rows}


def write_report(out: Path, scenarios: Sequence[Scenario], controllers: Sequence[str], outcomes: dict,
                 figures: dict[str, list[str]], command: str, mismatch: dict | None = None,
                 model: Airframe | None = None) -> tuple[Path, Path]:
    md = ["# Controller comparison", "",
          f"Made by `{command}`. Every flight is a deterministic in-process lockstep simulation of the "
          "nonlinear plant (RK4 at 1 kHz, first-order motors); the tick-time columns are this machine's.", "",
          "Position RMSE (mm) over the whole flight, best per scenario in bold:", ""]
    md += summary_table(scenarios, controllers, outcomes)
    md += ["", "Effort: RMS over the flight of the four rotor thrusts' deviation from hover (mN). Saturated: "
           "share of ticks where the mixer clipped a rotor. Solver failures: solves that failed or ran late "
           "and fell back (controllers with an online solver).", ""]
    for s in scenarios:
        md += [f"## {s.title}", "", f"`{s.name}`: trajectory `{s.trajectory}`"
               + (f", profile `{s.profile}`" if s.trajectory == "circle" else "")
               + (f", start offset {math.dist(s.start_offset_m, (0, 0, 0)):.2f} m" if any(s.start_offset_m) else "")
               + ".", ""]
        md += scenario_table([outcomes[(s.name, c)] for c in controllers])
        for path in figures.get(s.name, []):
            rel = os.path.relpath(path, out)
            md += ["", f"![{Path(rel).stem}]({rel})"]
        md.append("")
    if mismatch is not None:
        md += mismatch_section(mismatch, controllers, model)
    md_path = out / "report.md"
    md_path.write_text("\n".join(md) + "\n")
    data = {
        "command": command,
        "controllers": list(controllers),
        "scenarios": [
            {**{k: v for k, v in asdict(s).items() if k != "wind"},
             "wind": None if s.wind is None else asdict(s.wind),
             "results": [_jsonable(asdict(outcomes[(s.name, c)])) for c in controllers]}
            for s in scenarios
        ],
    }
    if mismatch is not None:
        data["mismatch"] = mismatch_json(mismatch, model)
    json_path = out / "report.json"
    json_path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    return md_path, json_path


def _jsonable(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def run_compare(
    out_dir: str | Path,
    controllers: Sequence[str],
    scenarios: Sequence[Scenario] = SCENARIOS,
    *,
    jobs: int | None = None,
    gains_path: str | None = None,
    figures: bool = True,
    progress: bool = True,
    command: str = "flightctl compare",
    on_done: Callable[[Outcome], None] | None = None,
    mismatch_points: int = 0,
    mismatch_refine: int = 0,
    mismatch_refine_flights: int = 24,
) -> dict:
    """Fly every pair in parallel processes, draw the figures, write the report. Returns the
    outcomes keyed by ``(scenario, controller)``.

    ``mismatch_points`` > 0 (a power of two) adds the model-mismatch section: the search over the box
    (:func:`flightctl.sim.robustness.search_box`, ``mismatch_points`` Sobol points, Nelder-Mead from the
    ``mismatch_refine`` worst, up to ``mismatch_refine_flights`` flights each) on those of ``scenarios`` in
    :data:`~flightctl.sim.robustness.BOX_SCENARIOS`."""
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = max(1, jobs or os.cpu_count() or 1)
    seed_controllers, seed_scenarios = SEED001_FIGURES
    tasks = [(c, s, gains_path, figures) for s in scenarios for c in controllers]
    outcomes: dict[tuple[str, str], Outcome] = {}
    arrays: dict[tuple[str, str], object] = {}
    figure_paths: dict[str, list[str]] = {}
    with cf.ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(_job, t): t for t in tasks}
        with tqdm(total=len(tasks), desc="flights", unit="flight", disable=not progress, leave=True) as bar:
            for future in cf.as_completed(futures):
                outcome, lean = future.result()
                outcomes[(outcome.scenario, outcome.controller)] = outcome
                if lean is not None:
                    arrays[(outcome.scenario, outcome.controller)] = lean
                bar.set_postfix_str(f"{outcome.controller} on {outcome.scenario}")
                bar.update()
                if on_done is not None:
                    on_done(outcome)
        if figures:
            fig_dir = out / "figures"
            plot_tasks = []
            for s in scenarios:
                flown = [arrays[(s.name, c)] for c in controllers if (s.name, c) in arrays]
                if flown:
                    plot_tasks.append((s.name, ("compare", s.name, flown, fig_dir)))
                seed = [arrays[(s.name, c)] for c in seed_controllers if (s.name, c) in arrays and c in controllers]
                if s.name in seed_scenarios and seed:
                    plot_tasks.append((s.name, ("seed001", s.name, seed, fig_dir)))
            futures = {pool.submit(_figures_job, args): name for name, args in plot_tasks}
            with tqdm(total=len(futures), desc="figures", unit="set", disable=not progress, leave=True) as bar:
                for future in cf.as_completed(futures):
                    figure_paths.setdefault(futures[future], []).extend(future.result())
                    bar.update()
            for name in figure_paths:
                figure_paths[name].sort(key=lambda p: ("compare" not in p, p))
    mismatch, model = None, None
    boxed = [s for s in scenarios if s.name in robustness.BOX_SCENARIOS]
    if mismatch_points > 0 and boxed:
        model = robustness.default_model(gains_path)
        results = robustness.search_box(controllers, boxed, points=mismatch_points, refine=mismatch_refine,
                                        refine_flights=mismatch_refine_flights, seed=MISMATCH_SEED, model=model,
                                        gains_path=gains_path, jobs=jobs, progress=progress)
        mismatch = {"results": results, "scenarios": [s.name for s in boxed], "points": mismatch_points,
                    "refine": mismatch_refine, "refine_flights": mismatch_refine_flights, "seed": MISMATCH_SEED}
    write_report(out, scenarios, controllers, outcomes, figure_paths, command, mismatch, model)
    return outcomes
