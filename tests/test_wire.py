"""sim_bridge.wire: the hot messages packed and unpacked with one struct call, byte for byte
what pymavlink writes and reads."""

from __future__ import annotations

import math
import os
import random

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_bridge import wire  # noqa: E402

NAN = math.nan


def _cases(rng: random.Random):
    f = lambda: rng.uniform(-100.0, 100.0)  # noqa: E731
    yield "hil_sensor", wire.HIL_SENSOR, (rng.randrange(2**40), *[f() for _ in range(13)], 0x1FFF, 0)
    yield "odometry", wire.ODOMETRY, (rng.randrange(2**40), 1, 8, f(), f(), f(), [f() for _ in range(4)], f(), f(),
                                      f(), f(), f(), f(), [NAN] * 21, [NAN] * 21, 0, 0, 0)
    yield "hil_state_quaternion", wire.HIL_STATE_QUATERNION, (
        rng.randrange(2**40), [f() for _ in range(4)], f(), f(), f(), rng.randrange(-2**31, 2**31),
        rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), rng.randrange(-2**15, 2**15),
        rng.randrange(-2**15, 2**15), rng.randrange(-2**15, 2**15), rng.randrange(2**16), rng.randrange(2**16),
        rng.randrange(-2**15, 2**15), rng.randrange(-2**15, 2**15), rng.randrange(-2**15, 2**15))
    # the daemon's 50 Hz telemetry (packed by the codecs, decoded by the ground station's pymavlink)
    yield "attitude", wire.ATTITUDE, (rng.randrange(2**32), *[f() for _ in range(6)])
    yield "attitude_quaternion", wire.ATTITUDE_QUATERNION, (rng.randrange(2**32), *[f() for _ in range(7)], [0.0] * 4)
    yield "local_position_ned", wire.LOCAL_POSITION_NED, (rng.randrange(2**32), *[f() for _ in range(6)])
    yield "attitude", wire.ATTITUDE, (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # all zeros: one payload byte is kept
    # trailing zeros: MAVLink 2 truncates the payload
    yield "hil_actuator_controls", wire.HIL_ACTUATOR_CONTROLS, (rng.randrange(2**40), [f() for _ in range(4)] + [0.0] * 12,
                                                               0, 0)


def test_frames_are_byte_identical_to_pymavlink():
    rng = random.Random(1)
    for _ in range(50):
        for name, codec, args in _cases(rng):
            seq = rng.randrange(256)
            mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)
            mav.seq = seq
            reference = getattr(mav, f"{name}_encode")(*args).pack(mav)
            assert codec.pack(seq, 1, 51, *args) == reference, name


def test_unpack_agrees_with_pymavlink_and_checks_the_crc():
    rng = random.Random(2)
    for name, codec, args in _cases(rng):
        frame = codec.pack(9, 1, 51, *args)
        ours = codec.unpack(frame)
        theirs = mavlink.MAVLink(None).decode(bytearray(frame))
        assert ours.get_msgId() == theirs.get_msgId() and ours.get_type() == theirs.get_type()
        assert (ours.get_seq(), ours.get_srcSystem(), ours.get_srcComponent()) == (9, 1, 51)
        for field in theirs.get_fieldnames():
            a, b = getattr(ours, field), getattr(theirs, field)
            if isinstance(b, list):
                assert all((x == y) or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True)), field
            else:
                assert a == b or (math.isnan(a) and math.isnan(b)), field
        broken = bytearray(frame)
        broken[12] ^= 0x01  # one payload bit
        assert codec.unpack(broken) is None
        assert codec.unpack(frame[:-1]) is None  # incomplete
        signed = bytearray(frame)
        signed[2] = 0x01
        assert codec.unpack(signed) is None  # signed frames are left to pymavlink


def test_a_frame_of_another_type_is_not_taken():
    frame = wire.HIL_SENSOR.pack(0, 1, 51, 1, *[0.0] * 13, 0, 0)
    assert wire.ODOMETRY.unpack(frame) is None


@pytest.mark.parametrize("codec", [*wire.BY_ID.values(), *wire.TELEMETRY])
def test_codec_tables_come_from_pymavlink(codec):
    cls = mavlink.mavlink_map[codec.msgid]
    assert (codec.name, codec.crc_extra, codec.payload_len) == (cls.msgname, cls.crc_extra, cls.unpacker.size)


def test_the_log_decodes_telemetry_frames_as_pymavlink_does():
    from flightctl.log.records import decoded_fields

    rng = random.Random(3)
    for name, codec, args in _cases(rng):
        if codec not in wire.TELEMETRY:
            continue
        frame = codec.pack(rng.randrange(256), 1, 1, *args)
        reference = mavlink.MAVLink(None).decode(bytearray(frame)).to_dict()
        reference.pop("mavpackettype")
        ours = decoded_fields(mavlink.MAVLink(None), frame)
        assert list(ours) == list(reference) and ours == reference, name  # same keys, same order, same values
        broken = bytearray(frame)
        broken[-1] ^= 0xFF  # CRC: neither decodes it
        assert decoded_fields(mavlink.MAVLink(None), bytes(broken)) is None


def test_the_written_out_sensor_step_is_the_composition_to_the_bit():
    """sim_bridge.sensors.sensor_step_fields (what each lockstep exchange sends) against
    hil_sensor_fields and odometry_fields (the frame changes of sim_bridge.frames composed):
    random attitudes, including w < 0 and near-inverted ones, give the same values exactly."""
    from sim_bridge.plant import PlantState
    from sim_bridge.rotation import quat_normalize
    from sim_bridge.sensors import SensorNoise, hil_sensor_fields, odometry_fields, sensor_step_fields

    rng = random.Random(7)
    noise = SensorNoise(0.0, 0.0)
    for _ in range(500):
        q = quat_normalize(tuple(rng.uniform(-1.0, 1.0) for _ in range(4)))
        state = PlantState(tuple(rng.uniform(-5, 5) for _ in range(3)), tuple(rng.uniform(-3, 3) for _ in range(3)),
                           q, tuple(rng.uniform(-9, 9) for _ in range(3)), (0.0,) * 4)
        force = tuple(rng.uniform(-20, 20) for _ in range(3))
        sensor, odometry = sensor_step_fields(state, force, 488.0, noise)
        assert sensor == tuple(hil_sensor_fields(state, force, 488.0, noise))
        composed = tuple(odometry_fields(state))
        assert odometry[:12] == composed[:12]  # the covariances are NaN-led: compared by identity below
        assert odometry[12] is composed[12] and odometry[13] is composed[13] and odometry[14:] == composed[14:]
    # with noise, the same draws in the same order
    a, b = SensorNoise(0.01, 0.1, seed=3), SensorNoise(0.01, 0.1, seed=3)
    assert sensor_step_fields(state, force, 488.0, a)[0] == tuple(hil_sensor_fields(state, force, 488.0, b))
