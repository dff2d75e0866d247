"""Occupancy IoU accumulation used for validation during training.

Counts TP / FP / FN per class over a whole split, as the OccWorld protocol does
(``shared/spec/metrics.md`` section 2): mIoU averages classes 0 .. C-2 (free,
the last class, excluded), leaving out classes absent from both prediction and
ground truth; IoU is the occupied-vs-free IoU. Distributed runs sum the counts
over processes before reading them.
"""

from __future__ import annotations

import torch

from worldmodel.train.distributed import DistContext


class IoUCounts:
    """Per-class TP / FP / FN over a split, for ``num_classes`` classes, the last = free."""

    def __init__(self, num_classes: int) -> None:
        self.num_classes = num_classes
        self.counts = torch.zeros(3, num_classes, dtype=torch.float64)  # TP, FP, FN
        self.occupied = torch.zeros(3, dtype=torch.float64)  # TP, FP, FN of occupied

    def add(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        """Add one or more frames: ``pred`` and ``gt`` int class ids of equal shape."""
        if pred.shape != gt.shape:
            raise ValueError(f"IoUCounts.add: pred {tuple(pred.shape)} vs gt {tuple(gt.shape)}")
        c = self.num_classes
        p, g = pred.reshape(-1).long().cpu(), gt.reshape(-1).long().cpu()
        confusion = torch.bincount(g * c + p, minlength=c * c).reshape(c, c).double()  # [gt, pred]
        tp = confusion.diagonal()
        self.counts[0] += tp
        self.counts[1] += confusion.sum(0) - tp
        self.counts[2] += confusion.sum(1) - tp
        free = c - 1
        po, go = p != free, g != free
        self.occupied += torch.tensor(
            [(po & go).sum(), (po & ~go).sum(), (~po & go).sum()], dtype=torch.float64
        )

    def reduce(self, ctx: DistContext) -> IoUCounts:
        """Sum the counts over all processes (in place); returns self."""
        ctx.all_reduce_sum_(self.counts)
        ctx.all_reduce_sum_(self.occupied)
        return self

    def miou(self) -> float:
        """Mean IoU over the semantic classes (all but free) seen in pred or gt, in [0, 1]."""
        tp, fp, fn = self.counts[:, : self.num_classes - 1]
        denom = tp + fp + fn
        seen = denom > 0
        if not bool(seen.any()):
            return float("nan")
        return float((tp[seen] / denom[seen]).mean())

    def iou(self) -> float:
        """Occupied (class != free) vs free IoU, in [0, 1]."""
        tp, fp, fn = self.occupied
        denom = tp + fp + fn
        return float(tp / denom) if denom > 0 else float("nan")
