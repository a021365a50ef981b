"""``flightctl params save``: the parameter set read over MAVLink from a running daemon and
written as a gains YAML that the daemon loads again. First the file format (pure), then the
command against the real daemon and plant, and a second daemon started on the saved file.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from flightctl.client import param_name, param_value
from flightctl.params import load_setup
from flightctl.launch import start_stack
from flightctl.params import DEFAULT_GAINS_PATH, load_flight_params
from flightctl.service.commander import ServiceParams
from flightctl.service.param_yaml import daemon_settings, daemon_settings_from_file, float32_decimal, saved_text
from flightctl.service.parameters import (
    PARAMETERS,
    ParameterStore,
    decode_value,
)
from flightctl.core.paramfile import ParamError

os.environ.setdefault("MAVLINK20", "1")


def wire_values(store: ParameterStore) -> dict[str, float | int]:
    """What PARAM_VALUE carries for each parameter: REAL32 rounded to float32."""
    out = {}
    for spec, value in zip(PARAMETERS, store.values):
        out[spec.name16] = value if spec.type == "INT32" else struct.unpack("<f", struct.pack("<f", value))[0]
    return out


# -- the file (pure) -------------------------------------------------------------------------------------


def test_float32_values_go_back_as_they_were_written():
    for written in (8.0e-4, 1.6e-5, 0.013, 16.4, 35.0, 3.0e-7, 0.1):
        assert float32_decimal(float(np.float32(written))) == written


def test_a_saved_set_reloads_to_the_same_params(tmp_path):
    setup = load_setup()
    store = ParameterStore(setup, ServiceParams(), "pd")
    store.set("PD_POS_KP_X", 4.0, armed=False)
    store.set("GF_ACTION", 5, armed=False)
    store.set("CTRL_SEL", 3, armed=False)
    text = saved_text(wire_values(store), DEFAULT_GAINS_PATH, ["a header line"])
    assert text.startswith("# a header line\n")
    assert "position_kp: [4.0, 17.0, 12.0]  # PD_POS_KP_X PD_POS_KP_Y PD_POS_KP_Z\n" in text
    assert "  physics: 1000  # not a parameter: from the base file\n" in text
    path = tmp_path / "saved.yaml"
    path.write_text(text)
    params = load_flight_params(path)
    assert params == replace(setup.params, pd_position=replace(setup.params.pd_position, kp=(4.0, 17.0, 12.0)),
                             source=str(path))
    controller, service = daemon_settings_from_file(path)
    assert controller == "se3"
    assert ServiceParams(**service) == replace(ServiceParams(), geofence_action=5)


def test_the_daemon_sections_are_validated_by_the_parameter_table():
    with pytest.raises(ParamError, match=r"f\.yaml: service\.geofence_action: GF_ACTION 4 \(terminate\)"):
        daemon_settings({"service": {"geofence_action": 4}}, "f.yaml")
    with pytest.raises(ParamError, match=r"service\.takeoff_alt_m: MIS_TAKEOFF_ALT 50 outside 0\.2\.\.10"):
        daemon_settings({"service": {"takeoff_alt_m": 50}}, "f.yaml")
    with pytest.raises(ParamError, match=r"service\.takeof_alt_m: unknown key"):
        daemon_settings({"service": {"takeof_alt_m": 1.0}}, "f.yaml")
    with pytest.raises(ParamError, match=r"service\.datalink_loss_action: NAV_DLL_ACT: must be an integer"):
        daemon_settings({"service": {"datalink_loss_action": 1.5}}, "f.yaml")
    with pytest.raises(ParamError, match=r"controller: must be one of"):
        daemon_settings({"controller": "pid"}, "f.yaml")
    assert daemon_settings({}, "f.yaml") == (None, {})  # both sections are optional


def test_a_set_missing_a_parameter_is_refused():
    values = wire_values(ParameterStore(load_setup(), ServiceParams(), "pd"))
    del values["GF_LAND_T"]
    with pytest.raises(ParamError, match="did not send GF_LAND_T"):
        saved_text(values, DEFAULT_GAINS_PATH, [])


# -- the command against the real daemon ------------------------------------------------------------------


def param_list(client) -> dict[str, float | int]:
    """The whole list as the vehicle sends it (values as on the wire)."""
    for _ in range(3):
        client.send(client.mav.param_request_list_encode(1, 1))
        seen: dict[int, tuple[str, float | int]] = {}
        try:
            while True:
                msg = client.wait("PARAM_VALUE", 2.0)
                seen[msg.param_index] = (param_name(msg), decode_value(msg.param_type, msg.param_value))
                if len(seen) == msg.param_count:
                    return dict(seen.values())
        except TimeoutError:
            continue
    raise TimeoutError("no full parameter list")


def run_cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightctl.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s)


@pytest.mark.integration
def test_save_over_mavlink_then_a_daemon_on_the_file_has_the_same_parameters(tmp_path):
    path = tmp_path / "tuned.yaml"
    s = start_stack()
    try:
        assert param_value(s.api.param_set("PD_POS_KP_X", 4.0)) == 4.0  # a softer gain, set over MAVLink
        assert param_value(s.api.param_set("MIS_TAKEOFF_ALT", 1.5)) == 1.5
        assert param_value(s.api.param_set("GF_MAX_HOR_DIST", 3.0)) == 3.0
        assert param_value(s.api.param_set("NAV_DLL_ACT", 1)) == 1
        before = param_list(s.api)
        s.gcs.close()  # the saver listens on the ground-station port, as MAVProxy would
        url = f"udpin:127.0.0.1:{s.processes.ports.gcs_remote}"
        done = run_cli("params", "save", str(path), "--connect", url)
    finally:
        s.stop()
    assert done.returncode == 0, done.stderr
    assert f"saved {len(PARAMETERS)} parameters" in done.stdout
    text = path.read_text()
    assert text.startswith("# flightctl parameters, saved 20") and f"from {url}" in text.splitlines()[0]
    params = load_flight_params(path)
    assert params.pd_position.kp == (4.0, 17.0, 12.0)  # the gain is there
    defaults = load_setup().params
    assert replace(params, pd_position=defaults.pd_position, source=defaults.source) == defaults  # the rest equal
    _, service = daemon_settings_from_file(path)
    assert ServiceParams(**service) == replace(ServiceParams(), takeoff_alt_m=1.5, geofence_max_hor_dist_m=3.0,
                                               datalink_loss_action=1)
    # A daemon started on the saved file serves exactly the list the first one had.
    s = start_stack(serve_args=("--gains", str(path)))
    try:
        after = param_list(s.api)
    finally:
        s.stop()
    assert after == before


@pytest.mark.integration
def test_save_says_what_went_wrong_without_a_traceback(tmp_path):
    import socket

    from flightctl.client import free_port

    nobody = run_cli("params", "save", str(tmp_path / "x.yaml"), "--connect",
                     f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}", "--timeout", "1")
    assert nobody.returncode == 2 and "no parameters from system 1" in nobody.stderr
    assert "Traceback" not in nobody.stderr and not (tmp_path / "x.yaml").exists()
    bad = run_cli("params", "save", str(tmp_path / "x.yaml"), "--connect", "nonsense:1:2:3", "--timeout", "1")
    assert bad.returncode == 2 and "cannot open nonsense:1:2:3" in bad.stderr and "Traceback" not in bad.stderr
    broken = tmp_path / "broken.yaml"
    broken.write_text(DEFAULT_GAINS_PATH.read_text() + "service:\n  geofence_action: 4\n")
    served = run_cli("serve", "--gains", str(broken), "--sim", "127.0.0.1:1")
    assert served.returncode == 2
    assert f"{broken}: service.geofence_action: GF_ACTION 4 (terminate) is not supported" in served.stderr
