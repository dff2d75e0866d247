# The forecast with the dynamic carry (occplan.dynamic_carry): the moving objects of the
# last two history frames carried into every forecast frame at their observed velocity,
# and forecast cost maps 120 m ahead on which, past the observed +-40 m, only those carried
# objects stand (the world model's far field is a guess). docs/costmap.md "Dynamic carry"
# says why and what it measured.
#   occplan eval --data-root D --occupancy forecast --planner-config configs/planner-carry.yaml --out O
dynamic_carry:
  enabled: true
  beyond_view: carried
forecast_x_range: [-40.0, 120.0]  # [m] planning frame (x forward)
