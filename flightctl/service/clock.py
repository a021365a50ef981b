"""The vehicle clock: the daemon's one time base, driven by the simulator's sensor stamps.

Each sensor step's ``time_usec`` sets it (:meth:`VehicleClock.advance`); a simulator that
reconnects starts its own clock again, and the vehicle clock carries on from where it was
(:meth:`VehicleClock.carry_on`), so stamps, timeouts and the flight log never go back.
"""

from __future__ import annotations

import time


class VehicleClock:
    """Vehicle time in seconds (``now_s``) and whole microseconds (``boot_us``), and the
    simulator's own stamp of the step being answered (``sim_time_usec``)."""

    def __init__(self, lockstep: bool) -> None:
        self.lockstep = lockstep
        self.now_s = 0.0
        self.boot_us = 0  # the vehicle clock (us): monotonic across simulator reconnects
        self.sim_time_usec = 0  # the simulator's own clock, echoed in HIL_ACTUATOR_CONTROLS
        self._offset_s = 0.0  # now_s = offset + (sim us - base) * 1e-6
        self._base_us: int | None = 0

    def advance(self, time_usec: int) -> float:
        """A sensor step stamped ``time_usec`` (the simulator's clock): the vehicle time now."""
        base_us = self._base_us
        if base_us is None:  # the first step after a reconnect: the vehicle clock carries on
            self._base_us = base_us = time_usec
        self.sim_time_usec = time_usec
        self.now_s = now_s = self._offset_s + (time_usec - base_us) * 1e-6
        self.boot_us = round(now_s * 1e6)
        return now_s

    def carry_on(self, step_s: float) -> None:
        """The simulator reconnected: its next step is one ``step_s`` after the last one seen."""
        self._offset_s, self._base_us = self.now_s + step_s, None

    def time_boot_ms(self) -> int:
        # from the integer vehicle clock: int(now_s * 1000) read 1 ms low for ~29 % of
        # milliseconds (a float clock), which moved a client's samples across the helix's
        # velocity step at T (the bimodal MAVLink-vs-in-process agreement)
        return self.boot_us // 1000

    def log_time_ns(self) -> int:
        """The flight log's clock: sim time in lockstep, wall time in real time."""
        return self.boot_us * 1000 if self.lockstep else time.time_ns()
