"""Published occupancy metric: golden from the reference code, a per-class loop from the spec,
the two conventions, Copy & Paste, streaming / merging, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from occplan.errors import DataError
from occplan.metrics import occupancy as O

GOLDEN = Path(__file__).parent / "data" / "occupancy_reference_golden.npz"


def slow_metrics(preds, gts, parity):
    """Spec section 2 written as loops: split-wide TP/FP/FN per time and class."""
    t_n = gts[0].shape[0]
    miou, iou = np.zeros(t_n), np.zeros(t_n)
    for t in range(t_n):
        ious = []
        for c in range(17):
            pairs = zip(preds, gts, strict=True)
            tp = sum(int(np.sum((g[t] == c) & (p[t] == c))) for p, g in pairs)
            seen = sum(int(np.sum(g[t] == c)) for g in gts)
            pos = sum(int(np.sum(p[t] == c)) for p in preds)
            if parity and seen == 0:
                ious.append(1.0)
            elif seen + pos - tp > 0:
                ious.append(tp / (seen + pos - tp))
        miou[t] = 100 * np.mean(ious)
        tp = sum(int(np.sum((g[t] != 17) & (p[t] != 17))) for p, g in zip(preds, gts, strict=True))
        seen = sum(int(np.sum(g[t] != 17)) for g in gts)
        pos = sum(int(np.sum(p[t] != 17)) for p in preds)
        iou[t] = 100 * (1.0 if parity and seen == 0 else tp / (seen + pos - tp))
    return miou, iou


def test_golden_matches_reference_code():
    g = np.load(GOLDEN)
    acc = O.OccupancyMetricAccumulator()
    for pred, gt in zip(g["pred"], g["gt"], strict=True):
        acc.add(pred, gt)
    par = acc.per_frame(parity=True)
    # reference accumulates in float32: agreement to float32 precision
    np.testing.assert_allclose(par["miou"], g["ref_miou"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(par["iou"], g["ref_iou"], rtol=0, atol=1e-4)


@pytest.mark.parametrize("seed", range(3))
def test_random_matches_slow_loops_in_both_conventions(seed):
    rng = np.random.default_rng(seed)
    shape = (6, 7, 5, 3)
    gts = [rng.choice([0, 3, 4, 11, 16, 17], size=shape).astype(np.uint8) for _ in range(3)]
    preds = [np.where(rng.random(shape) < 0.5, g, rng.integers(0, 18, shape)).astype(np.uint8)
             for g in gts]  # fmt: skip
    acc = O.OccupancyMetricAccumulator()
    for p, g in zip(preds, gts, strict=True):
        acc.add(p, g)
    for parity in (True, False):
        miou, iou = slow_metrics(preds, gts, parity)
        np.testing.assert_allclose(acc.per_frame(parity)["miou"], miou, atol=1e-12)
        np.testing.assert_allclose(acc.per_frame(parity)["iou"], iou, atol=1e-12)


def test_absent_class_conventions():
    gt = np.full((6, 4, 4, 2), 17, np.uint8)
    gt[:, 0] = 4  # car everywhere in row 0
    pred = gt.copy()
    pred[:, 1, 0, 0] = 7  # pedestrian predicted, never in the GT
    acc = O.OccupancyMetricAccumulator()
    acc.add(pred, gt)
    par, dft = acc.per_frame(True), acc.per_frame(False)
    # parity: car 1, pedestrian absent from GT -> 1, the 15 other classes absent -> 1
    np.testing.assert_allclose(par["miou"], 100.0)
    np.testing.assert_allclose(par["class_iou"][:, 7], 100.0)
    # default: classes absent from both left out; car 1, pedestrian 0 -> mean 50
    np.testing.assert_allclose(dft["miou"], 50.0)
    np.testing.assert_allclose(dft["class_iou"][:, 7], 0.0)
    assert np.isnan(dft["class_iou"][:, 3]).all()
    # binary IoU: occupied GT 8 voxels (4 x 2), predicted 9, overlap 8
    np.testing.assert_allclose(par["iou"], 100.0 * 8 / 9)


def test_class_absent_in_the_split_but_present_in_one_frame():
    gt = np.full((6, 3, 3, 1), 17, np.uint8)
    gt[2, 0, 0, 0] = 1  # barrier in frame 2 only
    acc = O.OccupancyMetricAccumulator()
    acc.add(np.full_like(gt, 17), gt)  # never predicted
    par, dft = acc.per_frame(True), acc.per_frame(False)
    assert par["class_iou"][2, 1] == 0.0 and par["class_iou"][0, 1] == 100.0
    assert dft["class_iou"][2, 1] == 0.0 and np.isnan(dft["class_iou"][0, 1])
    assert np.isnan(dft["miou"][0])  # nothing present in frame 0 at all
    assert par["iou"][0] == 100.0 and np.isnan(dft["iou"][0])


def test_summary_keys_use_frames_1_3_5():
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 18, (6, 5, 5, 2)).astype(np.uint8)
    pred = gt.copy()
    pred[1::2] = 17  # frames 1, 3, 5 (1 s, 2 s, 3 s) predict free only
    acc = O.OccupancyMetricAccumulator()
    acc.add(pred, gt)
    s = acc.summary()
    frames = acc.per_frame(parity=True)["miou"]
    assert s["occ.miou_parity.1s"] == frames[1] and s["occ.miou_parity.3s"] == frames[5]
    assert s["occ.miou_parity.avg"] == pytest.approx(np.mean(frames[[1, 3, 5]]))
    assert s["occ.iou.2s"] == 0.0


def test_merge_chunking_and_state_equal_one_pass(monkeypatch):
    rng = np.random.default_rng(4)
    data = [(rng.integers(0, 18, (6, 6, 5, 3)).astype(np.uint8),
             rng.integers(0, 18, (6, 6, 5, 3)).astype(np.uint8)) for _ in range(4)]  # fmt: skip
    one = O.OccupancyMetricAccumulator()
    for p, g in data:
        one.add(p, g)
    monkeypatch.setattr(O, "CHUNK_VOXELS", 7)  # chunk boundaries inside a frame
    a, b = O.OccupancyMetricAccumulator(), O.OccupancyMetricAccumulator()
    for i, (p, g) in enumerate(data):
        (a if i < 2 else b).add(p, g)
    a.merge(b)
    np.testing.assert_array_equal(a.confusion, one.confusion)
    assert a.confusion.sum() == 4 * 6 * 6 * 5 * 3
    c = O.OccupancyMetricAccumulator()
    c.load_state_dict(a.state_dict())
    assert c.summary() == one.summary()


def test_voxel_mask_restricts_scoring():
    gt = np.zeros((6, 2, 2, 1), np.uint8)
    pred = np.full_like(gt, 17)
    mask = np.zeros(gt.shape, bool)
    acc = O.OccupancyMetricAccumulator()
    acc.add(pred, gt, mask=mask)
    assert acc.confusion.sum() == 0
    mask[:, 0, 0, 0] = True
    acc.add(pred, gt, mask=mask)
    assert acc.confusion[:, 0, 17].tolist() == [1] * 6


def test_copy_paste_repeats_the_current_frame():
    rng = np.random.default_rng(2)
    cur = rng.integers(0, 18, (4, 3, 2)).astype(np.uint8)
    cp = O.copy_paste_forecast(cur)
    assert cp.shape == (6, 4, 3, 2) and cp.dtype == np.uint8
    assert all(np.array_equal(f, cur) for f in cp)
    cp[0, 0, 0, 0] = 99  # a real copy, not a view of the input
    assert cur[0, 0, 0] < 18 and cp[1, 0, 0, 0] == cur[0, 0, 0]


@pytest.mark.parametrize(
    "pred, gt, match",
    [
        (np.zeros((6, 2, 2, 2), np.uint8), np.zeros((6, 2, 2, 3), np.uint8), "pred"),
        (np.zeros((6, 2, 2, 2), np.uint8), np.zeros((5, 2, 2, 2), np.uint8), "frames"),
        (np.zeros((6, 2, 2, 2), np.float32), np.zeros((6, 2, 2, 2), np.uint8), "integer"),
        (np.full((6, 2, 2, 2), 18, np.int64), np.zeros((6, 2, 2, 2), np.uint8), "0..17"),
        (np.zeros((2, 2, 2), np.uint8), np.zeros((6, 2, 2, 2), np.uint8), "pred"),
    ],
)
def test_bad_input(pred, gt, match):
    with pytest.raises(DataError, match=match):
        O.OccupancyMetricAccumulator().add(pred, gt)


def test_grid_shape_fixed_after_first_sample():
    acc = O.OccupancyMetricAccumulator()
    acc.add(np.zeros((6, 2, 2, 2), np.uint8), np.zeros((6, 2, 2, 2), np.uint8))
    with pytest.raises(DataError, match="gt"):
        acc.add(np.zeros((6, 3, 2, 2), np.uint8), np.zeros((6, 3, 2, 2), np.uint8))
