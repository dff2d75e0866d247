"""Cost maps: SDF sign / gradient on analytic shapes, warp of a known moving box, class
grouping, time rule, lookups, validation. Tiny shapes; fast paths are checked against
independent computations (scipy EDT, numpy isin, forward rasterisation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from occplan.config import load_config
from occplan.constants import (
    BARRIER,
    CAR,
    DRIVEABLE_SURFACE,
    FREE,
    PEDESTRIAN,
    SIDEWALK,
    VEGETATION,
)
from occplan.costmap import (
    CostMapConfig,
    CostMaps,
    bev_masks,
    build_costmaps,
    grid_gradient,
    padded_bev_codes,
    sdf_grid,
    signed_distance,
    warp_bev,
    window_nodes,
)
from occplan.costmap.build import bev_masks_reference
from occplan.costmap.distance import signed_distance_reference
from occplan.errors import ConfigError, DataError
from occplan.geometry import se2

REPO = Path(__file__).resolve().parents[1]
RES = 0.4


def grid_centers(h: int, w: int, origin=(0.0, 0.0), res=RES):
    """Cell centres (H, W, 2) [m]."""
    x = origin[0] + res * (np.arange(h) + 0.5)
    y = origin[1] + res * (np.arange(w) + 0.5)
    return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)


def se3_from_se2(x, y, yaw):
    """(4, 4) planar pose."""
    T = np.eye(4)
    T[:2, :2] = se2(x, y, yaw)[:2, :2]
    T[:2, 3] = (x, y)
    return T


# --- signed distance ---------------------------------------------------------------


@pytest.mark.parametrize("clip", [0.3, 1.0, 2.0, 3.8])
def test_fast_sdf_equals_scipy_edt(clip):
    rng = np.random.default_rng(0)
    mask = rng.random((3, 31, 47)) < 0.04
    mask[1] = False  # a map without obstacles
    mask[2, :, :20] = True
    np.testing.assert_array_equal(
        signed_distance(mask, RES, clip), signed_distance_reference(mask, RES, clip)
    )


def test_sdf_disc_matches_true_distance():
    h = w = 41
    centre, radius, clip = np.array([8.2, 8.2]), 2.5, 3.0
    p = grid_centers(h, w)
    true = np.linalg.norm(p - centre, axis=-1) - radius
    mask = true <= 0
    sdf = signed_distance(mask[None], RES, clip)[0]
    assert np.all((sdf < 0) == mask)
    band = np.abs(true) < clip - RES
    # rasterising the disc moves its boundary by at most half a cell diagonal
    assert np.abs(sdf - true)[band].max() <= RES * np.sqrt(2) / 2 + 1e-6
    np.testing.assert_array_equal(
        sdf[np.abs(true) > clip + RES], np.sign(true)[np.abs(true) > clip + RES] * clip
    )
    grad = grid_gradient(sdf[None], RES)[0]
    outward = (p - centre) / np.linalg.norm(p - centre, axis=-1, keepdims=True)
    cos = np.sum(grad * outward, axis=-1)
    norm = np.linalg.norm(grad, axis=-1)
    # beyond 1.5 cells the staircase of the rasterised disc no longer bends the gradient
    ring = (true > 1.5 * RES) & (true < clip - 2 * RES)
    assert cos[ring].min() > 0.9 and np.abs(norm[ring] - 1).max() < 0.1
    near = (true > 0) & (true <= 1.5 * RES)
    assert cos[near].mean() > 0.9  # right next to it, right on average


def test_sdf_grid_aligned_half_plane_is_exact():
    h, w, clip = 30, 12, 2.0
    mask = np.zeros((1, h, w), dtype=bool)
    mask[0, 20:] = True  # obstacle for x >= 8.0 m
    x = grid_centers(h, w)[..., 0]
    true = np.clip(8.0 - x, -clip, clip)
    sdf = signed_distance(mask, RES, clip)[0]
    np.testing.assert_allclose(sdf, true, atol=1e-6)
    grad = grid_gradient(sdf[None], RES)[0]
    unsat = np.abs(8.0 - x) < clip - RES
    np.testing.assert_allclose(grad[unsat], np.tile([-1.0, 0.0], (unsat.sum(), 1)), atol=1e-5)


def test_sdf_rotated_half_plane_within_half_cell():
    h = w = 40
    normal = np.array([np.cos(0.5), np.sin(0.5)])
    p = grid_centers(h, w)
    true = 9.0 - p @ normal  # obstacle where p . n >= 9 m
    sdf = signed_distance((true <= 0)[None], RES, 3.0)[0]
    band = np.abs(true) < 2.5
    band[:8] = band[-8:] = band[:, :8] = band[:, -8:] = False  # the plane is cut at the border
    assert np.abs(sdf - true)[band].max() <= RES * np.sqrt(2) / 2 + 1e-6
    grad = grid_gradient(sdf[None], RES)[0]
    cos = np.sum(grad * -normal, axis=-1)[band & (np.abs(true) < 2.0) & (np.abs(true) > 0.6)]
    assert cos.min() > 0.85 and cos.mean() > 0.95


def test_grid_gradient_matches_numpy():
    f = np.random.default_rng(1).random((2, 5, 7)).astype(np.float32)
    expected = np.stack(np.gradient(f, RES, axis=(1, 2)), axis=-1)
    np.testing.assert_allclose(grid_gradient(f, RES), expected, rtol=1e-5, atol=1e-5)


# --- class grouping and masks ------------------------------------------------------


def column_grid(columns: dict[tuple[int, int], dict[int, int]], shape=(4, 4, 16)):
    """(1, X, Y, Z) occupancy: free except {(x, y): {z_layer: class}}."""
    occ = np.full((1,) + shape, FREE, dtype=np.uint8)
    for (i, j), layers in columns.items():
        for k, c in layers.items():
            occ[0, i, j, k] = c
    return occ


def test_default_class_grouping_and_height_band():
    cfg = CostMapConfig()  # band = layers 0..7 (centres -0.8 .. 2.0 m)
    occ = column_grid({
        (0, 0): {3: CAR},  # car at z = 0.4 m -> obstacle
        (0, 1): {8: CAR},  # car voxel at z = 2.4 m, above the band -> not an obstacle
        (0, 2): {4: VEGETATION},  # static scenery: not a hard obstacle by default
        (0, 3): {1: DRIVEABLE_SURFACE},
        (1, 0): {1: SIDEWALK},  # other ground: neither
        (1, 1): {1: DRIVEABLE_SURFACE, 4: PEDESTRIAN},
        (1, 2): {12: DRIVEABLE_SURFACE},  # a bridge deck 4 m up is not the ego's road
        (1, 3): {0: BARRIER},
    })  # fmt: skip
    obstacle, drivable = bev_masks(occ, cfg)
    expect_obs = np.zeros((4, 4), bool)
    expect_obs[0, 0] = expect_obs[1, 1] = expect_obs[1, 3] = True
    expect_drv = np.zeros((4, 4), bool)
    expect_drv[0, 3] = expect_drv[1, 1] = True
    np.testing.assert_array_equal(obstacle[0], expect_obs)
    np.testing.assert_array_equal(drivable[0], expect_drv)
    hard = CostMapConfig(obstacle_classes=tuple(range(11)) + (15, 16))
    assert bev_masks(occ, hard)[0][0, 0, 2]


@pytest.mark.parametrize("nz", [16, 8, 5])  # 5: the reference fallback path
@pytest.mark.parametrize(
    "classes, z_band",
    [
        (tuple(range(11)), (-1.0, 2.0)),
        ((3, 5, 6, 9, 16), (0.0, 5.4)),
        ((0,), (1.0, 1.2)),
        ((12, 13, 14), (-1.0, -0.8)),
        ((), (-1.0, 5.4)),
    ],
)
def test_bev_masks_fast_path_matches_reference(nz, classes, z_band):
    rng = np.random.default_rng(nz)
    values = np.array([FREE] * 18 + list(range(17)), dtype=np.uint8)
    occ = rng.choice(values, size=(2, 9, 11, nz))
    drivable = tuple(c for c in (DRIVEABLE_SURFACE, 15) if c not in classes)
    z_min, z_max = z_band
    cfg = CostMapConfig(obstacle_classes=classes, drivable_classes=drivable, z_min=z_min,
                        z_max=z_max)  # fmt: skip
    if -1.0 + RES * (nz - 0.5) < z_min:  # no voxel centre of this grid in the band
        with pytest.raises(ConfigError, match="height band"):
            bev_masks(occ, cfg)
        return
    fast, ref = bev_masks(occ, cfg), bev_masks_reference(occ, cfg)
    np.testing.assert_array_equal(fast[0], ref[0])
    np.testing.assert_array_equal(fast[1], ref[1])


# --- warp of a known moving box ----------------------------------------------------


@pytest.mark.parametrize("time_rule", ["nearest", "union"])
def test_warp_moving_box_lands_at_true_positions(time_rule):
    """A 4.4 x 2.0 m box drives along a known path in the planning frame while the ego
    drives and turns; each frame is rasterised in its own ego frame by the forward map
    (voxel centre -> planning frame -> inside the box?) and must land where the box
    truly is once warped back."""
    cfg = CostMapConfig(time_rule=time_rule)
    k = 3
    times = 0.5 * np.arange(1, k + 1)
    box_xy = np.stack([12.0 + 6.0 * times, 3.0 - 1.0 * times], axis=-1)  # (K, 2) [m]
    box_yaw = 0.2 * times  # [rad]
    half = np.array([2.2, 1.0])  # [m]
    ego_poses = np.stack([se3_from_se2(5.0 * t, 0.8 * t**2, 0.15 * t) for t in times])
    x_src = -40.0 + RES * (np.arange(200) + 0.5)
    p_ego = np.stack(np.meshgrid(x_src, x_src, indexing="ij"), axis=-1)  # (X, Y, 2)
    occ = np.full((k, 200, 200, 16), FREE, dtype=np.uint8)
    occ[..., 1] = DRIVEABLE_SURFACE

    def inside_box(p_plan, j, grow=0.0):
        c, s = np.cos(box_yaw[j]), np.sin(box_yaw[j])
        d = p_plan - box_xy[j]
        local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
        return np.all(np.abs(local) <= half + grow, axis=-1)

    for j in range(k):
        p_plan = p_ego @ ego_poses[j][:2, :2].T + ego_poses[j][:2, 3]
        occ[j, inside_box(p_plan, j), 3:6] = CAR

    maps = build_costmaps(occ, ego_poses, cfg, times=times)
    p_out = grid_centers(200, 200, origin=cfg.origin)
    # Two nearest-neighbour resamplings (rasterising in frame k, warping back) move a
    # boundary by at most two half-cell diagonals.
    slack = 2 * RES * np.sqrt(2) / 2
    for j in range(k):
        truth = inside_box(p_out, j)
        got = maps.obstacle[j]
        assert not np.any(got & ~inside_box(p_out, j, grow=slack))
        assert np.all(got[inside_box(p_out, j, grow=-slack)])
        assert (got & truth).sum() / (got | truth).sum() > 0.75
        np.testing.assert_allclose(p_out[got].mean(axis=0), p_out[truth].mean(axis=0), atol=0.15)
        sdf, _ = maps.lookup(np.array([times[j]] * 2), np.stack([box_xy[j], box_xy[j] + [0, 5.0]]))
        assert sdf[0] < -0.5 and sdf[1] > 1.5
    # Behind the frames' grids nothing is known: free and drivable (not penalised).
    assert maps.drivable.all() and maps.offroad(times, np.zeros((k, 2))).max() < 0


def test_warp_fine_source_grid_far_pose_uses_wide_indices():
    """A 0.02 m source grid with a pose 990 m away overflows 32-bit fixed point; the
    warp must switch to 64 bits and still land the obstacle where it belongs."""
    cfg = CostMapConfig(source_voxel_size=0.02, source_grid_min=(-2.0, -2.0, -1.0),
                        x_range=(985.0, 995.0), y_range=(-5.0, 5.0))  # fmt: skip
    occ = np.full((1, 200, 200, 8), FREE, dtype=np.uint8)
    occ[0, 100:150, 100:125, 2] = CAR  # x in [0, 1), y in [0, 0.5) m of the ego frame
    maps = build_costmaps(occ, se3_from_se2(990.0, 0.0, 0.0)[None], cfg)
    x, y = maps.cell_centers()
    i, j = np.nonzero(maps.obstacle[0])
    assert i.size > 0
    assert np.all((x[i] > 990.0 - 1e-6) & (x[i] < 991.0)) and np.all(np.abs(y[j]) < 0.5)


def test_warp_identity_pose_is_a_copy():
    cfg = CostMapConfig()
    occ = np.full((1, 200, 200, 16), FREE, dtype=np.uint8)
    rng = np.random.default_rng(3)
    cars = rng.random((200, 200)) < 0.05
    occ[0, cars, 4] = CAR
    maps = build_costmaps(occ, np.eye(4)[None], cfg)
    np.testing.assert_array_equal(maps.obstacle[0], cars)


def test_warp_rejects_codes_without_the_unknown_ring():
    cfg = CostMapConfig()
    occ = np.full((1, 200, 200, 16), FREE, dtype=np.uint8)
    occ[0, 50:60, 50:60, 4] = CAR
    padded = padded_bev_codes(occ, cfg)
    assert padded.shape == (1, 202, 202)
    obstacle, _ = warp_bev(padded, np.eye(4)[None], cfg)
    np.testing.assert_array_equal(obstacle[0], occ[0, :, :, 4] == CAR)
    with pytest.raises(DataError, match="ring of unknown cells"):
        warp_bev(padded[:, 1:-1, 1:-1], np.eye(4)[None], cfg)  # the bare column codes
    with pytest.raises(DataError, match="padded_bev_codes output"):
        warp_bev(padded.astype(np.int64), np.eye(4)[None], cfg)


# --- time rule and lookups ---------------------------------------------------------


def two_frame_maps(time_rule):
    obstacle = np.zeros((2, 20, 20), dtype=bool)
    obstacle[0, 2:4, 2:4] = True  # frame at 0.5 s: box near (1.2, 1.2) m
    obstacle[1, 14:16, 14:16] = True  # frame at 1.0 s: box near (6.0, 6.0) m
    return CostMaps.from_masks(
        times=[0.5, 1.0], obstacle=obstacle, drivable=np.ones_like(obstacle), origin=(0.0, 0.0),
        resolution=RES, time_rule=time_rule, sdf_clip=2.0,
    )  # fmt: skip


def test_time_rule_nearest_and_union():
    t = np.array([0.0, 0.5, 0.7, 0.75, 0.8, 1.0, 3.0])
    near = two_frame_maps("nearest")
    k0, k1 = near.frame_indices(t)
    np.testing.assert_array_equal(k0, [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(k0, k1)
    union = two_frame_maps("union")
    k0, k1 = union.frame_indices(t)
    np.testing.assert_array_equal(k0, [0, 0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(k1, [0, 0, 1, 1, 1, 1, 1])
    p = np.array([[1.2, 1.2], [6.0, 6.0]])
    tt = np.full(2, 0.7)
    s_near, _ = near.lookup(tt, p)
    s_union, _ = union.lookup(tt, p)
    assert s_near[0] < 0 < s_near[1]  # only the 0.5 s box
    assert s_union[0] < 0 and s_union[1] < 0  # both boxes
    s0, _ = near.lookup(np.full(2, 0.5), p)
    s1, _ = near.lookup(np.full(2, 1.0), p)
    np.testing.assert_allclose(s_union, np.minimum(s0, s1))
    grid_sdf, _ = union.maps_at(np.array([0.7]))
    np.testing.assert_array_equal(grid_sdf[0], np.minimum(near.sdf[0], near.sdf[1]))


def test_single_map_and_maps_at_nearest():
    near = two_frame_maps("nearest")
    sdf, grad = near.maps_at(np.array([0.2, 0.9]))
    np.testing.assert_array_equal(sdf, near.sdf)
    np.testing.assert_array_equal(grad, near.grad)
    one = CostMaps.from_masks([1.0], near.obstacle[:1], near.drivable[:1], (0.0, 0.0), RES)
    k0, k1 = one.frame_indices(np.array([0.0, 1.0, 7.0]))
    assert k0.tolist() == k1.tolist() == [0, 0, 0]


def test_lookup_bilinear_and_outside():
    maps = two_frame_maps("nearest")
    x, y = maps.cell_centers()
    pts = np.array([[x[5], y[7]], [0.5 * (x[5] + x[6]), y[7]], [-1.0, 3.0], [3.0, 8.1]])
    sdf, grad = maps.lookup(0.5, pts)
    assert sdf[0] == pytest.approx(maps.sdf[0, 5, 7])
    np.testing.assert_allclose(grad[0], maps.grad[0, 5, 7])
    assert sdf[1] == pytest.approx(0.5 * (maps.sdf[0, 5, 7] + maps.sdf[0, 6, 7]), abs=1e-6)
    assert sdf[2] == sdf[3] == maps.sdf_clip  # outside the 8 x 8 m map: clipped free value
    np.testing.assert_array_equal(grad[2:], 0.0)
    d = maps.offroad(np.full(4, 0.5), pts)
    assert np.all(d <= -maps.sdf_clip + 1e-6)  # everything drivable


def test_offroad_distance_sign_and_gradient():
    drivable = np.zeros((1, 30, 30), dtype=bool)
    drivable[0, :, 10:20] = True  # road for 4 <= y < 8 m
    maps = CostMaps.from_masks([0.5], ~np.ones_like(drivable), drivable, (0.0, 0.0), RES)
    pts = np.array([[5.0, 5.8], [5.0, 9.0], [5.0, 2.2], [5.0, 7.6], [5.0, 1.0]])
    d, g = maps.offroad_lookup(np.full(5, 0.5), pts)
    np.testing.assert_allclose(d, [-1.8, 1.0, 1.8, -0.4, 2.0], atol=1e-6)  # true distances
    np.testing.assert_allclose(g[1], [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(g[3], [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(g[4], [0.0, 0.0], atol=1e-6)  # saturated at the clip
    # Outside the map the border values extend outward.
    np.testing.assert_allclose(maps.offroad(0.5, np.array([[-3.0, 9.0]])), d[1:2], atol=1e-6)


def test_sdf_grid_samples_the_maps():
    maps = two_frame_maps("union")
    origin = window_nodes(np.array([[1.0, 1.0], [6.5, 5.0]]), spacing=0.8, shape=(8, 6))
    # centred on (3.75, 3.0): lower corner (0.95, 1.0) snapped to the 0.8 m lattice
    assert origin == pytest.approx((0.8, 0.8))
    grid = sdf_grid(maps, np.array([0.5, 0.7]), origin, 0.8, (8, 6))
    assert grid.values.shape == (2, 8, 6)
    xy = np.stack(np.meshgrid(grid.x_nodes, grid.y_nodes, indexing="ij"), -1).reshape(-1, 2)
    expect, _ = maps.lookup(np.full(len(xy), 0.7), xy)
    np.testing.assert_allclose(grid.values[1].reshape(-1), expect)
    assert grid.covers(np.array([[1.0, 1.2], [0.0, 0.0]])).tolist() == [True, False]


# --- config and validation ---------------------------------------------------------


def test_yaml_default_is_the_dataclass_default():
    assert load_config(CostMapConfig, REPO / "configs" / "costmap.yaml") == CostMapConfig()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"obstacle_classes": (4, 17)},
        {"drivable_classes": (18,)},
        {"obstacle_classes": (11,)},  # overlaps the default drivable class
        {"z_min": 2.0, "z_max": 1.0},
        {"resolution": 0.0},
        {"x_range": (-40.0, 40.1)},
        {"time_rule": "linear"},
        {"sdf_clip": float("nan")},
    ],
)
def test_config_rejects(kwargs):
    with pytest.raises(ConfigError):
        CostMapConfig(**kwargs)


def good_inputs(k=2):
    occ = np.full((k, 200, 200, 16), FREE, dtype=np.uint8)
    return occ, np.tile(np.eye(4), (k, 1, 1))


def _with_voxel(occ, index, value):
    occ = occ.copy()
    occ[index] = value
    return occ


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda o, p: (o.astype(np.int64), p), "dtype"),
        (lambda o, p: (o[..., 0], p), "shape"),
        (lambda o, p: (np.where(o == FREE, 18, o).astype(np.uint8), p), "class id 18"),
        # one voxel out of range, in a layer outside the height band, read in the same pass
        (lambda o, p: (_with_voxel(o, (1, 199, 0, 15), 18), p), "class id 18"),
        (lambda o, p: (_with_voxel(o, (0, 3, 5, 2), 200), p), "class id 200"),  # bit 7 set
        (lambda o, p: (_with_voxel(o[..., :12], (0, 3, 5, 2), 18), p), "class id 18"),  # Z % 8
        (lambda o, p: (o, p[:1]), "shape"),
        (lambda o, p: (o, p * 1.1), "rigid"),
        (lambda o, p: (o, p @ np.diag([1.0, -1.0, 1.0, 1.0])), "rigid"),  # a reflection
        (lambda o, p: (o, np.where(np.eye(4, dtype=bool), p, np.nan)), "NaN"),
        (lambda o, p: (o, p + np.eye(4)[3] * 0), None),
    ],
)
def test_build_rejects_bad_inputs(mutate, match):
    occ, poses = mutate(*good_inputs())
    if match is None:  # the unchanged control case builds
        assert build_costmaps(occ, poses, CostMapConfig()).shape == (2, 200, 200)
        return
    with pytest.raises(DataError, match=match):
        build_costmaps(occ, poses, CostMapConfig())


def test_build_rejects_global_poses_and_bad_times():
    occ, poses = good_inputs()
    poses[1, 0, 3] = 5000.0
    with pytest.raises(DataError, match="global poses"):
        build_costmaps(occ, poses, CostMapConfig())
    with pytest.raises(DataError, match="increasing"):
        build_costmaps(*good_inputs(), CostMapConfig(), times=np.array([1.0, 0.5]))


def test_container_rejects_inconsistent_fields():
    maps = two_frame_maps("nearest")
    fields = dict(times=maps.times, obstacle=maps.obstacle, drivable=maps.drivable,
                  sdf=maps.sdf, grad=maps.grad, origin=maps.origin, resolution=RES)  # fmt: skip
    with pytest.raises(DataError, match="sign"):
        CostMaps(**{**fields, "sdf": np.abs(maps.sdf)})
    with pytest.raises(DataError, match="NaN"):
        CostMaps(**{**fields, "grad": np.full_like(maps.grad, np.nan)})
    sdf = maps.sdf.copy()
    sdf[1, 2, 3] = -np.inf
    with pytest.raises(DataError, match="sdf: holds NaN or inf"):
        CostMaps(**{**fields, "sdf": sdf})
    with pytest.raises(DataError, match="times: holds NaN or inf"):
        CostMaps(**{**fields, "times": np.array([0.5, np.inf])})
    sdf = maps.sdf.copy()
    sdf[1, 14, 14] = 0.1  # an obstacle cell
    with pytest.raises(DataError, match="in 1 cells"):
        CostMaps(**{**fields, "sdf": sdf})
    with pytest.raises(DataError, match="bool"):
        CostMaps(**{**fields, "obstacle": maps.obstacle.astype(np.uint8)})
    with pytest.raises(DataError, match="shape"):
        CostMaps(**{**fields, "times": [0.5]})
    with pytest.raises(DataError, match="sdf_clip"):
        CostMaps(**{**fields, "sdf": maps.sdf * 2})
    with pytest.raises(DataError, match="xy shape"):
        maps.lookup(np.zeros(3), np.zeros((3, 3)))
    with pytest.raises(DataError, match="NaN"):
        maps.lookup(np.zeros(1), np.full((1, 2), np.nan))
