# Flight-control parameters: the tuned defaults that fly (docs/controllers.md, "Gains"; every key in docs/parameters.md).
# Loaded and validated by flightctl.params.load_flight_params. Units: SI; gains per axis.

rates_hz:
  physics: 1000        # plant integration (RK4); crazyflie-firmware stabilizer_types.h RATE_MAIN_LOOP 1000 Hz
  attitude: 500        # attitude + rate loop; crazyflie-firmware stabilizer_types.h ATTITUDE_RATE 500 Hz
  position: 100        # position loop; crazyflie-firmware stabilizer_types.h POSITION_RATE 100 Hz

tilt_max_deg: 35.0     # tilt cone for the position loops (PX4 MPC_TILTMAX_AIR default 45; tighter for a 30 g vehicle)

motor_lag_compensation:
  # Lead through an internal first-order motor model (flightctl.controllers.pipeline.MotorLagCompensator):
  # the rotors approach a new command with this time constant instead of the motor's own.
  # 0 disables. Ineffective (pass-through) when the airframe's motor is already faster.
  effective_time_constant_s: 0.015

actuator_estimation:   # what the airframe file may have wrong, measured in flight (flightctl.controllers.actuator_estimation)
  # A bank of first-order motor models fed the commands actually sent; the one whose predicted
  # angular acceleration fits the measured best is the motor lag the compensator leads for, and the
  # fitted scales divide the commanded thrust and torques. Published Crazyflie motor lags span
  # 0.005-0.08 s (params/crazyflie.yaml); a lead for the wrong one loses every controller.
  enabled: true
  min_time_constant_s: 0.004   # the bank's candidates, log-spaced: below the fastest published motor
  max_time_constant_s: 0.2     # and above the slowest (0.08 s) with room to report beyond it
  fit_window_s: 1.0            # forgetting time of the lag and torque fits: a second of manoeuvring
  thrust_window_s: 0.1         # of the thrust fit: thrust is excited at every tick (it holds the weight)
  lowpass_hz: 40.0             # on measured and predicted accelerations alike (finite differences of 500 Hz states)
  max_scale: 12.0              # effectiveness estimates within [1/12, 12]: yaw spans 0.3-10 over the robustness box

integral:              # integral action for every controller (flightctl.controllers.integral)
  ki: [0.0, 0.0, 15.0]   # 1/s^3 per axis x y z; z only: carries weight errors (mass +20 % costs ~16 cm without it); 15 < Kd_z Kp_z of every controller (LQR equivalent 5.9 * 12 = 71) keeps z stable
  limit_m_s2: 3.0                   # anti-windup clamp on the integral's acceleration (~30 % of g)
  engage_error_m: 0.3               # integral separation: integrate only within this position error
  hold_when_saturated: true         # conditional integration (PX4's anti-reset windup does the like): no integrating while the rotors saturate

pd:                    # cascaded PD (seed 001 structure)
  position_kp: [17.0, 17.0, 12.0]   # 1/s^2: seed 001 table 2, kept exactly
  position_kd: [16.4, 16.4, 10.0]   # 1/s:   seed 001 table 2, kept exactly
  # Attitude: seed 001 table 3 (30/30/20, 15/15/18) sits below its own position loop and
  # cannot fly (docs/controllers.md, "Why seed 001's exact table cannot fly"). These put the attitude loop
  # well above the position loop: roll/pitch natural frequency 22 rad/s.
  attitude_kp: [484.0, 484.0, 100.0]  # 1/s^2
  attitude_kd: [40.0, 40.0, 20.0]     # 1/s

luukkonen_pd:          # seed 000 PD (Luukkonen 2011 sec. 4 and 5); the seeds give no Crazyflie gains, these are ours
  position_kp: [30.0, 30.0, 20.0]   # 1/s^2
  position_kd: [11.0, 11.0, 9.0]    # 1/s
  position_kdd: [1.0, 1.0, 1.0]     # acceleration feed-forward weight (seed's K_DD)
  # Euler-angle PD, 1/s^2 and 1/s: the attitude loop of pd (natural frequency 22 rad/s, damping 0.91). 900 / 60
  # (30 rad/s, damping 1) flew the nominal circle at 15.5 mm against 18.7, but lost its height at the constant
  # circle's velocity steps on the heavy plant with weak, slow rotors: 358 mm RMSE at that vertex of the box, 25 mm
  # with these; margins with converged estimates 16.8 dB, 36.6 deg, 17.3 ms against 12.8 dB, 27.8 deg, 9.7 ms.
  attitude_kp: [484.0, 484.0, 100.0]
  attitude_kd: [40.0, 40.0, 20.0]

