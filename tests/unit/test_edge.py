"""The MAVLink edge: setpoint decoding (PX4 type_mask semantics) and state conversion."""

import math

import pytest

from flightctl.service import edge
from flightctl.core.frames import attitude_ned_from_enu
from flightctl.core.rotation import quat_from_euler

LIMITS = (100.0, 5.0, 15.0)
POS_MASK = 0x09F8  # MAVSDK set_position_ned: x y z and yaw
VEL_MASK = 0x09C7  # MAVSDK set_velocity_ned: vx vy vz and yaw


def decode(mask, p=(0, 0, 0), v=(0, 0, 0), a=(0, 0, 0), yaw=0.0, yaw_rate=0.0, frame=1, vehicle_yaw=0.0):
    return edge.position_setpoint_from_message(frame, mask, p, v, a, yaw, yaw_rate, vehicle_yaw, LIMITS).reference


def test_mavsdk_position_setpoint_maps_north_east_down_to_enu():
    ref = decode(POS_MASK, p=(1.0, 2.0, -3.0), yaw=0.0)
    assert ref.position_m == (2.0, 1.0, 3.0)  # east, north, up
    assert ref.velocity_m_s == (0.0, 0.0, 0.0)
    assert ref.yaw_rad == pytest.approx(math.pi / 2)  # facing north


def test_velocity_only_setpoint_leaves_position_unset():
    ref = decode(VEL_MASK, v=(0.5, 0.0, -0.2))
    assert ref.position_m is None
    assert ref.velocity_m_s == (0.0, 0.5, 0.2)


def test_body_ned_rotates_velocity_by_heading():
    # vehicle facing east (ENU yaw 0 = NED yaw 90 deg): "forward" 1 m/s is east
    ref = decode(VEL_MASK, v=(1.0, 0.0, 0.0), frame=8, vehicle_yaw=0.0)
    assert ref.velocity_m_s == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)


def setpoint(mask, p=(0, 0, 0), v=(0, 0, 0), a=(0, 0, 0), yaw=0.0, yaw_rate=0.0, frame=1, vehicle_yaw=0.0):
    return edge.position_setpoint_from_message(frame, mask, p, v, a, yaw, yaw_rate, vehicle_yaw, LIMITS)


def test_an_acceleration_only_setpoint_leaves_position_and_velocity_to_the_vehicle():
    sp = setpoint(0b000111111 | 0xC00, p=(9, 9, 9), v=(9, 9, 9), a=(1.0, -0.5, -2.0))
    assert sp.reference.acceleration_m_s2 == (-0.5, 1.0, 2.0)  # NED -> ENU
    assert sp.free_position == (True, True, True) and sp.free_velocity == (True, True, True)
    assert not sp.yaw_set and sp.reference.yaw_rate_rad_s == 0.0


def test_horizontal_velocity_at_a_held_altitude():
    """x and y velocity, z position (the pattern of a survey at fixed height): z holds its
    height at zero vertical speed, x and y have no position to hold."""
    sp = setpoint(0b111100011 | 0x400, p=(7, 7, -1.5), v=(0.5, -0.2, 9.0))
    ref = sp.reference
    assert ref.velocity_m_s == (-0.2, 0.5, 0.0)  # vz ignored: held altitude, so zero
    assert ref.position_m[2] == 1.5
    assert sp.free_position == (True, True, False) and sp.free_velocity is None


def test_position_and_velocity_only_setpoints_leave_nothing_free():
    assert setpoint(POS_MASK, p=(1, 2, -3)).free_position is None
    sp = setpoint(VEL_MASK, v=(1, 0, 0))
    assert sp.reference.position_m is None and sp.free_position is None and sp.free_velocity is None


def test_body_ned_rotates_acceleration_by_heading():
    sp = setpoint(0b000111111 | 0xC00, a=(1.0, 0.0, 0.0), frame=8, vehicle_yaw=math.pi / 2)  # facing north
    assert sp.reference.acceleration_m_s2 == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)


