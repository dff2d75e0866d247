"""Still pictures: the per-sample BEV figure, the forecast strip, the ablation scatter.

Every function builds its own ``matplotlib.figure.Figure`` (Agg canvas, no
pyplot, no global state), writes it atomically with
:func:`occplan.atomic.atomic_path` and returns the path. The image format
follows the suffix of ``out_path`` (png, pdf or svg).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from occplan.atomic import atomic_path
from occplan.constants import CLASS_NAMES, FREE, KEYFRAME_DT
from occplan.errors import DataError
from occplan.viz.bev import (
    auto_window,
    bev_in_window,
    bev_semantics,
    costmap_index,
    draw_costmap,
    draw_current_ego,
    draw_occupancy,
    draw_trajectory,
    grid_extent,
    setup_bev_axes,
    time_steps,
    trajectory_ego,
    trajectory_style,
)
from occplan.viz.palette import class_rgb01
from occplan.viz.views import SampleView, as_occupancy

DEFAULT_TIMES: tuple[float, ...] = (1.0, 2.0, 3.0)  # [s] marked with ego boxes / strip columns
IMAGE_FORMATS = ("png", "pdf", "svg")
DPI = 110
PANEL_SIZE_IN = 5.6  # [in] side of one BEV panel


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on its own Agg canvas (never registered with pyplot)."""
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, out_path: str | os.PathLike) -> Path:
    """Write ``fig`` atomically in the format named by the suffix of ``out_path``."""
    out_path = Path(out_path)
    fmt = out_path.suffix.lower().lstrip(".")
    if fmt not in IMAGE_FORMATS:
        raise DataError(f"{out_path}: image suffix must be one of {IMAGE_FORMATS}, got {fmt!r}")
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, format=fmt, dpi=DPI, bbox_inches="tight")
    return out_path


def class_legend_handles(*bevs: np.ndarray) -> list[Patch]:
    """Legend patches for the non-free classes present in any of the BEV images."""
    present = sorted(set(np.unique(np.concatenate([b.ravel() for b in bevs]))) - {FREE})
    return [Patch(facecolor=class_rgb01(c), edgecolor="#555555", linewidth=0.4,
                  label=CLASS_NAMES[c]) for c in present]


def legend_beside(fig: Figure, handles: list, right_of: Sequence, fontsize: float = 8) -> None:
    """Lay ``fig`` out tightly, then put a legend just right of the ``right_of`` axes.

    Equal-aspect BEV axes shrink inside their layout box, so the legend is
    placed from the drawn extent of those axes (labels and colour bars
    included), not from the figure edge; ``bbox_inches="tight"`` then crops
    the unused width.
    """
    fig.tight_layout()
    renderer = fig.canvas.get_renderer()
    right = 0.0
    for ax in right_of:
        ax.apply_aspect()
        bbox = ax.get_tightbbox(renderer)
        right = max(right, fig.transFigure.inverted().transform((bbox.x1, bbox.y1))[0])
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(right + 0.005, 0.5),
               fontsize=fontsize, frameon=False)


def _step_of(step: int, num_steps: int) -> int:
    if not isinstance(step, (int, np.integer)) or not 0 <= int(step) < num_steps:
        raise DataError(f"step: expected an int in 0..{num_steps - 1}, got {step!r}")
    return int(step)