se3:                   # geometric tracking on SE(3) (Lee, Leok, McClamroch, CDC 2010); not in the seeds
  kx: [40.0, 40.0, 20.0]            # 1/s^2, times the mass
  kv: [12.0, 12.0, 9.0]             # 1/s, times the mass
  # kR, kOmega: pd's attitude loop (22 rad/s, damping 0.91). 900 / 60 flew the nominal circle at 13.7 mm against
  # 14.6, but at the box's vertex of the heavy plant with weak, slow rotors the velocity steps saturated the rotors
  # and cost 114.8 mm RMSE (21.9 with these); margins as luukkonen_pd's.
  kR: [484.0, 484.0, 100.0]         # 1/s^2, times the inertia
  kOmega: [40.0, 40.0, 20.0]        # 1/s, times the inertia

feedback_linearization: # seed 002's dynamic feedback linearization (flightctl.controllers.feedback_linearization)
  # Error polynomial (s^2 + 2 z_o w_o s + w_o^2)(s^2 + 2 z_i w_i s + w_i^2) for each of x, y, z: pole
  # placement from the actuator, where seed 002 drew random gains until A was Hurwitz. Pairs are
  # [natural frequency rad/s, damping]; damping > 0 makes each pair Hurwitz.
  position_inner_pole_pair: [20.0, 1.0]  # thrust vector: 0.3 / tau_eff (15 ms lag-compensated motor), lagged-loop damping 0.37; damping 0.8 tumbles from 2 of 33 offsets at tau 0.072 s
  position_outer_pole_pair: [8.0, 1.0]   # position: w_i / 2.5, critically damped (poles -8, -8, -20, -20); 10 rad/s loses the circle at tau 0.072 s
  yaw_pole_pair: [10.0, 1.0]             # psi'' = -20 e' - 100 e: the se3 yaw loop's 100/20
  max_speed_m_s: 2.0                     # soft cap on the position error's velocity correction: none or 5 m/s loses 4-5 of 11 2 m offsets at tau 0.072 s, 3 m/s holds; 2 keeps margin
  min_thrust_weight_fraction: 0.3        # zero-thrust singularity guard, thrust floor: at 0.1 or 0.2, 4-6 of 44 offsets (0.5-3 m) tumble with a 0.1 s motor
  max_thrust_rotor_fraction: 0.9         # thrust cap: 90 % of 4 k_f w_max, leaving torque headroom (as the compensator's clamp)

lqr:                   # LQR on the hover linearisation (seed 000 eq. 4)
  # State weights in seed 000 order: x y z roll pitch yaw vx vy vz roll_rate pitch_rate yaw_rate.
  # Chosen (Bryson-style, then tuned in simulation over motor lags 0.005-0.072 s) against the
  # seed's R: with R = 1 on torques of ~1e-5 N m, angle weights ~1e-5 and rate weights ~1e-7
  # put the attitude loop near 20-30 rad/s. The rate weights are raised (K_rate / K_angle
  # 0.065 s) until a large-angle recovery survives the 0.072 s motor (the published Crazyflie lag): when the
  # rotors saturate the lag compensation can do nothing and a stiffer loop limit-cycles.
  # Position ~3-4 rad/s, well damped (1 m step: no overshoot, 2 % settling ~0.9 s).
  q_diag: [8.0e-4, 8.0e-4, 0.013, 1.6e-5, 1.6e-5, 8.4e-6, 1.6e-5, 1.6e-5, 0.001, 3.0e-7, 3.0e-7, 5.0e-8]
  r_diag: [0.1, 1.0, 1.0, 1.0]      # seed 001 R = diag(0.1, 1, 1, 1), kept exactly
  discrete: false                   # true: dlqr at the attitude rate (seed 001's discrete form)
  max_position_error_m: 1.0         # position error clamp keeping the linear model valid

