"""Windowed planning samples: 5 history frames + 6 future frames (2 s -> 3 s at 2 Hz).

Two protocols (``docs/data.md``); with ``t`` the
current frame (the last history frame) and ``F`` the scene length:

``clean`` (default): a window per t in [4, F - 7]; ``index`` entries are
(scene, t - 4).
* history frames t-4 .. t; ``history_disp[i]`` = the lidar-origin displacement
  INTO frame t-4+i from the frame before, from the ego2global poses, in frame
  t-4+i's lidar frame (zero for the scene's first frame);
* targets: occupancy t+1 .. t+6, ``gt_traj`` = cumsum(infos[t].gt_ego_fut_trajs)
  (all six steps in frame t's lidar frame), agents from frame t;
* ``command`` = pose_mode of frame t (the route command; it is derived from
  the future, so it stands for navigation; a planner may also ignore it).

``occworld`` (the reference's exact indexing, for parity with published
numbers): a window per start s in [0, F - 12] over frames s .. s+11, t = s+4.
* history frames s .. s+4; ``history_disp[i]`` = infos[s+i].gt_ego_fut_trajs[0]
  (the displacement OUT of frame s+i: for i = 4 that is already future);
* targets: occupancy s+5 .. s+10; ``gt_traj`` = cumsum of
  infos[s+5+k].gt_ego_fut_trajs[0], k = 0..5 (each in its own frame, summed
  without rotation); agents from frame s+5 (``traj_token``);
* ``command`` = pose_mode of frame s+5 (what the reference feeds and selects
  its decoded mode with); ``future_command`` holds those of s+5 .. s+10.

Both protocols give ``history_poses`` (T_ego_t <- ego_{t-4+i}) and
``future_poses`` (T_ego_t <- ego_{t+k}, k = 1..6) from the GT ego2global poses.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.utils.data

from occplan.constants import GRID_SHAPE, NUM_FUTURE, NUM_HISTORY
from occplan.data.formats import labels_path, load_infos_file, load_labels, scene_kinds
from occplan.data.types import AgentSet, _check, relative_pose
from occplan.errors import DataError
from occplan.geometry import invert_se3, pose_matrix

PROTOCOLS: tuple[str, ...] = ("clean", "occworld")
OCCWORLD_WINDOW = 12  # frames per window in the reference (return_len = 11 + 1)
CLEAN_WINDOW = NUM_HISTORY + NUM_FUTURE  # 11


@dataclass(frozen=True, eq=False)
class PlanningSample:
    """One window; shapes and frames as in the module docstring. Validated on construction."""

    scene: str
    token: str  # sample token of the current frame t
    protocol: str
    history_occ: np.ndarray  # uint8 (5, 200, 200, 16), each frame in its own ego frame
    history_disp: np.ndarray  # float32 (5, 2) [m] lidar frame of each history frame
    history_command: np.ndarray  # float32 (5, 3) one-hot [right, left, straight]
    command: np.ndarray  # float32 (3,)
    future_occ: np.ndarray | None  # uint8 (6, 200, 200, 16), each in its own ego frame
    gt_traj: np.ndarray  # float64 (6, 2) [m] cumulative, lidar frame of ``traj_token``
    gt_traj_mask: np.ndarray  # float32 (6,)
    agents: AgentSet  # lidar frame of ``traj_token``
    future_poses: np.ndarray  # float64 (6, 4, 4) T_ego_t <- ego_{t+k}
    history_poses: np.ndarray  # float64 (5, 4, 4) T_ego_t <- ego_{t-4+i}
    lidar2ego: np.ndarray  # float64 (4, 4)
    ego2global: np.ndarray  # float64 (4, 4) of frame t
    traj_token: str = ""  # frame whose lidar frame holds gt_traj and agents (clean: = token)
    frame_index: int = 0  # index of frame t in its scene
    future_command: np.ndarray | None = None  # float32 (6, 3) pose_mode of the target frames

    def __post_init__(self) -> None:
        w = f"PlanningSample({self.scene}, {self.token})"
        if self.protocol not in PROTOCOLS:
            raise DataError(f"{w}: protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        _check(self.history_occ, "history_occ", (NUM_HISTORY, *GRID_SHAPE), np.uint8, w)
        _check(self.history_disp, "history_disp", (NUM_HISTORY, 2), np.float32, w)
        _check(self.history_command, "history_command", (NUM_HISTORY, 3), np.float32, w)
        _check(self.command, "command", (3,), np.float32, w)
        if self.future_occ is not None:
            _check(self.future_occ, "future_occ", (NUM_FUTURE, *GRID_SHAPE), np.uint8, w)
        _check(self.gt_traj, "gt_traj", (NUM_FUTURE, 2), np.float64, w)
        _check(self.gt_traj_mask, "gt_traj_mask", (NUM_FUTURE,), np.float32, w)
        _check(self.future_poses, "future_poses", (NUM_FUTURE, 4, 4), np.float64, w)
        _check(self.history_poses, "history_poses", (NUM_HISTORY, 4, 4), np.float64, w)
        _check(self.lidar2ego, "lidar2ego", (4, 4), np.float64, w)
        _check(self.ego2global, "ego2global", (4, 4), np.float64, w)
        if self.future_command is not None:
            _check(self.future_command, "future_command", (NUM_FUTURE, 3), np.float32, w)
        if not isinstance(self.agents, AgentSet):
            raise DataError(f"{w}: 'agents' must be an AgentSet")


class WindowDataset:
    """Planning windows over an info pickle + ``gts`` tree (real or synthetic data).

    data_root: directory holding ``gts/<scene>/<token>/labels.npz``.
    infos_path: the info pickle (validated on load).
    protocol: "clean" (default) or "occworld".
    load_future_occ: read the six target frames (False: ``future_occ`` is None).
    skip_short: skip scenes too short for one window instead of raising DataError.

    ``scene_kinds`` maps each scene to its scenario kind where the info pickle records one
    (synthetic data: :func:`occplan.data.formats.scene_kinds`), else it is empty.
    """

    def __init__(
        self,
        data_root: str | os.PathLike,
        infos_path: str | os.PathLike,
        protocol: str = "clean",
        load_future_occ: bool = True,
        skip_short: bool = False,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise DataError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        self.data_root = Path(data_root)
        self.infos_path = Path(infos_path)
        self.protocol = protocol
        self.load_future_occ = load_future_occ
        if not (self.data_root / "gts").is_dir():
            raise DataError(f"{self.data_root}: no 'gts' directory (expected gts/<scene>/<token>/)")
        data = load_infos_file(self.infos_path)
        self.infos = data["infos"]
        self.scene_kinds = scene_kinds(data)
        need = CLEAN_WINDOW if protocol == "clean" else OCCWORLD_WINDOW
        self.index: list[tuple[str, int]] = []
        self.skipped_scenes: list[str] = []
        self._poses: dict[str, np.ndarray] = {}
        for scene, samples in self.infos.items():
            if len(samples) < need:
                if skip_short:
                    self.skipped_scenes.append(scene)
                    continue
                raise DataError(
                    f"{self.infos_path}: scene {scene!r} has {len(samples)} frames, the "
                    f"{protocol} protocol needs at least {need} for one window"
                )
            self._poses[scene] = np.stack(
                [
                    pose_matrix(s["ego2global_translation"], s["ego2global_rotation"])
                    for s in samples
                ]
            )
            self.index.extend((scene, start) for start in range(len(samples) - need + 1))
        if not self.index:
            raise DataError(f"{self.infos_path}: no scene is long enough for a {need}-frame window")

    def __len__(self) -> int:
        return len(self.index)

    def _occ(self, scene: str, frame: int) -> np.ndarray:
        return load_labels(
            labels_path(self.data_root, scene, self.infos[scene][frame]["token"])
        ).semantics

    def __getitem__(self, i: int) -> PlanningSample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} out of range for {len(self)} windows")
        try:
            return self._window(i)
        except DataError as err:  # name the window: the error may come from a labels file
            scene, start = self.index[i]
            token = self.infos[scene][start + NUM_HISTORY - 1]["token"]
            raise DataError(f"{self.infos_path}: window {i} (scene {scene!r}, token {token}): "
                            f"{err}") from None

    def _window(self, i: int) -> PlanningSample:
        scene, start = self.index[i]
        samples = self.infos[scene]
        poses = self._poses[scene]  # (F, 4, 4) T_global_ego
        t = start + NUM_HISTORY - 1
        hist = list(range(t - NUM_HISTORY + 1, t + 1))
        fut = list(range(t + 1, t + NUM_FUTURE + 1))
        cur = samples[t]
        lidar2ego = pose_matrix(cur["lidar2ego_translation"], cur["lidar2ego_rotation"])
        history_occ = np.stack([self._occ(scene, f) for f in hist])
        future_occ = np.stack([self._occ(scene, f) for f in fut]) if self.load_future_occ else None
        history_command = np.stack([_one_hot(samples[f]["pose_mode"]) for f in hist])
        future_command = np.stack([_one_hot(samples[f]["pose_mode"]) for f in fut])
        if self.protocol == "clean":
            history_disp = np.stack([self._disp_into(scene, f, lidar2ego) for f in hist]).astype(
                np.float32
            )
            plan = t
            gt_traj = np.cumsum(np.asarray(cur["gt_ego_fut_trajs"], dtype=np.float64), axis=0)
            gt_mask = np.asarray(cur["gt_ego_fut_masks"], dtype=np.float32)
            command = _one_hot(cur["pose_mode"])
        else:
            history_disp = np.stack(
                [np.asarray(samples[f]["gt_ego_fut_trajs"], dtype=np.float32)[0] for f in hist]
            )
            plan = t + 1
            steps = [np.asarray(samples[f]["gt_ego_fut_trajs"], dtype=np.float64)[0] for f in fut]
            gt_traj = np.cumsum(np.stack(steps), axis=0)
            gt_mask = np.array(
                [float(samples[f]["gt_ego_fut_masks"][0]) for f in fut], dtype=np.float32
            )
            command = future_command[0].copy()
        inv_t = invert_se3(poses[t])
        return PlanningSample(
            scene=scene,
            token=cur["token"],
            protocol=self.protocol,
            history_occ=history_occ,
            history_disp=history_disp,
            history_command=history_command,
            command=command,
            future_occ=future_occ,
            gt_traj=gt_traj,
            gt_traj_mask=gt_mask,
            agents=AgentSet.from_info(samples[plan]),
            future_poses=inv_t[None] @ poses[fut],
            history_poses=inv_t[None] @ poses[hist],
            lidar2ego=lidar2ego,
            ego2global=poses[t].copy(),
            traj_token=samples[plan]["token"],
            frame_index=t,
            future_command=future_command,
        )

    def _disp_into(self, scene: str, f: int, lidar2ego: np.ndarray) -> np.ndarray:
        """Lidar-origin displacement [m] from frame f-1 into frame f, in frame f's lidar frame."""
        if f == 0:
            return np.zeros(2)
        poses = self._poses[scene]
        # T_lidar_f <- lidar_{f-1}; the previous lidar origin expressed in frame f's lidar frame
        T = invert_se3(lidar2ego) @ relative_pose(poses[f - 1], poses[f]) @ lidar2ego
        return -T[:2, 3]

    def torch_dataset(self):
        """A torch ``Dataset`` view yielding dicts of tensors (see TorchWindowDataset)."""
        return TorchWindowDataset(self)


