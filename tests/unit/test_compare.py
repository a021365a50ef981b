"""``flightctl compare``: the report's numbers are the flights' numbers, whatever the number of
worker processes; each robustness scenario really changes the flight; bad arguments are
refused with a message."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from flightctl.sim.compare import SCENARIOS, fly_scenario, run_compare

BY_NAME = {s.name: s for s in SCENARIOS}


@pytest.mark.integration
def test_report_numbers_are_deterministic_and_match_direct_flights(tmp_path):
    scenarios = [BY_NAME["hover-0.5m"], BY_NAME["circle-gust"]]
    parallel = run_compare(tmp_path / "a", ["pd", "lqr"], scenarios, jobs=2, figures=True, progress=False)
    serial = run_compare(tmp_path / "b", ["pd", "lqr"], scenarios, jobs=1, figures=False, progress=False)
    for key, outcome in parallel.items():
        other = serial[key]
        assert outcome.error is None and outcome.exit_status == "complete"
        for name in ("rmse_m", "max_err_m", "final_err_m", "settle_s", "effort_n", "saturated_fraction"):
            assert getattr(outcome, name) == getattr(other, name), (key, name)  # bit for bit
    direct, _ = fly_scenario("lqr", BY_NAME["circle-gust"])
    assert direct.rmse_m == parallel[("circle-gust", "lqr")].rmse_m
    data = json.loads((tmp_path / "a" / "report.json").read_text())
    assert [s["name"] for s in data["scenarios"]] == ["hover-0.5m", "circle-gust"]
    row = data["scenarios"][1]["results"][1]
    assert row["controller"] == "lqr" and row["rmse_m"] == direct.rmse_m
    md = (tmp_path / "a" / "report.md").read_text()
    assert f"| `lqr` | {direct.rmse_m * 1000:.1f} |" in md
    assert "## Hover, 0.5 m initial offset (seed 002)" in md
    figures = tmp_path / "a" / "figures"
    assert (figures / "circle-gust_compare_path3d.png").stat().st_size > 10_000
    assert "figures/hover-0.5m_compare_position_error.png" in md


def test_robustness_scenarios_change_the_flight():
    nominal, _ = fly_scenario("pd", BY_NAME["circle-constant"])
    for name in ("circle-gust", "circle-mass+20%", "circle-tau0.005"):
        perturbed, _ = fly_scenario("pd", BY_NAME[name])
        assert perturbed.error is None and perturbed.exit_status == "complete", name
        assert perturbed.rmse_m != nominal.rmse_m, name
    gust, _ = fly_scenario("pd", BY_NAME["circle-gust"])
    assert gust.rmse_m > nominal.rmse_m  # drag and the gust push the vehicle off the path
    heavy, _ = fly_scenario("pd", BY_NAME["circle-mass+20%"])
    # The thrust effectiveness measured in flight is the model's over the heavier plant's, and
    # with it the heavy vehicle tracks as the nominal one does (measured 18.4 against 18.6 mm;
    # 38 mm when the model's mass was trusted).
    assert heavy.diagnostics["thrust_effectiveness_est"] == pytest.approx(1.0 / 1.2, rel=0.01)
    assert heavy.rmse_m < 1.1 * nominal.rmse_m


def test_hover_offsets_settle_and_report_it():
    small, _ = fly_scenario("lqr", BY_NAME["hover-0.5m"])
    large, _ = fly_scenario("lqr", BY_NAME["hover-2m"])
    assert small.max_err_m == pytest.approx(0.5, abs=1e-6) and large.max_err_m == pytest.approx(2.0, abs=1e-6)
    # measured 1.9 s and 2.9 s (LQR, default gains): the larger offset settles later, both within the 5 s flown
    assert 0.5 < small.settle_s < large.settle_s < 4.0
    assert large.final_err_m < 0.02


def test_a_controller_error_is_a_row_not_a_crash(tmp_path):
    outcome, _ = fly_scenario("pd", BY_NAME["circle-constant"], gains_path=str(tmp_path / "missing.yaml"))
    assert outcome.error and "missing.yaml" in outcome.error
    assert math.isnan(outcome.rmse_m)


@pytest.mark.integration
def test_cli_refuses_unknown_scenarios_and_controllers(tmp_path):
    run = [sys.executable, "-m", "flightctl.cli", "compare", "--out", str(tmp_path)]
    res = subprocess.run(run + ["--scenarios", "moon-landing"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "unknown scenario 'moon-landing'" in res.stderr and "hover-2m" in res.stderr
    res = subprocess.run(run + ["--controllers", "pid"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "invalid choice: 'pid'" in res.stderr
    res = subprocess.run(run + ["--jobs", "0"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--jobs must be at least 1" in res.stderr