mpc:                   # linear time-varying MPC (seed 000 "MPC"; issue 5 item 2), flightctl.controllers.mpc
  rate_hz: 50                       # re-solve rate and model step dt = 1/rate (issue 5: >= 50 Hz); must divide rates_hz.attitude
  horizon_steps: 20                 # N (issue 5: about 20): 0.4 s of preview at 50 Hz
  # Q on the 12 states (seed 000 order: x y z roll pitch yaw vx vy vz roll_rate pitch_rate yaw_rate),
  # Bryson's rule (Bryson and Ho 1975, 1/max_error^2): 1 cm position, ~0.3 rad attitude,
  # ~0.3 m/s velocity, ~10 rad/s rates; the velocity is weighted lightly on purpose so the
  # preview can brake before a velocity step of the reference (docs/controllers.md, "mpc").
  state_weights: [1.0e4, 1.0e4, 1.0e4, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 0.01, 0.01, 0.01]
  rotor_thrust_weight: 1000.0       # R per rotor, 1/N^2: Bryson 1/(0.03 N)^2, a fifth of the 0.144 N range
  model_motor_lag: true             # rotor thrusts as first-order lagged states; the MPC plans the lead
  # The lag planned through. The pipeline turns the measured motor into this one (slowing a faster
  # motor, leading a slower), so the plans meet the motor they were made for. Measured on the constant
  # circle (RMSE / max error, mm; docs/results.md, "Model mismatch"): planning for 0.03 s leads an 0.08 s
  # motor into saturation (75 / 368) and loses a heavy plant with weak rotors on it (348 / 1218); 0.08 s,
  # the slowest motor of the robustness box, loses a 20 % heavier plant on a 0.005 s motor (136 / 544).
  # 0.06 s loses neither: 32 / 164 and 72 / 329 there, 11 / 73 on the slow motor, 12 / 71 nominal.
  planned_motor_time_constant_s: 0.06
  envelope_position_m: 0.15         # the linear model's reach: beyond this position error (or tilt) the hover LQR flies,
  envelope_tilt_deg: 60.0           # back to the MPC within half of both (measured: tests/unit/test_mpc.py)
  solve_time_budget_s: 0.01         # replan CPU time (s) beyond which it is late -> hover LQR until the next one; half the 20 ms period
  max_iterations: 200               # OSQP max_iter (~5 ms here); measured at most 40 in flight, 35 on re-entering the envelope
  rho: 1.0                          # OSQP's initial ADMM step: OSQP's 0.1 took 200 iterations on re-entry, 0.3 70, 1 35, 3 35, 10 230
  eps_abs: 1.0e-3                   # OSQP tolerances, OSQP's defaults (Stellato et al. 2020), on the prescaled QP (flightctl.controllers.mpc): replans
  eps_rel: 1.0e-3                   # with a rotor bound active: first input within 4e-4 N of a tight solve (1e-4: 2e-4 N), 13 iterations mean (1e-4: 18)
  unconstrained_shortcut: true      # the bound-free optimum (Riccati, exact) is the QP's when it keeps every rotor bound: OSQP solves only the replans where it does not (flightctl.controllers.mpc)

nmpc:                  # nonlinear MPC, direct multiple shooting on the quaternion model (issue 5 item 2, the CasADi option), flightctl.controllers.nmpc
  rate_hz: 50                       # solve rate and shooting interval dt = 1/rate (the LTV MPC's, issue 5: >= 50 Hz); must divide rates_hz.attitude
  horizon_steps: 20                 # N: 0.4 s of preview, the LTV MPC's (issue 5: about 20)
  rk4_substeps: 1                   # RK4 steps of the rigid body per 20 ms interval (the lag is exact): measured the same circle RMSE as 2 (7.53 mm) at half the solve time
  # Q on position, attitude (rotation vector), velocity, body rate: the LTV MPC's Bryson weights
  # (Bryson and Ho 1975), whose Euler-angle errors and rates are these to first order.
  state_weights: [1.0e4, 1.0e4, 1.0e4, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 0.01, 0.01, 0.01]
  rotor_thrust_weight: 1000.0       # R per rotor, 1/N^2: Bryson 1/(0.03 N)^2, the LTV MPC's
  planned_motor_time_constant_s: 0.08  # the slowest motor of the robustness box (mpc plans through 0.06 s: its comment says why)
  solver: fatrop                    # CasADi's structure-exploiting interior point (Vanroye et al. 2023); ipopt also works, slower (docs/results.md, "NMPC")
  max_iterations: 30                # solver iteration limit; measured at most 15 on the circles and the diamond (their start)
  envelope_position_m: 0.3          # beyond this position error (or tilt) the hover LQR flies, back within half of both:
  envelope_tilt_deg: 60.0           # from 1.4 m off a solve did not converge in 200 iterations; with 0.3 m, hover from 0.5 m and 2 m: no failure, at most 8 iterations
  tolerance: 1.0e-6                 # the solver's convergence tolerance (Fatrop's and IPOPT's default is 1e-8; commands are in N, ~0.1 N)
  solve_time_budget_s: 1.0          # CPU s beyond which a solve is late -> hover LQR until the next. In-process flights (fly, compare) wait for the solver, and a budget near the 8-22 ms solves made results machine-dependent; a real-time host would need <= 0.018 (below the 20 ms period) and a faster solve
