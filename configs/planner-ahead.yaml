# Planner cost maps that reach 120 m ahead instead of the grid's 40 m (what 40 m/s covers
# in the 3 s horizon): beyond the current frame's +-40 m only the future frames (GT for the
# oracle, the forecast otherwise), each placed by its pose, fill them. For every source an
# option (the default gives 120 m to the gt source only, planner.gt_x_range): docs/mpc.md
# "Beyond the grid" and docs/eval_history.md "Cost maps 120 m ahead" say what it changes.
#   occplan eval --data-root D --planner-config configs/planner-ahead.yaml --out O
costmap:
  x_range: [-40.0, 120.0]  # [m] planning frame (x forward)
