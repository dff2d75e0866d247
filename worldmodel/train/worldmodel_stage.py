"""Stage 2: train the spatial-temporal transformer on cached codes of the frozen tokenizer.

A training window is ``num_history + num_future`` consecutive keyframes of one
scene (5 + 6 = 11 by default). Teacher forcing feeds frames 0 .. T-2 with the
causal mask; output t is scored against the codes and the ego displacement of
frame t + 1 (CE + ``disp_weight`` x L2, :func:`~worldmodel.train.losses.worldmodel_loss`).

Ego input of frame i (``docs/data.md``):

* ``clean`` protocol (default): the displacement INTO frame i from frame i-1,
  from the ego2global poses, in frame i's lidar frame (x right, y forward) [m];
  zero for the first frame of a scene. Never looks at the future.
* ``occworld`` protocol (parity): ``infos[i]['gt_ego_fut_trajs'][0]``, the
  displacement OUT of frame i in frame i's lidar frame (the reference's input).

Command of frame i: its ``pose_mode`` one-hot [right, left, straight].
Validation runs the :class:`worldmodel.Forecaster` rollout (what the planner
uses) from the 5 history frames and reports forecast mIoU / IoU at 1 / 2 / 3 s
beside Copy & Paste (the current frame repeated), and the L2 of the learned
plan (the commanded mode's displacements chained by the planner's rule) beside a constant
velocity extrapolation of the last history displacement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from occplan.constants import NUM_FUTURE
from occplan.data.formats import labels_path, load_labels
from occplan.errors import DataError
from occplan.geometry import chain_displacements, invert_se3, pose_matrix
from occplan.metrics.occupancy import OccupancyMetricAccumulator, copy_paste_forecast
from worldmodel.train.config import WorldModelStageConfig
from worldmodel.train.distributed import DistContext
from worldmodel.train.losses import worldmodel_loss
from worldmodel.train.token_cache import TokenCache

STAGE_NAME = "worldmodel"
FORECAST_FRAMES = tuple(range(NUM_FUTURE))  # the scored future frames, 0.5 .. 3 s
REPORT_STEPS: tuple[int, ...] = (1, 3, 5)  # future indices of 1 s, 2 s, 3 s (0.5 s steps)
REPORT_NAMES: tuple[str, ...] = ("1s", "2s", "3s")


@dataclass(frozen=True)
class Window:
    """One training / validation window of a scene, oldest frame first.

    keys: ``scene/token`` of the T = num_history + num_future frames.
    paths: their labels files.
    disp: (T, 2) float32 ego input of each frame [m], its own lidar frame (see module doc).
    command: (T, 3) float32 one-hot [right, left, straight] of each frame.
    traj: (num_future, 2) float32 ground-truth cumulative lidar-origin positions [m] in the
        lidar frame of the current frame (index num_history - 1).
    """

    keys: tuple[str, ...]
    paths: tuple[str, ...]
    disp: np.ndarray
    command: np.ndarray
    traj: np.ndarray

    def __post_init__(self) -> None:
        t = len(self.keys)
        if self.disp.shape != (t, 2) or self.command.shape != (t, 3) or self.traj.ndim != 2:
            raise DataError(f"Window: disp {self.disp.shape} / command {self.command.shape} "
                            f"do not match {t} frames")
        if not np.isfinite(self.disp).all() or not np.isfinite(self.traj).all():
            raise DataError(f"Window starting at {self.keys[0]}: non-finite ego motion")


def lidar_poses(samples: list[dict]) -> np.ndarray:
    """(N, 4, 4) lidar -> global transforms of a scene's samples."""
    return np.stack([
        pose_matrix(s["ego2global_translation"], s["ego2global_rotation"])
        @ pose_matrix(s["lidar2ego_translation"], s["lidar2ego_rotation"])
        for s in samples
    ])


def clean_ego_inputs(samples: list[dict]) -> np.ndarray:
    """(N, 2) displacement INTO each frame from the previous one, in its own lidar frame [m]."""
    poses = lidar_poses(samples)
    out = np.zeros((len(samples), 2), dtype=np.float64)
    if len(samples) > 1:
        step_global = poses[1:, :3, 3] - poses[:-1, :3, 3]  # (N-1, 3) global frame
        rot_to_lidar = invert_se3(poses[1:])[:, :3, :3]  # global -> lidar of frame i
        out[1:] = np.einsum("nij,nj->ni", rot_to_lidar, step_global)[:, :2]
    return out.astype(np.float32)


