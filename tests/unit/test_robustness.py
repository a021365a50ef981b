"""The model-mismatch box and its search (flightctl.sim.robustness, issue 16): the unit cube maps onto the box's
bounds exactly and never touches the model; the search finds a worst case planted in a cheap stand-in for a
flight, and the lag sweep a planted onset; the lost criterion judges real flights."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from flightctl.sim import robustness as rb
from flightctl.sim.flight import fly

MODEL = rb.default_model()
CIRCLE = SimpleNamespace(name="circle-constant", trajectory="circle", profile="constant", duration_s=None,
                         start_offset_m=(0.0, 0.0, 0.0))
QUINTIC = SimpleNamespace(name="circle-quintic", trajectory="circle", profile="quintic", duration_s=None,
                          start_offset_m=(0.0, 0.0, 0.0))

#: The planted worst case: a bump of height PEAK_M above FLOOR_M at PEAK_U, of width 0.3 in the unit cube.
PEAK_U = (0.3, 0.6, 0.45, 0.7, 0.2, 0.55)
FLOOR_M, PEAK_M = 0.01, 0.03
#: Planted lost region: motors slower than this point of the τ axis.
LOST_ABOVE_U = 0.9
#: Planted lag onset of the sweep (s).
ONSET_S = 0.1


def _bump(controller, case, plant):
    u = np.asarray(rb.unit_point(MODEL, plant))
    v = FLOOR_M + PEAK_M * math.exp(-float(np.sum((u - PEAK_U) ** 2)) / (2 * 0.3**2))
    lost = "fly-away" if u[0] > LOST_ABOVE_U else None
    return rb.Judgement(v, lost, "complete" if lost is None else lost, v, v)


def _lag_cliff(controller, case, plant):
    onset = ONSET_S if controller == "slow" else 0.076  # "fast": lost inside the box, above the model's 0.072 s
    lost = "fly-away" if plant.motor_time_constant_s >= onset else None
    return rb.Judgement(0.01, lost, "complete" if lost is None else lost, 0.01, 0.01)


def test_the_unit_cube_hits_each_bound_exactly_and_never_changes_the_model():
    before = dataclasses.replace(MODEL)
    for i, dim in enumerate(rb.BOX):
        for u_i, bound in ((0.0, dim.low), (1.0, dim.high)):
            u = [0.5] * len(rb.BOX)
            u[i] = u_i
            plant = rb.plant_at(MODEL, u)
            got = getattr(plant, dim.key)
            if dim.key == "inertia_kg_m2":  # one factor for the three moments
                assert got == tuple(v * bound for v in MODEL.inertia_kg_m2)
            elif dim.relative:
                assert got == getattr(MODEL, dim.key) * bound, dim.key
            else:
                assert got == bound, dim.key
            assert rb.unit_point(MODEL, plant)[i] == pytest.approx(u_i, abs=1e-12)
            for other in dataclasses.fields(MODEL):  # fields outside the box are the model's
                if other.name not in {d.key for d in rb.BOX}:
                    assert getattr(plant, other.name) == getattr(MODEL, other.name)
    assert MODEL == before == rb.default_model()
    home = rb.unit_point(MODEL, MODEL)  # the model's own point: τ 0.072 s near the top, κ ×1 at ln 2 / ln 12
    assert home[0] == pytest.approx(math.log(0.072 / 0.005) / math.log(0.08 / 0.005))
    assert home[3] == pytest.approx(math.log(2) / math.log(12)) and home[1] == pytest.approx(0.5)
    back = rb.plant_at(MODEL, home)
    for dim in rb.BOX:
        assert np.allclose(getattr(back, dim.key), getattr(MODEL, dim.key), rtol=1e-12), dim.key
    with pytest.raises(ValueError, match="motor_time_constant_s.*1.5"):
        rb.plant_at(MODEL, [1.5] + [0.5] * 5)
    with pytest.raises(ValueError, match="6 coordinates"):
        rb.plant_at(MODEL, [0.5] * 5)


def test_the_motor_lag_is_sampled_log_uniformly():
    mid = rb.plant_at(MODEL, [0.5] * len(rb.BOX))
    assert mid.motor_time_constant_s == pytest.approx(math.sqrt(0.005 * 0.08))  # 0.02 s, the geometric mean
    assert mid.mass_kg == pytest.approx(MODEL.mass_kg)  # the linear factors' middle is the model


def test_plant_with_sets_the_plant_only_and_refuses_unknown_fields():
    plant = rb.plant_with(MODEL, {"motor_time_constant_s": 0.005})
    assert plant.motor_time_constant_s == 0.005 and MODEL.motor_time_constant_s == 0.072
    with pytest.raises(ValueError, match="'motor_tau' is not an airframe field"):
        rb.plant_with(MODEL, {"motor_tau": 0.072})


def test_the_search_finds_a_planted_worst_case():
    found = rb.search_box(["toy"], [CIRCLE], points=16, refine=2, refine_flights=60, flight=_bump, model=MODEL,
                          jobs=1)[("toy", "circle-constant")]
    worst = found.worst_flown
    sampled = max(e.judgement.value_m for e in found.flights if e.stage == "sobol" and e.judgement.lost is None)
    assert worst.stage == "refine" and sampled < worst.judgement.value_m - 1e-3  # the sample alone fell short
    assert worst.judgement.value_m == pytest.approx(FLOOR_M + PEAK_M, abs=1e-3)  # measured 0.2 mm short
    assert max(abs(a - b) for a, b in zip(worst.u, PEAK_U)) < 0.05  # measured 0.013
    # where it is, in physical units
    assert worst.plant["motor_time_constant_s"] == rb.BOX[0].value(0.0, worst.u[0])
    assert worst.plant["mass_kg"] == pytest.approx(MODEL.mass_kg * rb.BOX[1].value(1.0, worst.u[1]))
    # the planted lost corner: found, listed, and the worst case over the box is a lost flight
    assert found.lost and all(e.u[0] > LOST_ABOVE_U for e in found.lost)
    assert found.worst.judgement.lost == "fly-away" and found.worst.judgement.objective_m == rb.LOST_PENALTY_M
    assert found.mildest_lost in found.lost
    refined = [e for e in found.flights if e.stage == "refine"]
    assert found.evaluations == len(found.flights) == 16 + len(refined) and 0 < len(refined) <= 2 * 60
    assert found.nominal.u is None and found.nominal.judgement.value_m < worst.judgement.value_m


def _vertex_worst(controller, case, plant):
    """Grows with every dimension's distance from the middle, as a flight's error grows with the mismatch:
    largest at the vertex (1, 0, 1, 0, 1, 0), which the sample and a short climb from inside miss."""
    u = np.asarray(rb.unit_point(MODEL, plant))
    v = 0.01 * float(np.prod(1.0 + 2.0 * (u - 0.5) * np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])))
    return rb.Judgement(v, None, "complete", v, v)


def test_the_corners_find_a_worst_case_at_a_vertex():
    target = (1.0, 0.0, 1.0, 0.0, 1.0, 0.0)
    peak = 0.01 * 2.0**6
    found = rb.search_box(["toy"], [CIRCLE], points=16, refine=1, refine_flights=24, flight=_vertex_worst,
                          model=MODEL, jobs=1)[("toy", "circle-constant")]
    assert found.worst.judgement.value_m < 0.75 * peak  # without the vertices the search falls short (measured 56 %)
    with_corners = rb.search_box(["toy"], [CIRCLE], points=16, refine=1, refine_flights=24, corners=True,
                                 flight=_vertex_worst, model=MODEL, jobs=1)[("toy", "circle-constant")]
    worst = with_corners.worst
    assert worst.stage == "corner" and worst.u == target and worst.judgement.value_m == pytest.approx(peak)
    corners = [e for e in with_corners.flights if e.stage == "corner"]
    assert len(corners) == 2 ** len(rb.BOX) and len({e.u for e in corners}) == 2 ** len(rb.BOX)


def test_the_search_does_not_depend_on_the_number_of_processes():
    one = rb.search_box(["toy"], [CIRCLE, QUINTIC], points=8, refine=1, refine_flights=10, flight=_bump,
                        model=MODEL, jobs=1)
    two = rb.search_box(["toy"], [CIRCLE, QUINTIC], points=8, refine=1, refine_flights=10, flight=_bump,
                        model=MODEL, jobs=2)
    for key in one:
        assert one[key].flights == two[key].flights and one[key].worst == two[key].worst


def test_the_search_refuses_a_sample_that_is_not_a_power_of_two():
    with pytest.raises(ValueError, match="power of two points .got 12"):
        rb.search_box(["toy"], [CIRCLE], points=12, flight=_bump, model=MODEL, jobs=1)


def test_the_lag_sweep_finds_a_planted_onset():
    onsets = rb.lag_onset(["slow", "fast"], [CIRCLE], flight=_lag_cliff, model=MODEL, jobs=1, tol_s=0.001)
    slow, fast = onsets[("slow", "circle-constant")], onsets[("fast", "circle-constant")]
    assert slow.first_lost_s == 0.1 and slow.onset_s == pytest.approx(ONSET_S, abs=0.001)
    assert slow.last_kept_s < ONSET_S <= slow.onset_s
    # lost at the first lag of the sweep: the bisection goes down to the model's own lag
    assert fast.first_lost_s == rb.BEYOND_LAGS_S[0] and fast.onset_s == pytest.approx(0.076, abs=0.001)
    assert fast.reason == "fly-away"
    assert [lag for lag, _ in slow.flights] == sorted(lag for lag, _ in slow.flights)


def test_the_lost_criterion_on_real_flights():
    # A plant whose rotors lift a quarter of what the model's do cannot hold its weight, whatever the controller.
    weak = dataclasses.replace(MODEL, thrust_coefficient_n_s2=0.25 * MODEL.thrust_coefficient_n_s2)
    falling = fly("pd", "circle", plant_airframe=weak)
    assert falling.exit_status.value == "fly-away"
    assert rb.lost_reason(falling, CIRCLE) == "fly-away"
    assert rb.judge(falling, CIRCLE).objective_m == rb.LOST_PENALTY_M
    good = fly("pd", "circle", profile="quintic")
    judged = rb.judge(good, QUINTIC)
    assert judged.lost is None and judged.target_met is True  # measured 0.16 mm
    assert judged.value_m == good.metrics()["rmse_m"] < 0.005
    # complete, but 0.6 m off the reference: lost
    off = dataclasses.replace(good, position_m=good.position_m + np.array([0.6, 0.0, 0.0]))
    assert rb.lost_reason(off, QUINTIC) == "off the reference (0.60 m)"
    # a hover from an offset is judged beyond its offset: 0.6 m off is not lost from 2 m
    hover = SimpleNamespace(name="hover-2m", trajectory="hover", profile="constant", duration_s=5.0,
                            start_offset_m=(2.0, 0.0, 0.0))
    assert rb.lost_reason(off, hover) is None


def test_the_tables_say_lost_and_where():
    found = rb.search_box(["toy"], [CIRCLE], points=8, refine=0, flight=_bump, model=MODEL, jobs=1)
    text = "\n".join(rb.worst_case_table(found, ["toy"], "circle-constant", MODEL))
    assert "| `toy` |" in text and "τ " in text and " s, m ×" in text
    lost = "\n".join(rb.lost_table(found, ["toy"], ["circle-constant"], MODEL))
    assert ("fly-away" in lost) == bool(found[("toy", "circle-constant")].lost)