def test_ignored_yaw_keeps_the_current_heading():
    ref = decode(POS_MASK | 0x400, p=(0, 0, -1), vehicle_yaw=0.7)
    assert ref.yaw_rad == 0.7


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(mask=0b111111111), "all ignored"),
        (dict(mask=POS_MASK, frame=7), "frame 7"),
        (dict(mask=POS_MASK | 0x200), "FORCE_SET"),
        (dict(mask=0x09F8 | 0b001, p=(0, 0, -1)), "position x and y must be set"),
        (dict(mask=0b111111011, p=(0, 0, -1)), "x and y without"),  # only z's position
        (dict(mask=0b100100100 | 0xC00, p=(1, 2, 0)), "z without"),  # nothing on z
        (dict(mask=POS_MASK, p=(math.nan, 0, -1)), "non-finite position"),
        (dict(mask=POS_MASK, p=(math.inf, 0, -1)), "non-finite position"),
        (dict(mask=POS_MASK, p=(1e6, 0, -1)), "position magnitude"),
        (dict(mask=VEL_MASK, v=(30.0, 0, 0)), "velocity magnitude"),
        (dict(mask=0b000111111 | 0xC00, a=(1e3, 0, 0)), "acceleration magnitude"),
        (dict(mask=0b000111111 | 0xC00, a=(math.nan, 0, 0)), "non-finite acceleration"),
        (dict(mask=POS_MASK & ~0x400, p=(0, 0, -1), yaw=math.nan), "non-finite yaw"),
    ],
)
def test_refused_setpoints_say_why(kwargs, words):
    mask = kwargs.pop("mask")
    with pytest.raises(edge.SetpointError, match=words):
        decode(mask, **kwargs)


def test_state_from_odometry_round_trips_a_tilted_moving_vehicle():
    q_enu = quat_from_euler(0.2, -0.1, 0.5)
    q_ned = attitude_ned_from_enu(q_enu)
    # body FRD velocity of a vehicle moving 1 m/s forward
    state = edge.state_from_odometry(1.0, 2.0, -3.0, q_ned, (1.0, 0.0, 0.0), (0.1, 0.2, 0.3))
    assert state.position_m == (2.0, 1.0, 3.0)
    assert state.body_rate_rad_s == (0.1, -0.2, -0.3)
    assert state.attitude_q == pytest.approx(q_enu, abs=1e-12)
    # forward in FLU, rotated into ENU, is the same world direction
    from flightctl.core.rotation import rotate

    assert state.velocity_m_s == pytest.approx(rotate(q_enu, (1.0, 0.0, 0.0)), abs=1e-12)


def test_attitude_target_decoding():
    q_level_north = [math.cos(0.0), 0.0, 0.0, 0.0]  # NED yaw 0: facing north
    t = edge.attitude_target_from_message(0b111, q_level_north, (0, 0, 0), 0.5, (1, 0, 0, 0), 0.6)
    assert t.thrust_n == pytest.approx(0.3)
    assert t.attitude_q == pytest.approx(quat_from_euler(0.0, 0.0, math.pi / 2), abs=1e-12)
    rates = edge.attitude_target_from_message(0x80, [1, 0, 0, 0], (0.1, 0.2, 0.3), 0.5, (1, 0, 0, 0), 0.6)
    assert rates.body_rate_rad_s == (0.1, -0.2, -0.3)
    for bad in (dict(thrust=1.5), dict(thrust=math.nan), dict(q=[2, 0, 0, 0]), dict(q=[math.nan, 0, 0, 0])):
        args = dict(type_mask=0b111, q=[1, 0, 0, 0], body_rates_frd=(0, 0, 0), thrust=0.5,
                    current_attitude_q=(1, 0, 0, 0), max_collective_thrust_n=0.6)
        args.update(bad)
        with pytest.raises(edge.SetpointError):
            edge.attitude_target_from_message(**args)


def _odometry_state(x, y, z, q, v_frd, rates_frd):
    """edge.odometry_state (compiled) as a VehicleState, ValueError where it refuses."""
    return edge.state_from_odometry(x, y, z, q, v_frd, rates_frd)


