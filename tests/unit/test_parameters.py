"""The MAVLink parameter protocol: the store's rules (pure), then the protocol over real UDP
sockets against the real daemon and plant in lockstep, then MAVProxy's ``param`` commands.
"""

from __future__ import annotations

import math
import os
import struct
import subprocess
import time

import pytest
from tests.helpers.mavproxy import MAVPROXY, start_mavproxy

from flightctl.client import param_name, param_value
from flightctl.params import load_setup
from flightctl.launch import Ports, start_processes, start_stack
from flightctl.service.commander import ServiceParams
from flightctl.service.parameters import (
    CONTROLLER_CHOICES,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    PARAMETERS,
    ParameterStore,
    decode_value,
    encode_value,
)

os.environ.setdefault("MAVLINK20", "1")

ARM, TAKEOFF_CMD, SET_MODE = 400, 22, 176
OFFBOARD = 6 << 16


@pytest.fixture(scope="module")
def setup():
    return load_setup()


@pytest.fixture()
def store(setup):
    return ParameterStore(setup, ServiceParams(), "pd")


# -- the store (pure) ---------------------------------------------------------------------------------


def test_names_are_short_unique_and_indices_stable():
    names = [s.name16 for s in PARAMETERS]
    assert len(set(names)) == len(names)
    assert all(len(n) <= 16 and n == n.upper() for n in names)
    assert ParameterStore.index_of("MIS_TAKEOFF_ALT") == 0  # position in the table
    for i, name in enumerate(names):
        assert ParameterStore.index_of(name) == i
    for required in ("MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_LAND_T", "COM_DISARM_LAND", "PD_POS_KP_X",
                     "PD_ATT_KD_Y", "LQR_Q_X", "LQR_R_T", "INT_KI_Z", "CTRL_SEL", "RATE_ATT_HZ", "RATE_POS_HZ",
                     "TILT_MAX_DEG", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"):
        assert required in names
    assert sum(n.startswith("LQR_Q_") for n in names) == 12 and sum(n.startswith("LQR_R_") for n in names) == 4


def test_initial_values_come_from_the_yaml_and_service_params(setup, store):
    p = setup.params
    assert store.get("PD_POS_KP_X") == p.pd_position.kp[0] == 17.0
    assert store.get("PD_POS_KD_Z") == p.pd_position.kd[2]
    assert store.get("LQR_Q_Z") == p.lqr.q_diag[2] and store.get("LQR_R_T") == p.lqr.r_diag[0]
    assert store.get("INT_KI_Z") == p.integral.ki[2]
    assert store.get("RATE_ATT_HZ") == 500 and store.get("RATE_POS_HZ") == 100
    assert store.get("TILT_MAX_DEG") == pytest.approx(35.0)
    assert store.get("MIS_TAKEOFF_ALT") == 1.0 and store.get("COM_OF_LOSS_T") == 1.0
    assert CONTROLLER_CHOICES[store.get("CTRL_SEL")] == "pd"
    for spec, value in zip(PARAMETERS, store.values):  # every default is inside its declared range
        assert spec.minimum <= value <= spec.maximum, spec.name16
    # the values round-trip to the same dataclasses
    assert store.flight_params() == p
    assert store.service_params() == ServiceParams()


def test_sets_are_checked_for_range_type_and_armed(store):
    assert store.set("PD_POS_KP_X", 4.0, armed=True) == (True, None)
    assert store.flight_params().pd_position.kp == (4.0, 17.0, 12.0)
    ok, why = store.set("PD_POS_KP_X", 1000.0, armed=False)
    assert not ok and "outside" in why and store.get("PD_POS_KP_X") == 4.0
    for bad in (math.nan, math.inf, "3", None, True):
        assert store.set("MIS_TAKEOFF_ALT", bad, armed=False)[0] is False
    assert store.set("MIS_TAKEOFF_ALT", 1.5, armed=False, param_type="INT32") == (
        False, "MIS_TAKEOFF_ALT: wrong type INT32, is REAL32")
    assert store.set("CTRL_SEL", 2.5, armed=False)[0] is False  # not an integer
    assert store.set("CTRL_SEL", 2, armed=False, param_type="REAL32")[0] is False
    ok, why = store.set("CTRL_SEL", 2, armed=True)
    assert not ok and "read-only while armed" in why
    assert store.set("CTRL_SEL", 2, armed=False, param_type="INT32") == (True, None)
    assert store.controller == "lqr"
    assert store.set("CTRL_SEL", len(CONTROLLER_CHOICES), armed=False)[0] is False
    assert store.set("LQR_R_T", 0.0, armed=False)[0] is False  # R stays positive definite
    assert store.set("MIS_TAKEOFF_ALT", 1.5, armed=True) == (True, None)
    assert store.service_params().takeoff_alt_m == 1.5


def test_a_real32_set_at_its_declared_bounds_is_accepted():
    from flightctl.service.parameters import check_value

    for name in ("LQR_R_T", "GF_MAX_HOR_DIST", "PD_POS_KP_X"):
        spec = ParameterStore.spec(name)
        for bound in (spec.minimum, spec.maximum):  # float32(1e-6) < 1e-6: once refused
            value, reason = check_value(spec, decode_value(MAV_PARAM_TYPE_REAL32, encode_value(spec, bound)))
            assert reason is None, reason
    assert check_value(ParameterStore.spec("LQR_R_T"), 0.9e-6)[1] is not None


def test_loop_rates_must_divide(store):
    assert store.set("RATE_ATT_HZ", 300, armed=False)[0] is False  # 1000 / 300 is not whole
    ok, why = store.set("RATE_ATT_HZ", 125, armed=False)  # divides 1000 but not a multiple of 100
    assert not ok and "RATE_POS_HZ" in why
    assert store.set("RATE_POS_HZ", 50, armed=False) == (True, None)
    assert store.set("RATE_ATT_HZ", 250, armed=False) == (True, None)
    assert store.set("RATE_POS_HZ", 300, armed=False)[0] is False
    rates = store.flight_params().rates
    assert (rates.attitude_hz, rates.position_hz, rates.physics_per_attitude) == (250.0, 50.0, 4)
    assert store.set("RATE_ATT_HZ", 500, armed=True)[0] is False


def test_int32_travels_bytewise():
    spec = PARAMETERS[ParameterStore.index_of("CTRL_SEL")]
    raw = encode_value(spec, 3)
    assert struct.pack("<f", raw) == struct.pack("<i", 3)
    assert decode_value(MAV_PARAM_TYPE_INT32, raw) == 3
    assert decode_value(MAV_PARAM_TYPE_REAL32, 1.5) == 1.5


# -- the protocol over real sockets --------------------------------------------------------------------


@pytest.fixture(scope="module")
def stack():
    # At most 2x real time: the step test's client lives on the wall clock and must keep
    # streaming setpoints within the 1 s (sim) offboard-loss timeout while it also sets
    # parameters, even on a loaded CI machine.
    s = start_stack(sim_args=("--max-speed", "2"))
    yield s
    s.stop()



@pytest.mark.integration
def test_list_returns_every_parameter_once(stack):
    gcs = stack.gcs
    gcs.send(gcs.mav.param_request_list_encode(1, 1))
    seen = {}
    first = gcs.wait("PARAM_VALUE", 5.0)
    seen[first.param_index] = first
    while len(seen) < first.param_count:
        msg = gcs.wait("PARAM_VALUE", 2.0)
        assert msg.param_index not in seen, f"{param_name(msg)} twice"
        seen[msg.param_index] = msg
    assert first.param_count == len(PARAMETERS)
    assert sorted(seen) == list(range(len(PARAMETERS)))
    for i, spec in enumerate(PARAMETERS):
        msg = seen[i]
        assert param_name(msg) == spec.name16 and msg.param_count == len(PARAMETERS)
        assert msg.param_type == (MAV_PARAM_TYPE_INT32 if spec.type == "INT32" else MAV_PARAM_TYPE_REAL32)
    assert param_value(seen[ParameterStore.index_of("RATE_ATT_HZ")]) == 500
    assert param_value(seen[ParameterStore.index_of("PD_POS_KP_X")]) == pytest.approx(17.0)


@pytest.mark.integration
def test_mavlink_ftp_is_refused_at_once_so_the_ground_station_falls_back(stack):
    gcs = stack.gcs
    path = b"@PARAM/param.pck?withdefaults=1"  # what MAVProxy asks for before PARAM_REQUEST_LIST
    payload = (struct.pack("<HBBBBBBI", 9, 0, 4, len(path), 0, 0, 0, 0) + path).ljust(251, b"\x00")
    gcs.send(gcs.mav.file_transfer_protocol_encode(0, 1, 1, payload))
    answer = gcs.wait("FILE_TRANSFER_PROTOCOL", 5.0)
    seq, _session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(answer.payload))
    assert (answer.target_system, answer.target_component) == (255, 230)  # back to the asker
    assert (seq, opcode, size, req_opcode, answer.payload[12]) == (10, 129, 1, 4, 10)  # NAK FileNotFound
    gcs.send(gcs.mav.file_transfer_protocol_encode(0, 7, 1, payload))  # for another system: ignored
    with pytest.raises(TimeoutError):
        gcs.wait("FILE_TRANSFER_PROTOCOL", 0.5)


