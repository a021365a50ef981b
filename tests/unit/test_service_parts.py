"""The daemon's parts through their narrow hand-overs, in-process (no sockets): a PARAM_SET
swaps the control loop's pipeline bumplessly (ControlLoop.use_pipelines), and a new attitude
rate retimes the lockstep grid and its statistics (ControlLoop.set_attitude_rate)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightctl.core.types import Reference, VehicleState
from flightctl.params import load_setup
from flightctl.service.daemon import Daemon, ServeOptions
from flightctl.service.parameters import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, ParameterStore, encode_value

#: A slow motor, so the lag compensator has a state to carry (the Crazyflie's needs no lead)
SETUP = load_setup(overrides=["motor_time_constant_s=0.072"])
REFERENCE = Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), yaw_rad=0.0)
SENSOR_DT_US = 2000  # the simulator's 500 Hz sensor steps


class FakeLink:
    name = "gcs"

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent: list = []
        self.streams: dict = {}  # no telemetry streams: only what is said to it

    def send(self, msg) -> None:
        self.sent.append(msg)


class Writer:
    def __init__(self) -> None:
        self.frames = 0

    def write(self, data) -> None:
        self.frames += 1


def _daemon(controller: str = "pd") -> tuple[Daemon, FakeLink, Writer]:
    d = Daemon(SETUP, ServeOptions(controller=controller, log_dir=None))
    link, writer = FakeLink(), Writer()
    d.links.append(link)
    d.sim.writer = writer
    d.commander.target = lambda now_s: REFERENCE  # flying a position setpoint
    return d, link, writer


def _steps(d: Daemon, first: int, count: int) -> None:
    for k in range(first, first + count):
        z = 0.8 + 1e-3 * k  # below the setpoint, within the integral's engage error
        state = VehicleState((0.01, 0.0, z), (0.0, 0.0, 0.05), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        d.loop.on_sim_step(1_000_000 + k * SENSOR_DT_US, state)


def _set(d: Daemon, link: FakeLink, name: str, value) -> None:
    spec = ParameterStore.spec(name)
    param_type = MAV_PARAM_TYPE_INT32 if spec.type == "INT32" else MAV_PARAM_TYPE_REAL32
    d.dispatcher.on_message(link, link.mav.param_set_encode(1, 1, name.encode(), encode_value(spec, value), param_type))


def test_a_gain_set_swaps_the_pipeline_and_it_carries_on_the_lag_estimate_and_the_integral():
    d, link, writer = _daemon()
    _steps(d, 0, 100)
    old = d.loop.pipeline
    w_hat, integral = old.lag._w_hat, old.controller.acceleration_m_s2
    assert integral[2] > 0.0 and w_hat != (SETUP.airframe.hover_rotor_speed_rad_s,) * 4
    _set(d, link, "PD_POS_KP_Z", 14.0)
    new = d.loop.pipeline
    assert new is not old and new.controller.inner.position.gains.kp[2] == 14.0
    assert new.lag._w_hat == w_hat and new.controller.acceleration_m_s2 == integral
    assert new.last_wrench == old.last_wrench
    assert d.loop.attitude_fallback.lag._w_hat == pytest.approx((SETUP.airframe.hover_rotor_speed_rad_s,) * 4)
    frames = writer.frames
    _steps(d, 100, 5)
    assert writer.frames == frames + 5  # each step answered, by the new pipeline
    assert new.controller.acceleration_m_s2[2] > integral[2]  # integrating on from where the old one was


def test_a_new_attitude_rate_retimes_the_lockstep_grid_and_its_statistics():
    d, link, _ = _daemon()
    _steps(d, 0, 50)  # 500 Hz sensors, 500 Hz ticks: the sensor period is measured
    assert d.loop.attitude_stats.ticks == 50
    d.loop.set_attitude_rate(250.0)
    assert d.loop.attitude_hz == 250.0 and d.loop.attitude_stats.period_s == pytest.approx(0.004)
    assert d.commander.loop_rate_problem is None
    _steps(d, 50, 50)
    assert d.loop.attitude_stats.ticks == 25  # every other sensor step
    d.loop.set_attitude_rate(300.0)  # does not divide the 500 Hz sensor steps: arming is refused, and said
    assert "does not divide" in d.commander.loop_rate_problem
    assert any("does not divide" in m.text for m in link.sent if m.get_type() == "STATUSTEXT")
    assert d.loop.loop_rate_problem(250.0) is None and d.loop.loop_rate_problem(300.0)
