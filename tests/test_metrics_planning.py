"""Published planning metric (L2, box collision): parity with the reference and the spec.

Three independent checks:
* a golden file produced by running the public OccWorld reference code
  (``utils/metric_stp3.py``, OpenCV 4.8.0, scikit-image 0.21) outside the repo;
* a slow re-implementation written here from the spec, pixel by pixel (iterative
  Bresenham / clipping / fixed-point scan lines instead of the closed forms);
* hand-built cases with known answers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from occplan.errors import DataError
from occplan.metrics import planning as P

GOLDEN = Path(__file__).parent / "data" / "planning_reference_golden.npz"
S = 200  # published grid: 200 x 200 cells of 0.5 m


# --------------------------------------------------------------------------------------
# Slow reference written from the spec (pixel loops, no vectorisation)
# --------------------------------------------------------------------------------------


def slow_clip(x1, y1, x2, y2, size):
    """Cohen-Sutherland as OpenCV's clipLine, with C integer division."""

    def cdiv(a, b):
        q = abs(a) // abs(b)
        return q if (a >= 0) == (b > 0) else -q

    r = b = size - 1

    def code(x, y):
        return (x < 0) + (x > r) * 2 + (y < 0) * 4 + (y > b) * 8

    c1, c2 = code(x1, y1), code(x2, y2)
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else b
            x1 += cdiv((a - y1) * (x2 - x1), y2 - y1)
            y1 = a
            c1 = (x1 < 0) + (x1 > r) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else b
            x2 += cdiv((a - y2) * (x2 - x1), y2 - y1)
            y2 = a
            c2 = (x2 < 0) + (x2 > r) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else r
                y1 += cdiv((a - x1) * (y2 - y1), x2 - x1)
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else r
                y2 += cdiv((a - x2) * (y2 - y1), x2 - x1)
                x2 = a
                c2 = 0
    return x1, y1, x2, y2, (c1 | c2) == 0


def slow_line(img, p, q):
    """8-connected Bresenham with OpenCV's error update, from the left endpoint."""
    x1, y1, x2, y2 = int(p[0]), int(p[1]), int(q[0]), int(q[1])
    if not all(0 <= v < S for v in (x1, y1, x2, y2)):
        x1, y1, x2, y2, ok = slow_clip(x1, y1, x2, y2, S)
        if not ok:
            return
    if x2 < x1:
        x1, y1, x2, y2 = x2, y2, x1, y1
    dx, dy = x2 - x1, y2 - y1
    sy = -1 if dy < 0 else 1
    dy = abs(dy)
    vert = dy > dx
    big, small = (dy, dx) if vert else (dx, dy)
    err = big - 2 * small
    x, y = x1, y1
    for _ in range(big + 1):
        img[y, x] = True
        minor = err < 0
        err += -2 * small + (2 * big if minor else 0)
        if vert:
            y += sy
            x += 1 if minor else 0
        else:
            x += 1
            y += sy if minor else 0


def slow_fill_poly(img, pts):
    """OpenCV 4.8 fillPoly of one integer polygon: outlines, then scan lines."""
    n = len(pts)
    edges = []
    for i in range(n):
        p0, p1 = pts[i - 1], pts[i]
        slow_line(img, p0, p1)
        outside = not all(0 <= v < S for v in (*p0, *p1))
        x0c, y0c, x1c, y1c = p0[0], p0[1], p1[0], p1[1]
        half = 0 if outside else 1 << 15
        ax0, ax1 = (x0c << 16) + half, (x1c << 16) + half
        ay0, ay1 = y0c, y1c
        if outside:
            cx0, cy0, cx1, cy1, _ = slow_clip(int(x0c), int(y0c), int(x1c), int(y1c), S)
            if cy0 != cy1:
                ax0, ax1, ay0, ay1 = cx0 << 16, cx1 << 16, cy0, cy1
        if p0[1] == p1[1]:
            continue
        num, den = ax1 - ax0, ay1 - ay0
        dxf = abs(num) // abs(den) * (1 if (num >= 0) == (den > 0) else -1)
        if p0[1] < p1[1]:
            edges.append([p0[1], p1[1], ax0 + (p0[1] - ay0) * dxf, dxf])
        else:
            edges.append([p1[1], p0[1], ax1 + (p1[1] - ay1) * dxf, dxf])
    if not edges:
        return
    for y in range(min(e[0] for e in edges), min(max(e[1] for e in edges), S)):
        xs = sorted(e[2] + (y - e[0]) * e[3] for e in edges if e[0] <= y < e[1])
        if y < 0:
            continue
        for a, b in zip(xs[0::2], xs[1::2], strict=True):
            x1, x2 = a >> 16, b >> 16
            if x1 < S and x2 >= 0:
                img[y, max(x1, 0) : min(x2, S - 1) + 1] = True


