"""What the simulated vehicle's sensors read: plant state in, MAVLink field values out.

Pure math, no I/O. Inputs follow :mod:`flightctl.core.rotation` (world ENU z up, body FLU,
quaternion body to world); outputs are in MAVLink's NED / FRD, converted only through
:mod:`flightctl.core.frames`. Each ``*_fields`` function returns a NamedTuple whose fields are
the arguments of the matching pymavlink ``*_encode`` method after ``time_usec``, in order,
so the caller writes ``mav.hil_sensor_encode(time_usec, *hil_sensor_fields(...))``.

* HIL_SENSOR (107): accelerometer (specific force, m/s^2), gyro (rad/s), magnetometer
  (gauss), barometer (hPa, m, degC), all FRD; ``fields_updated`` ACCEL | GYRO | MAG | BARO.
* ODOMETRY (331): LOCAL_NED position, NED attitude, body-FRD velocity and rates.
* HIL_STATE_QUATERNION (115): ground truth in PX4's integer units (degE7, mm, cm/s, mG).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from flightctl.mavlink import wire
from flightctl.core.frames import attitude_ned_from_enu, body_vector, swap_attitude, world_vector
from flightctl.core.jit import kernel
from sim_bridge.plant import PlantState, Quadrotor, Wind, specific_force
from flightctl.core.rotation import Quat, Vec3, quat_conjugate, rotate
from flightctl.mavlink.wire import pack_frame

#: Earth magnetic field in NED (gauss): 0.21 G north, 0.42 G down (about Zurich, PX4's SITL home).
EARTH_FIELD_NED_GAUSS: Vec3 = (0.21, 0.0, 0.42)
#: HIL_SENSOR_UPDATED_FLAGS: ACCEL 0x007 | GYRO 0x038 | MAG 0x1C0 | BARO 0x1A00 (abs pressure,
#: pressure altitude, temperature). A group counts only when all its bits are set.
FIELDS_UPDATED = 0x007 | 0x038 | 0x1C0 | 0x1A00  # 0x1BFF
#: ISA sea level: 1013.25 hPa, 15 degC, lapse 6.5 K/km; p = p0 (1 - 2.25577e-5 h)^5.25588.
ISA_P0_HPA = 1013.25
ISA_T0_C = 15.0
ISA_LAPSE_K_PER_M = 0.0065
ISA_K = 2.25577e-5
ISA_EXPONENT = 5.25588
#: Standard gravity, the "G" of MAVLink's mG.
ONE_G_M_S2 = 9.80665
#: Flat-earth conversion radius (WGS-84 equatorial), as PX4's SITL map projection.
EARTH_RADIUS_M = 6378137.0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_MOCAP = 6
#: MAVLink: a NaN first element marks a covariance as unknown.
UNKNOWN_COVARIANCE: tuple[float, ...] = (math.nan,) + (0.0,) * 20
ODOMETRY_QUALITY = 100  # percent: ground truth

_INT16_MIN, _INT16_MAX = -32768, 32767
_UINT16_MAX = 65535


@dataclass(frozen=True)
class Home:
    """Geodetic position of the local origin. Default: PX4's SITL home (Zurich)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0


