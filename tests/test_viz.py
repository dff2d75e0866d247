"""Tests of occplan.viz: palette, BEV reduction, frames / page orientation, footprints,
atomic image files and input validation. Tiny grids, Agg canvas only."""

from __future__ import annotations

import io
from types import SimpleNamespace

import matplotlib
import numpy as np
import pytest
from matplotlib import _pylab_helpers
from matplotlib.figure import Figure
from PIL import Image

from occplan.constants import (
    CAR,
    CLASS_NAMES,
    DRIVEABLE_SURFACE,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    FREE,
    MANMADE,
    OTHERS,
    PEDESTRIAN,
    VEGETATION,
    VOXEL_SIZE,
)
from occplan.costmap import CostMaps
from occplan.errors import DataError
from occplan.geometry import lidar2ego_matrix, transform_points
from occplan.viz import (
    CLASS_COLORS,
    OCC3D_PALETTE_RGB,
    PALETTE_NAMES,
    SampleView,
    TrajectoryView,
    bev_semantics,
    ego_footprint,
    heading_from_path,
    plot_l2_vs_collision,
    render_forecast_strip,
    render_gif,
    render_sample,
    trajectory_ego,
)
from occplan.viz.animation import rear_axle_pose
from occplan.viz.bev import (
    auto_window,
    bev_in_window,
    costmap_index,
    draw_occupancy,
    grid_extent,
    setup_bev_axes,
    time_steps,
)
from occplan.viz.figures import class_legend_handles, new_figure

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SHAPE = (20, 20, 4)  # tiny (X, Y, Z) grid: +-4 m
LIDAR_X = lidar2ego_matrix()[0, 3]  # [m] lidar origin ahead of the rear axle


def tiny_occ(car_at: tuple[int, int] | None = (14, 8)) -> np.ndarray:
    occ = np.full(SHAPE, FREE, np.uint8)
    occ[:, 6:14, 0] = DRIVEABLE_SURFACE
    occ[:, :3, :3] = MANMADE
    if car_at is not None:
        occ[car_at[0] : car_at[0] + 2, car_at[1], 1:3] = CAR
    return occ


def tiny_trajectories() -> tuple[TrajectoryView, ...]:
    steps = np.arange(1, 7)
    gt = np.stack([np.zeros(6), 0.5 * steps], 1)  # lidar: x right, y forward
    learned = np.stack([0.1 * steps, 0.55 * steps], 1)
    return (TrajectoryView("gt", gt, style="gt"), TrajectoryView("learned", learned),
            TrajectoryView("osqp", gt * [1, 0.9], heading=np.zeros(6)))


def tiny_costmaps(times=None) -> CostMaps:
    times = np.arange(1, 7) * 0.5 if times is None else np.asarray(times)
    k = len(times)
    obstacle = np.zeros((k,) + SHAPE[:2], bool)
    obstacle[:, 14:16, 8] = True
    drivable = np.zeros_like(obstacle)
    drivable[:, :, 6:14] = True
    return CostMaps.from_masks(times, obstacle, drivable, origin=(-4.0, -4.0),
                               resolution=VOXEL_SIZE)


def tiny_view(**kw) -> SampleView:
    args = dict(token="tok0", current_occ=tiny_occ(), trajectories=tiny_trajectories())
    args.update(kw)
    return SampleView(**args)


def leftovers(directory, keep) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name not in keep)


# --- palette ---------------------------------------------------------------------


def test_palette_has_18_named_distinct_colours_in_class_order():
    assert OCC3D_PALETTE_RGB.shape == (18, 3) and OCC3D_PALETTE_RGB.dtype == np.uint8
    assert PALETTE_NAMES == CLASS_NAMES
    assert len({tuple(c) for c in OCC3D_PALETTE_RGB}) == 18
    # Spot values of the OccWorld / Occ3D colours, and the class-id order.
    assert tuple(OCC3D_PALETTE_RGB[CAR]) == (0, 150, 245) == CLASS_COLORS["car"]
    assert tuple(OCC3D_PALETTE_RGB[DRIVEABLE_SURFACE]) == (255, 0, 255)
    assert tuple(OCC3D_PALETTE_RGB[VEGETATION]) == (0, 175, 0)
    assert tuple(OCC3D_PALETTE_RGB[FREE]) == (255, 255, 255)
    assert not OCC3D_PALETTE_RGB.flags.writeable