def slow_obstacle_raster(boxes, types, valid, fut, masks, fut_yaw):
    """Spec section 1: vehicle / human agents, box centre + cumsum, yaw_s convention."""
    occ = np.zeros((6, S, S), dtype=bool)
    for i in range(len(boxes)):
        if not valid[i] or not (2 <= types[i] <= 8 or 14 <= types[i] <= 23):
            continue
        yaw0 = -1 * (boxes[i, 6] + np.pi / 2)
        pos, yaw = boxes[i, :2].copy(), yaw0
        cum = np.cumsum(fut[i], axis=0)
        cyaw = np.cumsum(fut_yaw[i])
        for t in range(6):
            if masks[i, t] != 1:
                continue
            pos = boxes[i, :2] + cum[t]
            yaw = cyaw[t] + yaw0
            half_l, half_w = boxes[i, 4] / 2, boxes[i, 3] / 2
            corners = []
            for cx, cy in ((half_l, half_w), (-half_l, half_w), (-half_l, -half_w),
                           (half_l, -half_w)):  # fmt: skip
                x = (np.cos(yaw) * cx + (-np.sin(yaw)) * cy) + pos[0]
                y = (np.sin(yaw) * cx + np.cos(yaw) * cy) + pos[1]
                corners.append((int(np.rint(((x + 49.75) + 0.25) / 0.5)),
                                int(np.rint(((-y + 49.75) + 0.25) / 0.5))))  # fmt: skip
            slow_fill_poly(occ[t], corners)
    return occ


def slow_ego_cells():
    """skimage polygon rule: closed box [i0, i1] x [j0, j1] in cell units."""
    i0, i1 = (-4.084 / 2 + 0.5 + 49.75) / 0.5, (4.084 / 2 + 0.5 + 49.75) / 0.5
    j0, j1 = (-1.85 / 2 + 49.75) / 0.5, (1.85 / 2 + 49.75) / 0.5
    return [(i, j) for i in range(S) for j in range(S) if i0 <= i <= i1 and j0 <= j <= j1]


def slow_collisions(traj, occ):
    out = np.zeros(6, dtype=bool)
    for t in range(6):
        for i, j in slow_ego_cells():
            v = min(max(int(S - (traj[t, 1] / 0.5 + i)), 0), S - 1)
            u = min(max(int(traj[t, 0] / 0.5 + j), 0), S - 1)
            out[t] |= occ[t, v, u]
    return out


# --------------------------------------------------------------------------------------
# Random samples
# --------------------------------------------------------------------------------------


def random_sample(rng, n_agents=None):
    speed = rng.uniform(0, 12)
    s = speed * 0.5 * np.arange(1, 7)
    head = rng.uniform(-0.06, 0.06) * s
    gt = np.stack([-np.sin(head) * s, np.cos(head) * s], -1)
    pred = gt + np.cumsum(rng.normal(0, rng.choice([0.2, 1.0, 2.0]), (6, 2)), 0)
    n = int(rng.integers(0, 25)) if n_agents is None else n_agents
    types = rng.choice([2, 7, 9, 12, 14, 17, 23, 0], n)
    near = rng.random(n) < 0.4
    k = rng.integers(0, 6, n)
    boxes = np.zeros((n, 7))
    boxes[:, 0] = np.where(near, pred[k, 0] + rng.normal(0, 3, n), rng.uniform(-60, 60, n))
    boxes[:, 1] = np.where(near, pred[k, 1] + rng.normal(0, 4, n), rng.uniform(-60, 60, n))
    boxes[:, 3] = rng.uniform(0.4, 2.5, n)
    boxes[:, 4] = rng.uniform(0.4, 10, n)
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    fut = rng.normal(0, 1, (n, 6, 2))
    masks = (rng.random((n, 6)) < 0.85).astype(float)
    fut_yaw = rng.normal(0, 0.1, (n, 6))
    valid = rng.random(n) < 0.9
    return pred, gt, boxes, types, valid, fut, masks, fut_yaw


