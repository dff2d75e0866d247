"""``occplan eval-forecast``: occupancy forecast mIoU / IoU beside Copy & Paste.

The world model forecasts the six future frames of every window from its five
history frames; the published protocol (``occplan.metrics.occupancy``) scores them
against the GT frames, each in its own ego frame, at 1 / 2 / 3 s, in both the
parity and the default convention. Copy & Paste (the current frame repeated) is
scored on the same windows: the baseline a world model must beat. Beside them:
the world model's decoded occupancy alone (before :mod:`occplan.static_world`
carries the current frame's static classes in; the row "world model" is the
forecast the planner uses) and the current frame moved along the world model's
plan with nothing learned about the scene (what the ego motion alone is worth).
Per-class IoU
at 1 / 2 / 3 s (default convention) of both rows goes into the metadata
(``class_iou``) and a second table: the mIoU alone does not say which objects a
forecast keeps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.constants import CLASS_NAMES, NUM_SEMANTIC_CLASSES
from occplan.data.types import warp_occupancy
from occplan.metrics.occupancy import OccupancyMetricAccumulator, copy_paste_forecast
from occplan.metrics.results import HORIZONS, EvalResults, at_frames, format_cell, markdown_table

ROWS = ("world model", "world model, decoded only", "current frame moved by the plan",
        "copy & paste")
ROW_SOURCES = ("forecast, static world carried", "forecast", "current frame, ego plan",
               "current frame")


def evaluate_forecast(data_root: str, infos: str, checkpoint: str, protocol: str = "clean",
                      max_samples: int | None = None, device: str = "cpu",
                      out_dir: str | Path | None = None, progress: bool = True,
                      use_command: bool = True) -> EvalResults:  # fmt: skip
    from tqdm import tqdm

    from occplan.data.dataset import WindowDataset
    from occplan.planner import (
        Planner,
        history_commands,
        poses_from_waypoints,
    )
    from worldmodel import Forecaster, load_checkpoint
    from worldmodel.checkpoint import resolve_checkpoint

    dataset = WindowDataset(data_root, infos, protocol=protocol, load_future_occ=True)
    model, _, _ = load_checkpoint(resolve_checkpoint(checkpoint), map_location=device)
    planner = Planner(Forecaster(model.to(device)))
    n = len(dataset) if max_samples is None else min(max_samples, len(dataset))
    accs = {row: OccupancyMetricAccumulator() for row in ROWS}
    for i in tqdm(range(n), desc="eval-forecast", unit="sample", disable=not progress):
        s = dataset[i]
        hist_cmd = history_commands(s.command, s.history_command) if use_command else None
        history_occ = np.asarray(s.history_occ)
        decoded, modes, mode = planner.decoded_forecast(history_occ,
                                                        np.asarray(s.history_disp), hist_cmd)
        poses = poses_from_waypoints(modes[mode], planner.lidar2ego)  # (6, 4, 4) T_now <- ego_k
        moved = np.stack([warp_occupancy(history_occ[-1], pose) for pose in poses])
        preds = (planner.carry_static(decoded, history_occ[-1], modes[mode]), decoded, moved,
                 copy_paste_forecast(history_occ[-1]))  # fmt: skip
        for row, pred in zip(ROWS, preds, strict=True):
            accs[row].add(pred, s.future_occ)
    results = EvalResults(metadata={"data_root": str(data_root), "infos": str(infos),
                                    "checkpoint": str(checkpoint), "protocol": protocol,
                                    "samples": n, "class_iou": class_iou(accs)})  # fmt: skip
    for row, source in zip(ROWS, ROW_SOURCES, strict=True):
        results.add_row(row, source, accs[row].summary(), accs[row].counts())
    if out_dir is not None:
        out_dir = Path(out_dir)
        results.to_json(out_dir / "forecast_metrics.json")
        atomic_write_text(out_dir / "forecast_table.md", forecast_markdown(results))
    return results


def class_iou(accumulators: dict[str, OccupancyMetricAccumulator]) -> dict:
    """Per-class IoU [%] (default convention) at 1 / 2 / 3 s of each row:
    ``{row: {class name: {"1s": v, "2s": v, "3s": v}}}``, None where the class is in
    neither the GT nor the prediction of that frame."""
    out = {}
    for row, acc in accumulators.items():
        per_class = acc.per_frame(parity=False)["class_iou"]  # (6, 17) [%]
        out[row] = {}
        for c in range(NUM_SEMANTIC_CLASSES):
            at = at_frames(per_class[:, c])
            out[row][CLASS_NAMES[c]] = {h: (None if np.isnan(at[h]) else round(at[h], 4))
                                        for h in HORIZONS}  # fmt: skip
    return out


def class_iou_markdown(table: dict) -> str:
    """One line per class, the rows' 1 / 2 / 3 s IoU side by side ("-": class absent)."""
    rows = list(table)
    head = ["class"] + [f"{r} IoU (%) {h}" for r in rows for h in HORIZONS]
    body = [[name] + [format_cell(table[r][name][h]) for r in rows for h in HORIZONS]
            for name in table[rows[0]]]  # fmt: skip
    return markdown_table(head, body)


def forecast_markdown(results: EvalResults) -> str:
    """The mIoU / IoU table, then the per-class IoU table."""
    return (results.to_markdown() + "\nPer-class IoU (default convention):\n\n"
            + class_iou_markdown(results.metadata["class_iou"]))