@pytest.mark.integration
def test_read_by_name_and_index_and_refusals(stack):
    gcs = stack.gcs
    by_name = gcs.param_read("COM_OF_LOSS_T")
    assert by_name.param_index == ParameterStore.index_of("COM_OF_LOSS_T") and param_value(by_name) == pytest.approx(1.0)
    by_index = gcs.param_read(index=ParameterStore.index_of("RATE_POS_HZ"))
    assert param_name(by_index) == "RATE_POS_HZ" and param_value(by_index) == 100
    # unknown name: a STATUSTEXT, no PARAM_VALUE
    gcs.send(gcs.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    gcs.said("unknown parameter NO_SUCH_PARAM")
    # set round trip, then refusals that keep the value and say why
    echo = gcs.param_set("GF_MAX_HOR_DIST", 25.0)
    assert param_value(echo) == 25.0 and echo.param_index == ParameterStore.index_of("GF_MAX_HOR_DIST")
    assert param_value(gcs.param_read("GF_MAX_HOR_DIST")) == 25.0
    echo = gcs.param_set("GF_MAX_HOR_DIST", -5.0)
    assert param_value(echo) == 25.0
    gcs.said("outside")
    echo = gcs.param_set("GF_MAX_HOR_DIST", 30, MAV_PARAM_TYPE_INT32)  # wrong type
    assert param_value(echo) == 25.0 and echo.param_type == MAV_PARAM_TYPE_REAL32
    gcs.said("wrong type")
    echo = gcs.param_set("RATE_ATT_HZ", 300, MAV_PARAM_TYPE_INT32)
    assert param_value(echo) == 500
    gcs.said("divide")
    # a set for another system is ignored
    gcs.send(gcs.mav.param_set_encode(42, 1, b"GF_MAX_HOR_DIST", 99.0, MAV_PARAM_TYPE_REAL32))
    assert param_value(gcs.param_read("GF_MAX_HOR_DIST")) == 25.0


def _wait_armed(client, armed: bool):
    client.wait("HEARTBEAT", 10.0, lambda m: bool(m.base_mode & 128) == armed and m.get_srcSystem() == 1)


def _step_time(api, east_m: float, timeout_sim_s: float = 12.0) -> float:
    """Sim seconds for the vehicle to cover 90 % of an offboard step from its position to
    ``east_m`` (NED y, east: the controller's x axis)."""
    start_y = api.local_position().y
    target = start_y + 0.9 * (east_m - start_y)
    t0 = api.sim_ms
    end_ms = t0 + timeout_sim_s * 1000.0
    while api.sim_ms < end_ms:
        msgs = api.poll()
        if any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs):
            api.position_ned(0.0, east_m, -1.0)
            y = api.local_position().y
            if (y - target) * (east_m - start_y) >= 0.0:
                return (api.sim_ms - t0) / 1000.0
    return math.inf