def agents_of(sample):
    return P.AgentsLidar.from_arrays(*sample[2:])


# --------------------------------------------------------------------------------------
# Parity with the reference code (golden) and the slow re-implementation
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def golden():
    return dict(np.load(GOLDEN))


def test_golden_collisions_and_l2_match_reference(golden):
    acc = P.PlanningMetricAccumulator()
    for s in range(len(golden["pred"])):
        m = acc.add(golden["pred"][s], golden["gt"][s], np.ones(6), golden["boxes"][s],
                    golden["types"][s], golden["valid"][s], golden["fut"][s],
                    golden["masks"][s], golden["fut_yaw"][s])  # fmt: skip
        np.testing.assert_array_equal(m.collision, golden["ref_col"][s])
        np.testing.assert_array_equal(m.gt_collision, golden["ref_gt_col"][s])
        # the reference's per-sample conventions from our per-step values
        for h, steps in enumerate((2, 4, 6)):
            assert abs(m.l2[:steps].mean() - golden["ref_l2_avg"][s, h]) < 1e-9
            assert abs(m.l2[steps - 1] - golden["ref_l2_single"][s, h]) < 1e-9
            assert abs(m.collision[:steps].mean() - golden["ref_box_col_avg"][s, h]) < 1e-6
            assert m.collision[steps - 1] == golden["ref_box_col_single"][s, h]
    summary = acc.summary()
    n = len(golden["pred"])
    for h, key in enumerate(("1s", "2s", "3s")):
        ref_at = 100 * golden["ref_box_col_single"][:, h].sum() / n
        assert summary[f"plan.col_box_at_t.{key}"] == pytest.approx(ref_at, abs=1e-9)
        ref_avg = golden["ref_l2_avg"][:, h].mean()
        assert summary[f"plan.l2_avg_up_to_t.{key}"] == pytest.approx(ref_avg, abs=1e-9)
    assert golden["ref_col"].sum() > 0 and golden["ref_gt_col"].sum() > 0  # cases exercised


def test_golden_rasters_match_reference(golden):
    for s, packed in enumerate(golden["ref_raster_packed"]):
        ref = np.unpackbits(packed)[: 6 * S * S].reshape(6, S, S).astype(bool)
        agents = P.AgentsLidar.from_arrays(
            golden["boxes"][s], golden["types"][s], golden["valid"][s], golden["fut"][s],
            golden["masks"][s], golden["fut_yaw"][s],
        )
        np.testing.assert_array_equal(P.obstacle_raster(agents), ref)
        assert ref.any()


@pytest.mark.parametrize("seed", range(4))
def test_raster_and_collisions_match_slow_reimplementation(seed):
    rng = np.random.default_rng(seed)
    for _ in range(3):
        sample = random_sample(rng)
        agents = agents_of(sample)
        slow = slow_obstacle_raster(*sample[2:])
        np.testing.assert_array_equal(P.obstacle_raster(agents), slow)
        col, gt_col = P.box_collisions([sample[0], sample[1]], agents)
        np.testing.assert_array_equal(col, slow_collisions(sample[0], slow))
        np.testing.assert_array_equal(gt_col, slow_collisions(sample[1], slow))


