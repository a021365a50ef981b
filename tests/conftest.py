"""Shared test setup.

The rooms: tests/unit (the math and the pure modules, in-process flights included),
tests/integration (anything that starts a process or opens a socket), tests/compiled (fast
paths held to their interpreted form or to the form they replace). Every test is marked with
its room's marker here, by folder, so a new file is marked without anyone remembering to; a
test outside its room (a process test in a mostly pure file) carries the marker by hand.

Daemons started by tests write their flight logs into a temporary directory, not into
./logs of the checkout."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
#: folder under tests/ -> the marker every test in it carries (tests/unit: none)
ROOM_MARKERS = {"integration": "integration", "compiled": "compiled"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        try:
            room = Path(item.path).resolve().relative_to(TESTS).parts[0]
        except ValueError:  # a test outside tests/ (a path given on the command line)
            continue
        marker = ROOM_MARKERS.get(room)
        if marker is not None:
            item.add_marker(marker)


@pytest.fixture(autouse=True, scope="session")
def _flight_logs_in_a_temporary_directory(tmp_path_factory):
    os.environ.setdefault("FLIGHTCTL_LOG_DIR", str(tmp_path_factory.mktemp("flight-logs")))
    yield
