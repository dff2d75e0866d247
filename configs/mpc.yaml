# MPC refinement of the learned trajectory (controllers.MPCConfig); every key optional,
# defaults shown. Load with occplan.config.load_config(controllers.MPCConfig, "configs/mpc.yaml").
# Frames: planning frame = current EGO frame (x forward, y left), rear-axle poses. SI units.
horizon: 3.0            # [s] planning horizon (the 6 learned waypoints at 0.5 s)
dt: 0.1                 # [s] internal step, 0.1 .. 0.25; horizon must be a multiple of it
safety_margin: 0.1      # [m] hard clearance beyond the disc radius (L1 slack-penalised)
clearance_buffer: 0.6   # [m] soft clearance beyond the disc radius (quadratic penalty inside it)
fallback_decel: 6.0     # [m/s^2] braking of the fallback plan (<= -limits.min_accel)
brake_above_slack: .inf # [m] a plan with more clearance slack is replaced by braking (off)
lookahead_time: 0.6     # [s] pure-pursuit look-ahead of the reference tracker (initial guess, fallback)
min_lookahead: 2.0      # [m] minimum pure-pursuit look-ahead distance
protocol_box: false     # also keep the published metric's axis-aligned ego box clear (hard
                        # clearance only; the planner's default_mpc_config turns it on)
limits:                 # nuScenes Renault Zoe
  wheelbase: 2.588          # [m]
  length: 4.084             # [m] collision box
  width: 1.85               # [m] collision box
  rear_axle_to_center: 1.385  # [m] box centre ahead of the rear axle
  max_steer: 0.5            # [rad] |front wheel angle|
  max_steer_rate: 0.6       # [rad/s]
  min_accel: -6.0           # [m/s^2]
  max_accel: 2.5            # [m/s^2]
  min_speed: 0.0            # [m/s] no reversing
  max_speed: 20.0           # [m/s]
  max_lateral_accel: 4.0    # [m/s^2] soft limit on v^2 tan(steer) / L
  hard_lateral_accel: 4.5   # [m/s^2] hard limit on |v^2 tan(steer) / L| (.inf: none)
  num_discs: 3              # discs covering the box (>= 3): radius 1.149 m for the Zoe
weights:                # running terms are integrals over time (per second)
  position: 10.0        # [1/(m^2 s)] position tracking
  yaw: 1.0              # [1/(rad^2 s)] heading tracking
  speed: 0.5            # [s/m^2] speed tracking
  terminal: 5.0         # [1/m^2] final position tracking
  accel: 0.05           # acceleration effort
  steer_rate: 0.5       # steering-rate effort
  jerk: 0.01            # (accel change / dt)^2
  steer_accel: 0.02     # (steering-rate change / dt)^2
  lateral: 5.0          # lateral acceleration beyond its soft limit, squared
  clearance: 20.0       # clearance below radius + clearance_buffer, squared
  offroad: 10.0         # disc centre outside the drivable area [m], squared
  slack: 200.0          # [1/m] L1 weight of the hard-clearance slack
osqp:                   # SQP on OSQP
  max_iterations: 8     # QP solves at most (0 forces the fallback)
  trust_position: 3.0   # [m] initial trust radius on x, y
  trust_yaw: 0.5        # [rad] initial trust radius on yaw
  trust_shrink: 0.5     # radius factor after a rejected step
  tolerance: 0.01       # stop when the cost decrease < tolerance * cost + cost_tolerance
  cost_tolerance: 0.05
  qp_max_iter: 150      # ADMM iterations per QP (inexact is fine: steps are checked)
  qp_eps: 0.001         # OSQP eps_abs = eps_rel
  qp_rho: 0.1           # OSQP initial ADMM step (adaptive)
  qp_scaling: 2         # OSQP Ruiz equilibration passes (redone on every QP update)
  time_limit: 0.2       # [s] wall time per solve, checked between QPs (null: iterations only;
                        # occplan eval / ablate use null so tables do not depend on load)
casadi:                 # IPOPT on per-step cubic B-spline windows of the SDF / off-road distance
  max_iterations: 60    # IPOPT max_iter (0 forces the fallback)
  time_limit: 0.5       # [s] IPOPT max_wall_time (null: max_iterations only; eval uses null)
  tolerance: 0.0001     # IPOPT tol (acceptable_tol is 10x)
  spline_cells: [16, 16]  # nodes (x, y) of each step's window
  spline_resolution: 0.8  # [m] node spacing
  exact_hessian: true   # false: L-BFGS
  compile: auto         # NLP functions as C, built once by the system compiler and cached; never: interpreted