@pytest.mark.integration
def test_an_attitude_rate_the_sensor_steps_cannot_carry_is_refused(stack):
    """Lockstep ticks on the simulator's sensor steps (500 Hz here): 1000 Hz divides the
    physics rate but would tick at 500 Hz with controllers timed for 1 kHz, so it is refused."""
    gcs = stack.gcs
    echo = gcs.param_set("RATE_ATT_HZ", 1000)
    assert param_value(echo) == 500
    gcs.said("attitude rate 1000 Hz does not divide the 500 Hz sensor rate")


@pytest.mark.integration
def test_softer_gain_gives_a_slower_step_and_takeoff_altitude_applies(stack):
    api, gcs = stack.api, stack.gcs
    assert param_value(gcs.param_set("MIS_TAKEOFF_ALT", 1.5)) == 1.5
    assert api.command(ARM, 1).result == 0
    _wait_armed(api, True)
    # CTRL_SEL is read-only while armed: refused, value kept, STATUSTEXT says why
    echo = gcs.param_set("CTRL_SEL", 2, MAV_PARAM_TYPE_INT32)
    assert param_value(echo) == 0
    gcs.said("read-only while armed")
    assert api.command(TAKEOFF_CMD).result == 0  # NaN altitude: MIS_TAKEOFF_ALT
    api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.5) < 0.02 and abs(m.vz) < 0.05)
    api.fly_for(1.0)
    assert api.local_position().z == pytest.approx(-1.5, abs=0.03)
    # offboard at 1 m, then a 1 m step east with the stock gain (PD_POS_KP_X = 17)
    api.position_ned(0.0, 0.0, -1.0)
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(3.0, lambda: api.position_ned(0.0, 0.0, -1.0))
    stiff = _step_time(api, 1.0)
    api.fly_for(2.0, lambda: api.position_ned(0.0, 1.0, -1.0))
    # softer gain, set in flight (swapped in between ticks): the step back is slower
    assert param_value(gcs.param_set("PD_POS_KP_X", 4.0)) == 4.0
    soft = _step_time(api, 0.0)
    assert math.isfinite(stiff) and stiff < 4.0
    assert soft >= 1.5 * stiff, (stiff, soft)
    pos = api.local_position()
    assert abs(pos.z + 1.0) < 0.05  # the swap did not upset the height hold


