# Seed 001's PD tables (tables 2 and 3 of the course report), for reproducing its result.
# An overlay of gains.yaml: it holds only the keys it changes, every other key is gains.yaml's
# (docs/parameters.md, "Overlays"). The position gains are seed 001's table 2, which
# gains.yaml keeps exactly. This preset does not fly: tests/unit/test_seed_gains.py pins that
# (linear and nonlinear) and pins the seed's numbers of both tables.

base: gains.yaml

integral:
  ki: [0.0, 0.0, 0.0]    # 1/s^3 per axis x y z; off: seed 001 has no integral term

pd:
  # Attitude: seed 001 table 3, exactly. Its roll/pitch loop (5.5 rad/s) is slower than the
  # position loop it serves, so the cascade is unstable (poles 0.55 +- 5.6j).
  attitude_kp: [30.0, 30.0, 20.0]     # seed 001 table 3, exactly
  attitude_kd: [15.0, 15.0, 18.0]     # seed 001 table 3, exactly
