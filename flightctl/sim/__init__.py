"""The in-process harness: one flight with the plant and the controller in one process (runner,
flight) and the comparison of controllers over scenarios. With the launcher, the demo and the
command line, the only part of flightctl that imports sim_bridge."""
