"""Tests of ``flightctl fly`` in-process, through ``flightctl.cli.main`` (as a real process:
tests/integration/test_cli_process.py)."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest
import yaml

from flightctl.cli import main
from flightctl.params import DEFAULT_GAINS_PATH
from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH

from tests.helpers.cli import METRIC_KEYS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    """``main(argv)`` in-process; argparse errors (SystemExit) are turned into their exit code."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def last_json(out: str) -> dict:
    lines = [line for line in out.splitlines() if line.strip()]
    assert lines, "no output"
    obj = json.loads(lines[-1])
    assert isinstance(obj, dict)
    return obj


def fly_json(capsys, *argv: str) -> dict:
    code, out, err = run(capsys, "fly", *argv, "--json")
    assert code == 0, err
    return last_json(out)


# --------------------------------------------------------------------------- good runs


def test_fly_pd_hover_json(capsys):
    code, out, err = run(capsys, "fly", "--controller", "pd", "--trajectory", "hover", "--duration", "2", "--json")
    assert code == 0, err
    assert "Traceback" not in err
    lines = [line for line in out.splitlines() if line.strip()]
    metrics = json.loads(lines[-1])
    assert METRIC_KEYS <= set(metrics), set(metrics) ^ METRIC_KEYS
    assert set(metrics) - METRIC_KEYS <= {"exit_status"}
    assert metrics["controller"] == "pd"
    assert metrics["trajectory"] == "hover"
    assert metrics["rmse_m"] < 0.01
    assert abs(metrics["sim_s"] - 2.0) < 1e-9
    assert metrics["wall_s"] > 0.0
    assert metrics.get("exit_status", "complete") == "complete"
    # Human-readable summary before the JSON line.
    human = "\n".join(lines[:-1])
    assert len(lines) >= 2
    assert "pd" in lines[0]
    assert "RMSE" in human
    assert not human.lstrip().startswith("{")


def test_fly_json_line_is_strict_json(capsys):
    code, out, _ = run(capsys, "fly", "--controller", "pd", "--trajectory", "hover", "--duration", "2", "--json")
    assert code == 0

    def reject(token):
        raise ValueError(f"non-JSON constant {token}")

    json.loads(out.splitlines()[-1], parse_constant=reject)


def test_fly_without_json_prints_no_json(capsys):
    code, out, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5")
    assert code == 0, err
    assert "RMSE" in out
    assert not any(line.startswith("{") for line in out.splitlines())


def test_fly_lqr_circle_plots(capsys, tmp_path):
    out_dir = tmp_path / "figs"
    code, out, err = run(capsys, "fly", "--controller", "lqr", "--trajectory", "circle", "--duration", "3",
                         "--plot", str(out_dir), "--json")
    assert code == 0, err
    metrics = last_json(out)
    assert metrics["controller"] == "lqr"
    assert metrics["trajectory"].startswith("circle")
    assert abs(metrics["sim_s"] - 3.0) < 1e-9
    pngs = sorted(out_dir.glob("*.png"))
    for kind in ("path3d", "position", "velocity", "motors"):
        matches = [p for p in pngs if p.name.endswith(f"_{kind}.png")]
        assert len(matches) == 1, (kind, pngs)
        path = matches[0]
        assert path.stat().st_size > 1000
        with path.open("rb") as fh:
            assert fh.read(8) == PNG_SIGNATURE
        assert f"wrote {path}" in out


def test_set_motor_time_constant_changes_result(capsys):
    args = ("--controller", "pd", "--trajectory", "circle", "--duration", "1")
    base = fly_json(capsys, *args)  # the published 0.072 s motor
    fast = fly_json(capsys, *args, "--set", "motor_time_constant_s=0.005")
    assert math.isfinite(base["rmse_m"]) and math.isfinite(fast["rmse_m"])
    assert fast["rmse_m"] < base["rmse_m"]  # faster motors track better


def test_set_is_deterministic(capsys):
    args = ("--trajectory", "circle", "--duration", "1", "--set", "pd.attitude_kp=[400,400,100]")
    a, b = fly_json(capsys, *args), fly_json(capsys, *args)
    assert a["rmse_m"] == b["rmse_m"] and a["max_err_m"] == b["max_err_m"]


def test_start_offset_on_hover(capsys):
    metrics = fly_json(capsys, "--controller", "pd", "--trajectory", "hover", "--duration", "2",
                       "--start-offset", "0.5", "0", "0")
    assert metrics["max_err_m"] >= 0.49
    assert metrics["final_err_m"] < metrics["max_err_m"]  # it flies back towards the reference


