"""Bird's-eye-view drawing: occupancy, cost maps, trajectories, ego footprints.

Page orientation (every occplan BEV picture): ego **x forward points UP the
page** and ego **y left points to the LEFT**. The horizontal data axis of a
BEV ``Axes`` is therefore ego y with its limits inverted (+y on the left), the
vertical data axis is ego x; tick labels read directly in metres of the ego
frame. (OccWorld's own visualiser draws x and y transposed; this does not.)

All helpers take a matplotlib ``Axes`` and draw on it; none touches pyplot's
global state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib import colormaps, patheffects
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap
from matplotlib.patches import Polygon

from occplan.constants import (
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    FREE,
    KEYFRAME_DT,
    VOXEL_SIZE,
)
from occplan.errors import DataError
from occplan.geometry import transform_points
from occplan.viz.palette import colorize
from occplan.viz.views import TrajectoryView, as_occupancy, check_costmaps

# A path segment shorter than this [m] gives no heading (the previous one is kept).
MIN_HEADING_CHORD = 0.05
# SDF colour scale is clipped to +-this [m] when the maps carry no sdf_clip.
SDF_CLIP = 8.0
# Default share of blending toward white applied to occupancy under trajectories.
OCC_LIGHTEN = 0.5
# Automatic BEV window: margin around the drawn trajectories and smallest half side [m].
WINDOW_MARGIN = 10.0
WINDOW_MIN_HALF = 16.0


# --- occupancy --------------------------------------------------------------------


def bev_semantics(occ: np.ndarray) -> np.ndarray:
    """Top-most non-free class of every (x, y) column.

    Args:
        occ: (X, Y, Z) uint8 class ids 0..17, ego frame (axis 2 = z up).

    Returns:
        (X, Y) uint8: the class of the highest voxel that is not ``FREE`` in each
        column, ``FREE`` (17) where the whole column is free.
    """
    occ = as_occupancy(occ, "bev_semantics occ", ndim=3)
    nonfree = occ != FREE  # (X, Y, Z)
    z_count = occ.shape[2]
    top = z_count - 1 - np.argmax(nonfree[..., ::-1], axis=-1)  # (X, Y) highest non-free z
    bev = np.take_along_axis(occ, top[..., None], axis=-1)[..., 0]
    bev = np.where(nonfree.any(axis=-1), bev, FREE).astype(np.uint8)
    return bev


def grid_extent(shape_xy: Sequence[int], voxel_size: float = VOXEL_SIZE) -> tuple[float, ...]:
    """(x_min, x_max, y_min, y_max) [m] of an (X, Y) grid centred on the ego origin."""
    half_x = shape_xy[0] * voxel_size / 2.0
    half_y = shape_xy[1] * voxel_size / 2.0
    return (-half_x, half_x, -half_y, half_y)


def auto_window(points_ego: Sequence[np.ndarray], extent: Sequence[float],
                margin_m: float = WINDOW_MARGIN, min_half_m: float = WINDOW_MIN_HALF
                ) -> tuple[float, float, float, float]:
    """A square window (x_min, x_max, y_min, y_max) [m] around the ego and some points.

    Covers the ego origin and every (N, 2) ego-frame point array of
    ``points_ego`` with ``margin_m`` to spare, at least ``min_half_m`` from the
    centre to each side, shifted (and shrunk if need be) to stay inside
    ``extent``, the (x_min, x_max, y_min, y_max) of the grid.
    """
    pts = np.vstack([np.zeros((1, 2))] + [np.asarray(p, dtype=np.float64).reshape(-1, 2)
                                          for p in points_ego])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2.0
    half = max(float(np.max(hi - lo)) / 2.0 + margin_m, min_half_m)
    grid_lo = np.array([extent[0], extent[2]], dtype=np.float64)
    grid_hi = np.array([extent[1], extent[3]], dtype=np.float64)
    half = min(half, float(np.min(grid_hi - grid_lo)) / 2.0)
    centre = np.clip(centre, grid_lo + half, grid_hi - half)
    return (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)


def bev_in_window(bev: np.ndarray, window: Sequence[float],
                  voxel_size: float = VOXEL_SIZE) -> np.ndarray:
    """The part of an (X, Y) BEV image (grid centred on the ego) inside ``window``.

    ``window`` is (x_min, x_max, y_min, y_max) [m]; the cells overlapping it are
    returned (possibly empty).
    """
    x_min, _, y_min, _ = grid_extent(bev.shape, voxel_size)
    i0 = max(int(np.floor((window[0] - x_min) / voxel_size)), 0)
    i1 = max(int(np.ceil((window[1] - x_min) / voxel_size)), 0)
    j0 = max(int(np.floor((window[2] - y_min) / voxel_size)), 0)
    j1 = max(int(np.ceil((window[3] - y_min) / voxel_size)), 0)
    return bev[i0:i1, j0:j1]


def setup_bev_axes(ax: Axes, extent: Sequence[float], title: str = "") -> None:
    """Orient ``ax``: ego x up the page, ego y to the left, equal scale, labels in metres.

    Args:
        extent: (x_min, x_max, y_min, y_max) [m] in the ego frame.
    """
    x_min, x_max, y_min, y_max = extent
    ax.set_xlim(y_max, y_min)  # inverted: +y (left) on the left of the page
    ax.set_ylim(x_min, x_max)
    ax.set_aspect("equal")
    ax.set_xlabel("ego y, left [m]")
    ax.set_ylabel("ego x, forward [m]")
    if title:
        ax.set_title(title, fontsize=10)


def draw_occupancy(ax: Axes, bev: np.ndarray, lighten: float = OCC_LIGHTEN,
                   voxel_size: float = VOXEL_SIZE) -> tuple[float, ...]:
    """Draw an (X, Y) class-id BEV image in the Occ3D palette; return its extent.

    ``bev[i, j]`` is the column at ego x index i, y index j (as from
    :func:`bev_semantics`); the image is drawn so that +x is up and +y left.
    """
    bev = np.asarray(bev)
    if bev.ndim != 2:
        raise DataError(f"draw_occupancy: expected a BEV (X, Y) class image, got {bev.shape}")
    extent = grid_extent(bev.shape, voxel_size)
    x_min, x_max, y_min, y_max = extent
    # Rows follow x (origin='lower': row 0 at the bottom), columns follow y; the
    # inverted horizontal axis then puts column 0 (y_min) on the right.
    ax.imshow(colorize(bev, lighten), origin="lower", extent=(y_min, y_max, x_min, x_max),
              interpolation="nearest", zorder=0)
    return extent


# --- cost maps --------------------------------------------------------------------


def costmap_index(costmaps: Any, time_s: float) -> int:
    """Index k of the cost map whose time is nearest ``time_s`` [s] (within half a step)."""
    times = np.asarray(costmaps.times, dtype=np.float64)
    k = int(np.argmin(np.abs(times - time_s)))
    if abs(times[k] - time_s) > KEYFRAME_DT / 2 + 1e-9:
        raise DataError(f"costmaps: no map near t = {time_s:.2f} s (times {times.tolist()})")
    return k


def costmap_axes(costmaps: Any) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]]:
    """Cell-centre coordinates x (H,), y (W,) [m] and the extent of the cost-map grid."""
    sdf = np.asarray(costmaps.sdf)
    res = float(costmaps.resolution)
    x0, y0 = (float(v) for v in costmaps.origin)
    xs = x0 + res * (np.arange(sdf.shape[1]) + 0.5)
    ys = y0 + res * (np.arange(sdf.shape[2]) + 0.5)
    return xs, ys, (x0, x0 + res * sdf.shape[1], y0, y0 + res * sdf.shape[2])


def sdf_colormap() -> ListedColormap:
    """Diverging map for an SDF on [-clip, clip]: red inside obstacles, white at the
    boundary, light blue in free space (light enough for trajectories on top)."""
    base = colormaps["RdBu"]
    lower = base(np.linspace(0.0, 0.5, 128))  # dark red -> white
    upper = base(np.linspace(0.5, 0.72, 128))  # white -> light blue
    return ListedColormap(np.vstack([lower, upper]), name="occplan_sdf")


def draw_costmap(ax: Axes, costmaps: Any, k: int, clip_m: float | None = None):
    """Draw the signed distance field of cost map ``k`` with obstacle / drivable outlines.

    The SDF [m] (negative inside obstacles) is drawn in a diverging colour map
    clipped to +-``clip_m`` (default: the maps' own ``sdf_clip``, else
    ``SDF_CLIP``); obstacle cells are outlined in black and the drivable-area
    boundary dashed green. Returns the image (for a colour bar).
    """
    check_costmaps(costmaps)
    if clip_m is None:
        clip_m = float(getattr(costmaps, "sdf_clip", SDF_CLIP))
    sdf = np.asarray(costmaps.sdf[k], dtype=np.float64)  # (H, W), H along x
    if not np.all(np.isfinite(sdf)):
        raise DataError(f"costmaps.sdf[{k}]: holds NaN or inf")
    xs, ys, (x_min, x_max, y_min, y_max) = costmap_axes(costmaps)
    image = ax.imshow(np.clip(sdf, -clip_m, clip_m), origin="lower", cmap=sdf_colormap(),
                      vmin=-clip_m, vmax=clip_m, extent=(y_min, y_max, x_min, x_max),
                      interpolation="nearest", zorder=0)
    obstacle = np.asarray(costmaps.obstacle[k], dtype=np.float64)
    drivable = np.asarray(costmaps.drivable[k], dtype=np.float64)
    if 0.0 < obstacle.mean() < 1.0:
        ax.contour(ys, xs, obstacle, levels=[0.5], colors="black", linewidths=0.8, zorder=1)
    if 0.0 < drivable.mean() < 1.0:
        ax.contour(ys, xs, drivable, levels=[0.5], colors="#1b7837", linewidths=0.9,
                   linestyles="--", zorder=1)
    return image


# --- trajectories -----------------------------------------------------------------


@dataclass(frozen=True)
class TrajectoryStyle:
    """How one trajectory is drawn."""

    color: str
    linestyle: str = "-"
    marker: str = "o"
    linewidth: float = 1.8
    zorder: int = 4


STYLES: dict[str, TrajectoryStyle] = {
    "gt": TrajectoryStyle("#111111", "-", "o", 2.0, 5),
    "learned": TrajectoryStyle("#e6550d", "--", "s", 1.8, 6),
    "osqp": TrajectoryStyle("#08519c", "-", "^", 1.8, 7),
    "casadi": TrajectoryStyle("#00a35c", "-.", "v", 1.8, 7),
    "cv": TrajectoryStyle("#777777", ":", "x", 1.6, 4),
}
_FALLBACK_COLORS = ("#984ea3", "#a65628", "#f781bf", "#4daf4a", "#377eb8")


def trajectory_style(traj: TrajectoryView, index: int = 0) -> TrajectoryStyle:
    """The style of ``traj``: its ``style`` key, else its name, else a fallback colour."""
    for key in (traj.style, traj.name.lower()):
        if key is not None and key.lower() in STYLES:
            return STYLES[key.lower()]
    return TrajectoryStyle(_FALLBACK_COLORS[index % len(_FALLBACK_COLORS)], "-", "D")


def heading_from_path(points_ego: np.ndarray, start_ego: np.ndarray) -> np.ndarray:
    """Yaw [rad] (ego frame) along a path, from chords between neighbouring points.

    Args:
        points_ego: (T, 2) [m] positions in the current ego frame.
        start_ego: (2,) [m] position of the same reference point now (heading 0).

    Returns:
        (T,) [rad]: at step k the direction of p[k+1] - p[k-1] (p[-1] = start; the
        last step uses p[T-1] - p[T-2]); a chord shorter than ``MIN_HEADING_CHORD``
        keeps the previous heading (0 before the first).
    """
    pts = np.vstack([np.asarray(start_ego, dtype=np.float64)[None], points_ego])  # (T+1, 2)
    n = points_ego.shape[0]
    heading = np.zeros(n)
    previous = 0.0
    for k in range(1, n + 1):
        chord = pts[min(k + 1, n)] - pts[k - 1]
        if np.hypot(*chord) >= MIN_HEADING_CHORD:
            previous = float(np.arctan2(chord[1], chord[0]))
        heading[k - 1] = previous
    return heading


def trajectory_ego(traj: TrajectoryView, lidar2ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints and heading of ``traj`` in the current ego frame.

    Returns:
        points (T, 2) [m]: the lidar-origin waypoints in the ego frame;
        heading (T,) [rad]: ``traj.heading`` or :func:`heading_from_path`.
    """
    lidar2ego = np.asarray(lidar2ego, dtype=np.float64)
    wp = np.column_stack([traj.waypoints_lidar, np.zeros(traj.num_steps)])  # (T, 3), z = 0
    points = transform_points(lidar2ego, wp)[:, :2]
    if traj.heading is not None:
        return points, np.asarray(traj.heading, dtype=np.float64)
    return points, heading_from_path(points, lidar2ego[:2, 3])


