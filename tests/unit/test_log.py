"""The MCAP flight log: records, writer and reader in-process; then the real daemon and plant
(lockstep, and real time for the slow-disk case) writing it, killed with -9, and read back
by ``flightctl log info`` / ``flightctl log plot``."""

from __future__ import annotations

import json
import math
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightctl.log import records
from flightctl.log.reader import LogError, flight_arrays, read_log, summarize
from flightctl.log.records import FrameSplitter, Tick, TimingWindow
from flightctl.log.schemas import CHANNELS, SCHEMAS
from flightctl.log.writer import LogWriter
from flightctl.core.types import AttitudeTarget, Reference, VehicleState, Wrench

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

STATE = VehicleState((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.9238795, 0.0, 0.0, 0.3826834), (0.0, 0.0, 0.5))
MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def tick(t_ns: int, target=Reference((1.0, 2.0, 3.5), (0.0, 0.0, 0.0), yaw_rad=0.5), armed=True, mode="OFFBOARD",
         compute_s=50e-6, lateness_s=0.0, misses=0) -> Tick:
    return Tick(t_ns, STATE, target, Wrench(0.3, (1e-4, 0.0, 0.0)), (2000.0, 2001.0, 2002.0, 2003.0),
                (0.5, 0.5, 0.5, 0.5), False, armed, mode, 6 << 16, False, compute_s, lateness_s, misses)


# -- records -------------------------------------------------------------------------------------------