def scene_windows(
    scene: str, samples: list[dict], data_root: str, num_history: int, num_future: int,
    protocol: str,
) -> list[Window]:
    """Every full window of one scene (all future targets inside the scene)."""
    n = len(samples)
    total = num_history + num_future
    extra = 1 if protocol == "occworld" else 0  # the reference reads one frame further
    if protocol == "clean":
        disp_all = clean_ego_inputs(samples)
    elif protocol == "occworld":
        disp_all = np.stack([np.asarray(s["gt_ego_fut_trajs"], np.float32)[0] for s in samples])
    else:
        raise DataError(f"protocol must be 'clean' or 'occworld', got {protocol!r}")
    cmd_all = np.stack([np.asarray(s["pose_mode"], np.float32) for s in samples])
    windows = []
    for start in range(0, n - total - extra + 1):
        now = start + num_history - 1
        if protocol == "clean":
            fut = np.asarray(samples[now]["gt_ego_fut_trajs"], np.float32)[:num_future]
        else:
            fut = disp_all[now + 1: now + 1 + num_future]
        frames = samples[start:start + total]
        windows.append(Window(
            keys=tuple(f"{scene}/{s['token']}" for s in frames),
            paths=tuple(str(labels_path(data_root, scene, s["token"])) for s in frames),
            disp=disp_all[start:start + total].copy(),
            command=cmd_all[start:start + total].copy(),
            traj=np.cumsum(fut, axis=0).astype(np.float32),
        ))
    return windows


def build_windows(infos: dict[str, list[dict]], data_root: str, num_history: int,
                  num_future: int, protocol: str) -> list[Window]:
    """Windows of every scene, scenes in file order."""
    out: list[Window] = []
    for scene, samples in infos.items():
        out.extend(scene_windows(scene, samples, str(data_root), num_history, num_future,
                                 protocol))
    if not out:
        raise DataError(f"no scene holds {num_history + num_future} consecutive frames "
                        f"(history {num_history} + future {num_future})")
    return out


class WindowTokens(Dataset):
    """``dataset[i]`` = {"indices" (T, H, W) int64, "disp" (T, 2), "command" (T, 3)}."""

    def __init__(self, windows: list[Window], cache: TokenCache) -> None:
        self.windows = windows
        self.cache = cache

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        w = self.windows[i]
        return {"indices": self.cache.rows(w.keys), "disp": torch.from_numpy(w.disp),
                "command": torch.from_numpy(w.command)}


class WorldModelObjective(nn.Module):
    """Teacher-forced next-frame objective around an ``OccWorld`` with a frozen tokenizer."""

    def __init__(self, model: nn.Module, stage: WorldModelStageConfig) -> None:
        super().__init__()
        self.model = model
        self.stage = stage
        model.tokenizer.requires_grad_(False)

    def train(self, mode: bool = True) -> WorldModelObjective:
        super().train(mode)
        self.model.tokenizer.eval()  # frozen: never in training mode
        return self

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        idx, disp, cmd = batch["indices"], batch["disp"], batch["command"]  # (B, T, ...)
        code_logits, modes = self.model.transformer(idx[:, :-1], disp[:, :-1], cmd[:, :-1])
        if modes is None:  # a model without the ego path: codes only
            modes = disp.new_zeros(*disp.shape[:1], disp.shape[1] - 1, 3, 2)
            disp_weight = 0.0
        else:
            disp_weight = self.stage.disp_weight
        return worldmodel_loss(
            code_logits, idx[:, 1:], modes, disp[:, 1:], cmd[:, :-1],
            code_weight=self.stage.code_weight, disp_weight=disp_weight,
            disp_all_modes=self.stage.disp_all_modes, disp_smooth=self.stage.disp_smooth,
        )


def _load_occ(paths: tuple[str, ...]) -> torch.Tensor:
    return torch.from_numpy(np.stack([load_labels(p).semantics for p in paths]).astype(np.int64))


class WindowOcc(Dataset):
    """Validation items: history / future occupancy (T, X, Y, Z) int64 + ego inputs + traj."""

    def __init__(self, windows: list[Window], load=_load_occ) -> None:
        self.windows = windows
        self.load = load

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        w = self.windows[i]
        return {"occ": self.load(w.paths), "disp": torch.from_numpy(w.disp),
                "command": torch.from_numpy(w.command), "traj": torch.from_numpy(w.traj)}