# --- bev_semantics ---------------------------------------------------------------


def test_bev_semantics_hand_cases():
    occ = np.full((3, 2, 4), FREE, np.uint8)
    occ[0, 0, 0], occ[0, 0, 2] = DRIVEABLE_SURFACE, CAR  # car above road
    occ[1, 0, 1], occ[1, 0, 3] = CAR, VEGETATION  # canopy above a car
    occ[2, 0, 0] = OTHERS  # 'others' is a class, not free
    occ[2, 1, 3] = PEDESTRIAN  # only the top layer
    bev = bev_semantics(occ)
    assert bev.dtype == np.uint8 and bev.shape == (3, 2)
    expected = np.array([[CAR, FREE], [VEGETATION, FREE], [OTHERS, PEDESTRIAN]])
    np.testing.assert_array_equal(bev, expected)


def test_bev_semantics_matches_a_per_column_loop():
    rng = np.random.default_rng(3)
    occ = np.where(rng.random((7, 5, 6)) < 0.7, FREE, rng.integers(0, 17, (7, 5, 6)))
    occ = occ.astype(np.uint8)
    ref = np.full((7, 5), FREE, np.uint8)
    for i in range(7):
        for j in range(5):
            for k in range(6):  # bottom to top: the last non-free wins
                if occ[i, j, k] != FREE:
                    ref[i, j] = occ[i, j, k]
    np.testing.assert_array_equal(bev_semantics(occ), ref)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((4, 4), np.uint8), np.zeros((2, 4, 4, 4), np.uint8), np.zeros((4, 4, 4)),
     np.full((4, 4, 4), 18, np.uint8), np.zeros((4, 4, 4), bool), [[[0]]]],
    ids=["2d", "4d", "float", "class18", "bool", "list"],
)
def test_bev_semantics_rejects_bad_grids(bad):
    with pytest.raises(DataError):
        bev_semantics(bad)


# --- frames, orientation, footprints ----------------------------------------------


def _rendered_class_pixels(bev: np.ndarray, rgb: tuple[int, int, int]) -> tuple[np.ndarray, tuple]:
    """Rows / cols of the pixels of colour ``rgb`` in a PNG of the BEV drawn edge to edge."""
    fig = Figure(figsize=(2, 2), dpi=50)
    ax = fig.add_axes((0, 0, 1, 1))
    extent = draw_occupancy(ax, bev, lighten=0.0)
    setup_bev_axes(ax, extent)
    ax.set_axis_off()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    image = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB")).astype(int)
    hit = np.all(np.abs(image - np.array(rgb)) <= 2, axis=-1)
    return np.argwhere(hit), image.shape[:2]


@pytest.mark.parametrize(
    "cell, where",
    [((17, 10), "up"), ((2, 10), "down"), ((10, 17), "left"), ((10, 2), "right")],
)
def test_page_orientation_x_up_y_left(cell, where):
    bev = np.full(SHAPE[:2], FREE, np.uint8)
    bev[cell] = CAR  # +x is a high axis-0 index, +y a high axis-1 index
    pixels, (height, width) = _rendered_class_pixels(bev, tuple(OCC3D_PALETTE_RGB[CAR]))
    assert len(pixels) > 0
    row, col = pixels.mean(axis=0)
    centre_r, centre_c = (height - 1) / 2, (width - 1) / 2
    assert {"up": row < centre_r - 5, "down": row > centre_r + 5,
            "left": col < centre_c - 5, "right": col > centre_c + 5}[where]


