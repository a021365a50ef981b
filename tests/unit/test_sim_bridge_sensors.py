"""sim_bridge in-process: the sensor models, the stream parser the simulator reads its link
with, and one step's frames (the simulator process over a real loopback socket:
tests/integration/test_sim_bridge.py). Frames: MAVLink NED / FRD on the wire, ENU / FLU
inside (:mod:`flightctl.core.rotation`).
"""

from __future__ import annotations

import math
import os

os.environ["MAVLINK20"] = "1"

import pytest  # noqa: E402

from sim_bridge import sensors  # noqa: E402
from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe  # noqa: E402
from sim_bridge.plant import PlantState  # noqa: E402
from flightctl.core.rotation import quat_from_euler, quat_to_euler  # noqa: E402
from flightctl.mavlink.framing import FrameReader  # noqa: E402

from tests.helpers.frames import GARBAGE, actuator_frame, crc_broken, mav_encoder, unknown_id_frame  # noqa: E402

AF = load_airframe(DEFAULT_AIRFRAME_PATH)
G = AF.gravity_m_s2


# -- in-process: sensor models ----------------------------------------------------------------------


def _rest_state(position=(0.0, 0.0, 0.0), yaw_rad=0.0, velocity=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    return PlantState(position, velocity, quat_from_euler(0.0, 0.0, yaw_rad), rates, (0.0,) * 4)


def test_hil_sensor_at_rest_facing_east():
    """Level, facing east (ENU yaw 0): the accelerometer reads -g on FRD z, the field's north
    component lies along body right with a minus sign (right = south), down along body z."""
    f = sensors.hil_sensor_fields(_rest_state(), (0.0, 0.0, G), home_alt_m=0.0)
    assert (f.xacc, f.yacc, f.zacc) == (0.0, -0.0, -G)
    assert f.xmag == pytest.approx(0.0, abs=1e-15)
    assert f.ymag == pytest.approx(-0.21, abs=1e-15)
    assert f.zmag == pytest.approx(0.42, abs=1e-15)
    assert f.abs_pressure == 1013.25 and f.pressure_alt == 0.0 and f.temperature == 15.0
    assert f.fields_updated == 0x1BFF and f.id == 0


def test_barometer_matches_the_isa_table():
    # ICAO standard atmosphere at 1000 m: 898.76 hPa, 8.50 degC (table values, 0.01 hPa printed)
    pressure, alt, temp = sensors.barometer(1000.0)
    assert pressure == pytest.approx(898.76, abs=0.02)
    assert alt == 1000.0 and temp == pytest.approx(8.5, abs=1e-12)


def test_gyro_and_body_velocity_are_frd():
    """Facing north (ENU yaw 90 deg) and flying north-east: forward = north, right = east."""
    state = _rest_state(position=(1.0, 2.0, 3.0), yaw_rad=math.pi / 2, velocity=(0.5, 2.0, 0.25),
                        rates=(0.1, 0.2, 0.3))
    odo = sensors.odometry_fields(state)
    assert (odo.frame_id, odo.child_frame_id, odo.estimator_type, odo.quality) == (1, 12, 6, 100)
    assert (odo.x, odo.y, odo.z) == (2.0, 1.0, -3.0)  # NED
    assert (odo.vx, odo.vy, odo.vz) == pytest.approx((2.0, 0.5, -0.25), abs=1e-12)  # forward, right, down
    assert (odo.rollspeed, odo.pitchspeed, odo.yawspeed) == (0.1, -0.2, -0.3)
    assert math.isnan(odo.pose_covariance[0]) and math.isnan(odo.velocity_covariance[0])
    _, _, yaw_ned = quat_to_euler(tuple(odo.q))
    assert yaw_ned == pytest.approx(0.0, abs=1e-12)  # north
    hs = sensors.hil_sensor_fields(state, (0.0, 0.0, G))
    assert (hs.xgyro, hs.ygyro, hs.zgyro) == (0.1, -0.2, -0.3)


def test_hil_state_quaternion_units_and_clamps():
    home = sensors.Home(47.0, 8.0, 500.0)
    state = _rest_state(position=(1000.0, 2000.0, 10.0), velocity=(400.0, -3.0, 1.0))
    f = sensors.hil_state_quaternion_fields(state, (0.0, 0.0, G), home, wind_m_s=(0.0, 0.0, 1.0))
    assert f.lat == round((47.0 + math.degrees(2000.0 / 6378137.0)) * 1e7)  # 2 km north
    assert f.lon == round((8.0 + math.degrees(1000.0 / (6378137.0 * math.cos(math.radians(47.0))))) * 1e7)
    assert f.alt == 510_000  # mm AMSL
    assert (f.vx, f.vy, f.vz) == (-300, 32767, -100)  # north -3 m/s, east 400 m/s clamped, up 1 m/s
    assert f.true_airspeed == f.ind_airspeed == 40001  # |(400, -3, 0)| m/s in cm/s
    assert (f.xacc, f.yacc, f.zacc) == (0, 0, round(-G / 9.80665 * 1000.0))  # mG


def test_sensor_noise_is_seeded_and_has_the_requested_spread():
    a = sensors.SensorNoise(gyro_std_rad_s=0.01, accel_std_m_s2=0.2, seed=7)
    b = sensors.SensorNoise(gyro_std_rad_s=0.01, accel_std_m_s2=0.2, seed=7)
    samples = [a.accel((0.0, 0.0, 0.0))[0] for _ in range(4000)]
    assert samples == [b.accel((0.0, 0.0, 0.0))[0] for _ in range(4000)]
    std = math.sqrt(sum(x * x for x in samples) / len(samples))
    assert std == pytest.approx(0.2, rel=0.05)  # 4000 samples: std of the estimate ~1.1 %
    assert sensors.SensorNoise().gyro((1.0, 2.0, 3.0)) == (1.0, 2.0, 3.0)


# -- in-process: the stream parser ------------------------------------------------------------------


def test_frame_reader_resynchronises_after_garbage_and_broken_frames():
    mav = mav_encoder()
    good = actuator_frame(mav, (0.25,) * 4)
    reader = FrameReader()
    stream = GARBAGE + crc_broken(actuator_frame(mav)) + unknown_id_frame(mav) + good + good
    msgs = reader.feed(stream)
    assert [m.get_msgId() for m in msgs] == [93, 93]
    assert msgs[0].controls[:4] == [0.25] * 4
    assert reader.bad >= 3


def test_frame_reader_takes_frames_split_anywhere_and_keeps_unknown_ids_in_sync():
    mav = mav_encoder()
    stream = actuator_frame(mav) + unknown_id_frame(mav) + actuator_frame(mav)
    reader = FrameReader()
    names = []
    for k in range(len(stream)):
        names += [m.get_type() for m in reader.feed(stream[k : k + 1])]
    assert names == ["HIL_ACTUATOR_CONTROLS", f"UNKNOWN_{0x7FFF01}", "HIL_ACTUATOR_CONTROLS"] and reader.bad == 0


def test_step_messages_are_valid_mavlink():
    """Every frame of a step is decoded by pymavlink with a matching CRC."""
    from sim_bridge.server import SimConfig, Simulator

    sim = Simulator(SimConfig(AF, initial_position_m=(0.0, 0.0, 1.0)), log=lambda *_: None)
    data = sim.step_bytes()
    msgs = mav_encoder().parse_buffer(data)
    assert [m.get_msgId() for m in msgs] == [107, 331, 115]
    assert {m.time_usec for m in msgs} == {0}
