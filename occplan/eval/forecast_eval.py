"""``occplan eval-forecast``: occupancy forecast mIoU / IoU beside Copy & Paste.

The world model forecasts the six future frames of every window from its five
history frames; the published protocol (``occplan.metrics.occupancy``) scores them
against the GT frames, each in its own ego frame, at 1 / 2 / 3 s, in both the
parity and the default convention. Copy & Paste (the current frame repeated) is
scored on the same windows: the baseline a world model must beat. Beside them:
the world model's decoded occupancy alone (before :mod:`occplan.static_world`
carries the current frame's static classes in; the row "world model" is the
forecast the planner uses) and the current frame moved along the world model's
plan with nothing learned about the scene (what the ego motion alone is worth). The row
"world model, dynamic carry" also carries the moving objects of the last two history
frames in at their observed velocity (:mod:`occplan.dynamic_carry`, on whatever the
planner's default; the "world model" row carries them where that default is on).
Per-class IoU
at 1 / 2 / 3 s (default convention) of both rows goes into the metadata
(``class_iou``) and a second table: the mIoU alone does not say which objects a
forecast keeps.

Calibration (``sampling``, :mod:`occplan.metrics.calibration`): the occupancy
probability the planner plans on, of the argmax forecast (K = 1: 0 / 1) and of K sampled
futures (sample 0 the argmax): the obstacle masks of the ``forecast`` source's risk-aware
maps (:meth:`occplan.planner.Planner.sampled_obstacles`: planning frame, every sample
with the static world and the carried moving objects along its own plan, cut by the
forecast gate), against the GT frames placed by their true poses in the same frame
(:func:`planner_truth`), over the cells of the observed +-40 m that each GT frame covers
and that the GT or a sample marks occupied: Brier score, ECE (10 bins weighted by count)
in the metadata (``calibration``) and a third table; ``occplan eval-forecast`` draws the
reliability diagram ``reliability.png`` from them. With ``calibration`` (an
:class:`occplan.costmap.calibration.OccupancyCalibration`) the calibrated probability of
the argmax (K = 1) and of the K samples is scored beside the share, on the same cells,
and once more over the cells the samples mark (the part of the scored set that does not
depend on the outcome: ``calib.missed`` of the scored cells are GT obstacles no sample
shows, outcome 1 by how the cells are chosen).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from occplan.atomic import atomic_write_text
from occplan.constants import CAR, CLASS_NAMES, FREE, NUM_FUTURE, NUM_SEMANTIC_CLASSES
from occplan.costmap.calibration import calibrated_probability
from occplan.costmap.risk import sample_masks
from occplan.data.types import warp_occupancy
from occplan.dynamic_carry import MOVING_CLASS_GROUPS
from occplan.errors import ConfigError
from occplan.metrics.calibration import CalibrationAccumulator
from occplan.metrics.occupancy import OccupancyMetricAccumulator, copy_paste_forecast
from occplan.metrics.results import HORIZONS, EvalResults, at_frames, format_cell, markdown_table
from worldmodel import SamplingConfig

MOVING_CLASSES = sum(MOVING_CLASS_GROUPS.values(), ())
"""The class ids of moving objects (the missed share is split into them and the rest)."""
ROWS = ("world model", "world model, dynamic carry", "world model, decoded only",
        "current frame moved by the plan", "copy & paste")
ROW_SOURCES = ("forecast the planner uses", "forecast, static world and moving objects "
               "carried", "forecast", "current frame, ego plan", "current frame")


def evaluate_forecast(data_root: str, infos: str, checkpoint: str, protocol: str = "clean",
                      max_samples: int | None = None, device: str = "cpu",
                      out_dir: str | Path | None = None, progress: bool = True,
                      use_command: bool = True,
                      sampling: SamplingConfig | None = None,
                      calibration=None) -> EvalResults:  # fmt: skip
    """Score the forecast of the first ``max_samples`` windows (module docstring);
    ``sampling``: also the calibration of K = 1 and of these sampled futures;
    ``calibration``: an OccupancyCalibration whose maps for K = 1 and K are scored too."""
    from tqdm import tqdm

    from occplan.data.dataset import WindowDataset
    from occplan.planner import (
        Planner,
        history_commands,
        history_yaw_change,
        poses_from_waypoints,
    )
    from worldmodel import Forecaster, load_checkpoint
    from worldmodel.checkpoint import resolve_checkpoint

    dataset = WindowDataset(data_root, infos, protocol=protocol, load_future_occ=True)
    model, _, _ = load_checkpoint(resolve_checkpoint(checkpoint), map_location=device)
    planner = Planner(Forecaster(model.to(device)))
    carry_on = dataclasses.replace(planner.config.dynamic_carry, enabled=True)
    carrier = Planner(None, config=dataclasses.replace(planner.config, dynamic_carry=carry_on))
    n = len(dataset) if max_samples is None else min(max_samples, len(dataset))
    accs = {row: OccupancyMetricAccumulator() for row in ROWS}
    cost_cfg = planner.config.costmap
    calib = {} if sampling is None else {"argmax (K = 1)": CalibrationAccumulator(),
                                         sampled_label(sampling): CalibrationAccumulator()}
    maps = {}
    if sampling is not None and calibration is not None:
        for k, name in ((1, "argmax (K = 1)"), (sampling.num_samples, sampled_label(sampling))):
            maps[name] = calibration.map_for(k, sampling.temperature, sampling.top_k,
                                             cost_cfg.resolution)  # fmt: skip
            calib[f"{name}, calibrated"] = CalibrationAccumulator()
            calib[f"{name}, calibrated, sample-marked cells"] = CalibrationAccumulator()
    for i in tqdm(range(n), desc="eval-forecast", unit="sample", disable=not progress):
        s = dataset[i]
        hist_cmd = history_commands(s.command, s.history_command) if use_command else None
        history_occ = np.asarray(s.history_occ)
        decoded, modes, mode = planner.decoded_forecast(history_occ,
                                                        np.asarray(s.history_disp), hist_cmd)
        poses = poses_from_waypoints(modes[mode], planner.lidar2ego)  # (6, 4, 4) T_now <- ego_k
        moved = np.stack([warp_occupancy(history_occ[-1], pose) for pose in poses])
        yaw = history_yaw_change(s)
        static = planner.carry_static(decoded, history_occ[-1], modes[mode])
        carried = carrier.carry_dynamic(static, history_occ, s.history_disp, yaw, modes[mode])
        # the planner's own forecast: the same carry where its default has it on
        used = carried if planner.config.dynamic_carry == carry_on else static
        preds = (used, carried, decoded, moved, copy_paste_forecast(history_occ[-1]))
        for row, pred in zip(ROWS, preds, strict=True):
            accs[row].add(pred, s.future_occ)
        if sampling is not None:
            masks = planner.sampled_obstacles(
                history_occ, np.asarray(s.history_disp), s.command if use_command else None,
                history_command=hist_cmd, yaw_change=yaw, sampling=sampling)[:, 1:]
            gt_occupied, area, moving = planner_truth(planner, s.future_occ, s.future_poses)
            steps = np.arange(1, NUM_FUTURE + 1)
            for name, m in zip(list(calib)[:2], (masks[:1], masks), strict=True):
                share = m.mean(axis=0)  # (6, H, W), sample 0 alone: the argmax maps' 0 / 1
                calib[name].add(share, gt_occupied, area, moving=moving)
                if name in maps:
                    prob = calibrated_probability(m, steps, maps[name])
                    marked = share > 0
                    calib[f"{name}, calibrated"].add(prob, gt_occupied, area, marked, moving)
                    calib[f"{name}, calibrated, sample-marked cells"].add(
                        prob, gt_occupied & marked, area, marked)
    metadata = {"data_root": str(data_root), "infos": str(infos), "checkpoint": str(checkpoint),
                "protocol": protocol, "samples": n, "class_iou": class_iou(accs)}
    if sampling is not None:
        metadata["sampling"] = dataclasses.asdict(sampling)
        if calibration is not None:
            metadata["calibration_file"] = {"checkpoint": calibration.checkpoint,
                                            "fitted_on": calibration.fitted_on}  # fmt: skip
        metadata["calibration"] = {name: acc.summary() | {"bins": acc.bins()}
                                   for name, acc in calib.items()}  # fmt: skip
    results = EvalResults(metadata=metadata)
    for row, source in zip(ROWS, ROW_SOURCES, strict=True):
        results.add_row(row, source, accs[row].summary(), accs[row].counts())
    if out_dir is not None:
        out_dir = Path(out_dir)
        results.to_json(out_dir / "forecast_metrics.json")
        atomic_write_text(out_dir / "forecast_table.md", forecast_markdown(results))
    return results


def reliability_curves(results: EvalResults) -> dict[str, dict]:
    """The calibration rows' bins with their ECE, as :func:`occplan.viz.plot_reliability`
    takes them (empty without calibration)."""
    return {name: c["bins"] | {"ece": c["calib.ece"]}
            for name, c in results.metadata.get("calibration", {}).items()}  # fmt: skip


def sampled_label(sampling: SamplingConfig) -> str:
    """Row name of the sampled futures' calibration."""
    top = "" if sampling.top_k is None else f", top-k {sampling.top_k}"
    return f"sampled (K = {sampling.num_samples}, T = {sampling.temperature:g}{top})"


