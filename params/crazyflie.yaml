# Crazyflie 2.x airframe (SI units; body frame FLU: x forward, y left, z up).
# Every constant carries its source, and where public models disagree, what they say (docs/seeds.md; read: crazyflie-firmware 2026.08, rotorpy 3.0.0, gym-pybullet-drones 90b178a). Loaded and validated by flightctl.core.airframe.load_airframe.

mass_kg: 0.030                    # seed 001 table 1 (m = 0.03 kg), as rotorpy 3.0.0 crazyflie_params.py; crazyflie-firmware platform_defaults_cf2.h CF_MASS 0.029 (0.0325 with the thrust upgrade kit); gym-pybullet-drones cf2x.urdf 0.027
arm_length_m: 0.046               # seed 001 table 1 (l = 0.046 m), as crazyflie-firmware platform_defaults_cf2.h ARM_LENGTH 0.046f; rotorpy 3.0.0 crazyflie_params.py d = 0.043; gym-pybullet-drones cf2x.urdf arm 0.0397
inertia_kg_m2:                    # principal moments about the centre of mass
  # seed 001 table 1 prints 1.43 / 1.43 / 2.89 kg m^2: the 1e-5 factor is missing (a 30 g body
  # whose mass sits within 4.6 cm of its centre cannot exceed m l^2 = 6.3e-5 kg m^2).
  # Corrected values as rotorpy 3.0.0 crazyflie_params.py (Ixx, Iyy, Izz); gym-pybullet-drones cf2x.urdf has 1.4e-5 / 1.4e-5 / 2.17e-5.
  xx: 1.43e-5
  yy: 1.43e-5
  zz: 2.89e-5
thrust_coefficient_n_s2: 2.3e-8   # k_f, N/(rad/s)^2, as rotorpy 3.0.0 k_eta ("inferred from 14.5 g thrust at 2500 rad/s"): Bitcraze's 2015 thrust table (crazyflie-firmware docs/functional-areas/pwm-to-thrust.md, 57.9 g for 4 rotors at 23882 rpm) gives 2.27e-8; gym-pybullet-drones cf2x.urdf kf 3.16e-10 N/rpm^2 = 2.88e-8
torque_per_thrust_m: 0.005964552  # m: crazyflie-firmware src/modules/src/power_distribution_quadrotor.c thrustToTorque = 0.005964552f (releases 2022.12 to 2025.02), then THRUST2TORQUE in platform_defaults_cf2.h to 2025.12 ("value is for the legacy propellers") and still the platform_defaults.h fallback. Disagree: since 2025.12.1 platform_defaults_cf2.h THRUST2TORQUE is 0.0069929 (2.1+ propellers, its default), 0.0073509 (legacy), 0.0051649 (thrust upgrade kit); rotorpy k_m / k_eta = 0.0339; gym-pybullet-drones km / kf = 0.0251
max_rotor_speed_rad_s: 2500.0     # as rotorpy 3.0.0 rotor_speed_max: the top of Bitcraze's 2015 thrust table (23882 rpm = 2501 rad/s at 93.75 % PWM, 3.30 V); gym-pybullet-drones cf2x.urdf implies 21702 rpm = 2273 rad/s (thrust2weight 2.25)
# First-order motor lag. Published identification of the Crazyflie 2.x (brushed) motors: 0.072 s (Eschmann, Albani and Loianno 2024, arXiv 2404.07837, T_m of
# their sysid.ipynb on a Crazyflie 2.1), as rotorpy 3.0.0 crazyflie_params.py tau_m 0.072 (its hummingbird_params.py has 0.005, as its Crazyflie did before v2.1.2).
# Public models range 0.005 s to 0.15 s (learning-to-fly crazy_flie.h); Förster 2015 and Landry 2015 not read. The robustness box flies 0.005-0.08 s with the model at this default.
motor_time_constant_s: 0.072      # the identified value above (the default was 0.005 s, the Hummingbird value, until issue 16). The controllers do not rely on it: the pipeline measures the lag in flight (params/gains.yaml actuator_estimation)
layout: x                         # Crazyflie X: M1 front-right CCW, M2 back-right CW, M3 back-left CCW, M4 front-left CW
gravity_m_s2: 9.81                # seed 001 table 1, as rotorpy 3.0.0 (multirotor.py g); gym-pybullet-drones BaseAviary.py G 9.8
drag_coefficient_n_s_m: 0.0       # linear drag off by default (the seeds model none); e.g. 0.005 for drag studies
# Rotor drag (the "H force"), on by default. Rotor i whose hub moves through the air at u_i (body
# frame: the body's air-relative velocity plus w x r_i) feels F_i = -omega_i diag(k_d, k_d, k_z) u_i,
# omega_i its speed in rad/s, acting at the hub: rotorpy 3.0.0, rotorpy/vehicles/multirotor.py
# (Multirotor.compute_body_wrench, "H"). The values are rotorpy 3.0.0's
# rotorpy/vehicles/crazyflie_params.py, 'k_d': 10.2506e-07 and 'k_z': 7.553e-07, kg/rad = N per rad/s
# of rotor speed per m/s (that file's header also says "k_drag is mostly made up"). Forster 2015,
# "System Identification of the Crazyflie 2.0 Nano Quadrocopter" (ETH bachelor thesis), fits the same
# form, sum_i omega_i times K_aero times the body velocity, with K_aero = diag(9.1785e-7, 9.1785e-7,
# 10.311e-7) kg/rad (as gym-pybullet-drones' cf2x.urdf and others quote it): k_d within 12 %, k_z 27 % below.
# Faessler, Franchi and Scaramuzza, RA-L 2018, lump the four rotors into D = diag(d_x, d_y, d_z), a
# drag acceleration -R D R^T v in 1/s; here D = 4 omega_hover diag(k_d, k_d, k_z) / m with omega_hover
# = 1789 rad/s: d_x = d_y = 0.244 /s, d_z = 0.180 /s, the order of their racing quadrotor's identified
# d_x = 0.544, d_y = 0.386, d_z = 0 /s (rpg_quadrotor_control, position_controller/parameters/fpv.yaml).
# --set rotor_drag_in_plane_kg_rad=0 rotor_drag_inflow_kg_rad=0 turns it off.
rotor_drag_in_plane_kg_rad: 1.02506e-6  # k_d, kg/rad: rotorpy 3.0.0 crazyflie_params.py 'k_d'
rotor_drag_inflow_kg_rad: 7.553e-7      # k_z, kg/rad: rotorpy 3.0.0 crazyflie_params.py 'k_z'