def test_trajectory_lidar_to_ego_and_page_side():
    # lidar x right = ego -y: a waypoint to the right of the lidar goes right on the page.
    traj = TrajectoryView("t", np.array([[1.0, 0.0], [0.0, 5.0]]))
    points, _ = trajectory_ego(traj, lidar2ego_matrix())
    np.testing.assert_allclose(points, [[LIDAR_X, -1.0], [LIDAR_X + 5.0, 0.0]], atol=1e-9)
    fig = new_figure(3, 3)
    ax = fig.add_subplot(1, 1, 1)
    setup_bev_axes(ax, (-10, 10, -10, 10))
    centre = ax.transData.transform((0.0, 0.0))  # data = (ego y, ego x)
    right = ax.transData.transform((points[0, 1], points[0, 0]))
    ahead = ax.transData.transform((points[1, 1], points[1, 0]))
    assert right[0] > centre[0]  # display x grows to the right
    assert ahead[1] > centre[1]  # display y grows upward


def test_heading_from_path_straight_arc_and_stop():
    start = np.array([LIDAR_X, 0.0])
    straight = start + np.stack([np.arange(1, 7) * 2.0, np.zeros(6)], 1)
    np.testing.assert_allclose(heading_from_path(straight, start), 0.0, atol=1e-12)
    # Points on a circle of radius r centred at start + (0, r): tangent yaw = arc angle.
    r, ang = 20.0, np.arange(1, 7) * 0.1
    arc = start + np.stack([r * np.sin(ang), r * (1 - np.cos(ang))], 1)
    heading = heading_from_path(arc, start)
    np.testing.assert_allclose(heading[:-1], ang[:-1], atol=1e-9)  # chords are exact
    assert abs(heading[-1] - ang[-1]) < 0.1  # one-sided at the end
    stopped = np.repeat(start[None], 6, 0)
    np.testing.assert_array_equal(heading_from_path(stopped, start), np.zeros(6))


@pytest.mark.parametrize("yaw", [0.0, 0.6, -2.0])
def test_ego_footprint_geometry(yaw):
    l2e = lidar2ego_matrix()
    rear = np.array([3.0, -1.0])
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    lidar_xy = rear + rot @ l2e[:2, 3]
    corners = ego_footprint(lidar_xy, np.array(yaw), l2e)
    assert corners.shape == (4, 2)
    centre = rear + rot @ np.array([EGO_REAR_AXLE_TO_CENTER, 0.0])
    np.testing.assert_allclose(corners.mean(axis=0), centre, atol=1e-9)
    sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    np.testing.assert_allclose(sides, [EGO_WIDTH, EGO_LENGTH, EGO_WIDTH, EGO_LENGTH], atol=1e-9)
    front = (corners[0] + corners[1]) / 2 - centre  # front edge lies along the heading
    np.testing.assert_allclose(front, rot @ [EGO_LENGTH / 2, 0.0], atol=1e-9)


def test_rear_axle_pose_puts_the_reference_at_its_own_origin():
    traj = tiny_trajectories()[1]
    points, heading = trajectory_ego(traj, lidar2ego_matrix())
    poses = rear_axle_pose(points, heading, lidar2ego_matrix())
    for k in range(6):
        local = transform_points(np.linalg.inv(poses[k]), points[k])
        np.testing.assert_allclose(local, lidar2ego_matrix()[:2, 3], atol=1e-9)


def test_time_steps_and_costmap_index():
    assert time_steps((1.0, 2.0, 3.0), 6) == [(1.0, 1), (2.0, 3), (3.0, 5)]
    assert time_steps((1.0, 3.0), 4) == [(1.0, 1)]  # beyond the trajectory: skipped
    with pytest.raises(DataError):
        time_steps((0.7,), 6)
    assert costmap_index(tiny_costmaps(), 3.0) == 5
    assert costmap_index(tiny_costmaps(np.arange(7) * 0.5), 3.0) == 6  # current frame first
    with pytest.raises(DataError):
        costmap_index(tiny_costmaps([0.5, 1.0]), 3.0)


