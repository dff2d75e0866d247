"""Animated GIF of one sample over the planning horizon.

One frame per horizon step k (t = (k + 1) * 0.5 s). Where future occupancy is
given (forecast and / or GT, each frame in its own ego frame), frame k shows
that occupancy, and every trajectory is moved into the ego frame of step k:
the pose of step k is taken from a reference trajectory (the GT one by
default), so the reference's ego box sits at the origin and the others show
where they are relative to it. Without future occupancy the current
occupancy is shown in the current ego frame and the trajectories progress
over it. Written with matplotlib's PillowWriter, atomically.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.patches import Patch

from occplan.atomic import atomic_path
from occplan.constants import KEYFRAME_DT, NUM_FUTURE
from occplan.errors import DataError
from occplan.geometry import invert_se3, se2, transform_points
from occplan.viz.bev import (
    auto_window,
    bev_in_window,
    bev_semantics,
    draw_current_ego,
    draw_occupancy,
    draw_trajectory,
    grid_extent,
    setup_bev_axes,
    trajectory_ego,
    trajectory_style,
)
from occplan.viz.figures import class_legend_handles, new_figure
from occplan.viz.views import SampleView, TrajectoryView

GIF_DPI = 72
GIF_PANEL_IN = 4.6  # [in] side of one (square) panel
GIF_LEFT_IN = 0.75  # [in] room for the y-axis label
GIF_GAP_IN = 0.85  # [in] between panels
GIF_LEGEND_IN = 1.9  # [in] legend column
GIF_BOTTOM_IN = 0.55  # [in] room for the x-axis label
GIF_TOP_IN = 0.65  # [in] titles
MAX_FPS = 30


def rear_axle_pose(points_ego: np.ndarray, heading: np.ndarray,
                   lidar2ego: np.ndarray) -> np.ndarray:
    """(T, 3, 3) SE(2) poses (current ego <- ego at step k) of a trajectory's rear axle.

    The rear axle is the lidar-origin waypoint minus the heading-rotated
    lidar offset (the ``lidar2ego`` translation).
    """
    offset = np.asarray(lidar2ego, dtype=np.float64)[:2, 3]
    c, s = np.cos(heading), np.sin(heading)
    rear_x = points_ego[:, 0] - (c * offset[0] - s * offset[1])
    rear_y = points_ego[:, 1] - (s * offset[0] + c * offset[1])
    return se2(rear_x, rear_y, heading)


def _reference(view: SampleView, name: str | None) -> TrajectoryView | None:
    if name is not None:
        for traj in view.trajectories:
            if traj.name == name:
                return traj
        raise DataError(f"render_gif: no trajectory named {name!r} "
                        f"(have {[t.name for t in view.trajectories]})")
    for traj in view.trajectories:
        if (traj.style or traj.name).lower() == "gt":
            return traj
    return view.trajectories[0] if view.trajectories else None


def _se2_inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse of a (3, 3) SE(2) matrix (via the SE(3) helper)."""
    full = np.eye(4)
    full[:2, :2], full[:2, 3] = pose[:2, :2], pose[:2, 2]
    inv = invert_se3(full)
    out = np.eye(3)
    out[:2, :2], out[:2, 2] = inv[:2, :2], inv[:2, 3]
    return out



@contextmanager
def gif_writer(fig, out_path: str | os.PathLike, fps: int, dpi: int):
    """A PillowWriter on ``fig`` whose GIF appears at ``out_path`` only when the block
    ends without an error (written under a temporary name, then renamed)."""
    writer = PillowWriter(fps=int(fps))
    with atomic_path(out_path) as tmp:
        gif_tmp = tmp.with_name(tmp.name + ".gif")  # Pillow picks the format by suffix
        try:
            writer.setup(fig, gif_tmp, dpi=dpi)
            yield writer
            writer.finish()
            os.replace(gif_tmp, tmp)
        finally:
            if gif_tmp.exists():
                gif_tmp.unlink()