def test_random_polygons_with_clipping_match_slow_fill():
    rng = np.random.default_rng(5)
    polys = np.concatenate([
        rng.integers(-40, 240, (40, 4, 2)),  # large, mostly clipped
        rng.integers(90, 110, (1, 1, 2)) + rng.integers(-3, 4, (40, 4, 2)),  # tiny, degenerate
    ])  # fmt: skip
    for poly in polys:
        ref = np.zeros((S, S), dtype=bool)
        slow_fill_poly(ref, [tuple(map(int, p)) for p in poly])
        got = P.rasterize_polygons(poly[None].astype(np.int64), np.zeros(1, np.int64), 1, S)[0]
        np.testing.assert_array_equal(got, ref)


def test_windowed_raster_equals_crop_of_full_raster():
    rng = np.random.default_rng(9)
    poly = rng.integers(-20, 220, (30, 4, 2)).astype(np.int64)
    step = rng.integers(0, 6, 30)
    full = P.rasterize_polygons(poly, step, 6, S)
    v0, u0 = rng.integers(0, 180, 6), rng.integers(0, 180, 6)
    win = P.rasterize_polygons(poly, step, 6, S, (v0, u0, 17, 11))
    for t in range(6):
        np.testing.assert_array_equal(win[t], full[t, v0[t] : v0[t] + 17, u0[t] : u0[t] + 11])


def test_ego_box_has_the_reference_32_cells():
    cells = P.ego_box_cells()
    assert sorted(map(tuple, cells.tolist())) == slow_ego_cells()
    assert len(cells) == 32  # 8 rows (forward) x 4 columns, as the reference's comment says


# --------------------------------------------------------------------------------------
# Hand-built cases
# --------------------------------------------------------------------------------------

STRAIGHT = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], -1)  # 4 m/s straight ahead


def one_agent(x, y, length=4.0, width=2.0, yaw_lidar=0.0, lidarseg=17, steps=(0, 1, 2, 3, 4, 5)):
    """A static agent at (x, y) [m] lidar, heading yaw_lidar, present at ``steps``."""
    boxes = np.array([[x, y, 0.0, width, length, 1.5, -yaw_lidar - np.pi / 2]])
    masks = np.zeros((1, 6))
    masks[0, list(steps)] = 1
    valid = np.array([True])
    return boxes, np.array([lidarseg]), valid, np.zeros((1, 6, 2)), masks, np.zeros((1, 6))


def test_box_exactly_touching_the_ego_footprint_collides():
    # Ego at (0, 10): cells v = 180 - i (i = 97..104), u = j (j = 98..101).
    # Agent 4 x 2 m along lidar x at (2.5, 10): pixel columns 101..109 -> shares column 101.
    traj = np.tile([0.0, 10.0], (6, 1))
    touching = P.AgentsLidar.from_arrays(*one_agent(2.5, 10.0))
    apart = P.AgentsLidar.from_arrays(*one_agent(3.0, 10.0))  # columns 102..110
    assert P.box_collisions([traj], touching)[0].all()
    assert not P.box_collisions([traj], apart)[0].any()


def test_rotated_agent_vertex_decides():
    # A 2 x 2 m agent rotated by 45 deg: its left vertex at x = xa - sqrt(2).
    traj = np.tile([0.0, 10.0], (6, 1))
    xa = 0.5 + np.sqrt(2.0)  # vertex pixel column round(2 * 0.5 + 100) = 101 (ego column)
    rot = P.AgentsLidar.from_arrays(*one_agent(xa, 10.0, 2.0, 2.0, yaw_lidar=np.pi / 4))
    assert P.box_collisions([traj], rot)[0].all()
    moved = P.AgentsLidar.from_arrays(*one_agent(xa + 0.5, 10.0, 2.0, 2.0, yaw_lidar=np.pi / 4))
    assert not P.box_collisions([traj], moved)[0].any()
    # The same agent unrotated at xa: its left edge at xa - 1 = 0.91 m -> column 102: apart.
    axis = P.AgentsLidar.from_arrays(*one_agent(xa, 10.0, 2.0, 2.0, yaw_lidar=0.0))
    assert not P.box_collisions([traj], axis)[0].any()