def planner_truth(planner, future_occ: np.ndarray, future_poses: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """What the planner's occupancy probability is scored against: the GT's obstacle
    masks (6, H, W) bool of the forecast steps in the planning frame of the ``forecast``
    source's maps (GT frame k, ``future_occ`` (6, X, Y, Z), placed by its true pose
    ``future_poses`` (6, 4, 4) T_now <- ego_k, as the ``gt`` source's maps place it) and
    the scored area (6, H, W) bool: the cells of the current frame's observed area
    (+-40 m) that GT frame k's grid covers (beyond it the GT says nothing); and the GT
    obstacle cells (6, H, W) bool of moving objects
    (:data:`occplan.dynamic_carry.MOVING_CLASS_GROUPS`)."""
    cfg = planner.config.costmap_for("forecast")
    poses = np.asarray(future_poses, dtype=np.float64)[None]  # (1, 6, 4, 4)
    future_occ = np.ascontiguousarray(future_occ)
    gt, _ = sample_masks(future_occ[None], poses, cfg)
    moving_only = np.where(np.isin(future_occ, MOVING_CLASSES), future_occ, FREE).astype(np.uint8)
    moving, _ = sample_masks(moving_only[None], poses, cfg)
    solid = np.full((1, *np.shape(future_occ)), CAR, dtype=np.uint8)  # every column occupied
    view, _ = sample_masks(solid, poses, cfg)  # (1, 6, H, W): where frame k's grid lands
    i0, i1, j0, j1 = cfg.observed_cells()
    observed = np.zeros(cfg.shape, dtype=bool)
    observed[i0:i1, j0:j1] = True
    return gt[0], view[0] & observed[None], moving[0] & gt[0]


def calibration_markdown(calibration: dict) -> str:
    """ECE [%], Brier score and scored cells of each calibration row."""
    head = ["probability", "ECE (%)", "Brier", "cells scored", "missed (%)",
            "missed moving (%)"]
    body = [[name, format_cell(c["calib.ece"]), f"{c['calib.brier']:.4f}", str(c["calib.cells"]),
             format_cell(c.get("calib.missed", float("nan"))),
             format_cell(c.get("calib.missed_moving", float("nan")))]
            for name, c in calibration.items()]  # fmt: skip
    return markdown_table(head, body)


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
    text = (results.to_markdown() + "\nPer-class IoU (default convention):\n\n"
            + class_iou_markdown(results.metadata["class_iou"]))
    if "calibration" in results.metadata:
        text += ("\nObstacle probability calibration of the planner's maps (planning frame, "
                 "ego height band, observed +-40 m the GT frame covers, cells the GT or a "
                 "sample marks occupied; 10 bins):\n\n"
                 + calibration_markdown(results.metadata["calibration"]))
    return text


def fit_calibration(data_root: str, infos: str, checkpoint: str, ks: tuple[int, ...],
                    sampling: SamplingConfig, protocol: str = "clean",
                    max_samples: int | None = None, every: int = 1, device: str = "cpu",
                    progress: bool = True, use_command: bool = True,
                    max_levels: int = 12):  # fmt: skip
    """Fit the occupancy probability's calibration maps (:mod:`occplan.costmap.calibration`)
    for each K in ``ks`` on a tuning split: windows 0, every, 2 every, ... (at most
    ``max_samples``), max(ks) futures per window drawn as the planner draws them
    (``sampling``, sample 0 the argmax); the map for K uses samples 0 .. K-1 (samples 1 ..
    K-1 are draws like any others), fitted on every cell of the scored area of the 6
    forecast steps (the observed +-40 m each GT frame covers, free cells included) on the
    planner's masks (:meth:`occplan.planner.Planner.sampled_obstacles`) against the GT
    placed in the same frame (:func:`planner_truth`). Returns an OccupancyCalibration."""
    from tqdm import tqdm

    from occplan.costmap.calibration import CalibrationFitter, OccupancyCalibration
    from occplan.data.dataset import WindowDataset
    from occplan.planner import Planner, history_commands, history_yaw_change
    from worldmodel import Forecaster, load_checkpoint
    from worldmodel.checkpoint import resolve_checkpoint

    if not ks or any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in ks):
        raise ConfigError(f"calibrate: K values must be ints >= 1, got {ks!r}")
    if not isinstance(every, int) or every < 1:
        raise ConfigError(f"calibrate: every must be an int >= 1, got {every!r}")
    dataset = WindowDataset(data_root, infos, protocol=protocol, load_future_occ=True)
    model, _, _ = load_checkpoint(resolve_checkpoint(checkpoint), map_location=device)
    planner = Planner(Forecaster(model.to(device)))
    cost_cfg = planner.config.costmap
    sampling = dataclasses.replace(sampling, num_samples=max(ks), include_argmax=True)
    indices = list(range(0, len(dataset), every))[:max_samples]
    fitters = {k: CalibrationFitter(k) for k in sorted(set(ks))}
    steps = np.arange(1, NUM_FUTURE + 1)
    for i in tqdm(indices, desc="calibrate", unit="sample", disable=not progress):
        s = dataset[i]
        hist_cmd = history_commands(s.command, s.history_command) if use_command else None
        masks = planner.sampled_obstacles(
            np.asarray(s.history_occ), np.asarray(s.history_disp),
            s.command if use_command else None, history_command=hist_cmd,
            yaw_change=history_yaw_change(s), sampling=sampling)[:, 1:]  # (K, 6, H, W)
        gt, area, _ = planner_truth(planner, s.future_occ, s.future_poses)
        for k, fitter in fitters.items():
            fitter.add(masks[:k], steps, gt, area)
    name = Path(str(checkpoint)).name
    return OccupancyCalibration(
        checkpoint=name, temperature=float(sampling.temperature), top_k=sampling.top_k,
        resolution=float(cost_cfg.resolution),
        maps=tuple(f.fit(max_levels) for f in fitters.values()),
        fitted_on=f"{Path(data_root).name}: {len(indices)} windows (every {every}), seed "
                  f"{sampling.seed}")  # fmt: skip
