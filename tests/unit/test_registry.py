"""The controller table: everything that names a controller derives from it, and a controller
registered from outside the package flies like a shipped one."""

from __future__ import annotations

import pytest

from flightctl.cli import build_parser
from flightctl.controllers import registry
from flightctl.controllers.base import attitude_error, limit_tilt, thrust_vector_attitude
from flightctl.controllers.registry import REGISTRY, ControllerSpec, make_controller, register, unregister
from flightctl.core.airframe import Airframe
from flightctl.core.types import Reference, VehicleState, Wrench
from flightctl.params import load_setup
from flightctl.service import parameters
from flightctl.sim.flight import fly

SETUP = load_setup()


class ToyHover:
    """A deliberately small position-and-attitude PD: the worked example of docs/architecture.md."""

    name = "toy"

    def __init__(self, airframe: Airframe, kp: float, kd: float, kp_att: float, kd_att: float, tilt_max_rad: float):
        self.airframe, self.kp, self.kd, self.kp_att, self.kd_att = airframe, kp, kd, kp_att, kd_att
        self.tilt_max_rad = tilt_max_rad

    def reset(self) -> None:
        pass

    def update(self, t_s: float, state: VehicleState, reference: Reference) -> Wrench:
        af, g = self.airframe, self.airframe.gravity_m_s2
        p, v = state.position_m, state.velocity_m_s
        pr, vr = reference.position_m or p, reference.velocity_m_s or (0.0, 0.0, 0.0)
        acc = [self.kp * (pr[i] - p[i]) + self.kd * (vr[i] - v[i]) for i in range(3)]
        fx, fy, fz, _ = limit_tilt(af.mass_kg * acc[0], af.mass_kg * acc[1], af.mass_kg * (acc[2] + g),
                                   self.tilt_max_rad, 0.1 * af.weight_n)
        q_target, _, _, b3, thrust_n = thrust_vector_attitude(fx, fy, fz, reference.yaw_rad)
        e = attitude_error(state.attitude_q, q_target)
        w = state.body_rate_rad_s
        inertia = af.inertia_kg_m2
        torque = tuple(inertia[i] * (self.kp_att * e[i] - self.kd_att * w[i]) for i in range(3))
        return Wrench(thrust_n, torque)


def _build_toy(airframe: Airframe, params, trajectory) -> ToyHover:
    return ToyHover(airframe, kp=4.0, kd=3.0, kp_att=400.0, kd_att=40.0, tilt_max_rad=params.tilt_max_rad)


@pytest.fixture
def toy():
    spec = register(ControllerSpec("toy", 99, None, _build_toy, "a toy position PD (tests)"))
    yield spec
    unregister("toy")


def test_a_registered_controller_flies_and_is_offered_by_the_command_line(toy):
    result = fly("toy", "hover", setup=SETUP, start_offset_m=(0.2, -0.1, 0.1), duration_s=6.0)
    metrics = result.metrics()
    assert metrics["exit_status"] == "complete" and metrics["controller"] == "toy"
    # From 0.245 m off the hover point a 2 rad/s position loop (kp 4, kd 3) has settled to
    # well under a centimetre after 6 s; it never went further than where it started.
    assert metrics["final_err_m"] < 0.005
    assert metrics["max_err_m"] < 0.26
    fly_parser = build_parser()._subparsers._group_actions[0].choices["fly"]
    choices = next(a.choices for a in fly_parser._actions if "--controller" in a.option_strings)
    assert "toy" in choices


def test_a_name_or_ctrl_sel_is_registered_once():
    lqr = REGISTRY["lqr"]
    with pytest.raises(ValueError, match="registered already"):
        register(ControllerSpec("lqr", 50, lqr.section, lqr.build, "again"))
    with pytest.raises(ValueError, match="CTRL_SEL 2 is 'lqr'"):
        register(ControllerSpec("lqr-again", 2, lqr.section, lqr.build, "again"))


def test_an_unknown_controller_is_named_with_the_choices():
    with pytest.raises(ValueError, match=r"unknown controller 'pid'; choose one of pd, luukkonen-pd, lqr"):
        make_controller("pid", SETUP.airframe, SETUP.params)


def test_the_service_derives_ctrl_sel_and_its_lists_from_the_table():
    """CTRL_SEL's values are the rows' ctrl_sel (append-only: saved parameter files keep
    selecting the same controller), and the service's lists are the rows' flags."""
    assert parameters.CONTROLLER_CHOICES == ("pd", "luukkonen-pd", "lqr", "se3", "mpc", "feedback-linearization",
                                             "tvlqr", "nmpc")
    assert {n: REGISTRY[n].ctrl_sel for n in parameters.CONTROLLER_CHOICES} == {
        n: i for i, n in enumerate(parameters.CONTROLLER_CHOICES)}
    assert set(parameters.DESIGNED_OFF_TICK) == {"lqr", "tvlqr", "mpc", "nmpc"}
    assert set(parameters.LQR_USERS) == {"lqr", "tvlqr", "mpc", "nmpc"}
    assert set(parameters.LOCKSTEP_ONLY) == {"nmpc"}
    ctrl_sel = parameters.PARAMETERS[parameters.ParameterStore.index_of("CTRL_SEL")]
    assert ctrl_sel.description.endswith("6 tvlqr, 7 nmpc") and ctrl_sel.maximum == 7
    assert registry.controller_names()[:3] == ("pd", "luukkonen-pd", "lqr")
