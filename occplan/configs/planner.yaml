# The planner's defaults: exactly what `occplan eval`, `occplan demo` and
# `Planner.from_pretrained` run. The code loads this file
# (occplan.planner.default_planner_config / default_mpc_config); `--planner-config` and
# `--mpc-config` files override keys of it. Frames: cost maps and MPC work in the current
# EGO frame (x forward, y left, rear-axle poses); SI units. Why each value: docs/mpc.md,
# docs/costmap.md; the measurements behind them: docs/benchmarks.md.
planner:                  # occplan.planner.PlannerConfig
  mode_margin: 1.0        # [m] clearance below which a disc is penalised when modes are scored by cost
  mode_offroad_weight: 1.0  # [1] weight of the discs' off-road distance in the mode score
  trajectory_rule: arc    # world-model displacements -> waypoints: arc (turned) | sum (the reference's)
  forecast_decode: band   # decode the cost maps' height band only (same plans, less work) | full
  reference: learned      # what the MPC refines: learned (the learned plan) | candidates (the best
                          # of a PDM-Closed-style candidate set on the cost maps, docs/mpc.md)
  candidates:             # occplan.proposals.CandidateConfig (reference: candidates)
    lateral_offsets: [-1.0, 0.0, 1.0]  # [m] sideways shifts of each path (left > 0)
    speed_scales: [0.0, 0.4, 0.7, 1.0]  # target speeds / current speed (0: brake to a stop)
    paths: [learned, cv]  # proposals along the learned plan's and the constant-velocity path
    switch_margin: 0.4    # [1] the learned plan is kept unless a candidate scores this much more
  costmap:                # occplan.costmap.CostMapConfig (component defaults: configs/costmap.yaml)
    obstacle_classes: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]  # hard obstacles in the height band
    drivable_classes: [11]  # driveable_surface
    z_min: -1.0           # [m] height band of both masks (voxel centres, each frame's ego frame)
    z_max: 2.0
    resolution: 0.4       # [m] BEV cell
    x_range: [-40.0, 40.0]  # [m] planning-frame extent; [-40, 120] (configs/planner-ahead.yaml)
                          # reaches what 40 m/s covers in 3 s, filled by the future frames only
                          # (an option: docs/mpc.md "Beyond the grid")
    y_range: [-40.0, 40.0]
    time_rule: nearest    # MPC step times between forecast frames: nearest | union
    sdf_clip: 3.0         # [m] SDF saturation: clears the MPC's hard (1.55 m) and soft (2.0 m) radii
    source_grid_min: [-40.0, -40.0, -1.0]  # input Occ3D grid
    source_voxel_size: 0.4
  gt_x_range: [-40.0, 120.0]  # [m] x extent of the gt source's maps (null: costmap.x_range):
                          # the GT future frames are real and show the oracle what lies
                          # ahead up to 120 m (docs/mpc.md "Beyond the grid")
  forecast_x_range: [-40.0, 120.0]  # [m] x extent of the forecast source's maps (null:
                          # costmap.x_range): 120 m ahead, where past the observed 40 m only
                          # the carried objects stand (dynamic_carry.beyond_view, docs/costmap.md)
  gt_protocol_margin: 0.35  # [m] on gt the MPC's protocol box also covers itself shifted
                          # this much left, where the metric's 0.5 m cells overhang it by up
                          # to 0.58 m; more would conflict with a truck in the next lane
                          # (null: the MPC's own; docs/mpc.md "Protocol box")
  forecast_gate:          # occplan.costmap.gating.ForecastGateConfig (forecast source only)
    enabled: true         # drop forecast obstacles no observed object could reach
    shape_margin: 0.6     # [m] slack on an object's extent
    static_tolerance: 0.45  # [m] a cell with a previous one this close is static
    max_accel: 2.0        # [m/s^2] acceleration an object may add to its observed motion
    max_speed: 15.0       # [m/s] speed bound of a moving cell
  sampling:               # occplan.planner.SampledPlanningConfig (forecast source only)
    enabled: false        # true: plan on K sampled futures (risk-aware maps, docs/costmap.md)
    num_samples: 4        # K (sample 0 is the argmax rollout, the MPC's reference)
    temperature: 1.0      # code-logit temperature of samples 1 .. K-1
    top_k: null           # null: draw among all codes
    seed: 0               # the same seed, the same samples
    threshold: 0.5        # occupancy probability from which a cell is a hard obstacle
    calibration: null     # the probability: null, the share; shipped (or a file, occplan calibrate)
  road:                   # occplan.costmap.road.RoadConfig: what the MPC's off-road term measures
    observed: false       # true: the observed frame's road (drivable or obstacle columns), every step
    margin: 0.0           # [m] disc centres this close to the road edge already count as off-road
  static_world:           # occplan.static_world.StaticWorldConfig
    enabled: true         # carry the current frame's static classes into the forecast
    classes: [1, 8, 15, 16]  # barrier, traffic_cone, manmade, vegetation
  dynamic_carry:          # occplan.dynamic_carry.DynamicCarryConfig (forecast source only)
    enabled: true         # carry the moving objects of the last two history frames in
    groups: [vehicle, pedestrian, two_wheeler]  # class groups carried
    vehicle_max_speed: 40.0     # [m/s] matching gate: the fastest plausible vehicle
    pedestrian_max_speed: 4.0   # [m/s] ... pedestrian
    two_wheeler_max_speed: 15.0 # [m/s] ... bicycle / motorcycle
    lateral_speed: 2.0    # [m/s] ... across an elongated object's long axis (a lane change)
    match_margin: 1.0     # [m] slack on the gate (a centroid moves as the visible part does)
    still_speed: 0.5      # [m/s] slower matched objects are still
    unmatched_hold: 3.0   # [s] unmatched objects stay where they are this long (0: dropped)
    beyond_view: carried  # past the observed +-40 m keep: carried (only them) | forecast (+ model's)
    z_min: -1.0           # [m] height band of the columns that define objects
    z_max: 2.0