# -- MAVProxy --------------------------------------------------------------------------------------------



@pytest.mark.integration
@pytest.mark.skipif(not os.path.exists(MAVPROXY), reason="MAVProxy is not installed")
def test_mavproxy_param_show_and_set():
    ports = Ports.free()
    procs = start_processes(ports, lockstep=False, serve_args=("--no-lockstep",))
    console = start_mavproxy(ports.gcs_remote)
    proxy = console.proc
    try:
        console.wait_for("Mode LOITER")
        seen_vehicle = time.monotonic()
        console.wait_for(f"Received {len(PARAMETERS)} parameters", 30.0)
        # MAVProxy tries MAVLink FTP first; the daemon's NAK makes it fall back on its next 1 s
        # check (measured 1-2 s here), where an unanswered FTP attempt cost it about 11 s.
        assert time.monotonic() - seen_vehicle < 5.0
        console.send("param show MIS_TAKEOFF_ALT")
        console.wait_for("MIS_TAKEOFF_ALT  1.0")
        console.send("param show CTRL_SEL")
        console.wait_for(f"{'CTRL_SEL':<16} 0\n")  # INT32, decoded bytewise (autopilot PX4)
        console.send("param set MIS_TAKEOFF_ALT 1.2")
        deadline = time.monotonic() + 10.0
        while "MIS_TAKEOFF_ALT  1.2" not in console.text:  # the echo updates MAVProxy's copy
            assert time.monotonic() < deadline, console.text[-2000:]
            console.send("param show MIS_TAKEOFF_ALT")
            time.sleep(0.5)
        assert "Failed to set" not in console.text
    finally:
        try:
            console.send("exit")
        except (BrokenPipeError, OSError):
            pass
        try:
            proxy.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proxy.kill()
        procs.stop()