def _composed(x, y, z, q, v_frd, rates_frd):
    """What odometry_state computes, as flightctl.core.frames composes it: the definition
    the written-out kernel is checked against."""
    from flightctl.core.frames import attitude_enu_from_ned, body_vector, world_vector
    from flightctl.core.rotation import quat_normalize, rotate
    from flightctl.core.types import VehicleState

    q_ned = quat_normalize((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    return VehicleState(world_vector((x, y, z)), world_vector(rotate(q_ned, v_frd)), attitude_enu_from_ned(q_ned),
                        body_vector(rates_frd))


@pytest.mark.compiled
def test_the_compiled_odometry_state_is_the_composition_to_the_bit():
    """edge.odometry_state (the daemon's every sensor step, compiled) against its own
    interpreted form (``py_func``, the one source) and against the frame changes of
    flightctl.core.frames composed, on random un-normalised quaternions of both signs; a
    zero or NaN quaternion is refused alike."""
    import random

    import numpy as np

    rng = random.Random(3)
    out, out_py = np.zeros(14), np.zeros(14)
    for _ in range(2000):
        q = [rng.uniform(-1.0, 1.0) for _ in range(4)]
        args = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 5), q,
                tuple(rng.uniform(-3, 3) for _ in range(3)), tuple(rng.uniform(-9, 9) for _ in range(3)))
        assert _odometry_state(*args) == _composed(*args)
        flat = (*args[:3], *q, *args[4], *args[5])
        assert edge.odometry_state(*flat, out) and edge.odometry_state.py_func(*flat, out_py)
        assert out.tolist() == out_py.tolist()
    for bad in ([0.0] * 4, [math.nan, 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match="quaternion"):
            _odometry_state(0.0, 0.0, 0.0, bad, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert not edge.odometry_state.py_func(0.0, 0.0, 0.0, *bad, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, out_py)


def _sim_step_bytes(seq: int, rng, q=None, state_due: bool = False) -> bytes:
    """A simulator step as sim_bridge sends it: HIL_SENSOR, ODOMETRY [, HIL_STATE_QUATERNION]."""
    from flightctl.mavlink import wire

    t = rng.randrange(2**40)
    f = lambda: rng.uniform(-5.0, 5.0)  # noqa: E731
    q = q if q is not None else [rng.uniform(-1.0, 1.0) for _ in range(4)]
    out = wire.HIL_SENSOR.pack(seq, 1, 51, t, *[f() for _ in range(13)], 0x1BFF, 0)
    out += wire.ODOMETRY.pack((seq + 1) & 0xFF, 1, 51, t, 1, 12, f(), f(), f(), q, f(), f(), f(), f(), f(), f(),
                              [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20, 0, 6, 100)
    if state_due:
        out += wire.HIL_STATE_QUATERNION.pack((seq + 2) & 0xFF, 1, 51, t, q, f(), f(), f(), 1, 2, 3, 4, 5, 6, 7, 8,
                                              9, 10, 11)
    return out


def _parsed_state(data: bytes):
    """What the daemon's general path makes of the bytes: FrameReader, then odometry_state."""
    from flightctl.mavlink.framing import FrameReader

    states = []
    for msg in FrameReader(skip_ids=edge.SIM_IGNORED_IDS).feed(data):
        if msg.get_msgId() == 331:
            states.append((msg.time_usec, _odometry_state(msg.x, msg.y, msg.z, msg.q, (msg.vx, msg.vy, msg.vz),
                                                          (msg.rollspeed, msg.pitchspeed, msg.yawspeed))))
    return states


def _fast_state(data: bytes):
    import numpy as np

    buf, out, t = np.zeros(4096, dtype=np.uint8), np.zeros(14), np.zeros(1, dtype=np.uint64)
    buf[:len(data)] = np.frombuffer(data, dtype=np.uint8)
    found = edge.sim_step_state(buf, len(data), edge.SIM_SKIP_TABLE, edge.ODOMETRY_OFFSETS, out, t)
    return found, ((int(t[0]), edge.vehicle_state(out)) if found == 1 else None)


@pytest.mark.compiled
def test_a_simulator_step_takes_the_compiled_path_to_the_parsers_state():
    """edge.sim_step_state (the daemon's lockstep step, one compiled call) gives the state the
    general path (FrameReader + odometry_state) gives, to the bit, for the simulator's steps
    with and without ground truth; a zero quaternion is refused (-1) as the parser's path
    refuses it."""
    import random

    rng = random.Random(4)
    for i in range(300):
        data = _sim_step_bytes(rng.randrange(256), rng, state_due=i % 3 == 0)
        found, state = _fast_state(data)
        assert found == 1 and [state] == _parsed_state(data)
    found, _ = _fast_state(_sim_step_bytes(0, rng, q=[0.0] * 4))
    assert found == -1


@pytest.mark.compiled
def test_the_compiled_path_reads_truncated_payloads_and_any_time_as_the_parser_does():
    """MAVLink 2 drops a payload's trailing zero bytes, also part-way through a field: an
    ODOMETRY whose last non-zero byte is the low byte of a subnormal yaw rate, with every later
    field zero, reads the same on both paths; so does a time_usec beyond 2^53 (exact, not
    rounded through a float)."""
    from flightctl.mavlink import wire

    tiny = 3.6e-43  # a subnormal float32 whose upper three bytes are zero
    for t in (2**53 + 1, 2**64 - 1, 7):
        data = wire.ODOMETRY.pack(3, 1, 51, t, 0, 0, 0.5, -1.0, 2.0, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.01, -0.02,
                                  tiny, [0.0] * 21, [0.0] * 21, 0, 0, 0)
        assert len(data) < 12 + wire.ODOMETRY.payload_len - 3  # truncated into the yaw rate's bytes
        found, state = _fast_state(data)
        assert found == 1 and [state] == _parsed_state(data)
        assert state[0] == t and state[1].body_rate_rad_s[2] != 0.0


@pytest.mark.compiled
def test_anything_but_one_clean_step_goes_to_the_general_parser():
    """Bytes the compiled path does not take whole (0: the daemon parses them the general way):
    a broken CRC, a cut-off frame, garbage, two steps at once, a frame the daemon reads
    (HEARTBEAT), a signed frame, no ODOMETRY at all."""
    import random

    from pymavlink.dialects.v20 import common as mavlink

    rng = random.Random(5)
    step = _sim_step_bytes(7, rng)
    broken = bytearray(step)
    broken[len(wire_hil_sensor_frame(step)) + 20] ^= 0x40  # inside the ODOMETRY payload
    heartbeat = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 1, 51))
    signed = bytearray(step)
    signed[2] = 1  # incompat flags: signed
    for data in (bytes(broken), step[:-1], b"\x00" + step, step + _sim_step_bytes(9, rng), heartbeat + step,
                 bytes(signed), step[:len(wire_hil_sensor_frame(step))]):
        assert _fast_state(data)[0] == 0


def wire_hil_sensor_frame(step: bytes) -> bytes:
    """The first frame (HIL_SENSOR) of a step's bytes."""
    return step[:12 + step[1]]


@pytest.mark.compiled
def test_the_compiled_actuator_frame_is_the_codecs_frame():
    """edge.actuator_frame (the daemon's answer to every simulator step) against
    HIL_ACTUATOR_CONTROLS packed by its codec: random commands in [0, 1], NaN and exact
    zeros (MAVLink 2 truncation), armed (mode 129) or not (all zero, mode 1), lockstep flag,
    any time_usec, any sequence number."""
    import random

    import numpy as np

    from flightctl.mavlink import wire

    rng = random.Random(6)
    values, out = edge.actuator_values(), np.zeros(edge.ACTUATOR_FRAME_BYTES, dtype=np.uint8)
    for i in range(400):
        c = [rng.choice([0.0, 1.0, math.nan, rng.random()]) for _ in range(4)]
        armed, lockstep = rng.random() < 0.7, rng.random() < 0.5
        t, seq = rng.choice([0, 7, 2**53 + 1, 2**64 - 1, rng.randrange(2**40)]), rng.randrange(256)
        n = edge.actuator_frame(*c, armed, lockstep, t, seq, 1, 1, values, edge.ACTUATOR_LAYOUT, out)
        expected = wire.HIL_ACTUATOR_CONTROLS.pack(seq, 1, 1, t, (c if armed else [0.0] * 4) + [0.0] * 12,
                                                   129 if armed else 1, 1 if lockstep else 0)
        assert bytes(out[:n]) == expected, (c, armed, lockstep, t)
