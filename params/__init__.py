"""The default parameter files (YAML): airframe, gains and their presets, the obstacle scenario.

Shipped as the package ``flightctl.defaults`` and found with :mod:`importlib.resources`, so a
regular install flies from any folder.
"""
