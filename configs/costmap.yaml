# Occupancy cost maps (occplan.costmap.CostMapConfig). These are the defaults;
# every key is optional. Frames: planning frame = ego frame of the current sample
# (x forward, y left, origin at the rear axle). See docs/costmap.md.

# Class ids (Occ3D-nuScenes, 0..16) that are hard obstacles inside the height band:
# others, barrier, bicycle, bus, car, construction_vehicle, motorcycle, pedestrian,
# traffic_cone, trailer, truck. Static scenery (15 manmade, 16 vegetation) is left
# to the off-road term; add 15 and 16 here to make it a hard obstacle.
obstacle_classes: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
# Class ids whose presence in the height band makes a column drivable: driveable_surface.
drivable_classes: [11]
# [m] height band (voxel centres, each frame's ego frame) for both masks: layers 0..7.
z_min: -1.0
z_max: 2.0
# [m] output BEV cell and extent (planning frame): the Occ3D grid, 200 x 200 cells.
resolution: 0.4
x_range: [-40.0, 40.0]
y_range: [-40.0, 40.0]
# MPC step times between forecast frames: "nearest" frame, or the conservative
# "union" of the two bracketing frames.
time_rule: nearest
# [m] the SDF and the off-road distance saturate at +-sdf_clip (gradient 0 beyond).
# The planner builds its cost maps with 3.0 (configs/planner.yaml): the MPC
# refuses maps whose clip does not clear its clearance thresholds (controllers.problem).
sdf_clip: 2.0
# Input occupancy grid (each frame in its own ego frame): Occ3D-nuScenes.
source_grid_min: [-40.0, -40.0, -1.0]
source_voxel_size: 0.4
