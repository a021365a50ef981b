"""tvlqr's held-setpoint gains are designed off the attitude tick (the issue: "keep
design-time work (LQR gains, TVLQR) off the tick").

Without a known trajectory (the service) the TVLQR schedules its gain on a grid of the held
reference's roll, pitch and thrust, one DARE per grid cell (~1.2-3 ms). Designed inside
``update`` that DARE made the tick that first flew a cell late; deferred
(``defer_held_designs``) the tick only queues the cell and flies the nearest designed cell's
gain meanwhile, and the owner designs it (``pending_designs``, ``design_held``,
``store_held``): the daemon right after the tick's actuator message in lockstep, in the
loop's default executor in real time. The service flying it (``serve --controller tvlqr``):
tests/integration/test_tvlqr_off_tick_service.py.
"""

from __future__ import annotations

import asyncio
import math
import threading

from flightctl.controllers.tvlqr import DEFAULT_R_DIAG, HELD_GRID_RAD, TVLQR
from flightctl.controllers.pipeline import build_pipeline
from flightctl.params import load_setup
from flightctl.core.types import Reference, VehicleState
from flightctl.core.rotation import quat_from_euler

SETUP = load_setup()
AF = SETUP.airframe
Q_DIAG = SETUP.params.lqr.q_diag
G = AF.gravity_m_s2
LEVEL = VehicleState((0.02, -0.01, 1.0), (0.05, 0.0, 0.0), quat_from_euler(0.01, 0.02, 0.0), (0.1, 0.0, 0.0))


def tilted(deg: float) -> Reference:
    """A held setpoint asking ``deg`` of pitch (x acceleration g tan deg)."""
    return Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (G * math.tan(math.radians(deg)), 0.0, 0.0))


def count_dares(monkeypatch) -> list[int]:
    """Count scipy's DARE solves (what a held design runs)."""
    import scipy.linalg

    calls = [0]
    solve = scipy.linalg.solve_discrete_are

    def counted(*args, **kwargs):
        calls[0] += 1
        return solve(*args, **kwargs)

    monkeypatch.setattr(scipy.linalg, "solve_discrete_are", counted)
    return calls


# --- the controller: deferred mode ------------------------------------------------------


def test_deferred_update_never_designs_and_flies_the_hover_tick_until_the_gain_is_stored(monkeypatch):
    dares = count_dares(monkeypatch)
    ctrl = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG, defer_held_designs=True)
    ref = tilted(0.0)
    ctrl.hover.update(0.0, LEVEL, ref)  # (its first call loads its compiled kernels)
    for k in range(3):  # no cell designed yet: the hover LQR's tick, the cell queued once
        got = ctrl.update(0.002 * k, LEVEL, ref)  # (20-40 us measured; a design took 1.2-3 ms)
        assert repr(got) == repr(ctrl.hover.update(0.002 * k, LEVEL, ref))
    assert dares[0] == 0 and ctrl.held_designs == 0
    (cell,) = ctrl.pending_designs()
    gains = ctrl.design_held(cell)
    assert dares[0] == 1 and ctrl.held_designs == 0  # pure: the owner stores it
    ctrl.store_held(cell, gains)
    assert ctrl.pending_designs() == () and ctrl.held_designs == 1
    # from then on the designed gain: what the inline controller flies
    inline = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    expected = inline.update(0.01, LEVEL, ref)
    assert ctrl.update(0.01, LEVEL, ref) == expected
    assert repr(expected) != repr(ctrl.hover.update(0.01, LEVEL, ref))  # not the stand-in
    assert dares[0] == 2  # the inline one


def test_while_a_cell_is_pending_the_nearest_designed_cell_flies():
    """Once any cell is designed, a new one's ticks fly the gain of the nearest designed cell
    (about the new reference's own nominal), not the hover LQR: a neighbouring cell's gain is
    within ~2 % of the right one, the hover LQR's (a CARE gain at the attitude rate, its own
    thrust rule) ~25 % off."""
    ctrl = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG, defer_held_designs=True)
    ctrl.update(0.0, LEVEL, tilted(10.0))
    (first,) = ctrl.pending_designs()
    ctrl.store_held(first, ctrl.design_held(first))
    near = tilted(10.0 + math.degrees(HELD_GRID_RAD))  # the next pitch cell
    got = ctrl.update(0.002, LEVEL, near)
    (second,) = ctrl.pending_designs()
    assert second == (first[0], first[1] + 1, first[2])
    # the stand-in is the first cell's gain about the new nominal: exactly what a controller
    # whose grid put both references in the first cell flies
    stand_in = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    stand_in._held_gains[second] = ctrl._held_gains[first]
    assert got == stand_in.update(0.002, LEVEL, near)
    ctrl.store_held(second, ctrl.design_held(second))
    assert ctrl.update(0.004, LEVEL, near) == TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG).update(0.004, LEVEL, near)
    # a cell with no stabilising solution is the hover LQR's tick, as inline
    ctrl.store_held((0, 0, 3), None)
    assert ctrl.held_design_failures == 1


