"""ControlPipeline.carry_state_from: a pipeline built with new parameters and swapped in
between ticks (a PARAM_SET) continues the old one's motor-lag estimate and integral, so the
rotors see no bump. Checked on numbers: a swapped-in copy flies on exactly as the pipeline
that was never swapped, and one that did not carry over does not."""

from __future__ import annotations

import dataclasses

import pytest

from flightctl.controllers.integral import IntegralAction
from flightctl.controllers.motor_lag import MotorLagCompensator
from flightctl.controllers.pipeline import build_pipeline
from flightctl.core.types import Reference, VehicleState
from flightctl.params import Rates, load_setup

#: A slow motor (72 ms: the Crazyflie's 5 ms needs no lead, and the compensator passes through)
SETUP = load_setup(overrides=["motor_time_constant_s=0.072"])
AF = SETUP.airframe
DT_S = 1.0 / SETUP.params.rates.attitude_hz
REFERENCE = Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), yaw_rad=0.0)
TICKS_BEFORE, TICKS_AFTER = 60, 40


def _state(k: int) -> VehicleState:
    """A vehicle 12-20 cm below and beside the reference (inside the integral's engage
    error) and drifting, so the integral and the lag compensator both have work to do."""
    return VehicleState((0.02 + 1e-4 * k, -0.01, 0.8 + 1e-3 * k), (0.0, 0.0, 0.05), (1.0, 0.0, 0.0, 0.0),
                        (0.0, 0.0, 0.0))


def _fly(pipeline, ticks: range) -> list[tuple[float, ...]]:
    return [pipeline.step(k * DT_S, _state(k), REFERENCE).rotor_speed_rad_s for k in ticks]


@pytest.fixture(params=["lqr", "pd"])
def controller(request):
    return request.param


def test_a_swapped_pipeline_flies_on_as_the_one_never_swapped(controller):
    """``flown`` flies 60 ticks and is replaced by a fresh build of the same parameters
    that carries its state over; ``kept`` flies all 100. The commands after the swap are the
    kept pipeline's to the bit (pd's position loop runs at the swap, as the kept one's does on
    its 100 Hz grid); a fresh build that carries nothing over flies other commands."""
    flown, kept, fresh = (build_pipeline(controller, AF, SETUP.params) for _ in range(3))
    assert isinstance(flown.controller, IntegralAction) and flown.lag.enabled  # the defaults: both at work
    _fly(flown, range(TICKS_BEFORE))
    _fly(kept, range(TICKS_BEFORE))
    integral = flown.controller.acceleration_m_s2
    assert integral[2] > 0.0  # below the reference: the integral has built up
    swapped = build_pipeline(controller, AF, SETUP.params)
    swapped.carry_state_from(flown)
    assert swapped.controller.acceleration_m_s2 == integral
    assert swapped.last_wrench == flown.last_wrench
    after = range(TICKS_BEFORE, TICKS_BEFORE + TICKS_AFTER)
    kept_after = _fly(kept, after)
    assert _fly(swapped, after) == kept_after
    fresh_after = _fly(fresh, after)
    assert fresh_after[0] != kept_after[0] and fresh_after[-1] != kept_after[-1]


def test_new_gains_continue_the_integral_and_the_motor_estimate():
    """A swap to new gains (a stiffer z) starts from the old integral and the old rotor-speed
    estimate: its first tick integrates one tick's error onto the old integral."""
    old = build_pipeline("lqr", AF, SETUP.params)
    _fly(old, range(TICKS_BEFORE))
    w_hat, (ax, ay, az) = old.lag._w_hat, old.controller.acceleration_m_s2
    params = dataclasses.replace(SETUP.params, integral=dataclasses.replace(SETUP.params.integral, ki=(0.0, 0.0, 30.0)))
    new = build_pipeline("lqr", AF, params)
    new.carry_state_from(old)
    assert new.lag._w_hat == w_hat
    k = TICKS_BEFORE
    new.step(k * DT_S, _state(k), REFERENCE)
    ez = REFERENCE.position_m[2] - _state(k).position_m[2]
    assert new.controller.acceleration_m_s2[2] == pytest.approx(az + 30.0 * ez * DT_S, rel=1e-12)
    assert new.controller.acceleration_m_s2[:2] == (ax, ay)


def test_the_motor_estimate_is_carried_only_between_models_of_one_tick():
    """The lag model is discrete (decay per tick): at another attitude rate the old estimate
    is not this model's state, and the new compensator starts from hover, as built."""
    old = MotorLagCompensator(AF, 0.015, DT_S)
    old.update((1000.0, 1100.0, 1200.0, 1300.0))
    same = MotorLagCompensator(AF, 0.015, DT_S)
    same.carry_state_from(old)
    assert same._w_hat == old._w_hat and same._w_hat != MotorLagCompensator(AF, 0.015, DT_S)._w_hat
    other = MotorLagCompensator(AF, 0.015, 2 * DT_S)
    other.carry_state_from(old)
    assert other._w_hat == MotorLagCompensator(AF, 0.015, 2 * DT_S)._w_hat


def test_a_controller_without_an_integral_carries_nothing_into_one_with():
    """From a pipeline with no integral (all Ki 0) into one with: the integral starts at zero."""
    params = dataclasses.replace(SETUP.params, integral=dataclasses.replace(SETUP.params.integral, ki=(0.0, 0.0, 0.0)))
    old = build_pipeline("lqr", AF, params)
    assert not isinstance(old.controller, IntegralAction)
    _fly(old, range(TICKS_BEFORE))
    new = build_pipeline("lqr", AF, SETUP.params)
    new.carry_state_from(old)
    assert new.controller.acceleration_m_s2 == (0.0, 0.0, 0.0) and new.lag._w_hat == old.lag._w_hat


def test_rates_enter_the_lag_model():  # the guard above is what a RATE_ATT_HZ change meets
    params = dataclasses.replace(SETUP.params, rates=Rates(SETUP.params.rates.physics_hz, 250.0, 50.0))
    assert build_pipeline("lqr", AF, params).lag._decay != build_pipeline("lqr", AF, SETUP.params).lag._decay