def test_auto_window_covers_points_and_stays_in_grid():
    extent = grid_extent((200, 200))
    assert extent == pytest.approx((-40.0, 40.0, -40.0, 40.0))
    pts = np.array([[30.0, -5.0], [36.0, 2.0]])
    win = auto_window([pts], extent)
    assert win[1] - win[0] == pytest.approx(win[3] - win[2])  # square
    assert win[0] <= 0 and win[1] >= 36.0 and win[2] <= -5 and win[3] >= 2
    assert win[0] >= -40 and win[1] <= 40 and win[2] >= -40 and win[3] <= 40
    bev = np.full((200, 200), FREE, np.uint8)
    bev[199, 100] = CAR  # x = 39.8 m
    assert CAR in bev_in_window(bev, (30.0, 40.0, -5.0, 5.0))
    assert CAR not in bev_in_window(bev, (-10.0, 10.0, -10.0, 10.0))
    assert [h.get_label() for h in class_legend_handles(bev)] == ["car"]  # free left out


# --- files ------------------------------------------------------------------------


def test_render_sample_writes_png_atomically(tmp_path):
    before = _pylab_helpers.Gcf.get_num_fig_managers()
    out = render_sample(tiny_view(costmaps=tiny_costmaps()), tmp_path / "s.png")
    assert out == tmp_path / "s.png"
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000
    Image.open(out).verify()
    out2 = render_sample(tiny_view(), tmp_path / "plain.png", step=2, times=(0.5, 1.5),
                         window=None)
    assert out2.read_bytes()[:8] == PNG_MAGIC
    assert leftovers(tmp_path, {"s.png", "plain.png"}) == []
    assert _pylab_helpers.Gcf.get_num_fig_managers() == before  # no pyplot figures
    assert matplotlib.get_backend()  # untouched, but importable


def test_render_sample_accepts_duck_typed_costmaps(tmp_path):
    real = tiny_costmaps()

    stand = SimpleNamespace(times=real.times, obstacle=real.obstacle, drivable=real.drivable,
                            sdf=real.sdf, origin=real.origin, resolution=real.resolution)
    out = render_sample(tiny_view(costmaps=stand), tmp_path / "duck.pdf")
    assert out.read_bytes()[:5] == b"%PDF-"


def test_failed_write_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    out = tmp_path / "s.png"
    out.write_bytes(b"old")

    def broken_savefig(self, fname, **kwargs):
        with open(fname, "wb") as f:
            f.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    with pytest.raises(RuntimeError):
        render_sample(tiny_view(), out)
    assert out.read_bytes() == b"old"
    assert leftovers(tmp_path, {"s.png"}) == []


@pytest.mark.parametrize("future", [True, False], ids=["future", "current"])
def test_render_gif_one_frame_per_step(tmp_path, future):
    # Three-step trajectories (and three future frames) keep the test short.
    trajs = tuple(TrajectoryView(t.name, t.waypoints_lidar[:3], style=t.style)
                  for t in tiny_trajectories())
    fut = np.stack([tiny_occ((14 - 2 * k, 8)) for k in range(4)]) if future else None
    view = tiny_view(trajectories=trajs, forecast_occ=fut, gt_future_occ=fut)
    out = render_gif(view, tmp_path / "a.gif", fps=4)
    data = out.read_bytes()
    assert data[:6] == b"GIF89a" and len(data) < 2_000_000
    with Image.open(out) as im:
        assert im.n_frames == 3  # min(frames, reference steps)
        assert im.info["duration"] == 250  # [ms] at 4 fps
    assert leftovers(tmp_path, {"a.gif"}) == []


