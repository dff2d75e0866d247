# Default ablation grid: how much does the MPC change L2 and collision against the
# raw learned plan, with forecast vs GT vs copy-paste occupancy, and CasADi vs OSQP at
# what cost in time. Every variant runs through `occplan eval` unchanged.
#   occplan ablate --grid configs/ablations/default.yaml --data-root D --infos I --out O
base:
  controllers: [learned, osqp, casadi]
  occupancy: [forecast, gt, copy]
variants:
  - name: default               # 0.1 s internal step, 3 discs, all cost terms
  - name: mode-by-cost          # command withheld: the planner picks its mode on the cost maps
    use_command: false
  - name: no-clearance-cost     # hard clearance constraint only (no soft clearance term)
    controllers: [learned, osqp]
    mpc: {weights: {clearance: 0.0}}
  - name: no-offroad-cost       # drop the off-road penalty
    controllers: [learned, osqp]
    mpc: {weights: {offroad: 0.0}}
  - name: dt-0.2                # coarser internal step
    controllers: [learned, osqp]
    mpc: {dt: 0.2}
  - name: discs-5               # finer footprint cover
    controllers: [learned, osqp]
    mpc: {limits: {num_discs: 5}}
  - name: tracking-x4           # stick closer to the learned plan
    controllers: [learned, osqp]
    mpc: {weights: {position: 40.0}}
  - name: soft-lateral-only     # no hard lateral-acceleration limit (the soft one stays)
    controllers: [learned, osqp]
    mpc: {limits: {hard_lateral_accel: .inf}}
  - name: no-protocol-box       # keep only the car's own footprint clear, not the published box
    controllers: [learned, osqp, casadi]
    mpc: {protocol_box: false}
  - name: no-forecast-gate      # forecast obstacles no observed object could reach stay in
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {forecast_gate: {enabled: false}}
  - name: no-static-world       # the world model's decoded occupancy alone (no static world carried)
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {static_world: {enabled: false}}
  - name: no-dynamic-carry      # the forecast without the observed moving objects, +-40 m maps
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {dynamic_carry: {enabled: false}, forecast_x_range: null}
  - name: union-time-rule       # conservative union of neighbouring forecast frames
    controllers: [learned, osqp]
    planner: {costmap: {time_rule: union}}
  - name: sampled-k1            # risk-aware maps of K = 1 (the argmax: equals default's forecast rows)
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {sampling: {enabled: true, num_samples: 1}}
  - name: sampled-k4            # K = 4 sampled futures (sample 0 the argmax), hard part p >= 0.5
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {sampling: {enabled: true, num_samples: 4}}
  - name: sampled-k4-calibrated # K = 4 on the shipped calibrated probability (docs/sampled_planning.md)
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {sampling: {enabled: true, num_samples: 4, calibration: shipped}}
  - name: sampled-k8            # K = 8
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {sampling: {enabled: true, num_samples: 8}}
  - name: sampled-k4-no-gate    # is the forecast gate still worth it under sampled futures?
    controllers: [learned, osqp, casadi]
    occupancy: [forecast]
    planner: {sampling: {enabled: true, num_samples: 4}, forecast_gate: {enabled: false}}
  - name: maps-ahead-120        # every source's cost maps 120 m ahead (configs/planner-ahead.yaml)
    controllers: [learned, osqp, casadi]
    occupancy: [forecast, gt]
    planner: {costmap: {x_range: [-40.0, 120.0]}}
