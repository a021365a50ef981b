"""``flightctl compare``'s model-mismatch section (issue 16) and the plant-only overrides of its scenarios:
a tiny search (one controller, four points, no refinement) lands in report.md and report.json, and its
nominal flight is compare's own flight of the scenario; a flight that lost the vehicle is never a best."""

from __future__ import annotations

import json

import pytest

from flightctl.cli import build_parser
from flightctl.sim import robustness
from flightctl.sim.compare import (DEFAULT_MISMATCH_POINTS, DEFAULT_MISMATCH_REFINE, SCENARIOS, Outcome, run_compare,
                                   summary_table)

BY_NAME = {s.name: s for s in SCENARIOS}


def test_the_report_has_the_mismatch_section(tmp_path):
    outcomes = run_compare(tmp_path, ["pd"], [BY_NAME["circle-quintic"], BY_NAME["circle-gust"]], jobs=1,
                           figures=False, progress=False, mismatch_points=4, mismatch_refine=0)
    md = (tmp_path / "report.md").read_text()
    assert "## Model mismatch" in md and "4 scrambled Sobol points" in md and "no refinement" in md
    assert "### circle-quintic: RMSE" in md and "circle-gust:" not in md  # only the box's scenarios are searched
    assert "| τ | `motor_time_constant_s` | 0.072 | 0.005 to 0.08 | log-uniformly |" in md
    assert "### Lost" in md
    data = json.loads((tmp_path / "report.json").read_text())["mismatch"]
    assert data["points"] == 4 and data["refine"] == 0 and data["scenarios"] == ["circle-quintic"]
    assert [d["key"] for d in data["box"]] == [d.key for d in robustness.BOX]
    (row,) = data["results"]
    assert row["controller"] == "pd" and row["evaluations"] == 4 and len(row["flights"]) == 4
    assert row["nominal"]["judgement"]["rmse_m"] == outcomes[("circle-quintic", "pd")].rmse_m  # the same flight
    assert row["worst"]["where"].startswith("τ ") and set(row["worst"]["plant"]) == {d.key for d in robustness.BOX}
    nominal_mm = f"{row['nominal']['judgement']['value_m'] * 1000:.1f}"
    assert f"| `pd` | {nominal_mm} |" in md.split("## Model mismatch")[1]


def test_without_mismatch_points_there_is_no_section(tmp_path):
    run_compare(tmp_path, ["pd"], [BY_NAME["circle-quintic"]], jobs=1, figures=False, progress=False)
    assert "Model mismatch" not in (tmp_path / "report.md").read_text()
    assert "mismatch" not in json.loads((tmp_path / "report.json").read_text())


def test_the_fast_motor_scenario_speeds_up_the_plant_only():
    model = robustness.default_model()
    tau = BY_NAME["circle-tau0.005"]
    assert tau.motor_time_constant_s is None and tau.plant_set == {"motor_time_constant_s": 0.005}
    assert tau.plant_airframe(model).motor_time_constant_s == 0.005 and model.motor_time_constant_s == 0.072
    heavy = BY_NAME["circle-mass+20%"].plant_airframe(model)
    assert heavy.mass_kg == model.mass_kg * 1.2 and heavy.motor_time_constant_s == model.motor_time_constant_s


def test_the_command_line_defaults_are_compare_s(capsys):
    args = build_parser().parse_args(["compare"])
    assert args.mismatch_points is None and args.mismatch_refine is None  # filled in from compare's defaults
    with pytest.raises(SystemExit):
        build_parser().parse_args(["compare", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert f"(default {DEFAULT_MISMATCH_POINTS})" in help_text and f"(default {DEFAULT_MISMATCH_REFINE})" in help_text


def test_a_flight_that_lost_the_vehicle_is_marked_and_never_the_best():
    circle = BY_NAME["circle-tau0.005"]
    outcomes = {(circle.name, "a"): Outcome("a", circle.name, "complete", rmse_m=20.2, max_err_m=69.8),
                (circle.name, "b"): Outcome("b", circle.name, "complete", rmse_m=0.030, max_err_m=0.10),
                (circle.name, "c"): Outcome("c", circle.name, "fly-away", rmse_m=45.0, max_err_m=100.0)}
    rows = summary_table([circle], ["a", "b", "c"], outcomes)[2:]
    assert rows == ["| `a` | 20200.0 (lost: 69.8 m off) |", "| `b` | **30.0** |", "| `c` | 45000.0 (fly-away) |"]
