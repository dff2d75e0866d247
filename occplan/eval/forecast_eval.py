"""``occplan eval-forecast``: occupancy forecast mIoU / IoU beside Copy & Paste.

The world model forecasts the six future frames of every window from its five
history frames; the published protocol (``occplan.eval.occupancy``) scores them
against the GT frames, each in its own ego frame, at 1 / 2 / 3 s, in both the
parity and the default convention. Copy & Paste (the current frame repeated) is
scored on the same windows: the baseline a world model must beat.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.eval.occupancy import OccupancyMetricAccumulator, copy_paste_forecast
from occplan.eval.results import EvalResults


def evaluate_forecast(data_root: str, infos: str, checkpoint: str, protocol: str = "clean",
                      max_samples: int | None = None, device: str = "cpu",
                      out_dir: str | Path | None = None, progress: bool = True,
                      use_command: bool = True) -> EvalResults:  # fmt: skip
    from tqdm import tqdm

    from occplan.data.dataset import WindowDataset
    from occplan.planner import Planner, history_commands, resolve_checkpoint
    from worldmodel import Forecaster, load_checkpoint

    dataset = WindowDataset(data_root, infos, protocol=protocol, load_future_occ=True)
    model, _, _ = load_checkpoint(resolve_checkpoint(checkpoint), map_location=device)
    planner = Planner(Forecaster(model.to(device)))
    n = len(dataset) if max_samples is None else min(max_samples, len(dataset))
    forecast_acc, copy_acc = OccupancyMetricAccumulator(), OccupancyMetricAccumulator()
    for i in tqdm(range(n), desc="eval-forecast", unit="sample", disable=not progress):
        s = dataset[i]
        hist_cmd = history_commands(s.command, s.history_command) if use_command else None
        occ, _ = planner.forecast(np.asarray(s.history_occ), np.asarray(s.history_disp), hist_cmd)
        forecast_acc.add(occ, s.future_occ)
        copy_acc.add(copy_paste_forecast(s.history_occ[-1]), s.future_occ)
    results = EvalResults(metadata={"data_root": str(data_root), "infos": str(infos),
                                    "checkpoint": str(checkpoint), "protocol": protocol,
                                    "samples": n})  # fmt: skip
    results.add_row("world model", "forecast", forecast_acc.summary(), forecast_acc.counts())
    results.add_row("copy & paste", "current frame", copy_acc.summary(), copy_acc.counts())
    if out_dir is not None:
        out_dir = Path(out_dir)
        results.to_json(out_dir / "forecast_metrics.json")
        atomic_write_text(out_dir / "forecast_table.md", results.to_markdown())
    return results