def render_gif(view: SampleView, out_path: str | os.PathLike, fps: int = 2,
               reference: str | None = None, window: str | None = "auto") -> Path:
    """Animated GIF over the horizon, one frame per 0.5 s step.

    Args:
        view: the sample. Panels: forecast and / or GT future occupancy where
            given (side by side), else the current occupancy.
        out_path: a ``.gif`` file, written atomically.
        fps: frames per second (1..30); 2 = real time.
        reference: name of the trajectory whose step-k pose defines the frame of
            future occupancy k (default: the ``gt`` trajectory, else the first).
        window: ``"auto"`` = one square around every frame's trajectories, None =
            the whole grid.

    Returns:
        ``out_path`` as a Path.
    """
    window_mode = window
    if not isinstance(view, SampleView):
        raise DataError(f"render_gif: expected a SampleView, got {type(view).__name__}")
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".gif":
        raise DataError(f"{out_path}: render_gif writes a .gif file")
    if not isinstance(fps, (int, np.integer)) or not 1 <= fps <= MAX_FPS:
        raise DataError(f"render_gif: fps must be an int in 1..{MAX_FPS}, got {fps!r}")
    panels = [(name, seq) for name, seq in (("forecast", view.forecast_occ),
                                             ("GT", view.gt_future_occ)) if seq is not None]
    ref = _reference(view, reference)
    if panels:
        num_frames = min(seq.shape[0] for _, seq in panels)
        if ref is None:
            raise DataError("render_gif: future occupancy needs a trajectory to place its "
                            "frames (none given)")
        num_frames = min(num_frames, ref.num_steps)
    else:
        num_frames = max([t.num_steps for t in view.trajectories], default=NUM_FUTURE)
        panels = [("now", None)]

    drawn = []
    for i, traj in enumerate(view.trajectories):
        points, heading = trajectory_ego(traj, view.lidar2ego)
        drawn.append((traj, points, heading, trajectory_style(traj, i)))
    ref_poses = None
    if ref is not None and panels[0][1] is not None:
        ref_points, ref_heading = trajectory_ego(ref, view.lidar2ego)
        ref_poses = rear_axle_pose(ref_points, ref_heading, view.lidar2ego)
    current_bev = bev_semantics(view.current_occ)
    warps = []  # (3, 3) per frame: frame-k ego <- current ego
    for k in range(num_frames):
        warps.append(np.eye(3) if ref_poses is None else _se2_inverse(ref_poses[k]))
    start = view.lidar2ego[:2, 3]
    window = grid_extent(current_bev.shape)
    if window_mode == "auto":
        window = auto_window([transform_points(w, np.vstack([points, start]))
                              for w in warps for _, points, _, _ in drawn], window)
    elif window_mode is not None:
        raise DataError(f"render_gif: window must be 'auto' or None, got {window_mode!r}")

    # Fixed layout [in] (every frame must have the same size): square panels of
    # GIF_PANEL_IN, margins for labels, a column for the legend on the right.
    n = len(panels)
    width = GIF_LEFT_IN + n * GIF_PANEL_IN + (n - 1) * GIF_GAP_IN + GIF_LEGEND_IN
    height = GIF_BOTTOM_IN + GIF_PANEL_IN + GIF_TOP_IN
    rects = [((GIF_LEFT_IN + p * (GIF_PANEL_IN + GIF_GAP_IN)) / width, GIF_BOTTOM_IN / height,
              GIF_PANEL_IN / width, GIF_PANEL_IN / height) for p in range(n)]
    legend_x = (GIF_LEFT_IN + n * GIF_PANEL_IN + (n - 1) * GIF_GAP_IN + 0.15) / width
    fig = new_figure(width, height)
    with gif_writer(fig, out_path, fps, GIF_DPI) as writer:
        for k in range(num_frames):
            fig.clear()
            warp = warps[k]
            warp_yaw = float(np.arctan2(warp[1, 0], warp[0, 0]))  # [rad]
            bevs, lines = [], []
            for p, (name, seq) in enumerate(panels):
                ax = fig.add_axes(rects[p])
                bev = current_bev if seq is None else bev_semantics(seq[k])
                bevs.append(bev)
                draw_occupancy(ax, bev)
                frame = "current ego frame" if seq is None else f"ego frame at step {k + 1}"
                setup_bev_axes(ax, window, f"{name}, {frame}")
                lines = [
                    draw_trajectory(
                        ax, transform_points(warp, points), heading + warp_yaw, style,
                        view.lidar2ego, box_steps=[k] if k < traj.num_steps else [],
                        upto=min(k, traj.num_steps - 1), label=traj.name,
                        start_ego=transform_points(warp, start))
                    for traj, points, heading, style in drawn
                ]
                if seq is None:
                    draw_current_ego(ax)
            handles = lines + ([Patch(facecolor="#333333", label="ego now")]
                               if panels[0][1] is None else [])
            visible = [bev_in_window(b, window) for b in bevs]
            fig.legend(handles=handles + class_legend_handles(*visible), loc="center left",
                       bbox_to_anchor=(legend_x, 0.5), fontsize=7, frameon=False)
            fig.suptitle(f"{view.title or 'sample ' + view.token}: "
                         f"t = {(k + 1) * KEYFRAME_DT:g} s", fontsize=10)
            writer.grab_frame()
    return out_path