def test_gt_colliding_steps_add_nothing_but_stay_in_the_denominator():
    # An agent on the GT path present at step 3 only (index 2); the plan goes the same way.
    agent = one_agent(0.0, 6.0 + 1.0, steps=(2,))
    acc = P.PlanningMetricAccumulator()
    m = acc.add(STRAIGHT, STRAIGHT, np.ones(6), *agent)
    assert m.gt_collision.tolist() == [False, False, True, False, False, False]
    assert not m.collision.any()
    # a second sample without agents: collisions 0 / 2 samples; GT collision counted apart
    acc.add(STRAIGHT, STRAIGHT, np.ones(6), *one_agent(30.0, 30.0))
    s = acc.summary()
    assert acc.num_samples == 2 and s["plan.col_box_at_t.2s"] == 0.0
    assert s["plan.gt_col_box_at_t.2s"] == 0.0 and acc.gt_collision_count.tolist()[2] == 1


def test_plan_collision_counted_and_conventions():
    # plan drifts into a car present at every step near (3, 12): collides at steps 5, 6 only
    pred = STRAIGHT + np.array([[0, 0], [0, 0], [0, 0], [0, 0], [3.0, 0], [3.0, 0]])
    agent = one_agent(3.0, 11.0)
    acc = P.PlanningMetricAccumulator()
    m = acc.add(pred, STRAIGHT, np.ones(6), *agent)
    assert m.collision.tolist() == [False, False, False, False, True, True]
    s = acc.summary()
    assert s["plan.col_box_at_t.1s"] == 0 and s["plan.col_box_at_t.3s"] == 100.0
    assert s["plan.col_box_avg_up_to_t.2s"] == 0.0  # steps 1..4 are clear
    assert s["plan.col_box_avg_up_to_t.3s"] == pytest.approx(100.0 * 2 / 6)
    assert s["plan.l2_at_t.3s"] == pytest.approx(3.0)
    assert s["plan.l2_avg_up_to_t.3s"] == pytest.approx(1.0)
    assert s["plan.l2_at_t.avg"] == pytest.approx((0 + 0 + 3.0) / 3)
    assert s["plan.col_box_avg_up_to_t.avg"] == pytest.approx(100.0 * (0 + 0 + 2 / 6) / 3)


def test_non_obstacle_types_invalid_agents_and_masked_steps_are_ignored():
    traj = np.tile([0.0, 10.0], (6, 1))
    barrier = P.AgentsLidar.from_arrays(*one_agent(0.0, 10.0, lidarseg=9))
    assert not P.box_collisions([traj], barrier)[0].any()
    b, t, v, f, m, y = one_agent(0.0, 10.0)
    invalid = P.AgentsLidar.from_arrays(b, t, np.array([False]), f, m, y)
    assert not P.box_collisions([traj], invalid)[0].any()
    some = P.AgentsLidar.from_arrays(*one_agent(0.0, 10.0, steps=(1, 4)))
    assert P.box_collisions([traj], some)[0].tolist() == [False, True, False, False, True, False]
    human = P.AgentsLidar.from_arrays(*one_agent(0.0, 10.0, 0.6, 0.6, lidarseg=2))
    assert P.box_collisions([traj], human)[0].all()


def test_ego_cells_beyond_the_grid_edge_are_tested_on_the_edge():
    # waypoint 60 m ahead: the ego box is clipped to row 0 (reference behaviour)
    traj = np.tile([0.0, 60.0], (6, 1))
    edge = P.AgentsLidar.from_arrays(*one_agent(0.0, 49.9, 2.0, 2.0))  # touches row 0
    assert P.box_collisions([traj], edge)[0].all()
    v, u = P.ego_cells_px(traj, P.ego_box_cells())
    assert (v == 0).all() and set(u[0].tolist()) == {98, 99, 100, 101}


