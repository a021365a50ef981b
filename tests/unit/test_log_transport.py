"""The daemon -> writer-process hand-off of the flight log: ticks flattened to plain tuples
for pickling, arriving equal to what was sent, numpy scalars included."""

from __future__ import annotations

import pickle

import numpy as np

from flightctl.log.records import Tick, flat_tick, tick_from_flat
from flightctl.core.types import AttitudeTarget, Reference, VehicleState, Wrench

STATE = VehicleState((0.1, 0.2, 1.0), (0.01, -0.02, 0.03), (0.99, 0.01, 0.02, 0.03), (0.1, 0.2, -0.3))


def _tick(target, wrench) -> Tick:
    return Tick(123_000_000, STATE, target, wrench, (1000.0, 1001.0, 1002.0, 1003.0), (0.5, 0.51, 0.52, 0.53),
                False, True, "OFFBOARD", 393216, False, 1.2e-5, 3e-6, 2)


CASES = [
    _tick(Reference((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), yaw_rad=1.5), Wrench(0.3, (1e-4, -2e-4, 3e-5))),
    _tick(Reference(None, (0.5, 0.0, 0.0)), Wrench(0.3, (0.0, 0.0, 0.0))),
    _tick(AttitudeTarget((1.0, 0.0, 0.0, 0.0), 0.29, (0.1, 0.0, 0.0)), Wrench(0.29, (0.0, 0.0, 0.0))),
    _tick(None, None),  # disarmed: no target, no wrench
    _tick(Reference((0.0, 0.0, 1.0)), Wrench(np.float64(0.3), (np.float64(1e-4), 0.0, 0.0))),  # a numpy controller
]


def test_a_flattened_tick_comes_back_equal_and_of_the_same_types():
    for tick in CASES:
        back = tick_from_flat(pickle.loads(pickle.dumps(flat_tick(tick), protocol=pickle.HIGHEST_PROTOCOL)))
        assert back == tick
        assert type(back.state) is VehicleState and type(back.target) is type(tick.target)
        assert type(back.wrench) is type(tick.wrench)
        assert type(back.wrench.thrust_n if back.wrench else 0.0) is type(tick.wrench.thrust_n if tick.wrench else 0.0)


def test_the_writer_takes_flat_ticks_and_ticks_alike(tmp_path):
    from flightctl.log.reader import read_log
    from flightctl.log.writer import LogWriter

    paths = []
    for flat in (False, True):
        path = tmp_path / f"{flat}.mcap"
        writer = LogWriter(path)
        for tick in CASES:
            writer.write(("tick", flat_tick(tick) if flat else tick))
        writer.close()
        paths.append(path)
    plain, flattened = (read_log(p).messages for p in paths)
    assert plain.keys() == flattened.keys() and plain["/vehicle/state"]
    for topic in plain:
        assert [m for _, m in plain[topic]] == [m for _, m in flattened[topic]], topic
