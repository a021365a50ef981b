"""The attitude loop's robustness margins (flightctl.models.margins): the margin arithmetic
against a hand-computed loop, and the shipped gains over the robustness box's corners."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from flightctl.models import margins as M
from flightctl.params import load_setup

# A pure double integrator under PD, no actuator: L = (kp + kd s) / s^2 with kp = 100, kd = 10.
# |L(jw)| = 1: w^4 = kp^2 + kd^2 w^2, w^2 = (kd^2 + sqrt(kd^4 + 4 kp^2)) / 2
#   = (100 + sqrt(50000)) / 2 = 50 (1 + sqrt 5) = 100 phi (phi the golden ratio, 1.6180340):
# w_c = 10 sqrt(phi) = 12.7202 rad/s. Phase -180 + atan(kd w_c / kp) = -180 + atan(sqrt(phi)):
# PM = atan(1.27202) = 51.827 deg; the delay margin PM / w_c = 0.904557 / 12.7202 = 71.11 ms.
# No phase crossover: the gain margin is infinite.
KP, KD = 100.0, 10.0
W_C = 12.7202
PM_DEG = 51.827
DM_MS = 71.11


def test_double_integrator_pd_by_hand():
    m = M.stability_margins(M.loop_transfer(M.pd_law(KP, KD)))
    assert m.crossover_rad_s == pytest.approx(W_C, abs=1e-3)
    assert m.phase_margin_deg == pytest.approx(PM_DEG, abs=1e-3)
    assert m.delay_margin_ms == pytest.approx(DM_MS, abs=0.01)
    assert m.gain_margin_db == math.inf
    assert m.lower_gain_margin_db == -math.inf
    assert m.stable


def test_a_delay_in_the_loop_costs_its_phase_and_leaves_the_rest_of_the_delay_margin():
    # 3 ms at the same crossover (the delay does not change |L|): PM falls by w_c T
    # = 12.7202 * 0.003 rad = 2.186 deg to 49.641 deg; the margin left is 71.11 - 3 = 68.11 ms.
    m = M.stability_margins(M.loop_transfer(M.pd_law(KP, KD), delay_s=0.003))
    assert m.crossover_rad_s == pytest.approx(W_C, abs=1e-3)
    assert m.phase_margin_deg == pytest.approx(49.641, abs=1e-3)
    assert m.delay_margin_ms == pytest.approx(68.11, abs=0.01)
    # A finite gain margin now: the delay's phase reaches -180 at high frequency.
    assert 0.0 < m.gain_margin_db < math.inf


def test_a_gain_beyond_the_gain_margin_is_unstable():
    loop = M.loop_transfer(M.pd_law(KP, KD), delay_s=0.003)
    gm = M.stability_margins(loop).gain_margin_db
    below, above = 10.0 ** ((gm - 0.1) / 20.0), 10.0 ** ((gm + 0.1) / 20.0)
    assert M.stability_margins(loop * below).stable
    worse = M.stability_margins(loop * above)
    assert not worse.stable and worse.gain_margin_db < 0.0 and worse.delay_margin_ms == 0.0


def test_the_pade_delay_matches_the_exact_delay_on_a_shipped_loop():
    # pd's roll loop, converged on the slowest motor (lead to 15 ms), with exp(-sT) exact.
    law = M.pd_law(484.0, 40.0)
    act = M.actuator(0.08, 0.08, 0.015)
    pade = M.stability_margins(M.loop_transfer(law, 1.0, act, 0.003))
    w = np.geomspace(1.0, 1.0e4, 20000)
    rational = M.loop_transfer(law, 1.0, act)
    exact = control.frd(rational(1j * w) * np.exp(-1j * w * 0.003), w)
    gm, pm, _, _, _, _ = control.stability_margins(exact)
    assert pade.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert pade.gain_margin_db == pytest.approx(20.0 * math.log10(gm), abs=0.05)


def test_the_compensator_passes_a_motor_faster_than_its_target_through():
    passed = M.actuator(0.005, 0.005, 0.015)
    assert np.allclose(passed.num[0][0], [1.0]) and np.allclose(passed.den[0][0], [0.005, 1.0])
    lead = M.actuator(0.08, 0.08, 0.015)
    assert abs(lead(0.0)) == pytest.approx(1.0)
    assert abs(lead(1j * 1e5)) == pytest.approx(0.0, abs=1e-3)


def test_the_box_effectiveness_ranges():
    box = M.RobustnessBox()
    lo, hi = box.torque_effectiveness("roll")
    assert lo == pytest.approx(0.85 * 0.9 / 1.3) and hi == pytest.approx(1.15 * 1.1 / 0.7)
    lo, hi = box.torque_effectiveness("yaw")
    assert lo == pytest.approx(0.85 * 0.5 / 1.3) and hi == pytest.approx(1.15 * 6.0 / 0.7)


@pytest.fixture(scope="module")
def shipped():
    setup = load_setup()
    af, params = setup.airframe, setup.params
    return dict(laws=M.controller_laws(af, params), model_tau_s=af.motor_time_constant_s,
                tau_eff_s=params.motor_lag_effective_time_constant_s,
                delay_s=M.loop_delay_s(params.rates.attitude_hz))


CONTROLLERS = ("pd", "luukkonen_pd", "se3", "lqr", "lqr_full")


def _worst(shipped, controller, axis, case, tau_points=0):
    return M.worst_case(shipped["laws"][controller][axis], axis, case, model_tau_s=shipped["model_tau_s"],
                        tau_eff_s=shipped["tau_eff_s"], delay_s=shipped["delay_s"], tau_points=tau_points)


@pytest.mark.parametrize("axis", M.AXES)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_shipped_gains_have_positive_margins_with_converged_estimates(shipped, controller, axis):
    # Every corner, and 6 motor lags between the ends: the worst is a corner.
    w = _worst(shipped, controller, axis, "converged", tau_points=6)
    assert w.all_stable, w.unstable
    assert w.gain_margin_db > 0.0
    assert w.phase_margin_deg > 0.0
    assert w.delay_margin_ms > 0.0
    corner = _worst(shipped, controller, axis, "converged")
    assert corner.phase_margin_deg == pytest.approx(w.phase_margin_deg, abs=1e-6)


# Before the estimates converge (tau_hat the model's 0.072 s, the compensator leading it to 15 ms;
# rho_hat = 1), the corner of the fastest motor (5 ms, which the lead then over-drives) with the
# strongest torque is linearly unstable on yaw for every controller (rho 9.86: kappa x6) and on
# roll and pitch for lqr (rho 1.81); pd's, luukkonen_pd's and se3's roll and pitch (one law) keep
# 13.6 deg. The slowest motor, the published Crazyflie's neighbourhood, is stable from the first
# tick (with the 0.005 s model it was the unstable corner of every roll and pitch loop). In flight
# the lag estimate converges first (tests/unit/test_robustness_corners.py flies that corner). Measured
# (flightctl.models.margins at 3 ms of delay): the worst PM.
UNCONVERGED_UNSTABLE = {
    ("pd", "yaw"): "PM -37.8 deg at tau_p 0.005 s, rho 9.86",
    ("luukkonen_pd", "yaw"): "PM -37.8 deg at tau_p 0.005 s, rho 9.86",
    ("se3", "yaw"): "PM -37.8 deg at tau_p 0.005 s, rho 9.86",
    ("lqr", "roll"): "PM -4.5 deg at tau_p 0.005 s, rho 1.81",
    ("lqr", "pitch"): "PM -4.5 deg at tau_p 0.005 s, rho 1.81",
    ("lqr", "yaw"): "PM -24.5 deg at tau_p 0.005 s, rho 9.86",
    ("lqr_full", "roll"): "PM -4.4 deg at tau_p 0.005 s, rho 1.81",
    ("lqr_full", "pitch"): "PM -4.4 deg at tau_p 0.005 s, rho 1.81",
    ("lqr_full", "yaw"): "PM -24.5 deg at tau_p 0.005 s, rho 9.86",
}


@pytest.mark.parametrize("axis", M.AXES)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_margins_before_the_estimates_converge(shipped, request, controller, axis):
    known = UNCONVERGED_UNSTABLE.get((controller, axis))
    if known is not None:
        request.applymarker(pytest.mark.xfail(
            strict=True, reason=f"unstable before the lag estimate converges: {known}"))
    w = _worst(shipped, controller, axis, "unconverged")
    assert w.all_stable, [(c.tau_p_s, round(c.rho, 3)) for c in w.unstable]
    assert w.gain_margin_db > 0.0 and w.phase_margin_deg > 0.0 and w.delay_margin_ms > 0.0


@pytest.mark.parametrize("kp, kd, e, tau_hat, tau_p", [
    (484.0, 40.0, 1.0, 0.08, 0.08),      # pd roll, converged, slowest motor
    (484.0, 40.0, 1.807, 0.072, 0.005),  # pd roll, unconverged, its worst corner
    (900.0, 60.0, 1.807, 0.072, 0.005),  # a stiffer roll law there: unstable
    (100.0, 20.0, 0.327, 0.072, 0.08),   # a yaw loop, unconverged, weakest torque
])
def test_the_one_and_a_half_tick_delay_matches_the_sampled_loop(kp, kd, e, tau_hat, tau_p):
    # The exact sampled loop (hold, the compensator as it runs, one tick of computation)
    # against the continuous loop with 1.5 ticks of delay: within 0.5 dB, 2 deg, 0.5 ms (or 1 %).
    sampled = M.stability_margins(M.discrete_loop_transfer(kp, kd, e, tau_hat, tau_p, 0.015, 0.002, 1))
    continuous = M.corner_margins(M.pd_law(kp, kd), M.Corner(tau_p, e, tau_hat, 1.0), 0.015, 0.003)
    assert sampled.stable == continuous.stable
    assert sampled.gain_margin_db == pytest.approx(continuous.gain_margin_db, abs=0.5)
    assert sampled.phase_margin_deg == pytest.approx(continuous.phase_margin_deg, abs=2.0)
    assert sampled.delay_margin_ms == pytest.approx(continuous.delay_margin_ms, abs=0.5, rel=0.01)


def test_margins_uses_the_controllers_own_gains():
    from flightctl.controllers.registry import make_controller

    setup = load_setup()
    af, params = setup.airframe, setup.params
    lqr = make_controller("lqr", af, params, None)
    lqr = getattr(lqr, "inner", lqr)
    k = M.lqr_gain_matrix(af, params.lqr, params.rates.attitude_hz)
    np.testing.assert_allclose(k, lqr.gain_matrix, rtol=1e-9)
    laws = M.controller_laws(af, params)
    roll = laws["lqr"]["roll"]
    assert roll.num[0][0][-1] == pytest.approx(k[1, 3] / af.inertia_kg_m2[0])
    assert roll.num[0][0][0] == pytest.approx(k[1, 9] / af.inertia_kg_m2[0])
    pd_yaw = laws["pd"]["yaw"]
    np.testing.assert_allclose(pd_yaw.num[0][0], [params.pd_attitude.kd[2], params.pd_attitude.kp[2]])
