"""Fused cost-map lookup for the MPC's disc centres (planning frame, metres).

The back ends query, at every iterate, the clearance SDF and the off-road
distance (values and gradients) of the same N * D disc centres at the same
times. :class:`DiscLookup` does it in one compiled pass
(:func:`controllers.kernels.map_fields`): the time rule's map indices are
computed once per solve (``CostMaps.frame_indices``), and each point's six
fields come from one set of bilinear weights. It reproduces
:meth:`occplan.costmap.CostMaps.lookup` and
:meth:`~occplan.costmap.CostMaps.offroad_lookup` (same cell-centre convention,
border clamping, +sdf_clip outside the map for the SDF, border extension for
the off-road distance, union rule = min SDF / max off-road);
``tests/test_mpc.py::test_fused_lookup_matches_costmaps`` checks the agreement.
"""

from __future__ import annotations

import numpy as np

from controllers.kernels import disc_fields, map_fields, map_values
from controllers.vehicle import Footprint
from occplan.costmap import CostMaps
from occplan.errors import DataError


class DiscLookup:
    """SDF and off-road distance of ``costmaps`` at fixed query times t (M,) [s]."""

    def __init__(self, costmaps: CostMaps, times: np.ndarray):
        self.maps = costmaps
        k, h, w = costmaps.shape
        self.h, self.w = h, w
        times = np.asarray(times, dtype=np.float64)
        self.size = times.shape[0]
        k0, k1 = costmaps.frame_indices(times)
        self.union = costmaps.time_rule == "union" and bool(np.any(k0 != k1))
        self.base0 = k0.astype(np.int64) * (h * w)
        self.base1 = k1.astype(np.int64) * (h * w)
        self.sdf = np.ascontiguousarray(costmaps.sdf).reshape(-1)
        self.grad = np.ascontiguousarray(costmaps.grad).reshape(-1, 2)
        self.off = np.ascontiguousarray(costmaps.offroad_dist).reshape(-1)
        self.off_grad = np.ascontiguousarray(costmaps.offroad_grad).reshape(-1, 2)
        self.grid = np.array([*costmaps.origin, costmaps.resolution, costmaps.sdf_clip],
                             dtype=np.float64)  # fmt: skip
        self._args = (self.base0, self.base1, self.union, self.sdf, self.grad, self.off,
                      self.off_grad, h, w, self.grid)  # fmt: skip

    def fields(self, xy: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Points xy (M, 2) [m] -> fields (M, 6): sdf, sdf grad (2), offroad, offroad grad (2)."""
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        if xy.shape != (self.size, 2):
            raise DataError(f"DiscLookup: expected points ({self.size}, 2), got {xy.shape}")
        out = np.empty((self.size, 6)) if out is None else out
        return map_fields(xy, *self._args, out)

    def values(self, xy: np.ndarray) -> np.ndarray:
        """Points xy (M, 2) [m] at the first M <= size query times -> (M, 2): sdf, offroad
        (the fields without gradients)."""
        xy = np.ascontiguousarray(xy, dtype=np.float64)
        m = xy.shape[0]
        if xy.ndim != 2 or xy.shape[1] != 2 or m > self.size:
            raise DataError(f"DiscLookup: expected points (M <= {self.size}, 2), got {xy.shape}")
        return map_values(xy, self.base0[:m], self.base1[:m], self.union, self.sdf, self.off,
                          self.h, self.w, self.grid, np.empty((m, 2)))  # fmt: skip

    def disc_fields(self, states: np.ndarray, footprint: Footprint,
                    out: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """Fields (N*D, 6), step-major, at the ``footprint``'s disc centres
        (:meth:`~controllers.vehicle.Footprint.centers`) of states 1..N of ``states``
        (N+1, 5); the query times must be the steps' times repeated D times."""
        offsets = footprint.offsets
        if (states.shape[0] - 1) * offsets.shape[0] != self.size:
            raise DataError(
                f"DiscLookup: {states.shape[0] - 1} steps x {offsets.shape[0]} discs do not match "
                f"its {self.size} query times"
            )
        out = np.empty((self.size, 6)) if out is None else out
        return disc_fields(np.ascontiguousarray(states, dtype=np.float64), offsets,
                           footprint.shifts, *self._args, out)  # fmt: skip

    def __call__(self, xy: np.ndarray):
        """Points xy (M, 2) [m] -> sdf (M,), sdf grad (M, 2), offroad (M,), offroad grad (M, 2)."""
        f = self.fields(xy)
        return f[:, 0], f[:, 1:3], f[:, 3], f[:, 4:6]
