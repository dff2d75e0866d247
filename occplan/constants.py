"""Named constants shared by every occplan component.

Facts from ``docs/data.md`` (Occ3D-nuScenes, nuScenes, VAD info
pickles) and ``docs/metrics.md``. Nothing here is configuration: these
are properties of the data format and of the nuScenes ego vehicle.
"""

from __future__ import annotations

import numpy as np

# --- Occ3D-nuScenes semantic classes -------------------------------------------------
CLASS_NAMES: tuple[str, ...] = (
    "others",  # 0
    "barrier",  # 1
    "bicycle",  # 2
    "bus",  # 3
    "car",  # 4
    "construction_vehicle",  # 5
    "motorcycle",  # 6
    "pedestrian",  # 7
    "traffic_cone",  # 8
    "trailer",  # 9
    "truck",  # 10
    "driveable_surface",  # 11
    "other_flat",  # 12
    "sidewalk",  # 13
    "terrain",  # 14
    "manmade",  # 15
    "vegetation",  # 16
    "free",  # 17
)
NUM_CLASSES = 18  # including free
NUM_SEMANTIC_CLASSES = 17  # classes 0..16 scored by mIoU (free excluded)
OTHERS = 0
BARRIER = 1
BICYCLE = 2
BUS = 3
CAR = 4
CONSTRUCTION_VEHICLE = 5
MOTORCYCLE = 6
PEDESTRIAN = 7
TRAFFIC_CONE = 8
TRAILER = 9
TRUCK = 10
DRIVEABLE_SURFACE = 11
OTHER_FLAT = 12
SIDEWALK = 13
TERRAIN = 14
MANMADE = 15
VEGETATION = 16
FREE = 17

# --- Occ3D grid (ego frame of each sample: x forward, y left, z up) ------------------
GRID_SHAPE: tuple[int, int, int] = (200, 200, 16)  # (X, Y, Z)
VOXEL_SIZE = 0.4  # [m]
GRID_MIN: tuple[float, float, float] = (-40.0, -40.0, -1.0)  # [m] lower corner
GRID_MAX: tuple[float, float, float] = (40.0, 40.0, 5.4)  # [m] upper corner

# --- Time --------------------------------------------------------------------------
KEYFRAME_DT = 0.5  # [s] nuScenes keyframes at 2 Hz
NUM_HISTORY = 5  # history frames, current included (2 s)
NUM_FUTURE = 6  # future frames (3 s)

# --- Driving command (VAD gt_ego_fut_cmd order) --------------------------------------
COMMAND_NAMES: tuple[str, ...] = ("right", "left", "straight")
CMD_RIGHT, CMD_LEFT, CMD_STRAIGHT = 0, 1, 2
COMMAND_LATERAL_THRESHOLD = 2.0  # [m] |lidar x| at step 6 beyond which a turn is declared

# --- nuScenes ego vehicle (Renault Zoe) ----------------------------------------------
EGO_LENGTH = 4.084  # [m]
EGO_WIDTH = 1.85  # [m]
EGO_WHEELBASE = 2.588  # [m]
EGO_REAR_AXLE_TO_CENTER = 1.385  # [m] box centre ahead of the rear axle (ego origin)
# Actuation limits of the vehicle: the MPC's hard bounds (controllers.VehicleLimits) and the
# kinematic-feasibility judge's (the planner plans within tighter ones, configs/planner.yaml).
EGO_MAX_STEER = 0.5  # [rad] |front wheel angle|
EGO_MAX_STEER_RATE = 0.6  # [rad/s]
EGO_MIN_ACCEL = -6.0  # [m/s^2] strongest braking
EGO_MAX_ACCEL = 2.5  # [m/s^2]
EGO_MAX_SPEED = 40.0  # [m/s] top of the speed range (highway traffic runs at 20 - 33 m/s)
EGO_STEER_RATE_SPEED = 20.0
"""[m/s] speed up to which the full steering rate is allowed; above it the bound falls as
(EGO_STEER_RATE_SPEED / v)^2, which holds the lateral jerk a steering change causes,
v^2 * steer_rate / wheelbase, at its value at this speed (about 93 m/s^3: no bound in town,
0.15 rad/s at 40 m/s). controllers.vehicle.steer_rate_bound."""
METRIC_EGO_BOX_OFFSET = 0.5  # [m] published metric: ego box centre ahead of the waypoint

# --- LIDAR_TOP extrinsics written by the synthetic generator (real nuScenes values) ---
# Lidar frame: x right, y forward, z up; ego_x = lidar_y, ego_y = -lidar_x.
LIDAR2EGO_TRANSLATION: tuple[float, float, float] = (0.943713, 0.0, 1.84023)
LIDAR2EGO_YAW = -np.pi / 2  # [rad]

# --- nuScenes lidarseg category indices (the 32-name list starting 'noise') ----------
LIDARSEG_HUMAN = range(2, 9)  # human.* = 2..8
LIDARSEG_VEHICLE = range(14, 24)  # vehicle.* = 14..23
# mmdet3d detection name -> a representative lidarseg category index
DETECTION_NAME_TO_LIDARSEG: dict[str, int] = {
    "pedestrian": 2,  # human.pedestrian.adult
    "barrier": 9,  # movable_object.barrier
    "traffic_cone": 12,  # movable_object.trafficcone
    "bicycle": 14,  # vehicle.bicycle
    "bus": 16,  # vehicle.bus.rigid
    "car": 17,  # vehicle.car
    "construction_vehicle": 18,  # vehicle.construction
    "motorcycle": 21,  # vehicle.motorcycle
    "trailer": 22,  # vehicle.trailer
    "truck": 23,  # vehicle.truck
}
DETECTION_NAMES: tuple[str, ...] = tuple(DETECTION_NAME_TO_LIDARSEG)
