"""The model-mismatch search over the whole box (issue 16), and the motor lag beyond it.

Run: python benchmarks/bench_robustness.py [--controllers pd lqr ...] [--scenarios circle-constant ...]
     [--points N] [--refine K] [--refine-flights F] [--no-corners] [--jobs N] [--json FILE] [--no-lag-sweep]

Every controller is built from the default model and flown on plants anywhere in the box of
``flightctl/sim/robustness.py`` (motor time constant 0.005-0.08 s, mass ±20 %, inertia ±30 %, yaw torque per
thrust ×0.5-×6, thrust coefficient ±15 %, arm ±10 %), the model left at its defaults: ``--points`` scrambled
Sobol points of the box (the same plants for every controller) and its 64 vertices (``--no-corners`` leaves them
out: the worst plant is often a vertex, which neither the sample nor a climb reaches), then Nelder-Mead from the
``--refine`` worst flights not lost, up to ``--refine-flights`` flights each. Printed (Markdown): per scenario,
each controller's nominal figure, the worst over the box and where, the worst flight not lost and where, the lost
count and the issue's target; the lost flights; and the smallest plant motor lag at which each controller is lost, from a
sweep of 0.08-0.15 s (bisected down to the model's own lag where it is lost at 0.08 s already).

Every flight is a deterministic in-process simulation, so the tables are the same on any machine and for any
``--jobs``; only the wall times printed at the end are the machine's. With the defaults, all eight controllers
and the four scenarios make about 2600 flights over the box and 450 for the lag sweep; nmpc's take 5-25 s each
off the model and the others' a fraction of a second, so nmpc is nearly all of the time (docs/results.md says
how long a run took).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from flightctl.controllers.registry import controller_names  # noqa: E402
from flightctl.sim import robustness as rb  # noqa: E402
from flightctl.sim.compare import MISMATCH_SEED, SCENARIOS  # noqa: E402

BY_NAME = {s.name: s for s in SCENARIOS}


def _commit() -> str:
    try:
        root = Path(__file__).resolve().parents[1]
        out = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def _summary(results: dict, controllers: list[str], scenarios: list[str]) -> list[str]:
    """The headline: per controller and scenario, nominal and worst over the box (mm, or "lost")."""
    header = ["controller"] + [f"{s}: nominal / worst" for s in scenarios]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for c in controllers:
        cells = [f"`{c}`"]
        for s in scenarios:
            r = results[(c, s)]
            nominal = "lost" if r.nominal.judgement.lost else f"{r.nominal.judgement.value_m * 1000:.1f}"
            worst = f"lost ({len(r.lost)} of {r.evaluations})" if r.lost else f"{r.worst.judgement.value_m * 1000:.1f}"
            cells.append(f"{nominal} / {worst}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    names = list(controller_names())
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controllers", nargs="+", choices=names, default=names, metavar="NAME")
    parser.add_argument("--scenarios", nargs="+", choices=rb.BOX_SCENARIOS, default=list(rb.BOX_SCENARIOS),
                        metavar="NAME", help=f"default: {' '.join(rb.BOX_SCENARIOS)}")
    parser.add_argument("--points", type=int, default=32, metavar="N", help="Sobol points, a power of two (32)")
    parser.add_argument("--refine", type=int, default=2, metavar="K", help="refinements from the K worst (2)")
    parser.add_argument("--refine-flights", type=int, default=24, metavar="F", help="flights per refinement (24)")
    parser.add_argument("--no-corners", dest="corners", action="store_false",
                        help="leave out the box's 64 vertices (flown by default besides the Sobol points)")
    parser.add_argument("--jobs", type=int, default=None, metavar="N", help="processes (default: CPU count)")
    parser.add_argument("--json", default=None, metavar="FILE", help="write every flight's judgement here")
    parser.add_argument("--no-lag-sweep", dest="lag_sweep", action="store_false", help="the box search only")
    args = parser.parse_args()
    scenarios = [BY_NAME[s] for s in args.scenarios]
    model = rb.default_model()
    commit = _commit()  # now, before anything can change the tree under the run

    t0 = time.perf_counter()
    results = rb.search_box(args.controllers, scenarios, points=args.points, refine=args.refine,
                            refine_flights=args.refine_flights, corners=args.corners, seed=MISMATCH_SEED, model=model,
                            jobs=args.jobs,
                            progress=True)
    search_s = time.perf_counter() - t0
    onsets, sweep_s = {}, 0.0
    if args.lag_sweep:
        t1 = time.perf_counter()
        onsets = rb.lag_onset(args.controllers, scenarios, model=model, jobs=args.jobs, progress=True)
        sweep_s = time.perf_counter() - t1

    flights = sum(r.evaluations + 1 for r in results.values())
    print(f"# Model mismatch over the box ({commit}, {time.strftime('%Y-%m-%d')})\n")
    corners = f" and the box's {2 ** len(rb.BOX)} vertices" if args.corners else ""
    print(f"{args.points} Sobol points (seed {MISMATCH_SEED}){corners}, Nelder-Mead from the {args.refine} worst "
          f"flights not lost, up to {args.refine_flights} flights each. Lost: the plant stopped the flight, the "
          f"controller raised, or the vehicle got more than {rb.LOST_ERROR_M:g} m from its reference (beyond its start offset "
          "for a hover). Relative dimensions are factors of the model's value; a lost case's plant is the lost one "
          "nearest the model.\n")
    print("\n".join(rb.box_table(model)) + "\n")
    print("## Nominal and worst over the box (mm)\n")
    print("\n".join(_summary(results, args.controllers, args.scenarios)) + "\n")
    for s in scenarios:
        print(f"## {s.name}: {rb.figure_name(s)}\n")
        print("\n".join(rb.worst_case_table(results, args.controllers, s.name, model)) + "\n")
    print("## Lost\n")
    print("\n".join(rb.lost_table(results, args.controllers, args.scenarios, model)) + "\n")
    if args.lag_sweep:
        print(f"## Motor lag beyond the box ({rb.BEYOND_LAGS_S[0]:g}-{rb.BEYOND_LAGS_S[-1]:g} s, model "
              f"{model.motor_time_constant_s:g} s)\n")
        print("\n".join(rb.lag_table(onsets, args.controllers, args.scenarios)) + "\n")
    lag_flights = sum(len(o.flights) for o in onsets.values())
    print(f"{flights} flights over the box (the nominal ones included) in {search_s:.0f} s, {lag_flights} of the lag sweep in {sweep_s:.0f} s "
          f"({args.jobs or os.cpu_count()} processes, load average {os.getloadavg()[0]:.1f} at the end)")
    if args.json:
        data = {
            "commit": commit, "date": time.strftime("%Y-%m-%d"), "points": args.points, "corners": args.corners,
            "refine": args.refine,
            "refine_flights": args.refine_flights, "seed": MISMATCH_SEED, "box": rb.jsonable(list(rb.BOX)),
            "model": rb.jsonable(model), "search_s": search_s, "sweep_s": sweep_s,
            "results": [{**rb.jsonable(r), "where": rb.describe(r.worst.plant, model),
                         "lost": len(r.lost)} for r in results.values()],
            "lag_sweep": [rb.jsonable(o) for o in onsets.values()],
        }
        Path(args.json).write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
