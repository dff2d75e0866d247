"""Property tests (hypothesis) of the cost maps: random masks, poses and queries never
give NaN, the SDF sign follows the mask, values stay within the clip, the fast field
equals the scipy EDT, and lookups at cell centres return the grid."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from occplan.constants import FREE, NUM_CLASSES
from occplan.costmap import CostMapConfig, CostMaps, build_costmaps, signed_distance
from occplan.costmap.distance import signed_distance_reference
from occplan.geometry import se2

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

masks = st.tuples(st.integers(1, 3), st.integers(2, 14), st.integers(2, 14)).flatmap(
    lambda shape: arrays(np.bool_, shape)
)


@SETTINGS
@given(obstacle=masks, clip=st.floats(0.2, 3.5), res=st.sampled_from([0.2, 0.4, 0.5]),
       rule=st.sampled_from(["nearest", "union"]), seed=st.integers(0, 2**31 - 1))  # fmt: skip
def test_costmaps_from_random_masks(obstacle, clip, res, rule, seed):
    rng = np.random.default_rng(seed)
    drivable = rng.random(obstacle.shape) < 0.5
    k = obstacle.shape[0]
    maps = CostMaps.from_masks(np.arange(1, k + 1) * 0.5, obstacle, drivable, (-1.0, 2.0), res,
                               rule, clip)  # fmt: skip
    for field, region in ((maps.sdf, obstacle), (maps.offroad_dist, drivable)):
        assert np.all(np.isfinite(field))
        assert np.all((field < 0) == region)
        assert np.abs(field).max() <= clip + 1e-6
    np.testing.assert_array_equal(maps.sdf, signed_distance_reference(obstacle, res, clip))
    m = 64
    x0, x1, y0, y1 = maps.extent
    xy = np.stack([rng.uniform(x0 - 2, x1 + 2, m), rng.uniform(y0 - 2, y1 + 2, m)], axis=-1)
    t = rng.uniform(-1.0, 4.0, m)
    sdf, grad = maps.lookup(t, xy)
    off, ogrd = maps.offroad_lookup(t, xy)
    for a in (sdf, grad, off, ogrd):
        assert np.all(np.isfinite(a))
    assert np.all(np.abs(sdf) <= clip + 1e-6) and np.all(np.abs(off) <= clip + 1e-6)
    # at cell centres the lookup returns the grid value of the map the time rule picks
    xc, yc = maps.cell_centers()
    i, j = rng.integers(0, len(xc), m), rng.integers(0, len(yc), m)
    s_c, _ = maps.lookup(t, np.stack([xc[i], yc[j]], axis=-1))
    k0, k1 = maps.frame_indices(t)
    expect = np.minimum(maps.sdf[k0, i, j], maps.sdf[k1, i, j])
    np.testing.assert_allclose(s_c, expect, atol=1e-6)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 3),
    xy=st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
    yaw=st.floats(-np.pi, np.pi),
)
def test_build_from_random_occupancy_and_pose(seed, k, xy, yaw):
    rng = np.random.default_rng(seed)
    values = np.array([FREE] * 30 + list(range(NUM_CLASSES - 1)), dtype=np.uint8)
    occ = rng.choice(values, size=(k, 200, 200, 16))
    poses = np.tile(np.eye(4), (k, 1, 1))
    poses[:, :3, :3][:, :2, :2] = se2(xy[0], xy[1], yaw)[:2, :2]
    poses[:, :2, 3] = xy
    maps = build_costmaps(occ, poses, CostMapConfig(time_rule="union"))
    assert np.all(np.isfinite(maps.sdf)) and np.all(np.isfinite(maps.grad))
    assert np.all((maps.sdf < 0) == maps.obstacle)
    assert np.all((maps.offroad_dist < 0) == maps.drivable)
    # build_costmaps skips the container's checks: the validating constructor accepts
    # what it built, with the same field types
    values = {f.name: getattr(maps, f.name) for f in dataclasses.fields(CostMaps)}
    checked = CostMaps(**values)
    for name, value in values.items():
        assert type(getattr(checked, name)) is type(value), name
        np.testing.assert_array_equal(getattr(checked, name), value)
    q = rng.uniform(-50, 50, size=(32, 2))
    sdf, grad = maps.lookup(rng.uniform(0, 3, 32), q)
    assert np.all(np.isfinite(sdf)) and np.all(np.isfinite(grad))


def test_fast_field_handles_empty_and_full_maps():
    mask = np.zeros((2, 5, 6), dtype=bool)
    mask[1] = True
    out = signed_distance(mask, 0.4, 1.0)
    assert np.all(out[0] == 1.0) and np.all(out[1] == -1.0)