def render_sample(view: SampleView, out_path: str | os.PathLike, step: int = 5,
                  times: Sequence[float] = DEFAULT_TIMES, window: str | None = "auto") -> Path:
    """BEV figure of one sample: occupancy + trajectories, and the cost map of ``step``.

    Left panel: the current occupancy (top-most class per column, Occ3D palette,
    lightened), every trajectory of ``view`` (lidar-origin waypoints converted
    to the ego frame) with the ego footprint at each of ``times`` [s] and the
    ego vehicle now (filled). Right panel (when ``view.costmaps`` is set): the
    signed distance field of the cost map nearest t = (step + 1) * 0.5 s with
    obstacle (black) and drivable (dashed green) outlines, the same
    trajectories, and the ego footprint at that step. Ego x points up the
    page, ego y left; axes in metres.

    Args:
        view: the sample.
        out_path: .png / .pdf / .svg file, written atomically.
        step: horizon index 0..5 of the cost map shown (5 = 3.0 s).
        times: times [s] (multiples of 0.5 s) at which footprints are drawn.
        window: ``"auto"`` = a square around the ego and the trajectories
            (:func:`occplan.viz.bev.auto_window`), None = the whole grid.

    Returns:
        ``out_path`` as a Path.
    """
    if not isinstance(view, SampleView):
        raise DataError(f"render_sample: expected a SampleView, got {type(view).__name__}")
    horizon = max([t.num_steps for t in view.trajectories], default=6)
    step = _step_of(step, max(horizon, 6))
    bev = bev_semantics(view.current_occ)
    panels = 2 if view.costmaps is not None else 1
    # The legend goes beside the axes; bbox_inches="tight" widens the saved image for it.
    fig = new_figure(PANEL_SIZE_IN * panels + (1.0 if panels > 1 else 0.0), PANEL_SIZE_IN + 0.5)
    axes = [fig.add_subplot(1, panels, i + 1) for i in range(panels)]
    extent = draw_occupancy(axes[0], bev)
    if window == "auto":
        extent = auto_window([trajectory_ego(t, view.lidar2ego)[0] for t in view.trajectories],
                             extent)
    elif window is not None:
        raise DataError(f"render_sample: window must be 'auto' or None, got {window!r}")
    setup_bev_axes(axes[0], extent, "occupancy now, footprints at "
                   + ", ".join(f"{t:g}" for t in times) + " s")

    def draw_all(ax, box_of) -> list[Line2D]:
        lines = []
        for i, traj in enumerate(view.trajectories):
            points, heading = trajectory_ego(traj, view.lidar2ego)
            style = trajectory_style(traj, i)
            boxes = box_of(traj)
            lines.append(draw_trajectory(ax, points, heading, style, view.lidar2ego,
                                         box_steps=boxes, label=traj.name,
                                         start_ego=view.lidar2ego[:2, 3]))
        draw_current_ego(ax)
        return lines

    lines = draw_all(axes[0], lambda traj: [k for _, k in time_steps(times, traj.num_steps)])
    _label_times(axes[0], view, times)
    if view.costmaps is not None:
        t_s = (step + 1) * KEYFRAME_DT
        k = costmap_index(view.costmaps, t_s)
        image = draw_costmap(axes[1], view.costmaps, k)
        map_time = float(np.asarray(view.costmaps.times)[k])
        setup_bev_axes(axes[1], extent, f"cost map: SDF at t = {map_time:g} s, "
                       f"footprints at {t_s:g} s")
        draw_all(axes[1], lambda traj: [step] if step < traj.num_steps else [])
        bar = fig.colorbar(image, ax=axes[1], fraction=0.04, pad=0.02, shrink=0.85)
        bar.set_label("signed distance to obstacles [m]")
    handles = lines + [Patch(facecolor="#333333", label="ego now")]
    handles += class_legend_handles(bev_in_window(bev, extent))
    fig.suptitle(view.title or f"sample {view.token}", fontsize=11)
    legend_beside(fig, handles, [bar.ax if view.costmaps is not None else axes[-1]])
    return save_figure(fig, out_path)


def _label_times(ax, view: SampleView, times: Sequence[float]) -> None:
    """Write '1 s', '2 s', ... beside the footprints of the first trajectory."""
    if not view.trajectories:
        return
    ref = next((t for t in view.trajectories if (t.style or t.name).lower() == "gt"),
               view.trajectories[0])
    points, _ = trajectory_ego(ref, view.lidar2ego)
    for t, k in time_steps(times, ref.num_steps):
        ax.annotate(f"{t:g} s", (points[k, 1], points[k, 0]), xytext=(12, 0),
                    textcoords="offset points", fontsize=7, color="#111111", zorder=9,
                    va="center", bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none",
                                           alpha=0.8))


def render_forecast_strip(forecast_occ: np.ndarray, gt_occ: np.ndarray,
                          out_path: str | os.PathLike,
                          times: Sequence[float] = DEFAULT_TIMES,
                          ious: Sequence[float] | None = None) -> Path:
    """Two rows of BEV images: forecast (top) vs ground truth (bottom), one column per time.

    Args:
        forecast_occ: (T, X, Y, Z) uint8, frame k at (k + 1) * 0.5 s in its own ego frame.
        gt_occ: (T, X, Y, Z) uint8, same frames.
        out_path: .png / .pdf / .svg, written atomically.
        times: times [s] shown (multiples of 0.5 s within the T frames).
        ious: optional per-column scores [%] (e.g. from the evaluation) printed
            in the column titles; one per entry of ``times``.
    """
    forecast_occ = as_occupancy(forecast_occ, "render_forecast_strip forecast_occ", ndim=4)
    gt_occ = as_occupancy(gt_occ, "render_forecast_strip gt_occ", ndim=4)
    if forecast_occ.shape != gt_occ.shape:
        raise DataError(f"render_forecast_strip: forecast {forecast_occ.shape} and GT "
                        f"{gt_occ.shape} differ in shape")
    steps = time_steps(times, forecast_occ.shape[0])
    if len(steps) != len(tuple(times)) or not steps:
        raise DataError(f"render_forecast_strip: times {tuple(times)} s need frames beyond the "
                        f"{forecast_occ.shape[0]} given")
    if ious is not None and len(ious) != len(steps):
        raise DataError(f"render_forecast_strip: {len(ious)} ious for {len(steps)} times")
    cols = len(steps)
    size = 3.2
    fig = new_figure(size * cols + 2.0, 2 * size + 0.6)
    bevs, right_axes = [], []
    for col, (t, k) in enumerate(steps):
        for row, (name, seq) in enumerate((("forecast", forecast_occ), ("GT", gt_occ))):
            ax = fig.add_subplot(2, cols, row * cols + col + 1)
            bev = bev_semantics(seq[k])
            bevs.append(bev)
            extent = draw_occupancy(ax, bev, lighten=0.0)
            title = f"{name}, t = {t:g} s"
            if row == 0 and ious is not None:
                title += f" ({float(ious[col]):.1f}%)"
            setup_bev_axes(ax, extent, title)
            draw_current_ego(ax)
            ax.tick_params(labelsize=7)
            if col:
                ax.set_ylabel("")
            if row == 0:
                ax.set_xlabel("")
            if col == cols - 1:
                right_axes.append(ax)
    fig.suptitle("occupancy forecast vs ground truth (each frame in its own ego frame)",
                 fontsize=11)
    legend_beside(fig, class_legend_handles(*bevs), right_axes)
    return save_figure(fig, out_path)


