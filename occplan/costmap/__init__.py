"""Occupancy cost maps for the MPC (issue 6, "Cost maps").

Public API::

    from occplan.costmap import CostMapConfig, CostMaps, build_costmaps

    maps = build_costmaps(occ, poses, CostMapConfig())  # occ (K, X, Y, Z) uint8, poses (K, 4, 4)
    sdf, grad = maps.lookup(t, xy)                      # (M,), (M, 2) at t (M,) [s], xy (M, 2) [m]
    d_off = maps.offroad(t, xy)                         # (M,) [m], > 0 off the drivable area

``docs/costmap.md`` explains frames, the SDF convention, the time rule and speed.
"""

from occplan.costmap.build import bev_masks, build_costmaps, padded_bev_codes, warp_bev
from occplan.costmap.config import TIME_RULES, CostMapConfig
from occplan.costmap.distance import grid_gradient, signed_distance
from occplan.costmap.maps import CostMaps
from occplan.costmap.smooth import SdfGrid, sdf_grid, window_nodes

__all__ = [
    "TIME_RULES",
    "CostMapConfig",
    "CostMaps",
    "SdfGrid",
    "bev_masks",
    "build_costmaps",
    "grid_gradient",
    "padded_bev_codes",
    "sdf_grid",
    "signed_distance",
    "warp_bev",
    "window_nodes",
]