def ego_footprint(lidar_xy_ego: np.ndarray, heading: np.ndarray,
                  lidar2ego: np.ndarray) -> np.ndarray:
    """Corners of the ego rectangle for lidar-origin positions and headings.

    The rear axle sits at the lidar position minus the heading-rotated lidar
    offset (``lidar2ego`` translation); the box (EGO_LENGTH x EGO_WIDTH) is
    centred EGO_REAR_AXLE_TO_CENTER ahead of the rear axle along the heading.

    Args:
        lidar_xy_ego: (..., 2) [m] lidar-origin positions, current ego frame.
        heading: (...) [rad] yaw in the current ego frame.
        lidar2ego: (4, 4) LIDAR_TOP -> ego.

    Returns:
        (..., 4, 2) [m] corners (front-left, front-right, rear-right, rear-left).
    """
    lidar_xy_ego = np.asarray(lidar_xy_ego, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (..., 2, 2)
    offset = np.asarray(lidar2ego, dtype=np.float64)[:2, 3]
    rear_axle = lidar_xy_ego - np.einsum("...ij,j->...i", rot, offset)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [EGO_LENGTH / 2, EGO_WIDTH / 2]
    local = local + [EGO_REAR_AXLE_TO_CENTER, 0.0]  # (4, 2) body frame, rear-axle origin
    return rear_axle[..., None, :] + np.einsum("...ij,kj->...ki", rot, local)


def draw_box(ax: Axes, corners: np.ndarray, color: str, fill: bool = False,
             alpha: float = 1.0, linewidth: float = 1.2, zorder: int = 3) -> None:
    """Draw one (4, 2) ego-frame rectangle."""
    corners = np.asarray(corners)
    ax.add_patch(Polygon(corners[:, ::-1], closed=True, fill=fill, facecolor=color,
                         edgecolor=color, alpha=alpha, linewidth=linewidth, zorder=zorder))


def draw_current_ego(ax: Axes) -> None:
    """The ego vehicle now (rear axle at the origin, heading 0), filled dark grey."""
    corners = ego_footprint(np.zeros(2), np.zeros(()), np.eye(4))
    draw_box(ax, corners, "#333333", fill=True, alpha=0.85, zorder=8)


def time_steps(times: Sequence[float], num_steps: int) -> list[tuple[float, int]]:
    """(time [s], waypoint index) for each of ``times`` that the trajectory reaches.

    Waypoint k (0-based) lies at (k + 1) * KEYFRAME_DT; a time that is not a
    multiple of KEYFRAME_DT raises :class:`DataError`.
    """
    out = []
    for t in times:
        k = round(float(t) / KEYFRAME_DT) - 1
        if k < 0 or abs((k + 1) * KEYFRAME_DT - float(t)) > 1e-6:
            raise DataError(f"times: {t} s is not a positive multiple of {KEYFRAME_DT} s")
        if k < num_steps:
            out.append((float(t), k))
    return out


def draw_trajectory(ax: Axes, points_ego: np.ndarray, heading: np.ndarray,
                    style: TrajectoryStyle, lidar2ego: np.ndarray,
                    box_steps: Sequence[int] = (), upto: int | None = None,
                    label: str | None = None, start_ego: np.ndarray | None = None):
    """Draw a path (from ``start_ego``) with markers and ego boxes at ``box_steps``.

    ``upto`` (an index) draws the path only through that waypoint (animation);
    the rest is drawn faint. Returns the line artist (for a legend).
    """
    pts = points_ego if start_ego is None else np.vstack([start_ego, points_ego])
    first = 0 if start_ego is None else 1
    outline = [patheffects.Stroke(linewidth=style.linewidth + 2.2, foreground="white"),
               patheffects.Normal()]
    stop = len(pts) if upto is None else first + upto + 1
    if upto is not None:
        ax.plot(pts[:, 1], pts[:, 0], color=style.color, linestyle=style.linestyle,
                linewidth=style.linewidth, alpha=0.3, zorder=style.zorder)
    (line,) = ax.plot(pts[:stop, 1], pts[:stop, 0], color=style.color,
                      linestyle=style.linestyle, linewidth=style.linewidth,
                      zorder=style.zorder, label=label, path_effects=outline)
    ax.plot(pts[first:stop, 1], pts[first:stop, 0], linestyle="none", marker=style.marker,
            markersize=4, color=style.color, markeredgecolor="white", markeredgewidth=0.6,
            zorder=style.zorder)
    for k in box_steps:
        corners = ego_footprint(points_ego[k], heading[k], lidar2ego)
        draw_box(ax, corners, style.color, linewidth=1.3, zorder=style.zorder)
    return line