def _label_offsets(x: list[float], y: list[float], step: float = 9.0) -> list[float]:
    """[points] vertical offset of each point's label: a point near an earlier one (within
    3 % of the axes' spans) moves its label one line up per such neighbour, so that the
    labels of near-coincident rows do not print over each other."""
    xs, ys = np.asarray(x, float), np.asarray(y, float)
    sx = max(float(np.ptp(xs)), 1e-9)
    sy = max(float(np.ptp(ys)), 1e-9)
    out = []
    for i in range(len(xs)):
        near = (np.abs(xs[:i] - xs[i]) < 0.03 * sx) & (np.abs(ys[:i] - ys[i]) < 0.03 * sy)
        out.append(step * int(near.sum()))
    return out


def plot_l2_vs_collision(rows: list[dict], out_path: str | os.PathLike, l2_key: str,
                         col_key: str, label_key: str = "variant", xlabel: str | None = None,
                         ylabel: str | None = None) -> Path:  # fmt: skip
    """Scatter of L2 [m] (x) against collision rate [%] (y), one labelled point per row.

    Args:
        rows: one dict per variant (e.g. ablation table rows) holding finite
            numbers under ``l2_key`` and ``col_key`` and a label under ``label_key``.
        out_path: .png / .pdf / .svg, written atomically.
        l2_key / col_key: the keys plotted (also the axis labels).
        label_key: key of each point's text label.
        xlabel / ylabel: the axes' titles in words (default: the keys).
    """
    if not isinstance(rows, (list, tuple)) or not rows:
        raise DataError("plot_l2_vs_collision: expected a non-empty list of row dicts")
    l2, col, labels = [], [], []
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise DataError(f"plot_l2_vs_collision rows[{i}]: expected a dict, got "
                            f"{type(row).__name__}")
        for key in (l2_key, col_key, label_key):
            if key not in row:
                raise DataError(f"plot_l2_vs_collision rows[{i}]: missing key {key!r} "
                                f"(has {sorted(row)})")
        try:
            values = float(row[l2_key]), float(row[col_key])
        except (TypeError, ValueError) as err:
            raise DataError(f"plot_l2_vs_collision rows[{i}]: {l2_key!r} / {col_key!r} must "
                            f"be numbers, got {row[l2_key]!r} / {row[col_key]!r}") from err
        if not all(math.isfinite(v) for v in values):
            raise DataError(f"plot_l2_vs_collision rows[{i}]: non-finite {values}")
        l2.append(values[0])
        col.append(values[1])
        labels.append(str(row[label_key]))
    fig = new_figure(6.4, 4.8)
    ax = fig.add_subplot(1, 1, 1)
    colors = [f"C{i % 10}" for i in range(len(rows))]
    ax.scatter(l2, col, c=colors, s=42, zorder=3, edgecolors="black", linewidths=0.5)
    for (x, y, text, c), dy in zip(zip(l2, col, labels, colors, strict=True),
                                   _label_offsets(l2, col), strict=True):
        ax.annotate(text, (x, y), xytext=(5, 4 + dy), textcoords="offset points", fontsize=8,
                    color=c)
    ax.set_xlabel(xlabel or f"{l2_key} [m]")
    ax.set_ylabel(ylabel or f"{col_key} [%]")
    ax.grid(True, alpha=0.3, zorder=0)
    ax.set_title("L2 vs collision per variant (lower left is better)", fontsize=10)
    ax.margins(0.15)
    fig.tight_layout()
    return save_figure(fig, out_path)


__all__ = [
    "DEFAULT_TIMES",
    "grid_extent",
    "new_figure",
    "plot_l2_vs_collision",
    "render_forecast_strip",
    "render_sample",
    "save_figure",
]