def test_tick_messages_use_foxglove_layouts_in_enu_and_xyzw_order():
    msgs = dict(records.tick_messages(tick(1_500_000_000), with_pose=True))
    pose = msgs["/vehicle/pose"]
    assert pose["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    assert pose["frame_id"] == "world"
    assert pose["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 3.0}
    # ours is (w, x, y, z); Foxglove's quaternion is x, y, z, w
    assert pose["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.3826834, "w": 0.9238795}
    tf = msgs["/tf"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
    assert tf["rotation"] == pose["pose"]["orientation"]
    sp = msgs["/setpoint/pose"]["pose"]
    assert sp["position"] == {"x": 1.0, "y": 2.0, "z": 3.5}
    assert sp["orientation"]["z"] == pytest.approx(math.sin(0.25)) and sp["orientation"]["w"] == pytest.approx(math.cos(0.25))
    assert msgs["/control"]["thrust_n"] == 0.3
    assert msgs["/motors"]["rotor_speed_rad_s"] == [2000.0, 2001.0, 2002.0, 2003.0]
    assert set(msgs) <= set(CHANNELS)
    assert all(CHANNELS[t] in SCHEMAS for t in CHANNELS)


def test_setpoint_kinds_and_decimated_pose():
    off = dict(records.tick_messages(tick(0, target=None, armed=False), with_pose=False))
    assert off["/setpoint"]["kind"] == "off" and off["/setpoint"]["position_m"] is None
    assert "/vehicle/pose" not in off and "/tf" not in off
    att = dict(records.tick_messages(tick(0, target=AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.25)), with_pose=True))
    assert att["/setpoint"]["kind"] == "attitude" and att["/setpoint"]["thrust_n"] == 0.25
    vel = dict(records.tick_messages(tick(0, target=Reference(None, (0.5, 0.0, 0.0))), with_pose=True))
    assert vel["/setpoint"]["position_m"] is None and vel["/setpoint"]["velocity_m_s"] == [0.5, 0.0, 0.0]
    assert "/setpoint/pose" not in vel  # no position to draw


def test_encode_is_strict_json_with_nan_as_null():
    data = records.encode({"a": math.nan, "b": [1.0, math.inf], "c": {"d": -math.inf}, "e": 2})
    assert json.loads(data) == {"a": None, "b": [1.0, None], "c": {"d": None}, "e": 2}
    assert b"NaN" not in data and b"Infinity" not in data


def test_frame_splitter_reassembles_tcp_reads_and_isolates_garbage():
    a = mavlink.MAVLink(None, 1, 1).heartbeat_encode(2, 12, 0, 0, 3).pack(MAV)
    b = MAV.hil_actuator_controls_encode(7, [0.5] * 16, 129, 1).pack(MAV)
    stream = a + b"\x01\x02\x03" + b
    splitter = FrameSplitter()
    frames = []
    for cut in range(0, len(stream), 7):  # arbitrary read boundaries
        frames += splitter.feed(stream[cut:cut + 7])
    assert frames == [a, b"\x01\x02\x03", b]
    assert [records.frame_header(f)[0] for f in frames] == [0, -1, 93]
    assert records.message_name(93) == "HIL_ACTUATOR_CONTROLS" and records.message_name(-1) == "BAD_DATA"


def test_timing_window_summarises_once_a_second():
    window = TimingWindow("attitude")
    out = []
    for k in range(1001):  # 2.0 s at 500 Hz
        msg = window.add(tick(k * 2_000_000, compute_s=(k % 100) * 1e-6, lateness_s=1e-5 if k % 10 == 0 else 0.0))
        if msg:
            out.append(msg)
    assert len(out) == 2
    first = out[0]
    assert first["ticks"] == 500
    assert first["period_mean_us"] == pytest.approx(2000.0)
    assert first["compute_p50_us"] == pytest.approx(50.0, abs=1.0)
    assert first["compute_p99_us"] == pytest.approx(99.0, abs=1.0)
    assert first["lateness_max_us"] == pytest.approx(10.0)
    assert first["lateness_p50_us"] == 0.0


# -- writer and reader in-process -------------------------------------------------------------------------


def write_sample(path: Path, seconds: float = 3.0) -> LogWriter:
    writer = LogWriter(path, {"flightctl": {"time_base": "sim", "controller": "pd"}}, flush_interval_s=0.5)
    hb = MAV.heartbeat_encode(6, 8, 0, 0, 4).pack(MAV)
    for k in range(int(seconds * 500)):
        t = k * 2_000_000
        writer.write(("tick", tick(t, mode="HOLD" if k < 500 else "OFFBOARD")))
        if k % 250 == 0:
            writer.write(("mavlink", t, "in", "gcs", "127.0.0.1:14550", hb))
        writer.maybe_flush()
    writer.write(("text", int(seconds * 1e9), 4, "geofence breached: holding", True, "statustext"))
    return writer


def test_round_trip_counts_channels_modes_and_failsafes(tmp_path):
    path = tmp_path / "a.mcap"
    writer = write_sample(path)
    writer.close({"note": "test"})
    contents = read_log(path)
    assert contents.complete and contents.problem is None
    assert contents.counts["/vehicle/state"] == 1500 and contents.counts["/motors"] == 1500
    assert contents.counts["/vehicle/pose"] == 150  # every 10th tick
    assert contents.counts["/mavlink"] == 6
    assert contents.schemas["/vehicle/pose"] == "foxglove.PoseInFrame" and contents.schemas["/log"] == "foxglove.Log"
    hb = contents.messages  # only flight topics are decoded; /mavlink is counted
    assert "/mavlink" not in hb
    info = summarize(contents)
    assert [m["mode"] for m in info["modes"]] == ["HOLD (armed)", "OFFBOARD (armed)"]
    assert info["failsafes"] == [{"t_s": 3.0, "text": "geofence breached: holding"}]
    assert info["duration_s"] == pytest.approx(3.0)
    assert info["loop_timing"]["ticks"] == 1500
    assert info["dropped_records"] == 0
    assert contents.metadata["flightctl.final"]["note"] == "test"
    fields = read_log(path, topics=("/mavlink",)).messages["/mavlink"][0][1]
    assert fields["name"] == "HEARTBEAT" and fields["direction"] == "in" and fields["fields"]["type"] == 6


def test_truncated_file_reads_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "a.mcap"
    write_sample(path, seconds=3.0).close()
    data = path.read_bytes()
    seen = []
    for keep in (0.3, 0.6, 0.9, 0.99):
        cut = tmp_path / f"cut{keep}.mcap"
        cut.write_bytes(data[: int(len(data) * keep)])
        contents = read_log(cut)  # never raises on a truncated file
        assert not contents.complete
        assert contents.problem and "truncated" in contents.problem
        seen.append(contents.counts["/vehicle/state"])
    # chunks close every 0.5 s of log time (250 ticks): a cut loses the tail after the last
    # whole chunk, and a cut in the summary section (at the end) loses no flight at all
    assert 0 < seen[0] < seen[1] < 1500 and seen[-1] == 1500
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP flight log"):
        read_log(garbage)
    with pytest.raises(LogError, match="No such file"):
        read_log(tmp_path / "missing.mcap")


@pytest.mark.integration
def test_log_cli_on_truncated_and_bad_files(tmp_path):
    path = tmp_path / "a.mcap"
    write_sample(path).close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    env = dict(os.environ)
    run = [sys.executable, "-m", "flightctl.cli", "log"]
    info = subprocess.run(run + ["info", str(cut)], capture_output=True, text=True, env=env, timeout=60)
    assert info.returncode == 0, info.stderr
    assert "INCOMPLETE" in info.stdout and "truncated" in info.stdout
    plot = subprocess.run(run + ["plot", str(cut), "--out", str(tmp_path / "fig")], capture_output=True, text=True,
                          env=env, timeout=120)
    assert plot.returncode == 0, plot.stderr
    assert "warning" in plot.stderr and len(list((tmp_path / "fig").glob("*.png"))) == 4
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    res = subprocess.run(run + ["info", str(bad)], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 2 and "not an MCAP flight log" in res.stderr and "Traceback" not in res.stderr


# -- the real daemon and plant ----------------------------------------------------------------------------

HOLD, OFFBOARD = (4 << 16) | (3 << 24), 6 << 16
ARM, TAKEOFF_CMD, LAND_CMD, SET_MODE = 400, 22, 21, 176


def _log_path(processes) -> tuple[Path, int]:
    for line in processes.output["flightctl"]:
        if "logging to" in line:
            rest = line.split("logging to ", 1)[1]
            path, pid = rest.split(" (writer pid ")
            return Path(path), int(pid.rstrip(")\n"))
    raise AssertionError(f"no log line in {processes.output['flightctl']}")


def _take_off_and_offboard(api) -> None:
    assert api.command(ARM, 1).result == 0
    api.wait("HEARTBEAT", 10.0, lambda m: m.base_mode & 128)
    assert api.command(TAKEOFF_CMD).result == 0
    api.wait("LOCAL_POSITION_NED", 30.0, lambda m: abs(m.z + 1.0) < 0.02 and abs(m.vz) < 0.05)
    api.position_ned(0.5, 0.0, -1.0)
    assert api.command(SET_MODE, 1, 6, 0).result == 0
    api.fly_for(2.0, lambda: api.position_ned(0.5, 0.0, -1.0))


def _wait_for_file(path: Path, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


@pytest.mark.integration
def test_flight_log_of_a_lockstep_flight_has_every_channel_and_plots(tmp_path):
    from flightctl.launch import start_stack

    stack = start_stack(serve_args=("--log-dir", str(tmp_path)))
    try:
        path, _ = _log_path(stack.processes)
        _take_off_and_offboard(stack.api)
        stack.gcs.send(stack.gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))
        assert stack.api.command(LAND_CMD).result == 0
        stack.api.wait("EXTENDED_SYS_STATE", 40.0, lambda m: m.landed_state == 1)
        flown_s = stack.api.local_position().time_boot_ms * 1e-3
    finally:
        stack.stop()  # SIGTERM: the daemon closes the log
    contents = read_log(path, topics=("/vehicle/state", "/setpoint", "/motors", "/mode", "/mavlink", "/timing", "/log"))
    assert contents.complete, contents.problem
    meta = contents.metadata["flightctl"]
    assert meta["time_base"] == "sim" and meta["controller"] == "pd"
    from flightctl.service.parameters import PARAMETERS

    logged = contents.metadata["flightctl.params"]
    assert set(logged) == {spec.name16 for spec in PARAMETERS}  # the params in force, every one
    assert float(logged["PD_POS_KP_X"]) == 17.0 and int(logged["RATE_ATT_HZ"]) == 500
    # every control tick at 500 Hz of sim time, each with its setpoint and motor command
    ticks = contents.counts["/vehicle/state"]
    stamps = [t for t, _ in contents.messages["/vehicle/state"]]
    assert ticks == round((stamps[-1] - stamps[0]) / 2e6) + 1  # none missing: one every 2 ms of sim time
    # from connecting (the simulator says at what sim time: it free-runs until then, longer
    # on a loaded machine) to the end
    connected = re.search(r"autopilot connected from \S+ at t = ([0-9.]+) s", "".join(stack.processes.output["sim_bridge"]))
    connected_s = float(connected.group(1))
    assert stamps[-1] * 1e-9 >= flown_s - 0.01 and abs(stamps[0] * 1e-9 - connected_s) < 0.05
    assert contents.counts["/motors"] == ticks == contents.counts["/setpoint"]
    assert contents.counts["/vehicle/pose"] == pytest.approx(ticks / 10, abs=2)
    assert contents.counts["/tf"] == contents.counts["/vehicle/pose"]
    assert contents.counts["/timing"] >= int(flown_s - connected_s) - 1  # once a second while connected
    modes = [m["mode"] for _, m in contents.messages["/mode"]]
    assert modes[:1] == ["HOLD"] and "TAKEOFF" in modes and "OFFBOARD" in modes and "LAND" in modes
    # MAVLink in and out, per peer, the ground-station links decoded
    mav = [m for _, m in contents.messages["/mavlink"]]
    names = {(m["direction"], m["peer"].split()[0], m["name"]) for m in mav}
    assert ("in", "api", "COMMAND_LONG") in names and ("out", "api", "COMMAND_ACK") in names
    assert ("in", "gcs", "HEARTBEAT") in names and ("out", "gcs", "LOCAL_POSITION_NED") in names
    assert ("in", "sim", "ODOMETRY") in names and ("out", "sim", "HIL_ACTUATOR_CONTROLS") in names
    arm = next(m for m in mav if m["name"] == "COMMAND_LONG" and m["fields"]["command"] == ARM)
    assert arm["fields"]["param1"] == 1.0
    sim_out = sum(1 for m in mav if m["direction"] == "out" and m["name"] == "HIL_ACTUATOR_CONTROLS")
    assert sim_out >= ticks  # one per 500 Hz sensor step, one tick each
    assert any("armed" in m["message"] for _, m in contents.messages["/log"])
    # the flight itself, from the log: it reached the offboard setpoint
    flight = flight_arrays(contents)
    assert flight.t_s[-1] == pytest.approx((stamps[-1] - stamps[0]) * 1e-9)
    # NED (0.5, 0, -1) is ENU (0, 0.5, 1): the log is in the internal frame
    # (pd's slow position pole covers ~90 % of the 0.5 m in the 2 s flown)
    assert 0.4 < flight.position_m[:, 1].max() < 0.55
    assert flight.position_m[:, 2].max() == pytest.approx(1.0, abs=0.05)
    assert flight.ref_position_m[:, 1][~np.isnan(flight.ref_position_m[:, 1])].max() == pytest.approx(0.5)
    out = subprocess.run([sys.executable, "-m", "flightctl.cli", "log", "plot", str(path), "--out", str(tmp_path / "f")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in (tmp_path / "f").glob("*.png")) == [
        "log_motors.png", "log_path3d.png", "log_position.png", "log_velocity.png"]


@pytest.mark.integration
def test_kill_9_leaves_a_log_that_reads_to_within_a_second(tmp_path):
    from flightctl.launch import start_stack

    stack = start_stack(serve_args=("--log-dir", str(tmp_path)))
    try:
        path, writer_pid = _log_path(stack.processes)
        _take_off_and_offboard(stack.api)
        stack.api.fly_for(1.5, lambda: stack.api.position_ned(0.5, 0.0, -1.0))
        killed_at_s = stack.api.local_position().time_boot_ms * 1e-3
        os.kill(writer_pid, signal.SIGKILL)  # the worst case: writer and daemon die at once
        stack.processes.daemon.send_signal(signal.SIGKILL)
        stack.processes.daemon.wait(10)
    finally:
        stack.stop()
    _wait_for_file(path)
    contents = read_log(path)
    assert not contents.complete
    last_s = contents.messages["/vehicle/state"][-1][0] * 1e-9
    assert last_s >= killed_at_s - 1.0, (last_s, killed_at_s)
    assert "TAKEOFF" in [m["mode"] for _, m in contents.messages["/mode"]]


@pytest.mark.integration
def test_daemon_killed_alone_the_writer_finalises_the_file(tmp_path):
    from flightctl.launch import start_stack

    stack = start_stack(serve_args=("--log-dir", str(tmp_path)))
    try:
        path, writer_pid = _log_path(stack.processes)
        stack.api.fly_for(1.0)
        flown_s = stack.api.wait("LOCAL_POSITION_NED", 10.0).time_boot_ms * 1e-3
        stack.processes.daemon.send_signal(signal.SIGKILL)
        stack.processes.daemon.wait(10)
    finally:
        stack.stop()
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:  # the writer sees end-of-file and closes the file
        try:
            os.kill(writer_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    contents = read_log(path)
    assert contents.complete
    assert "end of file" in contents.metadata["flightctl.final"]["closed_by"]
    assert contents.messages["/vehicle/state"][-1][0] * 1e-9 >= flown_s - 0.1


@pytest.mark.integration
def test_slow_disk_drops_log_records_not_control_ticks(tmp_path):
    """Real time, the writer emulating a disk that takes 1 s per chunk and a small queue:
    records are dropped and counted, the 500 Hz loop keeps its deadlines."""
    from flightctl.launch import Ports, start_processes

    from flightctl.client import Client

    ports = Ports.free()
    api = Client(ports.api_remote)
    procs = start_processes(ports, lockstep=False, serve_args=(
        "--no-lockstep", "--log-dir", str(tmp_path), "--log-write-delay", "1.0", "--log-queue-limit", "500"))
    try:
        path, _ = _log_path(procs)
        api.wait("HEARTBEAT", 20.0)
        assert api.command(ARM, 1).result == 0
        assert api.command(TAKEOFF_CMD).result == 0
        time.sleep(4.0)
    finally:
        procs.stop()
        api.close()
    contents = read_log(path)
    assert contents.complete
    final = contents.metadata["flightctl.final"]
    assert int(final["dropped"]) > 0
    info = summarize(contents)
    assert info["dropped_records"] == int(final["dropped"])
    ticks, misses = float(final["attitude_ticks"]), float(final["attitude_misses"])
    assert ticks > 1500
    # A logger that blocked for its 1 s writes would miss 500 ticks a write (over half of
    # them). Not blocking, the loop misses what the machine's load makes it miss: 0-0.2 %
    # on an idle 2-core machine, ~2 % with or without logging while four other test runs
    # share it (measured side by side), 7 % at a load average of 8. 20 % still tells the
    # two apart by a wide margin.
    assert misses / (ticks + misses) < 0.20


def test_flight_arrays_take_a_logged_null_as_nan(tmp_path):
    """A non-finite state is logged as JSON null; plotting such a log must not raise."""
    from flightctl.log.reader import LogContents

    contents = LogContents(tmp_path / "x.mcap")
    contents.messages["/vehicle/state"] = [
        (0, {"position_m": [0.0, 0.0, 1.0], "velocity_m_s": [0.0, 0.0, 0.0]}),
        (2_000_000, {"position_m": [None, 0.0, 1.0], "velocity_m_s": [0.0, None, 0.0]}),
    ]
    contents.messages["/motors"] = [(2_000_000, {"rotor_speed_rad_s": [1.0, None, 1.0, 1.0]})]
    flight = flight_arrays(contents)
    assert math.isnan(flight.position_m[1, 0]) and flight.position_m[1, 2] == 1.0
    assert math.isnan(flight.velocity_m_s[1, 1]) and math.isnan(flight.rotor_speed_cmd_rad_s[1, 1])


def test_a_malformed_datagram_does_not_swallow_the_next_ones(tmp_path):
    """UDP datagrams stand alone: a cut-short frame is logged as BAD_DATA and the following
    datagrams' frames are all logged and decoded (a stream splitter once held them as the
    tail of a bogus 44-byte frame)."""
    from flightctl.log.writer import DATAGRAM, LogWriter

    hb = mavlink.MAVLink(None, 255, 190).heartbeat_encode(6, 8, 0, 0, 4).pack(MAV)
    path = tmp_path / "x.mcap"
    writer = LogWriter(path, {}, decode_peers=("gcs",))
    for k, data in enumerate((b"\xfd\x20", hb, hb + hb[:5])):
        writer.write((DATAGRAM, 1_000_000 * (k + 1), "in", "gcs", "127.0.0.1:14550", data))
    writer.close()
    logged = [m for _, m in read_log(path, topics=("/mavlink",)).messages["/mavlink"]]
    assert [m["name"] for m in logged] == ["BAD_DATA", "HEARTBEAT", "HEARTBEAT", "BAD_DATA"]
    assert all(m["fields"]["type"] == 6 for m in logged if m["name"] == "HEARTBEAT")


@pytest.mark.integration
def test_a_log_file_that_cannot_be_created_is_a_clear_error_at_start(tmp_path):
    """The writer process reports whether it created the file; the daemon refuses to start
    with a message naming the file and the reason (it used to fly on with a dead writer and
    say 'writer process gone' at the end)."""
    from flightctl.log.process import FlightLog, LogOpenError

    (tmp_path / "taken.mcap").mkdir()  # a directory where the file should go
    with pytest.raises(LogOpenError, match=r"taken\.mcap: Is a directory \(use --log-dir DIR or --no-log\)"):
        FlightLog(tmp_path / "taken.mcap")
    log = FlightLog(tmp_path / "fine.mcap")
    assert log.close()["written"] >= 1


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_file_that_cannot_be_written_is_an_os_error_naming_the_cause():
    """The MCAP writer (foxglove-sdk) reports a failed write as FoxgloveError; the log writer
    raises it as OSError, which the writer process sends back to the daemon by name."""
    with pytest.raises(OSError, match="No space left on device|writing the MCAP file failed"):
        LogWriter("/dev/full", {"flightctl": {"time_base": "sim"}})


def test_a_footer_without_the_writers_final_metadata_is_not_complete(tmp_path):
    """A writer process that dies on an error can still get a footer written as the MCAP
    library is torn down; without flightctl.final (close() writes it) the file is not
    reported as closed properly."""
    path = tmp_path / "torn.mcap"
    writer = LogWriter(path, {"flightctl": {"time_base": "sim"}})
    writer.write(("text", 1_000_000, 6, "hello", False, "flightctl"))
    writer._mcap.close()  # what the library's teardown does
    writer._file.close()
    contents = read_log(path)
    assert not contents.complete and "flightctl.final" not in contents.metadata
    assert [m["message"] for _, m in contents.messages["/log"]] == ["hello"]
    closed = tmp_path / "closed.mcap"
    writer = LogWriter(closed, {"flightctl": {"time_base": "sim"}})
    writer.close()
    assert read_log(closed).complete
