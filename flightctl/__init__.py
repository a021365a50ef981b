"""flightctl: a MAVLink offboard flight-control stack for a Crazyflie-class quadrotor."""

__version__ = "0.1.0"