class TorchWindowDataset(torch.utils.data.Dataset):
    """Thin torch adapter: ``__getitem__`` returns a dict of tensors (None fields omitted).

    Keys: history_occ (T=5, X, Y, Z) int64, history_disp (5, 2), history_command (5, 3),
    command (3,), future_occ (6, X, Y, Z) int64, gt_traj (6, 2) float32, gt_traj_mask (6,),
    future_poses (6, 4, 4) float32, history_poses (5, 4, 4) float32, plus ``index`` int.
    """

    def __init__(self, windows: WindowDataset) -> None:
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict:
        s = self.windows[i]
        out = {
            "index": i,
            "history_occ": torch.from_numpy(s.history_occ.astype(np.int64)),
            "history_disp": torch.from_numpy(s.history_disp),
            "history_command": torch.from_numpy(s.history_command),
            "command": torch.from_numpy(s.command),
            "gt_traj": torch.from_numpy(s.gt_traj.astype(np.float32)),
            "gt_traj_mask": torch.from_numpy(s.gt_traj_mask),
            "future_poses": torch.from_numpy(s.future_poses.astype(np.float32)),
            "history_poses": torch.from_numpy(s.history_poses.astype(np.float32)),
        }
        if s.future_occ is not None:
            out["future_occ"] = torch.from_numpy(s.future_occ.astype(np.int64))
        return out


def _one_hot(cmd) -> np.ndarray:
    return np.asarray(cmd, dtype=np.float32).reshape(3)
