"""Pure building blocks every other part of flightctl (and sim_bridge) stands on: rotations and
frames, the airframe, the typed values passed between modules, the parameter-file rules and
the numba kernel helper. Imports nothing else of flightctl's."""
