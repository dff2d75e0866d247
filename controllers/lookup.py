"""Fused cost-map lookup for the MPC's disc centres (planning frame, metres).

The OSQP back end queries, at every iterate, the clearance SDF and the
off-road distance (values and gradients) of the same N * D disc centres at the
same times. :class:`DiscLookup` does both in one pass: the time rule's map
indices are computed once per solve (``CostMaps.frame_indices``), the bilinear
weights once per call, and the four fields are gathered with flat indices.
It reproduces :meth:`occplan.costmap.CostMaps.lookup` and
:meth:`~occplan.costmap.CostMaps.offroad_lookup` exactly (same cell-centre
convention, border clamping, +sdf_clip outside the map for the SDF, border
extension for the off-road distance, union rule = min SDF / max off-road);
``tests/test_mpc_lookup.py`` checks the agreement.
"""

from __future__ import annotations

import numpy as np

from occplan.costmap import CostMaps


class DiscLookup:
    """SDF and off-road distance of ``costmaps`` at fixed query times t (M,) [s]."""

    def __init__(self, costmaps: CostMaps, times: np.ndarray):
        self.maps = costmaps
        k, h, w = costmaps.shape
        self.h, self.w = h, w
        k0, k1 = costmaps.frame_indices(np.asarray(times, dtype=np.float64))
        self.union = costmaps.time_rule == "union" and bool(np.any(k0 != k1))
        self.base0 = k0.astype(np.intp) * (h * w)
        self.base1 = k1.astype(np.intp) * (h * w)
        self.sdf = costmaps.sdf.reshape(-1)
        self.grad = costmaps.grad.reshape(-1, 2)
        self.off = costmaps.offroad_dist.reshape(-1)
        self.off_grad = costmaps.offroad_grad.reshape(-1, 2)
        self.origin = costmaps.origin
        self.res = costmaps.resolution
        self.clip = costmaps.sdf_clip

    def __call__(self, xy: np.ndarray):
        """Points xy (M, 2) [m] -> sdf (M,), sdf grad (M, 2), offroad (M,), offroad grad (M, 2)."""
        h, w = self.h, self.w
        u = (xy[:, 0] - self.origin[0]) * (1.0 / self.res) - 0.5  # continuous cell index
        v = (xy[:, 1] - self.origin[1]) * (1.0 / self.res) - 0.5
        inside = (u >= -0.5) & (u <= h - 0.5) & (v >= -0.5) & (v <= w - 0.5)
        np.clip(u, 0.0, h - 1.0, out=u)
        np.clip(v, 0.0, w - 1.0, out=v)
        i0 = np.minimum(u.astype(np.intp), max(h - 2, 0))  # u >= 0: truncation = floor
        j0 = np.minimum(v.astype(np.intp), max(w - 2, 0))
        fu, fv = u - i0, v - j0
        di, dj = (w if h > 1 else 0), (1 if w > 1 else 0)
        gu, gv = 1.0 - fu, 1.0 - fv
        # corner weights (M, 1, 4) in the order 00, 01, 10, 11
        wts = np.stack([gu * gv, gu * fv, fu * gv, fu * fv], axis=1)[:, None, :]
        cell = i0 * w + j0
        offs = np.stack([cell, cell + dj, cell + di, cell + di + dj], axis=1)  # (M, 4)

        def gather(base):
            idx = base[:, None] + offs
            s = np.matmul(wts, self.sdf[idx][:, :, None])[:, 0, 0]
            o = np.matmul(wts, self.off[idx][:, :, None])[:, 0, 0]
            g = np.matmul(wts, self.grad[idx])[:, 0]
            og = np.matmul(wts, self.off_grad[idx])[:, 0]
            return s, g, o, og

        s, g, o, og = gather(self.base0)
        if self.union:
            s1, g1, o1, og1 = gather(self.base1)
            take = s1 < s
            s = np.where(take, s1, s)
            g = np.where(take[:, None], g1, g)
            take = o1 > o
            o = np.where(take, o1, o)
            og = np.where(take[:, None], og1, og)
        s = np.where(inside, s, self.clip)
        g[~inside] = 0.0
        return s, g, o, og
