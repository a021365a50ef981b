"""The vehicle model controllers and planners are designed on: 12-state dynamics, its
Jacobians, differential flatness, discretisation and Riccati solutions. Pure numpy/scipy;
imports only :mod:`flightctl.core`."""
