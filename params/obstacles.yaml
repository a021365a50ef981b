# DDP obstacle course: seed 002's two-obstacle case ("3D Trajectory using DDP", Figure 1).
# World frame z up, SI units. Loaded and validated by flightctl.planning.scenario.load_scenario;
# `flightctl plan --scenario FILE` plans any file of this schema.
#
# Seed 002 names the case but prints none of its numbers (start, centres, radii, horizon): it says
# only that the trajectory ends at the origin and avoids two spheres. The numbers marked "ours" are
# chosen at Crazyflie scale so that the straight line from start to goal passes through both
# spheres off-centre (the plan must go round each, on the side of less effort) and the plan stays
# gentle enough to be tracked (measured max tilt 7 deg, speed 1.4 m/s; tests/unit/test_ddp.py).

start_m: [2.4, 1.2, 1.0]          # ours: seed 002 gives no start; 2.9 m from the goal, hovering at rest
goal_m: [0.0, 0.0, 0.0]           # seed 002 sec. 3: "the quadcopter was set to finish its trajectory at the origin"
yaw_rad: 0.0                      # seed 002 sec. 4: yaw converges to 0 (held there; no cost depends on it)
horizon_s: 4.0                    # ours: seed 002 gives no horizon; mean speed 0.7 m/s over the 2.9 m
step_s: 0.02                      # ours: DDP knot spacing (snap held per step, the path exact in between); 200 steps

# Stated clearance: the gap between the vehicle's bounding sphere and each obstacle's surface stays
# >= safety_margin_m, on the planned path and (tests/unit/test_ddp.py) on the tracked flights. The sphere's
# radius is the airframe file's arm_length_m (params/crazyflie.yaml, 0.046 m: centre to rotor hub);
# the propeller discs reach beyond the hubs by their radius and use up part of the margin.
safety_margin_m: 0.05             # ours: 5 cm: the propeller discs plus the tracked flights' error (< 5 mm, tests/unit/test_ddp.py)

obstacles:                        # spheres; seed 002 Figure 1 draws two, between start and goal
  - centre_m: [1.6, 0.85, 0.75]   # ours: 0.1 m off the start-goal line at a third of the way
    radius_m: 0.3                 # ours
  - centre_m: [0.8, 0.35, 0.25]   # ours: 0.1 m off the line on the other side, at two thirds
    radius_m: 0.25                # ours

# Cost (flightctl/planning/ddp.py docstring). Seed 002 minimises "the cost of controls and a terminal
# cost term" with no running cost on the states; its weights are not given (and its R would be for a
# 0.2 kg model), so these are ours.
weights:
  acceleration: 1.0               # ours: on int |a|^2 dt; m a is the thrust vector's deviation from hover
  jerk: 0.1                       # ours, s^2: (0.32 s)^2, jerk (~ body rate x T/m) weighed like acceleration over 0.32 s
  snap: 0.01                      # ours, s^4: (0.32 s)^4, snap (~ torque / (J m / T)); 0.32 s is 4x the slowest motor lag (0.072 s)
  terminal_position: 1.0e4        # ours: on |p_N - goal|^2; measured residual 0.3 mm
  terminal_rate: 1.0e4            # ours: on |v_N|^2 + |a_N|^2 + |j_N|^2 (arrive at rest); measured residual 0.4 mm/s
  obstacle: 1.0e4                 # ours: w_o of 1/2 w_o max(0, d_act - gap)^2 per second; measured 4.5 mm into the shell
  obstacle_buffer_m: 0.02         # ours: the penalty starts 2 cm beyond the safety margin (d_act = margin + buffer)

solver:
  max_iterations: 200             # ours: the default scenario converges in ~40
  tolerance: 1.0e-9               # ours: stop when an iteration lowers the cost by less than this fraction
  max_penalty_rounds: 3           # ours: times w_o may grow 10x if the soft penalty leaves the margin violated