def test_lqr_weights_are_recomputed_off_the_tick_and_swapped_whole(setup):
    """In-process (no sockets): an LQR weight set answers at once with the echo, the Riccati
    solution is computed in the executor, and the finished pipeline replaces the old one
    whole; the old pipeline object is never modified."""
    import asyncio

    from pymavlink.dialects.v20 import common as mavlink

    from flightctl.service.daemon import Daemon, ServeOptions

    sent = []

    class FakeLink:
        mav = mavlink.MAVLink(None)

        def send(self, msg):
            sent.append(msg)

    async def run():
        d = Daemon(setup, ServeOptions(controller="lqr"))
        d.links.append(FakeLink())
        old = d.loop.pipeline
        old_k = old.controller.inner.gain_matrix.copy()
        msg = FakeLink.mav.param_set_encode(1, 1, b"LQR_Q_X", 8.0e-3, MAV_PARAM_TYPE_REAL32)
        d.dispatcher.on_message(d.links[0], msg)
        assert sent[-1].get_type() == "PARAM_VALUE" and sent[-1].param_value == pytest.approx(8.0e-3)
        assert d.loop.pipeline is old  # not yet: the design runs off the tick
        await d.parameters.pending
        await asyncio.sleep(0)  # the done-callback runs in the loop, between ticks
        assert d.loop.pipeline is not old
        assert (old.controller.inner.gain_matrix == old_k).all()
        new_k = d.loop.pipeline.controller.inner.gain_matrix
        assert abs(new_k[:, 0]).max() > 1.5 * abs(old_k[:, 0]).max()  # heavier x weight: stiffer x gain

    asyncio.run(run())


def _in_process_daemon(setup, controller: str):
    """A Daemon without sockets and a link that collects what it sends."""
    from pymavlink.dialects.v20 import common as mavlink

    from flightctl.service.daemon import Daemon, ServeOptions

    class FakeLink:
        mav = mavlink.MAVLink(None)
        sent: list = []

        def send(self, msg):
            self.sent.append(msg)

    d = Daemon(setup, ServeOptions(controller=controller))
    d.links.append(FakeLink())
    return d, d.links[0]


def _set(d, link, name: str, value) -> float | int:
    spec = ParameterStore.spec(name)
    param_type = MAV_PARAM_TYPE_INT32 if spec.type == "INT32" else MAV_PARAM_TYPE_REAL32
    d.dispatcher.on_message(link, link.mav.param_set_encode(1, 1, name.encode(), encode_value(spec, value), param_type))
    return param_value(link.sent[-1])