@dataclass
class SensorNoise:
    """Zero-mean Gaussian noise on the gyro and the accelerometer, per axis, seeded.

    The draws come from one ``random.Random`` in a fixed order (gyro x, y, z, then
    accelerometer x, y, z, each step). :meth:`at_step` seeds it from ``seed`` and the step's
    sim time, so a step's noise depends on nothing else: a lockstep run is the same however
    long the simulator ran before the autopilot connected or answered (drawn in sequence,
    the noise followed the count of steps sent, which the connection's timing sets). A zero
    std draws nothing.
    """

    gyro_std_rad_s: float = 0.0
    accel_std_m_s2: float = 0.0
    seed: int = 0
    _rng: random.Random = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("gyro_std_rad_s", "accel_std_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {value})")
        self._rng = random.Random(self.seed)

    def at_step(self, time_usec: int) -> None:
        """The draws from here on are those of the step at ``time_usec`` (~7 us: the noise
        path is the interpreted one anyway)."""
        self._rng.seed(self.seed * 2**64 + time_usec)

    def gyro(self, v: Vec3) -> Vec3:
        return self._perturb(v, self.gyro_std_rad_s)

    def accel(self, v: Vec3) -> Vec3:
        return self._perturb(v, self.accel_std_m_s2)

    def draw_into(self, out: np.ndarray, gyro_at: int, accel_at: int) -> None:
        """This step's draws, in :meth:`gyro` then :meth:`accel`'s order, into ``out`` at the
        two offsets (three each; none for a zero std)."""
        gauss = self._rng.gauss
        std = self.gyro_std_rad_s
        if std != 0.0:
            out[gyro_at], out[gyro_at + 1], out[gyro_at + 2] = gauss(0.0, std), gauss(0.0, std), gauss(0.0, std)
        std = self.accel_std_m_s2
        if std != 0.0:
            out[accel_at], out[accel_at + 1], out[accel_at + 2] = gauss(0.0, std), gauss(0.0, std), gauss(0.0, std)

    def _perturb(self, v: Vec3, std: float) -> Vec3:
        if std == 0.0:
            return v
        gauss = self._rng.gauss
        return (v[0] + gauss(0.0, std), v[1] + gauss(0.0, std), v[2] + gauss(0.0, std))


class HilSensorFields(NamedTuple):
    xacc: float
    yacc: float
    zacc: float
    xgyro: float
    ygyro: float
    zgyro: float
    xmag: float
    ymag: float
    zmag: float
    abs_pressure: float
    diff_pressure: float
    pressure_alt: float
    temperature: float
    fields_updated: int
    id: int


class OdometryFields(NamedTuple):
    frame_id: int
    child_frame_id: int
    x: float
    y: float
    z: float
    q: list[float]
    vx: float
    vy: float
    vz: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    pose_covariance: tuple[float, ...]
    velocity_covariance: tuple[float, ...]
    reset_counter: int
    estimator_type: int
    quality: int


class HilStateQuaternionFields(NamedTuple):
    attitude_quaternion: list[float]
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    lat: int
    lon: int
    alt: int
    vx: int
    vy: int
    vz: int
    ind_airspeed: int
    true_airspeed: int
    xacc: int
    yacc: int
    zacc: int


def barometer(altitude_amsl_m: float) -> tuple[float, float, float]:
    """ISA ``(abs_pressure_hpa, pressure_alt_m, temperature_c)`` at an altitude above sea level."""
    pressure_hpa = ISA_P0_HPA * (1.0 - ISA_K * altitude_amsl_m) ** ISA_EXPONENT
    return pressure_hpa, altitude_amsl_m, ISA_T0_C - ISA_LAPSE_K_PER_M * altitude_amsl_m


def magnetometer_frd(q_ned_frd: Quat) -> Vec3:
    """The earth field (gauss) seen in the FRD body: ``R_ned_frd^T m_ned``."""
    return rotate(quat_conjugate(q_ned_frd), EARTH_FIELD_NED_GAUSS)


def hil_sensor_fields(
    state: PlantState,
    specific_force_flu_m_s2: Vec3,
    home_alt_m: float = Home.alt_m,
    noise: SensorNoise | None = None,
) -> HilSensorFields:
    """HIL_SENSOR: IMU (FRD), magnetometer (FRD), barometer at ``home_alt_m + z_up``.

    ``specific_force_flu_m_s2`` is the plant's :meth:`Quadrotor.specific_force_body_m_s2`
    (what an ideal accelerometer reads: at rest it points up, so FRD z reads -g).
    """
    acc = body_vector(specific_force_flu_m_s2)
    gyro = body_vector(state.body_rate_rad_s)
    if noise is not None:
        gyro = noise.gyro(gyro)
        acc = noise.accel(acc)
    mag = magnetometer_frd(attitude_ned_from_enu(state.attitude_q))
    pressure, pressure_alt, temperature = barometer(home_alt_m + state.position_m[2])
    return HilSensorFields(
        acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2], mag[0], mag[1], mag[2],
        pressure, 0.0, pressure_alt, temperature, FIELDS_UPDATED, 0,
    )


