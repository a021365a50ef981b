"""One lockstep exchange of the simulator in one compiled call.

Each lockstep exchange is the same four stages: decode the autopilot's HIL_ACTUATOR_CONTROLS
(:func:`flightctl.mavlink.wire.actuator_controls`), turn its controls into rotor speed commands
(:meth:`Simulator.apply_controls <sim_bridge.server.Simulator.apply_controls>`), step the
plant to the next sensor step (:func:`sim_bridge.plant.run_steps`) and pack that step's
HIL_SENSOR and ODOMETRY (:func:`sim_bridge.sensors.sensor_frames`). Called one by one from
Python they cost the simulator about 19 us an exchange here, most of it the interpreter
between them; :func:`exchange` runs the four in one call, on the same arrays, and the caller
does the bookkeeping after it (tests/compiled/test_lockstep.py holds it to the stages run one by one,
byte for byte and state for state).
"""

from __future__ import annotations

import math

from flightctl.core.jit import kernel
from sim_bridge.plant import run_steps
from sim_bridge.sensors import sensor_frames
from flightctl.mavlink.wire import actuator_controls

#: exchange's results, by index in its ``result`` array
TAKEN, EXIT_CODE, ON_GROUND, FRAME_BYTES, NONFINITE = 0, 1, 2, 3, 4
RESULT_SIZE = 5


@kernel("int64(float64[::1], float64, float64[::1])")
def rotor_commands(controls, w_max, commands):
    """HIL_ACTUATOR_CONTROLS ``controls[0..3]`` (normalised speed) -> rotor speed commands
    (rad/s) into ``commands``: ``clip(u, 0, 1) * w_max``, a NaN or infinite control 0.
    Returns how many were NaN or infinite."""
    nonfinite = 0
    for i in range(4):
        u = controls[i]
        if not math.isfinite(u):
            nonfinite += 1
            commands[i] = 0.0
        else:
            commands[i] = 0.0 if u <= 0.0 else w_max if u >= 1.0 else u * w_max
    return nonfinite


@kernel("boolean(uint8[::1], int64, boolean[::1], int64[::1], float64[::1], uint64[::1], float64, float64[::1],"
        " float64[::1], float64[::1], float64[::1], int64, float64[::1], float64[::1], float64[::1], uint64,"
        " int64[:, ::1], int64[:, ::1], int64, int64, int64, uint8[::1], int64[::1])")
def exchange(buf, n, skip, offsets, controls, mode_flags, w_max, commands, x, k, air, steps, bounds, c, values,
             time_usec, sensor_layout, odometry_layout, seq, sysid, compid, out, result):
    """One exchange, when ``buf[:n]`` is one lone HIL_ACTUATOR_CONTROLS (otherwise False, and
    nothing is changed): its controls and mode/flags into ``controls`` and ``mode_flags``,
    the rotor speed commands (:func:`rotor_commands`) into ``commands``, ``steps`` plant steps on ``x`` (:func:`run_steps`, with the plant's ``k``,
    ``air``, ``bounds``) and, if all of them ran (no exit), the sensor step at ``time_usec``
    packed into ``out`` (:func:`sensor_frames`, sequence numbers ``seq`` and ``seq + 1``).
    ``result`` gets the steps taken, the exit code, the floor contact, the frames' length
    (0 after an exit) and the count of non-finite controls; True."""
    if not actuator_controls(buf, n, skip, offsets, controls, mode_flags):
        return False
    nonfinite = rotor_commands(controls, w_max, commands)
    taken, code, on_ground = run_steps(x, commands[0], commands[1], commands[2], commands[3], k, air, steps, bounds)
    result[TAKEN], result[EXIT_CODE], result[ON_GROUND], result[NONFINITE] = taken, code, on_ground, nonfinite
    result[FRAME_BYTES] = 0
    if code == 0:
        result[FRAME_BYTES] = sensor_frames(x, on_ground == 1, k, c, values, time_usec, sensor_layout,
                                            odometry_layout, seq, sysid, compid, out)
    return True
