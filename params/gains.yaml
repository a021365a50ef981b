# Flight-control parameters: the tuned defaults that fly (see README "Gains").
# Loaded and validated by flightctl.params.load_flight_params. Units: SI; gains per axis.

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

pd:                    # cascaded PD (seed 001 structure)
  position_kp: [17.0, 17.0, 12.0]   # 1/s^2: seed 001 table 2, kept exactly
  position_kd: [16.4, 16.4, 10.0]   # 1/s:   seed 001 table 2, kept exactly
  position_ki: [0.0, 0.0, 0.0]      # 1/s^3: off, as in the seeds (integral windup, seed 000); anti-windup when on
  integral_limit_m_s2: 2.0
  # Attitude: seed 001 table 3 (30/30/20, 15/15/18) sits below its own position loop and
  # cannot fly (README "Why the seed 001 table diverges"). These put the attitude loop
  # well above the position loop: roll/pitch natural frequency 22 rad/s.
  attitude_kp: [484.0, 484.0, 100.0]  # 1/s^2
  attitude_kd: [40.0, 40.0, 20.0]     # 1/s

luukkonen_pd:          # seed 000 PD (Luukkonen 2011 sec. 4 and 5); our tuning for the Crazyflie
  position_kp: [17.0, 17.0, 12.0]   # 1/s^2
  position_kd: [16.4, 16.4, 10.0]   # 1/s
  position_kdd: [1.0, 1.0, 1.0]     # acceleration feed-forward weight
  attitude_kp: [484.0, 484.0, 100.0]
  attitude_kd: [40.0, 40.0, 20.0]

lqr:                   # LQR on the hover linearisation (seed 000 eq. 4)
  # State weights in seed 000 order: x y z roll pitch yaw vx vy vz roll_rate pitch_rate yaw_rate.
  q_diag: [5.0e-5, 5.0e-5, 0.013, 3.3e-5, 3.3e-5, 8.4e-6, 1.6e-5, 1.6e-5, 0.001, 1.0e-7, 1.0e-7, 5.0e-8]
  r_diag: [0.1, 1.0, 1.0, 1.0]      # seed 001 R = diag(0.1, 1, 1, 1), kept exactly
  discrete: false                   # true: dlqr at the attitude rate (seed 001's discrete form)
  max_position_error_m: 1.0         # position error clamp keeping the linear model valid
