"""GIF of a closed-loop episode (``occplan sim-viz``): world-frame BEV, one frame per 0.5 s.

Each frame shows the drivable area (where the record has it: a polygon, or a log's
raster), the obstacles of the cost maps the latest replan was made on (where the planner
returned cost maps: the MPC rows), coloured by the time of the first map that marks each
cell (dark red: the observed frame, yellow: 3 s ahead), the other road users' boxes at
that step (vehicles blue, people orange), the ego box, the ego's driven path so far, the
expert's path (dashed), and the plan made at the latest replan (its six waypoints), in a
window that follows the ego.
Written with matplotlib's PillowWriter, atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import shapely
from matplotlib import colormaps
from matplotlib.patches import Polygon
from matplotlib.transforms import Affine2D

from occplan.constants import LIDARSEG_HUMAN
from occplan.errors import DataError
from occplan.metrics.at_fault import BoxState
from occplan.metrics.episode import DrivableRaster, EpisodeTrace, ReplanObstacles
from occplan.sim.records import load_trace
from occplan.viz.animation import gif_writer
from occplan.viz.figures import new_figure

WINDOW = 40.0  # [m] half side of the window around the ego
FRAME_EVERY = 0.5  # [s]


def _box(ax, state, length, width, color, fill, z=3):
    corners = BoxState(*state[:3], length, width).corners()
    ax.add_patch(Polygon(corners, closed=True, fill=fill, facecolor=color, edgecolor=color,
                         alpha=0.8 if fill else 1.0, linewidth=1.0, zorder=z))


def obstacle_image(obstacles: ReplanObstacles, replan: int) -> np.ndarray:
    """(W, H, 4) RGBA image of one replan's cost-map obstacles, rows along the planning
    frame's y and columns along its x (``imshow(..., origin="lower")``): transparent where
    no map marks the cell, else the colour of the first map's time (``YlOrRd`` reversed)."""
    first = np.asarray(obstacles.first[replan]).T
    k = len(obstacles.times)
    rgba = colormaps["YlOrRd_r"](np.clip((first.astype(np.float64) - 1) / max(k - 1, 1), 0, 1))
    rgba[..., 3] = np.where(first > 0, 0.75, 0.0)
    return rgba


def _draw_obstacles(ax, obstacles: ReplanObstacles, replan: int) -> None:
    h, w = obstacles.first.shape[1:]
    x0, y0 = obstacles.origin
    res = obstacles.resolution
    px, py, yaw = obstacles.pose[replan]
    place = Affine2D().rotate(yaw).translate(px, py) + ax.transData
    ax.imshow(obstacle_image(obstacles, replan), origin="lower", interpolation="nearest",
              extent=(x0, x0 + h * res, y0, y0 + w * res), transform=place, zorder=1)  # fmt: skip


def render_episode_gif(trace: EpisodeTrace, out_path: str | os.PathLike, fps: int = 2) -> Path:
    """Write the GIF of ``trace`` to ``out_path`` (.gif); fps 2 = real time."""
    out_path = Path(out_path)
    if out_path.suffix != ".gif":
        raise DataError(f"{out_path}: the episode animation is a .gif")
    every = max(1, int(round(FRAME_EVERY / trace.dt)))
    steps = list(range(0, len(trace.ego), every))
    drivable = trace.map.drivable if isinstance(trace.map.drivable, shapely.Geometry) else None
    raster = trace.map.drivable if isinstance(trace.map.drivable, DrivableRaster) else None
    fig = new_figure(5.0, 5.2)
    with gif_writer(fig, out_path, fps, 80) as writer:
        for t in steps:
            fig.clear()
            ax = fig.add_axes((0.08, 0.06, 0.9, 0.86))
            cx, cy = trace.ego[t, :2]
            ax.set_xlim(cx - WINDOW, cx + WINDOW)
            ax.set_ylim(cy - WINDOW, cy + WINDOW)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            if drivable is not None:
                view = shapely.box(cx - WINDOW, cy - WINDOW, cx + WINDOW, cy + WINDOW)
                area = drivable.intersection(view)
                for poly in getattr(area, "geoms", [area]):
                    if isinstance(poly, shapely.Polygon) and not poly.is_empty:
                        ax.add_patch(Polygon(np.asarray(poly.exterior.coords), closed=True,
                                             facecolor="#dddddd", edgecolor="none",
                                             zorder=0))  # fmt: skip
            if raster is not None:
                h, w = raster.mask.shape
                x0, y0 = raster.origin
                ax.imshow(np.where(raster.mask.T, 0.87, 1.0), cmap="gray", vmin=0, vmax=1,
                          origin="lower", interpolation="nearest", zorder=0,
                          extent=(x0, x0 + h * raster.resolution, y0,
                                  y0 + w * raster.resolution))  # fmt: skip
            for n in np.flatnonzero(trace.agent_valid[t]):
                human = trace.agent_type[n] in LIDARSEG_HUMAN
                _box(ax, trace.agents[t, n], *trace.agent_size[n],
                     "#e08000" if human else "#3060c0", fill=True)  # fmt: skip
            if trace.expert is not None:
                ax.plot(*trace.expert[:, :2].T, "--", color="#777777", lw=0.8, zorder=1,
                        label="expert")  # fmt: skip
            ax.plot(*trace.ego[: t + 1, :2].T, color="#202020", lw=1.5, zorder=4,
                    label="driven")  # fmt: skip
            made = np.flatnonzero(trace.plan_steps <= t)
            if len(made) and trace.obstacles is not None:
                _draw_obstacles(ax, trace.obstacles, int(made[-1]))
            if len(made):
                plan = trace.plans[made[-1]]
                ax.plot(*plan.T, "o-", color="#c02020", ms=2.5, lw=1.0, zorder=5,
                        label="plan")  # fmt: skip
            _box(ax, trace.ego[t], trace.ego_length, trace.ego_width, "#202020", True, 6)
            ax.legend(loc="upper left", fontsize=6, frameon=False)
            ax.set_title(f"{trace.episode} [{trace.planner}]  t = {t * trace.dt:.1f} s  "
                         f"v = {trace.ego[t, 3]:.1f} m/s", fontsize=7)  # fmt: skip
            writer.grab_frame()
    return out_path


def register(sub) -> None:
    p = sub.add_parser("sim-viz", help="GIF of one closed-loop episode (BEV: driven path, "
                       "plans, agents)",
                       description=__doc__)  # fmt: skip
    p.add_argument("results", help="the `occplan sim --out` folder")
    p.add_argument("--episode", required=True, help="episode id (per_episode.jsonl)")
    p.add_argument("--row", required=True, help="planner row, e.g. learned+osqp")
    p.add_argument("--gif", required=True, help="output .gif path")
    p.add_argument("--fps", type=int, default=2, help="frames per second (2 = real time)")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    trace = load_trace(args.results, args.episode, args.row)
    print(render_episode_gif(trace, args.gif, fps=args.fps))
    return 0
