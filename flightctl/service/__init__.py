"""The MAVLink offboard service: the commander (pure logic), the MAVLink edge, and the daemon's
parts (clock, control loop, simulator link, UDP links and dispatch, telemetry, parameter
protocol, FTP), wired by ``daemon.py``."""