def odometry_fields(state: PlantState) -> OdometryFields:
    """ODOMETRY: LOCAL_NED pose, body-FRD velocity and rates, covariances unknown."""
    q = state.attitude_q
    x, y, z = world_vector(state.position_m)
    q_ned = attitude_ned_from_enu(q)
    v_frd = body_vector(rotate(quat_conjugate(q), state.velocity_m_s))  # R(q)^T v_enu, FLU -> FRD
    roll_rate, pitch_rate, yaw_rate = body_vector(state.body_rate_rad_s)
    return OdometryFields(
        MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD, x, y, z, list(q_ned), v_frd[0], v_frd[1], v_frd[2],
        roll_rate, pitch_rate, yaw_rate, UNKNOWN_COVARIANCE, UNKNOWN_COVARIANCE,
        0, MAV_ESTIMATOR_TYPE_MOCAP, ODOMETRY_QUALITY,
    )


# sensor_frames' constants (SensorStep.constants), by index: the home altitude (m), whether
# each noise is on, the wind at the step's time (ENU, m/s), then this step's noise draws
_HOME_ALT_M, _GYRO_NOISE_ON, _ACCEL_NOISE_ON, _WIND = 0, 1, 2, 3
_GYRO_DRAWS, _ACCEL_DRAWS, SENSOR_CONSTANTS_SIZE = 6, 9, 12
#: Where each message's values start in sensor_frames' value array (declared order, flattened:
#: what the codec packs): HIL_SENSOR's 16, then ODOMETRY's 61.
HIL_SENSOR_VALUES, ODOMETRY_VALUES = 0, wire.HIL_SENSOR.declared_size
SENSOR_VALUES_SIZE = wire.HIL_SENSOR.declared_size + wire.ODOMETRY.declared_size


class SensorStep:
    """Each sensor step's HIL_SENSOR and ODOMETRY frames of one plant, compiled
    (:func:`sensor_frames`): the arrays it fills, and the draws and wind it reads from Python."""

    def __init__(self, plant: Quadrotor, home_alt_m: float = Home.alt_m, noise: SensorNoise | None = None) -> None:
        self.plant = plant
        self.noise = noise if noise is not None and (noise.gyro_std_rad_s or noise.accel_std_m_s2) else None
        self._x, self._k = plant.step_arrays
        self._still_air = plant.wind == Wind()
        c = self.constants = np.zeros(SENSOR_CONSTANTS_SIZE)
        c[_HOME_ALT_M] = home_alt_m
        c[_GYRO_NOISE_ON] = noise is not None and noise.gyro_std_rad_s != 0.0
        c[_ACCEL_NOISE_ON] = noise is not None and noise.accel_std_m_s2 != 0.0
        v = self.values = np.zeros(SENSOR_VALUES_SIZE)  # the fields that never change, filled in once
        v[HIL_SENSOR_VALUES + 14] = FIELDS_UPDATED
        o = ODOMETRY_VALUES
        v[o + 1], v[o + 2] = MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD
        v[o + 16:o + 37] = UNKNOWN_COVARIANCE
        v[o + 37:o + 58] = UNKNOWN_COVARIANCE
        v[o + 59], v[o + 60] = MAV_ESTIMATOR_TYPE_MOCAP, ODOMETRY_QUALITY
        self._out = np.zeros(2 * (wire.HEADER_LEN + wire.CRC_LEN) + wire.HIL_SENSOR.payload_len
                             + wire.ODOMETRY.payload_len, dtype=np.uint8)

    @property
    def sensor_frames_arguments(self) -> tuple[np.ndarray, ...] | None:
        """:func:`sensor_frames`' arrays (state, plant constants, constants, values, the two
        layouts, the frames' buffer) for a caller that packs a step itself
        (sim_bridge.lockstep), or None where :meth:`frames` has Python to run first (noise
        draws, wind)."""
        if self.noise is not None or not self._still_air:
            return None
        return self._x, self._k, self.constants, self.values, _SENSOR_LAYOUT, _ODOMETRY_LAYOUT, self._out

    def frames(self, time_usec: int, seq: int, sysid: int, compid: int) -> bytes:
        """The two frames at the plant's current state, sequence numbers ``seq`` and ``seq + 1``."""
        c = self.constants
        if self.noise is not None:
            self.noise.at_step(time_usec)
            self.noise.draw_into(c, _GYRO_DRAWS, _ACCEL_DRAWS)
        if not self._still_air:
            plant = self.plant
            c[_WIND], c[_WIND + 1], c[_WIND + 2] = plant.wind.velocity_m_s(plant.t_s)
        n = sensor_frames(self._x, self.plant.on_ground, self._k, c, self.values, time_usec, _SENSOR_LAYOUT,
                          _ODOMETRY_LAYOUT, seq, sysid, compid, self._out)
        return self._out[:n].tobytes()