mpc:                      # controllers.MPCConfig
  horizon: 3.0            # [s] the 6 learned waypoints at 0.5 s
  dt: 0.1                 # [s] internal step
  safety_margin: 0.4      # [m] hard clearance beyond the footprint discs: one BEV cell
  clearance_buffer: 0.85  # [m] soft clearance beyond the discs (>= safety_margin)
  fallback_decel: 5.0     # [m/s^2] braking of the fallback plan, within the planning limits
  brake_above_slack: .inf # [m] a plan with more clearance slack is replaced by braking (off)
  lookahead_time: 0.6     # [s] pure-pursuit look-ahead of the reference tracker
  min_lookahead: 2.0      # [m]
  protocol_box: true      # also keep the published metric's axis-aligned ego box clear
  protocol_margin: 0.0    # [m] ... and that box shifted this much left (a second disc row);
                          # the gt source's: planner.gt_protocol_margin
  limits:                 # controllers.VehicleLimits: the vehicle (geometry, steering rate,
                          # speeds) is occplan.constants'; the planner plans within tighter
                          # bounds so that a plan judged from its 0.5 s waypoints stays within
                          # the vehicle's (max_steer 0.5 rad, accel -6.0 .. 2.5 m/s^2)
    max_steer: 0.45       # [rad]
    min_accel: -5.0       # [m/s^2]
    max_accel: 1.8        # [m/s^2]
    max_lateral_accel: 3.3  # [m/s^2] soft limit
    max_speed: 40.0       # [m/s] top of the speed range (highway traffic: 20 - 33 m/s)
    steer_rate_speed: 20.0  # [m/s] above it |steer rate| <= 0.6 rad/s * (20 / v)^2 (docs/mpc.md)
  weights:                # running terms are integrals over time (per second)
    position: 10.0        # [1/(m^2 s)] position tracking
    yaw: 1.0              # [1/(rad^2 s)] heading tracking
    speed: 0.5            # [s/m^2] speed tracking
    terminal: 5.0         # [1/m^2] final position tracking
    accel: 0.05           # acceleration effort
    steer_rate: 0.5       # steering-rate effort
    jerk: 0.01            # (accel change / dt)^2
    steer_accel: 0.02     # (steering-rate change / dt)^2
    lateral: 50.0         # lateral acceleration beyond its soft limit, squared (stiff: the judge)
    clearance: 20.0       # clearance below radius + clearance_buffer, squared
    offroad: 10.0         # disc centre outside the drivable area [m], squared
    slack: 200.0          # [1/m] L1 weight of the hard-clearance slack
    along_scale: 1.0      # [1] factor on the along-path part of position tracking (sim: 0.2)
  osqp:                   # SQP on OSQP
    max_iterations: 12    # QP solves at most (the stiff lateral weight needs more than 8)
    trust_position: 3.0   # [m] initial trust radius on x, y
    trust_yaw: 0.5        # [rad] initial trust radius on yaw
    trust_shrink: 0.5     # radius factor after a rejected step
    tolerance: 0.01       # stop when the cost decrease < tolerance * cost + cost_tolerance
    cost_tolerance: 0.05
    qp_max_iter: 150      # ADMM iterations per QP
    qp_eps: 0.001         # OSQP eps_abs = eps_rel
    qp_rho: 0.1           # OSQP initial ADMM step (adaptive)
    qp_scaling: 2         # OSQP Ruiz equilibration passes
    time_limit: null      # [s] wall time per solve, checked between QPs; null: iterations
                          # only, so a plan does not depend on the machine's load (a
                          # real-time caller sets one, e.g. 0.2)
  casadi:                 # IPOPT on per-step cubic B-spline windows of the SDF / off-road distance
    max_iterations: 100   # IPOPT max_iter
    time_limit: null      # [s] IPOPT max_wall_time; null: iterations only (real time: e.g. 0.5)
    tolerance: 0.0001     # IPOPT tol (acceptable_tol is 10x)
    spline_cells: [16, 16]  # nodes (x, y) of each step's window
    spline_resolution: 0.8  # [m] node spacing
    exact_hessian: true   # false: L-BFGS
    compile: auto         # NLP functions as C, built once and cached; never: interpreted
