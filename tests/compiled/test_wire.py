"""flightctl.mavlink.wire: the hot messages packed and unpacked with one struct call, byte for byte
what pymavlink writes and reads."""

from __future__ import annotations

import math
import os
import random

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightctl.mavlink import wire  # noqa: E402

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
    # and its 10 Hz streams (integer fields)
    yield "global_position_int", wire.GLOBAL_POSITION_INT, (
        rng.randrange(2**32), rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31),
        rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31), rng.randrange(-2**15, 2**15),
        rng.randrange(-2**15, 2**15), rng.randrange(-2**15, 2**15), rng.randrange(2**16))
    yield "servo_output_raw", wire.SERVO_OUTPUT_RAW, (rng.randrange(2**32), rng.randrange(256),
                                                      *[rng.randrange(2**16) for _ in range(16)])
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


def _flat(fields) -> list[float]:
    out: list[float] = []
    for v in fields:
        out.extend(v if isinstance(v, (list, tuple)) else (v,))
    return out


def _same(a, b) -> bool:
    """Equal (a zero equal to a zero of either sign, as swap_attitude's quaternion is to the
    composed one, tests/unit/test_frames.py), NaN matching NaN."""
    return len(a) == len(b) and all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b))


@pytest.mark.parametrize("noise_std", [(0.0, 0.0), (0.01, 0.1), (0.0, 0.1)])
def test_the_compiled_sensor_step_is_the_composition_to_the_bit(noise_std):
    """sim_bridge.sensors.SensorStep (what each lockstep exchange sends, compiled) against
    hil_sensor_fields and odometry_fields (the frame changes of flightctl.core.frames composed)
    packed by the codecs: random attitudes (w < 0, near-inverted), resting on the floor or
    not, still air and gusts with drag, noise off and on (the same draws in the same order)
    give the same values exactly, and the frames are those values packed by the codecs."""
    from flightctl.core.airframe import DEFAULT_AIRFRAME_PATH, load_airframe
    from sim_bridge.plant import Quadrotor, Wind
    from flightctl.core.rotation import quat_normalize
    from sim_bridge.sensors import (
        FIELDS_UPDATED,
        HIL_SENSOR_VALUES,
        ODOMETRY_VALUES,
        SensorNoise,
        SensorStep,
        hil_sensor_fields,
        odometry_fields,
    )

    af = load_airframe(DEFAULT_AIRFRAME_PATH)
    rng = random.Random(7)
    gust = Wind(steady_m_s=(1.0, -0.5, 0.2), gust_peak_m_s=(2.0, 1.0, 0.0), gust_start_s=0.0, gust_duration_s=0.5)
    for drag, wind in ((0.0, Wind()), (0.005, gust), (0.005, Wind())):
        plant = Quadrotor(af.replace(drag_coefficient_n_s_m=drag), wind=wind, ground_z_m=0.0)
        step = SensorStep(plant, 488.0, SensorNoise(*noise_std, seed=3))
        reference_noise = SensorNoise(*noise_std, seed=3)
        for i in range(300):
            q = quat_normalize(tuple(rng.uniform(-1.0, 1.0) for _ in range(4)))
            if i % 3 == 0:
                q = (1.0, 0.0, 0.0, 0.0)
            plant.reset((rng.uniform(-5, 5), rng.uniform(-5, 5), rng.choice([0.0, rng.uniform(0, 5)])),
                        tuple(rng.uniform(-3, 3) for _ in range(3)), q, tuple(rng.uniform(-9, 9) for _ in range(3)),
                        tuple(rng.uniform(0, af.max_rotor_speed_rad_s) for _ in range(4)), t_s=rng.uniform(0, 0.6))
            if i % 2:
                plant.step([rng.uniform(0, af.max_rotor_speed_rad_s) for _ in range(4)])
            t_usec, seq = rng.randrange(2**40), rng.randrange(256)
            data = step.frames(t_usec, seq, 1, 51)
            state, force = plant.state, plant.specific_force_body_m_s2()
            reference_noise.at_step(t_usec)
            sensor = tuple(hil_sensor_fields(state, force, 488.0, reference_noise))
            odometry = tuple(odometry_fields(state))
            values = step.values.tolist()
            assert _same(values[HIL_SENSOR_VALUES:ODOMETRY_VALUES], [t_usec, *_flat(sensor)])
            assert _same(values[ODOMETRY_VALUES:], [t_usec, *_flat(odometry)])
            o = values[ODOMETRY_VALUES:]
            assert data == (
                wire.HIL_SENSOR.pack(seq, 1, 51, t_usec, *values[1:14], FIELDS_UPDATED, 0)
                + wire.ODOMETRY.pack(seq + 1, 1, 51, t_usec, *odometry[:2], *o[3:6], o[6:10], *o[10:16], o[16:37],
                                     o[37:58], *odometry[-3:]))
        # time_usec goes on the wire exact, whatever its size (not through a float)
        from flightctl.mavlink.framing import FrameReader

        for t_usec in (2**53 + 1, 2**64 - 1):
            assert [m.time_usec for m in FrameReader().feed(step.frames(t_usec, 0, 1, 51))] == [t_usec, t_usec]


