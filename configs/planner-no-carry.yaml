# The forecast without the dynamic carry (occplan.dynamic_carry), on +-40 m maps: the
# planner's forecast before the carry became the default (docs/costmap.md "Dynamic carry").
#   occplan eval --data-root D --planner-config configs/planner-no-carry.yaml --out O
dynamic_carry:
  enabled: false
forecast_x_range: null