def test_render_forecast_strip_and_scatter(tmp_path):
    fut = np.stack([tiny_occ((14 - k, 8)) for k in range(6)])
    out = render_forecast_strip(fut, fut[::-1].copy(), tmp_path / "strip.png",
                                times=(1.0, 3.0), ious=[10.0, 30.0])
    assert out.read_bytes()[:8] == PNG_MAGIC
    rows = [{"variant": "learned", "l2": 1.1, "col": 0.6},
            {"variant": "osqp", "l2": np.float32(1.2), "col": 0.2}]
    out = plot_l2_vs_collision(rows, tmp_path / "ab.png", "l2", "col")
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert leftovers(tmp_path, {"strip.png", "ab.png"}) == []


# --- validation -------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [dict(waypoints_lidar=np.zeros((6, 3))), dict(waypoints_lidar=np.full((6, 2), np.nan)),
     dict(waypoints_lidar=np.zeros((0, 2))), dict(waypoints_lidar="abc"),
     dict(waypoints_lidar=np.zeros((6, 2)), heading=np.zeros(5)),
     dict(waypoints_lidar=np.zeros((6, 2)), name="")],
    ids=["3cols", "nan", "empty", "text", "heading5", "noname"],
)
def test_trajectory_view_rejects_bad_input(kwargs):
    args = dict(name="x")
    args.update(kwargs)
    with pytest.raises(DataError):
        TrajectoryView(**args)


def test_sample_view_rejects_bad_input():
    good = tiny_occ()
    with pytest.raises(DataError, match="forecast_occ"):
        tiny_view(forecast_occ=np.stack([good[:-1]] * 6))  # frames of another grid
    with pytest.raises(DataError, match="forecast_occ"):
        tiny_view(forecast_occ=good)  # one frame, not a sequence
    with pytest.raises(DataError, match="current_occ"):
        tiny_view(current_occ=good.astype(np.float32))
    with pytest.raises(DataError, match="lidar2ego"):
        tiny_view(lidar2ego=np.eye(3))
    with pytest.raises(DataError, match="repeat"):
        tiny_view(trajectories=tiny_trajectories()[:1] * 2)
    with pytest.raises(DataError, match="TrajectoryView"):
        tiny_view(trajectories=(np.zeros((6, 2)),))
    with pytest.raises(DataError, match="costmaps"):
        tiny_view(costmaps=object())


def test_renderers_reject_bad_arguments(tmp_path):
    view = tiny_view()
    fut = np.stack([tiny_occ()] * 6)
    with pytest.raises(DataError):
        render_sample("not a view", tmp_path / "x.png")
    with pytest.raises(DataError, match="suffix"):
        render_sample(view, tmp_path / "x.jpg")
    with pytest.raises(DataError, match="step"):
        render_sample(view, tmp_path / "x.png", step=6)
    with pytest.raises(DataError, match="no map"):
        render_sample(tiny_view(costmaps=tiny_costmaps([0.5, 1.0])), tmp_path / "x.png")
    with pytest.raises(DataError, match="fps"):
        render_gif(view, tmp_path / "x.gif", fps=0)
    with pytest.raises(DataError, match=".gif"):
        render_gif(view, tmp_path / "x.png")
    with pytest.raises(DataError, match="named"):
        render_gif(tiny_view(gt_future_occ=fut), tmp_path / "x.gif", reference="nope")
    with pytest.raises(DataError, match="differ"):
        render_forecast_strip(fut, fut[:3], tmp_path / "x.png")
    with pytest.raises(DataError, match="beyond"):
        render_forecast_strip(fut[:2], fut[:2], tmp_path / "x.png")
    with pytest.raises(DataError, match="missing key"):
        plot_l2_vs_collision([{"variant": "a", "l2": 1.0}], tmp_path / "x.png", "l2", "col")
    with pytest.raises(DataError, match="numbers"):
        plot_l2_vs_collision([{"variant": "a", "l2": "x", "col": 1}], tmp_path / "x.png",
                             "l2", "col")
    with pytest.raises(DataError, match="non-empty"):
        plot_l2_vs_collision([], tmp_path / "x.png", "l2", "col")
    assert leftovers(tmp_path, set()) == []