def test_the_compiled_frame_packer_writes_the_codecs_bytes():
    """flightctl.mavlink.wire.pack_frame (the compiled sensor step's packer) against Codec.pack for
    every hot message: random values, signed and unsigned integers, trailing zeros."""
    import numpy as np

    rng = random.Random(8)
    out = np.zeros(600, dtype=np.uint8)
    for _ in range(100):
        for name, codec, args in _cases(rng):
            values = np.array([0.0, 0.0, *map(float, _flat(args))])
            seq, at = rng.randrange(256), rng.randrange(20)
            end = wire.pack_frame(values, 2, codec.layout, args[0] if isinstance(args[0], int) else 0, seq, 1, 51,
                                  out, at)
            assert bytes(out[at:end]) == codec.pack(seq, 1, 51, *args), name


def test_the_compiled_actuator_read_decodes_what_the_frame_reader_decodes():
    """flightctl.mavlink.wire.actuator_controls (the simulator's every lockstep answer, one compiled
    call) against FrameReader + Codec.unpack: random commands (NaN, infinities, exact zeros
    that MAVLink 2 truncation cuts), any flags; and a read that is anything else is left to
    the reader (0): a broken CRC, a cut frame, two frames, a HEARTBEAT with it, a signed frame."""
    import numpy as np

    from flightctl.mavlink.framing import FrameReader

    rng = random.Random(9)
    buf, controls, mode_flags = np.zeros(256, dtype=np.uint8), np.zeros(4), np.zeros(2, dtype=np.uint64)
    skip_none = np.zeros(1, dtype=np.bool_)

    def read(data: bytes) -> int:
        buf[:len(data)] = np.frombuffer(data, dtype=np.uint8)
        return wire.actuator_controls(buf, len(data), skip_none, wire.ACTUATOR_OFFSETS, controls, mode_flags)

    for _ in range(300):
        c = [rng.choice([0.0, 1.0, NAN, math.inf, -math.inf, rng.random()]) for _ in range(4)] + [0.0] * 12
        flags, mode = rng.choice([0, 1, 2**63 + 1, 2**64 - 1]), rng.choice([0, 1, 129])
        data = wire.HIL_ACTUATOR_CONTROLS.pack(rng.randrange(256), 1, 1, rng.randrange(2**64), c, mode, flags)
        (msg,) = FrameReader().feed(data)
        assert read(data) == 1
        assert _same(controls.tolist(), msg.controls[:4])
        assert int(mode_flags[0]) == msg.mode and int(mode_flags[1]) == msg.flags
    data = wire.HIL_ACTUATOR_CONTROLS.pack(5, 1, 1, 1000, [0.5] * 4 + [0.0] * 12, 129, 1)
    broken = bytearray(data)
    broken[20] ^= 1
    heartbeat = mavlink.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3).pack(mavlink.MAVLink(None, 1, 1))
    signed = bytearray(data)
    signed[2] = 1
    for other in (bytes(broken), data[:-1], data + data, heartbeat + data, bytes(signed), b""):
        assert read(other) == 0


def test_a_frame_batch_packs_what_the_codecs_pack():
    """wire.FrameBatch (the daemon's telemetry burst, one compiled call per link): for every
    selection of its messages, the frames Codec.pack writes for the same fields, in the
    batch's order, with consecutive sequence numbers (wrapping past 255)."""
    rng = random.Random(5)
    batch = wire.FrameBatch(wire.TELEMETRY)
    for _ in range(40):
        cases = {codec.msgid: (codec, args) for _, codec, args in _cases(rng) if codec in wire.TELEMETRY}
        mask = 0
        for msgid, (codec, args) in cases.items():
            if rng.random() < 0.6:
                mask |= batch.set(msgid, _flat(args))
        seq = rng.randrange(256)
        expected, k = b"", 0
        for codec in wire.TELEMETRY:
            if mask & batch.slots[codec.msgid][0]:
                expected += codec.pack((seq + k) & 0xFF, 1, 1, *cases[codec.msgid][1])
                k += 1
        assert batch.pack(mask, seq, 1, 1) == expected
    assert batch.pack(0, 0, 1, 1) == b""
