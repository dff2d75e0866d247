"""Published occupancy-forecasting metric (OccWorld): per-time mIoU and binary IoU.

``docs/metrics.md``, reproducing ``utils/metric_util.py::
multi_step_MeanIou`` of the public OccWorld code: for each future time
(0.5 .. 3.0 s) TP, FP, FN per class are summed over the whole split, then
IoU_c = TP / (TP + FP + FN). mIoU is the mean over classes 0..16 (free = 17
excluded); IoU is the binary occupied (class != 17) vs free IoU of the
occupied class. No voxel is ignored in the reference (no camera / lidar mask).

Two conventions, both labelled in the output keys:

* ``parity`` (``occ.miou_parity``, ``occ.iou_parity``): a class absent from the
  GT at that time counts IoU = 1, even where it was predicted (the reference).
* default (``occ.miou``, ``occ.iou``): classes absent from both GT and
  prediction are left out of the mean; a class predicted but absent from the
  GT scores 0 (its TP is 0 and FP > 0).

The accumulator keeps one (T, 18, 18) int64 confusion matrix (rows: GT class,
columns: predicted class), filled with one ``np.bincount`` per sample, so
shards merge exactly by addition.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from occplan.constants import FREE, NUM_CLASSES, NUM_FUTURE, NUM_SEMANTIC_CLASSES
from occplan.errors import DataError
from occplan.metrics.results import at_frames, expand


def _check_labels(name: str, arr: Any, shape: tuple[int, ...] | None) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim != 4 or (shape is not None and a.shape != shape):
        want = "(T, X, Y, Z)" if shape is None else str(shape)
        raise DataError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise DataError(f"{name}: expected integer class labels, got dtype {a.dtype}")
    if a.dtype != np.uint8:
        if a.size and (a.min() < 0 or a.max() >= NUM_CLASSES):
            raise DataError(f"{name}: class labels must lie in 0..{NUM_CLASSES - 1}")
        a = a.astype(np.uint8)
    return a


def copy_paste_forecast(current_occ: Any, num_future: int = NUM_FUTURE) -> np.ndarray:
    """Copy & Paste baseline: the current frame (X, Y, Z) repeated -> (T, X, Y, Z) uint8.

    Each future frame of the GT lies in its own ego frame; the baseline is the
    current frame unchanged (not warped), as in OccWorld's table.
    """
    cur = np.asarray(current_occ)
    if cur.ndim != 3:
        raise DataError(f"current_occ: expected shape (X, Y, Z), got {cur.shape}")
    cur = _check_labels("current_occ", cur[None], None)[0]
    return np.broadcast_to(cur, (num_future,) + cur.shape).copy()


CHUNK_VOXELS = 1 << 17  # voxels per bincount call: keeps the int16 index in cache


def confusion_matrices(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None):
    """(T, 18, 18) int64 counts [gt, pred] per frame of uint8 labels (T, X, Y, Z).

    One ``np.bincount`` of ``gt * 18 + pred`` (int16) per chunk of voxels.
    """
    n_frames = gt.shape[0]
    n_cls2 = NUM_CLASSES * NUM_CLASSES
    out = np.zeros((n_frames, n_cls2), dtype=np.int64)
    for t in range(n_frames):
        g = gt[t].reshape(-1)
        p = pred[t].reshape(-1)
        m = None if mask is None else mask[t].reshape(-1)
        for s in range(0, g.size, CHUNK_VOXELS):
            idx = g[s : s + CHUNK_VOXELS].astype(np.int16)
            idx *= NUM_CLASSES
            idx += p[s : s + CHUNK_VOXELS]
            if m is not None:
                idx = idx[m[s : s + CHUNK_VOXELS]]
            out[t] += np.bincount(idx, minlength=n_cls2)
    return out.reshape(n_frames, NUM_CLASSES, NUM_CLASSES)


def iou_from_confusion(
    confusion: np.ndarray, parity: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-class IoU of classes 0..16, mIoU and binary IoU from confusion matrices.

    confusion (T, C, C) counts [gt, pred] with C = 18. Returns (iou (T, 17),
    miou (T,), binary iou (T,)), all fractions in [0, 1]; NaN (default mode)
    where a mean has no class to average.
    """
    conf = np.asarray(confusion, dtype=np.int64)
    if conf.ndim != 3 or conf.shape[1:] != (NUM_CLASSES, NUM_CLASSES):
        raise DataError(f"confusion: expected (T, {NUM_CLASSES}, {NUM_CLASSES}), got {conf.shape}")
    tp = np.diagonal(conf, axis1=1, axis2=2)  # (T, C)
    seen = conf.sum(axis=2)  # GT count per class
    positive = conf.sum(axis=1)  # predicted count per class
    sem = slice(0, NUM_SEMANTIC_CLASSES)
    iou = _iou(tp[:, sem], seen[:, sem], positive[:, sem], parity)
    miou = _nanmean(iou, axis=1)
    # Binary: occupied = every class but FREE.
    occ_tp = conf[:, :FREE, :FREE].sum(axis=(1, 2))
    occ_seen = seen[:, :FREE].sum(axis=1)
    occ_pos = positive[:, :FREE].sum(axis=1)
    biou = _iou(occ_tp, occ_seen, occ_pos, parity)
    return iou, miou, biou