def test_a_failed_off_tick_design_leaves_rates_setup_and_other_sets_alone(setup, monkeypatch):
    """mpc at a 25 Hz position rate, then RATE_ATT_HZ 250 whose design fails in the executor
    (made to fail here: a rate the MPC's 50 Hz does not divide is now refused at once, by the
    rule the file loader runs too), so the set is refused. Nothing of it may have taken
    effect (the loop grid and setup were once switched before the build), and a service
    parameter set while the build ran stays in force and in the store."""
    import asyncio
    from dataclasses import replace

    from flightctl.controllers.registry import REGISTRY

    row = REGISTRY["mpc"]

    def failing_at_250(airframe, params, trajectory):
        if params.rates.attitude_hz == 250:
            raise ValueError("the design failed")
        return row.build(airframe, params, trajectory)

    async def run():
        d, link = _in_process_daemon(setup, "mpc")
        assert _set(d, link, "RATE_POS_HZ", 25) == 25
        await d.parameters.pending
        await asyncio.sleep(0)
        old_pipeline = d.loop.pipeline
        monkeypatch.setitem(REGISTRY, "mpc", replace(row, build=failing_at_250))
        assert _set(d, link, "RATE_ATT_HZ", 250) == 250  # echoed at once; the design runs off the tick
        assert _set(d, link, "COM_OF_LOSS_T", 2.5) == 2.5  # meanwhile
        await asyncio.wait([d.parameters.pending])
        await asyncio.sleep(0)
        assert param_value(link.sent[-1]) == 500 and param_name(link.sent[-1]) == "RATE_ATT_HZ"  # the refusal's echo
        assert d.loop.attitude_hz == 500 and d.parameters.setup.params.rates.attitude_hz == 500
        assert d.loop.attitude_stats.period_s == pytest.approx(0.002)
        assert d.loop.pipeline is old_pipeline
        assert d.parameters.store.values[ParameterStore.index_of("RATE_ATT_HZ")] == 500
        assert d.parameters.store.values[ParameterStore.index_of("COM_OF_LOSS_T")] == 2.5
        assert d.commander.params.offboard_loss_timeout_s == 2.5

    asyncio.run(run())


def test_lqr_weights_reach_the_mpc_fallback(setup):
    """The MPC hands a failed solve's tick to the hover LQR built from the lqr: weights, so an
    LQR_Q_* set under CTRL_SEL mpc must rebuild it (it used to be accepted and ignored)."""
    import asyncio

    async def run():
        d, link = _in_process_daemon(setup, "mpc")
        old_k = d.loop.pipeline.controller.fallback.gain_matrix.copy()
        assert _set(d, link, "LQR_Q_X", 8.0e-3) == pytest.approx(8.0e-3)
        await d.parameters.pending
        await asyncio.sleep(0)
        new_k = d.loop.pipeline.controller.fallback.gain_matrix
        assert abs(new_k[:, 0]).max() > 1.5 * abs(old_k[:, 0]).max()

    asyncio.run(run())


@pytest.mark.integration
def test_attitude_rate_change_retimes_the_lockstep_loop(tmp_path):
    """RATE_ATT_HZ set over MAVLink while disarmed: the loop ticks on the new grid (seen in
    the flight log: 2 ms between ticks before, 10 ms after; 100 Hz divides the simulator's
    500 Hz sensor steps)."""
    from flightctl.log.reader import read_log

    s = start_stack(serve_args=("--log-dir", str(tmp_path)))
    try:
        s.gcs.wait("HEARTBEAT", 10.0)
        s.api.fly_for(2.0)
        echo = s.gcs.param_set("RATE_ATT_HZ", 100, MAV_PARAM_TYPE_INT32)
        assert param_value(echo) == 100
        s.api.fly_for(1.0)
    finally:
        s.stop()
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path, topics=("/vehicle/state", "/mavlink"))
    # when the daemon took the set, on its own clock (the client's view of sim time lags it
    # on a loaded machine, since lockstep does not wait for the client)
    changed_ns = next(t for t, m in log.messages["/mavlink"]
                      if m["name"] == "PARAM_SET" and m["fields"]["param_id"] == "RATE_ATT_HZ")
    stamps = [t for t, _ in log.messages["/vehicle/state"]]
    before = {b - a for a, b in zip(stamps, stamps[1:]) if b <= changed_ns}
    after = {b - a for a, b in zip(stamps, stamps[1:]) if a > changed_ns + 10_000_000}
    assert {round(d / 1e6) for d in before} == {2} and {round(d / 1e6) for d in after} == {10}