@torch.no_grad()
def evaluate_worldmodel(
    model: nn.Module,
    dataset: Dataset,
    ctx: DistContext,
    max_samples: int = 0,
    batch_size: int = 2,
    trajectory_rule: str = "arc",
) -> dict[str, float]:
    """Autoregressive rollout from the history of every window, summed over ranks.

    Returns (fractions in [0, 1], distances in m) ``forecast_miou_{1s,2s,3s,avg}``,
    ``forecast_iou_*``, ``copy_paste_miou_*``, ``copy_paste_iou_*``, the ratios
    ``miou_vs_copy_paste`` / ``iou_vs_copy_paste`` (of the averages), ``plan_l2_*``
    (L2 at t) and ``plan_l2_avg_upto`` (VAD style), ``const_vel_l2_*``, ``val_windows``.
    The plan chains the commanded mode's displacements by ``trajectory_rule``
    (:func:`occplan.geometry.chain_displacements`, the planner's rule: "arc" for the
    clean protocol, "sum" for the occworld protocol).
    """
    from torch.utils.data import DataLoader

    from worldmodel.forecast import Forecaster
    from worldmodel.train.tokenizer_stage import shard

    was_training = model.training
    forecaster = Forecaster(model)
    n_hist, n_fut = model.config.num_history, model.config.num_future
    if n_fut != len(FORECAST_FRAMES):
        raise DataError(f"validation scores {len(FORECAST_FRAMES)} future frames, the model "
                        f"config forecasts {n_fut}")
    fc = OccupancyMetricAccumulator(n_fut)  # occplan.eval: the published protocol
    cp = OccupancyMetricAccumulator(n_fut)
    l2 = torch.zeros(2, n_fut, dtype=torch.float64)  # learned plan, constant velocity
    count = torch.zeros(1, dtype=torch.float64)
    loader = DataLoader(shard(dataset, ctx, max_samples), batch_size=batch_size)
    use_ego = model.config.transformer.use_ego
    for batch in loader:
        occ = batch["occ"]  # (B, T, X, Y, Z)
        hist, fut = occ[:, :n_hist], occ[:, n_hist:n_hist + n_fut]
        disp, cmd = batch["disp"][:, :n_hist], batch["command"][:, :n_hist]
        out = forecaster.forecast(hist.to(ctx.device), disp, cmd, steps=n_fut)
        pred = out.occ.cpu().numpy()
        for b in range(occ.shape[0]):
            gt = fut[b].numpy().astype(np.uint8)
            fc.add(pred[b], gt)
            cp.add(copy_paste_forecast(hist[b, -1].numpy().astype(np.uint8), n_fut), gt)
        traj = batch["traj"].double()  # (B, S, 2)
        steps = torch.arange(1, n_fut + 1, dtype=torch.float64)[None, :, None]
        const_vel = disp[:, -1:, :].double() * steps
        l2[1] += (const_vel - traj).norm(dim=-1).sum(0)
        if use_ego and out.disp is not None:
            plan = torch.from_numpy(chain_displacements(out.disp.cpu().numpy(), trajectory_rule))
            l2[0] += (plan - traj).norm(dim=-1).sum(0)
        count += occ.shape[0]
    model.train(was_training)
    for acc in (fc, cp):
        conf = torch.from_numpy(acc.confusion)
        ctx.all_reduce_sum_(conf)
        acc.confusion = conf.numpy()
    ctx.all_reduce_sum_(l2)
    ctx.all_reduce_sum_(count)
    n = max(float(count.item()), 1.0)
    metrics: dict[str, float] = {"val_windows": float(count.item())}
    for prefix, acc in (("forecast", fc), ("copy_paste", cp)):
        summary = acc.summary()  # percent; default convention and the reference's (parity)
        for name in (*REPORT_NAMES, "avg"):
            metrics[f"{prefix}_miou_{name}"] = summary[f"occ.miou.{name}"] / 100.0
            metrics[f"{prefix}_iou_{name}"] = summary[f"occ.iou.{name}"] / 100.0
        metrics[f"{prefix}_miou_parity_avg"] = summary["occ.miou_parity.avg"] / 100.0
    metrics["miou_vs_copy_paste"] = metrics["forecast_miou_avg"] / max(
        metrics["copy_paste_miou_avg"], 1e-12)
    metrics["iou_vs_copy_paste"] = metrics["forecast_iou_avg"] / max(
        metrics["copy_paste_iou_avg"], 1e-12)
    for row, prefix in ((0, "plan_l2"), (1, "const_vel_l2")):
        if row == 0 and not use_ego:
            continue
        per_step = l2[row] / n  # (S,) mean L2 at each step [m]
        at = [float(per_step[s]) for s in REPORT_STEPS]
        upto = [float(per_step[: s + 1].mean()) for s in REPORT_STEPS]
        for name, v in zip(REPORT_NAMES, at, strict=True):
            metrics[f"{prefix}_{name}"] = v
        metrics[f"{prefix}_avg"] = float(np.mean(at))
        metrics[f"{prefix}_avg_upto"] = float(np.mean(upto))
    return metrics