def test_inline_mode_is_the_default_and_designs_in_update(monkeypatch):
    """In-process held flights without an owner (``flightctl fly --no-preview``, the tests of
    tests/unit/test_tvlqr.py) keep designing inline."""
    dares = count_dares(monkeypatch)
    ctrl = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG)
    assert ctrl.defer_held_designs is False
    ctrl.update(0.0, LEVEL, tilted(5.0))
    assert dares[0] == 1 and ctrl.held_designs == 1 and ctrl.pending_designs() == ()


def test_the_pipeline_reaches_the_designer_through_integral_action():
    """The daemon's one check per tick: ``pipeline.designer`` is the held TVLQR (inside the
    integral wrapper), None for every other controller and for a TVLQR with a trajectory."""
    from flightctl.trajectories import make_trajectory

    pipeline = build_pipeline("tvlqr", AF, SETUP.params)
    assert pipeline.designer is pipeline.controller.inner and isinstance(pipeline.designer, TVLQR)
    assert build_pipeline("tvlqr", AF, SETUP.params, make_trajectory("hover")).designer is None
    for name in ("pd", "lqr", "se3", "mpc", "luukkonen-pd", "feedback-linearization"):
        assert build_pipeline(name, AF, SETUP.params).designer is None, name


def test_design_held_runs_in_another_thread():
    """``design_held`` reads configuration only: designs of several cells in threads equal
    the same designs in the caller's thread."""
    ctrl = TVLQR(AF, None, Q_DIAG, DEFAULT_R_DIAG, defer_held_designs=True)
    cells = [(0, k, 10) for k in range(0, 24, 3)]
    results: dict = {}

    def work(cell):
        results[cell] = ctrl.design_held(cell)

    threads = [threading.Thread(target=work, args=(c,)) for c in cells]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for cell in cells:
        assert results[cell] == ctrl.design_held(cell)
    assert ctrl.held_designs == 0 and ctrl._held_gains == {}


# --- the daemon: lockstep and real time ---------------------------------------------------


def _daemon(lockstep: bool):
    from flightctl.service.daemon import Daemon, ServeOptions

    return Daemon(SETUP, ServeOptions(controller="tvlqr", lockstep=lockstep, log_dir=None))


def test_real_time_designs_in_the_executor_one_at_a_time_and_stores_between_ticks():
    """Real time: a queued cell is designed by the loop's default executor, one design in
    flight at a time, and stored by a done-callback in the loop's thread."""

    async def run():
        d = _daemon(lockstep=False)
        designer = d.loop.pipeline.designer
        designer.defer_held_designs = True
        for deg in (3.0, 6.0):
            designer.update(0.0, LEVEL, tilted(deg))
        assert len(designer.pending_designs()) == 2
        loop_thread = threading.get_ident()
        design_threads, store_threads = [], []
        design, store = designer.design_held, designer.store_held
        designer.design_held = lambda cell: (design_threads.append(threading.get_ident()), design(cell))[1]
        designer.store_held = lambda cell, gains: (store_threads.append(threading.get_ident()), store(cell, gains))[1]
        d.loop.design_off_tick(designer)
        d.loop.design_off_tick(designer)  # the next tick: the first design is still in flight
        assert store_threads == [] and len(designer.pending_designs()) == 2
        for _ in range(200):
            await asyncio.sleep(0.005)
            d.loop.design_off_tick(designer)
            if not designer.pending_designs():
                break
        assert designer.pending_designs() == () and designer.held_designs == 2
        assert len(design_threads) == 2 and loop_thread not in design_threads
        assert store_threads == [loop_thread] * 2

    asyncio.run(run())


def test_lockstep_designs_right_after_the_tick_and_a_new_pipeline_is_deferred_before_it_flies():
    """Lockstep: what the tick queued is designed synchronously after its actuator message
    (vehicle time stands still), so the next tick flies the designed gain; a pipeline swapped
    in (a parameter set) defers its designs from its first tick on."""
    d = _daemon(lockstep=True)
    pipeline = d.loop.pipeline
    order = []

    class Writer:
        def write(self, data):
            order.append("actuators")

    d.sim.writer = Writer()
    original = pipeline.designer.design_held
    pipeline.designer.design_held = lambda cell: (order.append("design"), original(cell))[1]
    state = VehicleState((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    d.commander.target = lambda now_s: tilted(4.0)  # armed, flying a tilted setpoint
    d.loop.on_sim_step(1_000_000, state)
    assert pipeline.designer.defer_held_designs
    assert order == ["actuators", "design"] and pipeline.designer.held_designs == 1
    d.loop.on_sim_step(1_002_000, state)
    assert order == ["actuators", "design", "actuators"]  # the next tick: designed already
    # a new pipeline (as a parameter set commits it, between ticks): deferred before its first tick
    d.loop.use_pipelines(build_pipeline("tvlqr", AF, SETUP.params), build_pipeline("pd", AF, SETUP.params))
    designer = d.loop.pipeline.designer
    assert not designer.defer_held_designs
    swapped = designer.design_held
    designer.design_held = lambda cell: (order.append("design"), swapped(cell))[1]
    d.loop.on_sim_step(1_004_000, state)
    assert designer.defer_held_designs and designer.held_designs == 1
    assert order[3:] == ["actuators", "design"]  # its first tick did not design: the design came after it