_SENSOR_LAYOUT, _ODOMETRY_LAYOUT = wire.HIL_SENSOR.layout, wire.ODOMETRY.layout


@kernel("void(float64[::1], boolean, float64[::1], float64[::1], float64[::1], uint64)")
def sensor_step_values(x, on_ground, k, c, values, time_usec):
    """HIL_SENSOR's and ODOMETRY's changing fields at the plant step state ``x`` (its
    :class:`~sim_bridge.plant.Quadrotor`'s array and constants ``k``) into ``values``
    (:attr:`SensorStep.values`; ``c`` is :attr:`SensorStep.constants`): what
    :func:`hil_sensor_fields` and :func:`odometry_fields` give, written out, exactly (a zero may
    differ in sign, as :func:`~flightctl.core.frames.swap_attitude`'s does; tests/compiled/test_wire.py).

    The frame changes of :mod:`flightctl.core.frames` are the fixed signs and permutations they
    are (``q_NED_FRD = q_ENU_NED q_ENU_FLU q_FLU_FRD`` is a constant linear map of the four
    components, :func:`~flightctl.core.frames.swap_attitude`), the rotations the rows of ``R(q)``.
    """
    px, py, pz, vx, vy, vz = x[0], x[1], x[2], x[3], x[4], x[5]
    w, qx, qy, qz, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
    fx, fy, fz = specific_force(x, on_ground, c[_WIND], c[_WIND + 1], c[_WIND + 2], k)
    ax, ay, az, gx, gy, gz = fx, -fy, -fz, p, -q, -r  # FLU -> FRD
    if c[_GYRO_NOISE_ON] != 0.0:
        gx, gy, gz = gx + c[_GYRO_DRAWS], gy + c[_GYRO_DRAWS + 1], gz + c[_GYRO_DRAWS + 2]
    if c[_ACCEL_NOISE_ON] != 0.0:
        ax, ay, az = ax + c[_ACCEL_DRAWS], ay + c[_ACCEL_DRAWS + 1], az + c[_ACCEL_DRAWS + 2]
    nw, nx, ny, nz = swap_attitude(w, qx, qy, qz)
    # magnetometer: R(q_ned)^T m_ned, m_ned = (mn, 0, md)
    mn, md = EARTH_FIELD_NED_GAUSS[0], EARTH_FIELD_NED_GAUSS[2]
    altitude = c[_HOME_ALT_M] + pz
    s = HIL_SENSOR_VALUES
    values[s] = time_usec
    values[s + 1], values[s + 2], values[s + 3], values[s + 4], values[s + 5], values[s + 6] = ax, ay, az, gx, gy, gz
    values[s + 7] = (1.0 - 2.0 * (ny * ny + nz * nz)) * mn + 2.0 * (nx * nz - nw * ny) * md
    values[s + 8] = 2.0 * (nx * ny - nw * nz) * mn + 2.0 * (ny * nz + nw * nx) * md
    values[s + 9] = 2.0 * (nx * nz + nw * ny) * mn + (1.0 - 2.0 * (nx * nx + ny * ny)) * md
    values[s + 10] = ISA_P0_HPA * (1.0 - ISA_K * altitude) ** ISA_EXPONENT
    values[s + 12] = altitude
    values[s + 13] = ISA_T0_C - ISA_LAPSE_K_PER_M * altitude
    # velocity in the body: R(q_enu)^T v_enu (FLU), then FRD
    xx, yy, zz, xy, xz, yz = qx * qx, qy * qy, qz * qz, qx * qy, qx * qz, qy * qz
    wx, wy, wz = w * qx, w * qy, w * qz
    o = ODOMETRY_VALUES
    values[o] = time_usec
    values[o + 3], values[o + 4], values[o + 5] = py, px, -pz
    values[o + 6], values[o + 7], values[o + 8], values[o + 9] = nw, nx, ny, nz
    values[o + 10] = (1.0 - 2.0 * (yy + zz)) * vx + 2.0 * (xy + wz) * vy + 2.0 * (xz - wy) * vz
    values[o + 11] = -(2.0 * (xy - wz) * vx + (1.0 - 2.0 * (xx + zz)) * vy + 2.0 * (yz + wx) * vz)
    values[o + 12] = -(2.0 * (xz + wy) * vx + 2.0 * (yz - wx) * vy + (1.0 - 2.0 * (xx + yy)) * vz)
    values[o + 13], values[o + 14], values[o + 15] = p, -q, -r