def test_incomplete_gt_sample_is_skipped_and_counted():
    acc = P.PlanningMetricAccumulator()
    mask = np.array([1, 1, 1, 1, 0, 0.0])
    m = acc.add(STRAIGHT, STRAIGHT, mask, *one_agent(30.0, 30.0))
    assert not m.scored and acc.num_samples == 0 and acc.num_skipped == 1
    assert np.isnan(acc.summary()["plan.l2_at_t.1s"])


def test_merge_equals_one_pass():
    rng = np.random.default_rng(3)
    samples = [random_sample(rng) for _ in range(8)]
    one, a, b = (P.PlanningMetricAccumulator() for _ in range(3))
    for i, s in enumerate(samples):
        one.add(s[0], s[1], np.ones(6), *s[2:])
        (a if i % 2 else b).add(s[0], s[1], np.ones(6), *s[2:])
    a.merge(b)
    np.testing.assert_array_equal(a.collision_count, one.collision_count)
    np.testing.assert_array_equal(a.gt_collision_count, one.gt_collision_count)
    np.testing.assert_allclose(a.l2_sum, one.l2_sum, rtol=0, atol=1e-12)
    c = P.PlanningMetricAccumulator()
    c.load_state_dict(a.state_dict())
    assert c.summary() == a.summary() and c.counts() == a.counts()


def test_from_sample_duck_typing():
    class Agents:
        boxes, lidarseg_type, valid, fut_trajs, fut_masks, fut_yaw = one_agent(0.0, 7.0)

    class Sample:
        gt_traj, gt_traj_mask, agents = STRAIGHT, np.ones(6, np.float32), Agents

    acc = P.PlanningMetricAccumulator()
    m = acc.add_sample(STRAIGHT, Sample)
    assert m.scored and m.gt_collision.any()
    with pytest.raises(DataError, match="missing"):
        acc.add_sample(STRAIGHT, object())


def test_flat_info_pickle_agent_trajectories_accepted():
    b, t, v, f, m, y = one_agent(0.0, 7.0)
    a = P.AgentsLidar.from_arrays(b, t, v, f.reshape(1, 12), m, y)
    assert a.fut_trajs.shape == (1, 6, 2)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: a.__setitem__(0, np.array([[np.nan, 0.0]] + [[0.0, 1.0]] * 5)), "pred_traj"),
        (lambda a: a.__setitem__(1, np.zeros((5, 2))), "gt_traj"),
        (lambda a: a.__setitem__(4, np.array([40])), "unknown agent type"),
        (lambda a: a.__setitem__(4, np.array([17, 2])), "lidarseg_type"),
        (lambda a: a.__setitem__(7, np.zeros((2, 6))), "fut_masks"),
        (lambda a: a.__setitem__(3, np.full((1, 7), np.nan)), "non-finite"),
        (lambda a: a.__setitem__(2, np.array([1, 1, 1, 1, 1, 0.5])), "gt_traj_mask"),
    ],
)
def test_bad_input_raises_clear_errors(change, match):
    args = [STRAIGHT.copy(), STRAIGHT.copy(), np.ones(6), *one_agent(0.0, 7.0)]
    change(args)
    with pytest.raises(DataError, match=match):
        P.PlanningMetricAccumulator().add(*args)


def test_nan_in_an_invalid_agent_is_allowed_but_never_scored():
    b, t, v, f, m, y = one_agent(0.0, 7.0)
    b[0, 0] = np.nan
    acc = P.PlanningMetricAccumulator()
    r = acc.add(STRAIGHT, STRAIGHT, np.ones(6), b, t, np.array([False]), f, m, y)
    assert not r.gt_collision.any()


def test_merge_rejects_other_types():
    with pytest.raises(DataError):
        P.PlanningMetricAccumulator().merge(object())


def test_no_agents_in_any_empty_layout():
    acc = P.PlanningMetricAccumulator()
    m = acc.add(STRAIGHT, STRAIGHT + 1.0, np.ones(6), [], [], [], [], [], [])
    assert not m.collision.any() and np.allclose(m.l2, np.sqrt(2.0))
    with pytest.raises(DataError, match="lidarseg_type"):
        acc.add(STRAIGHT, STRAIGHT, np.ones(6), [], [17], [], [], [], [])
