# Seed 001 exactly: tables 2 and 3 of the course report, for reproducing its result.
# This preset does not fly (README "Why the seed 001 table diverges"); tests/test_seed_gains.py pins that.

rates_hz:
  physics: 1000        # plant integration (RK4); crazyflie-firmware main loop RATE_MAIN_LOOP 1000 Hz
  attitude: 500        # attitude + rate loop; crazyflie-firmware ATTITUDE_RATE 500 Hz
  position: 100        # position loop; crazyflie-firmware POSITION_RATE 100 Hz

tilt_max_deg: 35.0     # tilt cone for the position loops (PX4 MPC_TILTMAX_AIR default 45; tighter for a 30 g vehicle)

motor_lag_compensation:
  # Lead through an internal first-order motor model (flightctl.pipeline.MotorLagCompensator):
  # the rotors approach a new command with this time constant instead of the motor's own.
  # 0 disables. Ineffective (pass-through) when the airframe's motor is already faster.
  effective_time_constant_s: 0.015

integral:              # integral action for every controller (flightctl.controllers.integral)
  ki: [0.0, 0.0, 0.0]    # 1/s^3 per axis x y z; off: seed 001 has no integral term
  limit_m_s2: 3.0                   # anti-windup clamp on the integral's acceleration (~30 % of g)
  engage_error_m: 0.3               # integral separation: integrate only within this position error

pd:                    # cascaded PD (seed 001 structure)
  position_kp: [17.0, 17.0, 12.0]   # 1/s^2: seed 001 table 2, kept exactly
  position_kd: [16.4, 16.4, 10.0]   # 1/s:   seed 001 table 2, kept exactly
  # Attitude: seed 001 table 3, exactly. Its roll/pitch loop (5.5 rad/s) is slower than the
  # position loop it serves, so the cascade is unstable.
  attitude_kp: [30.0, 30.0, 20.0]     # seed 001 table 3, exactly
  attitude_kd: [15.0, 15.0, 18.0]     # seed 001 table 3, exactly

luukkonen_pd:          # seed 000 PD (Luukkonen 2011 sec. 4 and 5); the seeds give no Crazyflie gains, these are ours
  position_kp: [30.0, 30.0, 20.0]   # 1/s^2
  position_kd: [11.0, 11.0, 9.0]    # 1/s
  position_kdd: [1.0, 1.0, 1.0]     # acceleration feed-forward weight (seed's K_DD)
  attitude_kp: [900.0, 900.0, 100.0]  # 1/s^2, Euler-angle PD
  attitude_kd: [60.0, 60.0, 20.0]     # 1/s

se3:                   # geometric tracking on SE(3) (Lee, Leok, McClamroch, CDC 2010); not in the seeds
  kx: [40.0, 40.0, 20.0]            # 1/s^2, times the mass
  kv: [12.0, 12.0, 9.0]             # 1/s, times the mass
  kR: [900.0, 900.0, 100.0]         # 1/s^2, times the inertia; stable with 0.005-0.072 s motors
  kOmega: [60.0, 60.0, 20.0]        # 1/s, times the inertia

lqr:                   # LQR on the hover linearisation (seed 000 eq. 4)
  # State weights in seed 000 order: x y z roll pitch yaw vx vy vz roll_rate pitch_rate yaw_rate.
  # Chosen (Bryson-style, then tuned in simulation over motor lags 0.005-0.072 s) against the
  # seed's R: with R = 1 on torques of ~1e-5 N m, angle weights ~1e-5 and rate weights ~1e-7
  # put the attitude loop near 20-30 rad/s. The rate weights are raised (K_rate / K_angle
  # 0.065 s) until a large-angle recovery survives the slowest motor (0.072 s): when the
  # rotors saturate the lag compensation can do nothing and a stiffer loop limit-cycles.
  # Position ~3-4 rad/s, well damped (1 m step: no overshoot, 2 % settling ~0.9 s).
  q_diag: [8.0e-4, 8.0e-4, 0.013, 1.6e-5, 1.6e-5, 8.4e-6, 1.6e-5, 1.6e-5, 0.001, 3.0e-7, 3.0e-7, 5.0e-8]
  r_diag: [0.1, 1.0, 1.0, 1.0]      # seed 001 R = diag(0.1, 1, 1, 1), kept exactly
  discrete: false                   # true: dlqr at the attitude rate (seed 001's discrete form)
  max_position_error_m: 1.0         # position error clamp keeping the linear model valid
