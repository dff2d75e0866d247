"""Arc-length parameterised 2-D polylines in the global frame (x east, y north) [m].

A :class:`Path` is the reference line that a vehicle, a lane or a pedestrian
follows; positions off the line are given by a lateral offset ``d`` [m],
positive to the LEFT of the direction of travel.
"""

from __future__ import annotations

import numpy as np

from occplan.geometry import wrap_angle

SAMPLE_SPACING = 0.5  # [m] spacing of the polyline points built below


class Path:
    """A polyline (M, 2) [m] with cumulative arc length ``s`` (M,) [m] and heading (M,) [rad]."""

    def __init__(self, points: np.ndarray) -> None:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
            raise ValueError(f"Path needs (M>=2, 2) points, got {points.shape}")
        seg = np.diff(points, axis=0)
        keep = np.concatenate([[True], np.linalg.norm(seg, axis=1) > 1e-9])
        self.points = points[keep]
        seg = np.diff(self.points, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length = float(self.s[-1])
        seg_yaw = np.arctan2(seg[:, 1], seg[:, 0])
        self._seg_yaw = seg_yaw
        self._seg = seg
        self._seg_len = seg_len
        # heading at points: mean of adjacent segments (unwrapped), curvature = d(yaw)/ds
        yaw_u = np.unwrap(seg_yaw)
        mid = np.concatenate([[yaw_u[0]], 0.5 * (yaw_u[1:] + yaw_u[:-1]), [yaw_u[-1]]])
        self.yaw = mid
        self.curvature = np.gradient(mid, self.s)  # [1/m], left turns positive

    def pose(self, s, d=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Global (x, y, yaw) of arc length ``s`` [m] at lateral offset ``d`` [m] (broadcast)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        d = np.asarray(d, dtype=np.float64)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        yaw = np.interp(s, self.s, self.yaw)
        return x - np.sin(yaw) * d, y + np.cos(yaw) * d, wrap_angle(yaw)

    def curvature_at(self, s) -> np.ndarray:
        """Curvature [1/m] of the line at arc length ``s``."""
        return np.interp(s, self.s, self.curvature)

    def project(
        self, xy: np.ndarray, s_min: float = -np.inf, s_max: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length s (P,), signed lateral offset d (P,) [m], path heading (P,) of points (P, 2).

        Only segments overlapping arc lengths [s_min, s_max] are searched.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        m0 = max(0, int(np.searchsorted(self.s, s_min)) - 1)
        m1 = min(len(self._seg), int(np.searchsorted(self.s, s_max)) + 1)
        if m1 <= m0:
            m0, m1 = 0, len(self._seg)
        pts, seg, seg_len = self.points[m0:m1], self._seg[m0:m1], self._seg_len[m0:m1]
        rel = xy[:, None, :] - pts[None, :, :]  # (P, M', 2)
        u = (rel[..., 0] * seg[:, 0] + rel[..., 1] * seg[:, 1]) / seg_len**2
        u = np.clip(u, 0.0, 1.0)
        fx = pts[None, :, 0] + u * seg[None, :, 0]
        fy = pts[None, :, 1] + u * seg[None, :, 1]
        dist2 = (xy[:, None, 0] - fx) ** 2 + (xy[:, None, 1] - fy) ** 2
        m = np.argmin(dist2, axis=1)
        p = np.arange(len(xy))
        s = self.s[m0 + m] + u[p, m] * seg_len[m]
        yaw = self._seg_yaw[m0 + m]
        r = xy - np.stack([fx[p, m], fy[p, m]], axis=1)
        d = -np.sin(yaw) * r[:, 0] + np.cos(yaw) * r[:, 1]
        return s, d, yaw

    def offset(self, d: float) -> Path:
        """The parallel line at lateral offset ``d`` [m] (valid while |d| < radius of curvature)."""
        x, y, _ = self.pose(self.s, d)
        return Path(np.stack([x, y], axis=1))

    def reversed(self) -> Path:
        return Path(self.points[::-1].copy())


def straight(start: np.ndarray, heading: float, length: float) -> np.ndarray:
    """Points (M, 2) of a straight line [m] from ``start`` along ``heading`` [rad]."""
    n = max(2, int(np.ceil(length / SAMPLE_SPACING)) + 1)
    t = np.linspace(0.0, length, n)
    return np.asarray(start)[None, :] + t[:, None] * np.array([np.cos(heading), np.sin(heading)])


def arc(start: np.ndarray, heading: float, radius: float, angle: float) -> np.ndarray:
    """Points (M, 2) of a circular arc [m]: signed ``angle`` [rad] (> 0 turns left)."""
    n = max(2, int(np.ceil(abs(angle) * radius / SAMPLE_SPACING)) + 1)
    sign = 1.0 if angle >= 0 else -1.0
    centre = np.asarray(start) + sign * radius * np.array([-np.sin(heading), np.cos(heading)])
    phi0 = heading - sign * np.pi / 2
    phi = phi0 + np.linspace(0.0, angle, n)
    return centre[None, :] + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)


def join(*parts: np.ndarray) -> np.ndarray:
    """Concatenate point runs that start where the previous one ends."""
    out = [parts[0]]
    for p in parts[1:]:
        out.append(p[1:])
    return np.concatenate(out, axis=0)


def fillet_path(
    p_in: np.ndarray,
    heading_in: float,
    corner: np.ndarray,
    heading_out: float,
    radius: float,
    length_out: float,
) -> np.ndarray:
    """Straight from ``p_in`` towards ``corner``, a tangent arc of ``radius``, then straight.

    The incoming line passes through ``p_in`` along ``heading_in``; the outgoing line
    leaves ``corner`` along ``heading_out``. Returns points (M, 2) [m].
    """
    turn = float(wrap_angle(heading_out - heading_in))
    tangent = radius * np.tan(abs(turn) / 2)
    d_in = np.array([np.cos(heading_in), np.sin(heading_in)])
    a = np.asarray(corner) - tangent * d_in
    approach = float(np.dot(a - np.asarray(p_in), d_in))
    if approach <= 0:
        raise ValueError("fillet: the corner is too close to the start for this radius")
    seg1 = straight(p_in, heading_in, approach)
    seg2 = arc(seg1[-1], heading_in, radius, turn)
    seg3 = straight(seg2[-1], heading_out, length_out)
    return join(seg1, seg2, seg3)
