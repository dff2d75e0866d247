"""Pictures of occplan samples and results (matplotlib, Agg canvas, no pyplot state).

Ego x points up the page and ego y to the left in every BEV picture; colours
are the Occ3D palette (:mod:`occplan.viz.palette`). Every file is written
atomically. See ``docs/viz.md``.
"""

from occplan.viz.animation import render_gif
from occplan.viz.bev import bev_semantics, ego_footprint, heading_from_path, trajectory_ego
from occplan.viz.figures import plot_l2_vs_collision, render_forecast_strip, render_sample
from occplan.viz.palette import CLASS_COLORS, OCC3D_PALETTE_RGB, PALETTE_NAMES, class_colormap
from occplan.viz.reliability import plot_reliability
from occplan.viz.views import SampleView, TrajectoryView

__all__ = [
    "CLASS_COLORS",
    "OCC3D_PALETTE_RGB",
    "PALETTE_NAMES",
    "SampleView",
    "TrajectoryView",
    "bev_semantics",
    "class_colormap",
    "ego_footprint",
    "heading_from_path",
    "plot_l2_vs_collision",
    "plot_reliability",
    "render_forecast_strip",
    "render_gif",
    "render_sample",
    "trajectory_ego",
]