def _iou(tp: np.ndarray, seen: np.ndarray, positive: np.ndarray, parity: bool) -> np.ndarray:
    union = seen + positive - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = tp / union
    if parity:
        return np.where(seen == 0, 1.0, iou)  # reference: absent from GT -> 1
    return np.where(union == 0, np.nan, iou)  # absent from both -> left out


def _nanmean(a: np.ndarray, axis: int) -> np.ndarray:
    ok = ~np.isnan(a)
    n = ok.sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(ok, a, 0.0).sum(axis=axis) / n, np.nan)


class OccupancyMetricAccumulator:
    """Streaming per-time confusion matrices of occupancy forecasts over a split.

    ``add(pred, gt)`` with (T, X, Y, Z) class labels 0..17 (each frame in its own
    ego frame, as the Occ3D GT is), optional ``mask`` (T, X, Y, Z) bool of voxels
    to score (not part of the published protocol, which scores every voxel).
    """

    def __init__(
        self, num_frames: int = NUM_FUTURE, grid_shape: tuple[int, int, int] | None = None
    ):
        if num_frames < 1:
            raise DataError("num_frames must be >= 1")
        self.num_frames = num_frames
        self.grid_shape = grid_shape
        self.num_samples = 0
        self.confusion = np.zeros((num_frames, NUM_CLASSES, NUM_CLASSES), dtype=np.int64)

    def add(self, pred: Any, gt: Any, mask: Any = None) -> None:
        """Accumulate one sample's forecast ``pred`` against ``gt`` (T, X, Y, Z)."""
        shape = None if self.grid_shape is None else (self.num_frames, *self.grid_shape)
        gt_a = _check_labels("gt", gt, shape)
        if gt_a.shape[0] != self.num_frames:
            raise DataError(f"gt: expected {self.num_frames} frames, got {gt_a.shape[0]}")
        pred_a = _check_labels("pred", pred, gt_a.shape)
        if self.grid_shape is None:
            self.grid_shape = gt_a.shape[1:]
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != gt_a.shape or m.dtype != np.bool_:
                raise DataError(f"mask: expected bool {gt_a.shape}, got {m.dtype} {m.shape}")
        self.confusion += confusion_matrices(pred_a, gt_a, mask)
        self.num_samples += 1

    def merge(self, other: OccupancyMetricAccumulator) -> OccupancyMetricAccumulator:
        """Add another shard's confusion matrices (in place; returns self)."""
        if not isinstance(other, OccupancyMetricAccumulator) or other.num_frames != self.num_frames:
            raise DataError("merge: expected an OccupancyMetricAccumulator with as many frames")
        if None not in (self.grid_shape, other.grid_shape) and self.grid_shape != other.grid_shape:
            raise DataError(f"merge: grid {other.grid_shape} != {self.grid_shape}")
        self.confusion += other.confusion
        self.num_samples += other.num_samples
        self.grid_shape = self.grid_shape or other.grid_shape
        return self

    def state_dict(self) -> dict[str, np.ndarray]:
        """Arrays to all-reduce (sum) across workers."""
        return {"confusion": self.confusion.copy(), "num_samples": np.array(self.num_samples)}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        conf = np.asarray(state["confusion"], dtype=np.int64)
        if conf.shape != self.confusion.shape:
            raise DataError(f"occupancy state: confusion {conf.shape} != {self.confusion.shape}")
        self.confusion = conf.copy()
        self.num_samples = int(state["num_samples"])

    def per_frame(self, parity: bool) -> dict[str, np.ndarray]:
        """Per-frame mIoU and IoU [%] (T,) and per-class IoU [%] (T, 17)."""
        iou, miou, biou = iou_from_confusion(self.confusion, parity)
        return {"class_iou": 100.0 * iou, "miou": 100.0 * miou, "iou": 100.0 * biou}

    def summary(self) -> dict[str, float]:
        """Flat metrics at 1 s / 2 s / 3 s (frames 1, 3, 5) and avg, both conventions [%]."""
        if self.num_frames != NUM_FUTURE:
            raise DataError(f"summary needs {NUM_FUTURE} frames, accumulator has {self.num_frames}")
        par = self.per_frame(parity=True)
        dft = self.per_frame(parity=False)
        out: dict[str, float] = {}
        out |= expand("occ.miou_parity", at_frames(par["miou"]))
        out |= expand("occ.iou_parity", at_frames(par["iou"]))
        out |= expand("occ.miou", at_frames(dft["miou"]))
        out |= expand("occ.iou", at_frames(dft["iou"]))
        return out

    def counts(self) -> dict[str, int]:
        return {"occ.num_samples": self.num_samples}