@kernel("int64(float64[::1], boolean, float64[::1], float64[::1], float64[::1], uint64, int64[:, ::1],"
        " int64[:, ::1], int64, int64, int64, uint8[::1])")
def sensor_frames(x, on_ground, k, c, values, time_usec, sensor_layout, odometry_layout, seq, sysid, compid, out):
    """One sensor step's HIL_SENSOR and ODOMETRY frames (sequence numbers ``seq``, ``seq + 1``)
    into ``out``: :func:`sensor_step_values`, then :func:`~flightctl.mavlink.wire.pack_frame` for
    each; returns their length in bytes."""
    sensor_step_values(x, on_ground, k, c, values, time_usec)
    end = pack_frame(values, HIL_SENSOR_VALUES, sensor_layout, time_usec, seq, sysid, compid, out, 0)
    return pack_frame(values, ODOMETRY_VALUES, odometry_layout, time_usec, seq + 1, sysid, compid, out, end)


def geodetic_from_ned(home: Home, north_m: float, east_m: float, down_m: float) -> tuple[int, int, int]:
    """Flat-earth ``(lat degE7, lon degE7, alt mm)`` of a NED offset from ``home``."""
    lat = home.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return round(lat * 1e7), round(lon * 1e7), round((home.alt_m - down_m) * 1000.0)


def _int16(value: float) -> int:
    v = round(value)
    return _INT16_MIN if v < _INT16_MIN else _INT16_MAX if v > _INT16_MAX else v


def hil_state_quaternion_fields(
    state: PlantState,
    specific_force_flu_m_s2: Vec3,
    home: Home = Home(),
    wind_m_s: Vec3 = (0.0, 0.0, 0.0),
) -> HilStateQuaternionFields:
    """HIL_STATE_QUATERNION: ground truth in integer units.

    Velocity NED (cm/s), airspeed ``|v - wind|`` (cm/s, indicated = true), accelerations the
    accelerometer's specific force in FRD (mG), all clamped to their integer fields.
    """
    north, east, down = world_vector(state.position_m)
    lat, lon, alt = geodetic_from_ned(home, north, east, down)
    vn, ve, vd = world_vector(state.velocity_m_s)
    vx, vy, vz = state.velocity_m_s
    airspeed = min(_UINT16_MAX, round(100.0 * math.sqrt(
        (vx - wind_m_s[0]) ** 2 + (vy - wind_m_s[1]) ** 2 + (vz - wind_m_s[2]) ** 2)))
    ax, ay, az = body_vector(specific_force_flu_m_s2)
    p, q, r = body_vector(state.body_rate_rad_s)
    mg = 1000.0 / ONE_G_M_S2
    return HilStateQuaternionFields(
        list(attitude_ned_from_enu(state.attitude_q)), p, q, r, lat, lon, alt,
        _int16(100.0 * vn), _int16(100.0 * ve), _int16(100.0 * vd), airspeed, airspeed,
        _int16(ax * mg), _int16(ay * mg), _int16(az * mg),
    )