def test_gains_file_option_is_used(capsys, tmp_path):
    data = yaml.safe_load(Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8"))
    data["pd"]["position_kp"] = [5.0, 5.0, 5.0]
    path = tmp_path / "soft_gains.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    args = ("--trajectory", "circle", "--duration", "1")
    assert fly_json(capsys, *args, "--gains", str(path))["rmse_m"] != fly_json(capsys, *args)["rmse_m"]


def test_an_overlay_gains_file_flies_as_the_whole_file_it_stands_for(capsys, tmp_path):
    """--gains takes an overlay (base: plus the keys it changes) as it takes a whole file."""
    data = yaml.safe_load(Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8"))
    data["pd"]["position_kp"] = [5.0, 5.0, 5.0]
    whole = tmp_path / "whole.yaml"
    whole.write_text(yaml.safe_dump(data), encoding="utf-8")
    overlay = tmp_path / "overlay.yaml"
    overlay.write_text(f"base: {DEFAULT_GAINS_PATH}\npd:\n  position_kp: [5.0, 5.0, 5.0]\n", encoding="utf-8")
    args = ("--trajectory", "circle", "--duration", "1")
    by_overlay = fly_json(capsys, *args, "--gains", str(overlay))["rmse_m"]
    assert by_overlay == fly_json(capsys, *args, "--gains", str(whole))["rmse_m"]
    code, _, err = run(capsys, "fly", *args, "--gains", str(tmp_path / "bad.yaml"))
    assert code == 2 and "cannot read file" in err
    (tmp_path / "bad.yaml").write_text("base: overlay.yaml\ntilt_max_deg: 85\n", encoding="utf-8")
    code, _, err = run(capsys, "fly", *args, "--gains", str(tmp_path / "bad.yaml"))
    assert_clean_failure(code, err, f"{tmp_path / 'bad.yaml'}: tilt_max_deg: must be <= 80 (got 85)")


# --------------------------------------------------------------------------- bad input: exit 2, clear message


def assert_clean_failure(code, err, *fragments):
    assert code == 2, err
    assert "Traceback" not in err
    assert err.strip(), "no message on stderr"
    for fragment in fragments:
        assert fragment in err, err


@pytest.mark.parametrize(
    "argv,fragments",
    [
        (["--controller", "bogus"], ["invalid choice", "bogus"]),
        (["--trajectory", "loop"], ["invalid choice", "loop"]),
        (["--duration", "-1"], ["--duration", "must be > 0"]),
        (["--duration", "0"], ["--duration", "must be > 0"]),
        (["--duration", "nan"], ["--duration", "must be finite"]),
        (["--duration", "inf"], ["--duration", "must be finite"]),
        (["--duration", "two"], ["--duration", "not a number"]),
        (["--start-offset", "1", "2"], ["--start-offset", "expected 3 arguments"]),
        (["--start-offset", "1", "2", "nan"], ["--start-offset", "must be finite"]),
    ],
    ids=["controller", "trajectory", "duration-negative", "duration-zero", "duration-nan", "duration-inf",
         "duration-word", "offset-two", "offset-nan"],
)
def test_bad_arguments_are_argparse_errors(capsys, argv, fragments):
    code, out, err = run(capsys, "fly", "--trajectory", "hover", *argv)
    assert_clean_failure(code, err, "usage:", "error:", *fragments)
    assert "RMSE" not in out  # nothing flew


@pytest.mark.parametrize(
    "override,fragments",
    [
        ("nonsense_key=1", ["parameter error", "nonsense_key", "no such parameter"]),
        ("mass_kg=-1", ["parameter error", str(DEFAULT_AIRFRAME_PATH), "mass_kg", "must be > 0"]),
        ("pd.attitude_kp=[1,2]", ["parameter error", str(DEFAULT_GAINS_PATH), "pd.attitude_kp",
                                  "must be a list of 3 numbers"]),
        ("pd.attitude_kpp=[1,2,3]", ["parameter error", "pd.attitude_kpp", "known here", "attitude_kp"]),
        ("pd.attitude_kp=[1,2", ["parameter error", "cannot parse override value"]),
        ("mass_kg", ["parameter error", "key=value"]),
        ("rates_hz.attitude=300", ["parameter error", "rates_hz.attitude", "must divide"]),
        ("max_rotor_speed_rad_s=10", ["parameter error", "cannot lift"]),
        ("layout=hexa", ["parameter error", "layout", "must be one of"]),
    ],
    ids=["unknown", "mass-negative", "kp-short", "unknown-nested", "unparseable", "no-equals", "rates",
         "cannot-lift", "layout"],
)
def test_bad_set_is_a_parameter_error(capsys, override, fragments):
    code, out, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5", "--set", override)
    assert_clean_failure(code, err, *fragments)
    assert err.startswith("flightctl: parameter error: ")
    assert "RMSE" not in out


def test_missing_gains_file(capsys):
    code, _, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5", "--gains", "/nonexistent.yaml")
    assert_clean_failure(code, err, "/nonexistent.yaml", "cannot read file")


def test_missing_airframe_file(capsys, tmp_path):
    path = tmp_path / "nope.yaml"
    code, _, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5", "--airframe", str(path))
    assert_clean_failure(code, err, str(path), "cannot read file")


def test_gains_file_with_bad_key(capsys, tmp_path):
    data = copy.deepcopy(yaml.safe_load(Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8")))
    data["pd"]["attitude_kpp"] = data["pd"].pop("attitude_kp")
    path = tmp_path / "gains_typo.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    code, _, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5", "--gains", str(path))
    # The missing attitude_kp is found first; either way file, key and rule are named.
    assert_clean_failure(code, err, str(path), "pd.attitude_kp")
    assert "missing" in err or "unknown key" in err


def test_gains_file_with_extra_key(capsys, tmp_path):
    data = yaml.safe_load(Path(DEFAULT_GAINS_PATH).read_text(encoding="utf-8"))
    data["pd"]["attitude_kpp"] = [1.0, 2.0, 3.0]
    path = tmp_path / "gains_extra.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    code, _, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5", "--gains", str(path))
    assert_clean_failure(code, err, str(path), "pd.attitude_kpp", "unknown key")


def test_gains_file_not_yaml(capsys, tmp_path):
    path = tmp_path / "gains_broken.yaml"
    path.write_text("rates_hz: {physics: 1000\n", encoding="utf-8")
    code, _, err = run(capsys, "fly", "--trajectory", "hover", "--duration", "0.5", "--gains", str(path))
    assert_clean_failure(code, err, str(path), "not valid YAML", "line")


def test_no_command_is_an_error(capsys):
    code, _, err = run(capsys)
    assert_clean_failure(code, err, "usage:")


@pytest.mark.parametrize(
    "argv,fragments",
    [
        (["--sim", "localhost:0"], ["--sim", "a remote port must be 1-65535"]),
        (["--gcs-remote", "127.0.0.1:70000"], ["--gcs-remote", "must be 0-65535"]),
        (["--api-remote", "14540"], ["--api-remote", "expected HOST:PORT"]),
        (["--api-port", "x"], ["--api-port", "not a port number"]),
    ],
    ids=["remote-port-zero", "port-too-big", "no-host", "port-word"],
)
def test_bad_serve_addresses_are_argparse_errors(capsys, argv, fragments):
    code, _out, err = run(capsys, "serve", *argv)
    assert_clean_failure(code, err, "usage:", "error:", *fragments)


def test_fly_no_preview_builds_the_controller_as_the_service_does(capsys):
    """--no-preview: the MPC is built without the trajectory, so it holds each reference
    instead of previewing the circle's velocity steps: measured 19.4 mm against 17.4 mm with
    the preview (default setup)."""
    results = {}
    for flag in ((), ("--no-preview",)):
        code, out, err = run(capsys, "fly", "--controller", "mpc", "--trajectory", "circle", "--json", *flag)
        assert code == 0, err
        results[flag] = json.loads(out.strip().splitlines()[-1])["rmse_m"]
    assert results[()] < 0.02 and results[("--no-preview",)] > 1.08 * results[()]


def test_demo_says_which_command_the_vehicle_refused_without_a_traceback(monkeypatch, capsys):
    """A refused command ends the demo (its processes already stopped) with status 1 and
    the reason on stderr; it was a RuntimeError traceback."""
    import flightctl.demo

    def refused(*args, **kwargs):
        raise RuntimeError("command 400 refused (MAV_RESULT 2): ['arming refused: not landed']")

    monkeypatch.setattr(flightctl.demo, "run_demo", refused)
    assert main(["demo"]) == 1
    err = capsys.readouterr().err
    assert "flightctl demo: command 400 refused" in err and "Traceback" not in err
