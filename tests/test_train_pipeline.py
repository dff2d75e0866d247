"""Both training stages through the CLI on a tiny dataset in the real on-disk format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from occplan.cli import main
from occplan.constants import FREE, LIDAR2EGO_TRANSLATION, LIDAR2EGO_YAW
from occplan.data.formats import OccLabels, labels_path, save_infos, save_labels
from occplan.geometry import yaw_to_quat
from worldmodel.train.token_cache import read_token_cache
from worldmodel.train.worldmodel_stage import build_windows, clean_ego_inputs

SPEED = 4.0  # [m] per 0.5 s keyframe, along ego x
MICRO_MODEL = """
tokenizer: {class_dim: 2, base_channels: 8, channel_mult: [1, 2, 2, 2], num_res_blocks: 1,
            attn_at_latent: false, latent_dim: 16, codebook_size: 32}
transformer: {channels: [16, 32], num_heads: 2, temporal_layers: 1, ego_layers: 1, ego_dim: 16}
"""
MICRO_TRAIN = """
seed: 5
tokenizer:
  lovasz_max_voxels: 2048
  crop_xy: 96
  loop: {max_steps: 2, batch_size: 1, log_every: 1, checkpoint_every: 1, max_val_samples: 2}
worldmodel:
  loop: {max_steps: 2, batch_size: 1, log_every: 1, checkpoint_every: 1, max_val_samples: 1}
"""


def sample_dict(token: str, xy_yaw: tuple[float, float, float], fut: np.ndarray,
                mask: np.ndarray) -> dict:
    x, y, yaw = xy_yaw
    return dict(
        token=token, gt_ego_fut_trajs=fut.astype(np.float32),
        gt_ego_fut_masks=mask.astype(np.float32), pose_mode=np.array([0, 0, 1], np.float32),
        ego2global_translation=[x, y, 0.0], ego2global_rotation=list(yaw_to_quat(yaw)),
        lidar2ego_translation=list(LIDAR2EGO_TRANSLATION),
        lidar2ego_rotation=list(yaw_to_quat(LIDAR2EGO_YAW)),
        gt_boxes=np.zeros((0, 7)), gt_agent_fut_trajs=np.zeros((0, 12), np.float32),
        gt_agent_fut_masks=np.zeros((0, 6), np.float32),
        gt_agent_fut_yaw=np.zeros((0, 6), np.float32),
        gt_agent_lcf_feat=np.zeros((0, 9), np.float32), gt_velocity=np.zeros((0, 2)),
        gt_names=np.zeros((0,), "<U10"), valid_flag=np.zeros((0,), bool),
        num_lidar_pts=np.zeros((0,), np.int64),
    )


def write_split(root: Path, n_scenes: int, n_frames: int, seed: int) -> Path:
    """Straight drives through a static strip world: road, walls, parked boxes."""
    rng = np.random.default_rng(seed)
    infos = {}
    for s in range(n_scenes):
        scene = f"scene-{seed}-{s}"
        world = np.full((200 + n_frames * 10, 200, 16), FREE, np.uint8)
        world[:, :, 0] = 11
        world[:, :20, :6], world[:, 180:, :6] = 15, 16
        for _ in range(20):
            i, j = rng.integers(0, world.shape[0] - 10), rng.integers(30, 170)
            world[i:i + 10, j:j + 5, 1:4] = 4
        samples = []
        for f in range(n_frames):
            sem = world[f * 10: f * 10 + 200].copy()  # 10 voxels = SPEED m per frame
            token = f"{scene}-{f:02d}"
            save_labels(labels_path(root, scene, token),
                        OccLabels(sem, np.ones_like(sem), np.ones_like(sem)))
            mask = np.array([float(f + k + 1 < n_frames) for k in range(6)])
            fut = np.tile([0.0, SPEED], (6, 1)) * mask[:, None]  # lidar frame: y forward
            samples.append(sample_dict(token, (f * SPEED, 0.0, 0.0), fut, mask))
        infos[scene] = samples
    path = root / "infos.pkl"
    save_infos(path, infos)
    return path


@pytest.fixture(scope="module")
def mini_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("mini")
    return root, write_split(root, n_scenes=1, n_frames=12, seed=0)


def test_clean_ego_inputs_match_planar_motion():
    # Ego drives an arc: yaw grows 0.1 rad per frame, 3 m per frame along its heading.
    poses, x, y, yaw = [], 0.0, 0.0, 0.3
    for _ in range(4):
        poses.append((x, y, yaw))
        x, y, yaw = x + 3 * np.cos(yaw), y + 3 * np.sin(yaw), yaw + 0.1
    samples = [sample_dict(f"t{i}", p, np.zeros((6, 2)), np.zeros(6)) for i, p in enumerate(poses)]
    got = clean_ego_inputs(samples)

    def lidar_xy_heading(p):  # planar lidar origin [m] and heading [rad] in the global frame
        ex, ey, eyaw = p
        lx, ly = LIDAR2EGO_TRANSLATION[:2]
        return (np.array([ex + np.cos(eyaw) * lx - np.sin(eyaw) * ly,
                          ey + np.sin(eyaw) * lx + np.cos(eyaw) * ly]), eyaw + LIDAR2EGO_YAW)

    assert np.allclose(got[0], 0.0)
    for i in range(1, 4):
        (p0, _), (p1, h1) = lidar_xy_heading(poses[i - 1]), lidar_xy_heading(poses[i])
        c, s = np.cos(h1), np.sin(h1)
        expected = np.array([[c, s], [-s, c]]) @ (p1 - p0)  # global -> lidar frame of frame i
        assert np.allclose(got[i], expected, atol=1e-5)


def test_windows_per_protocol(mini_split):
    root, infos_path = mini_split
    from occplan.data.formats import load_infos

    infos = load_infos(infos_path)
    clean = build_windows(infos, str(root), 5, 6, "clean")
    parity = build_windows(infos, str(root), 5, 6, "occworld")
    assert len(clean) == 12 - 11 + 1 and len(parity) == 12 - 12 + 1
    w = clean[0]
    assert np.allclose(w.disp[1:], [0.0, SPEED])  # straight ahead = lidar +y
    assert np.allclose(w.disp[0], 0.0)  # first frame of the scene
    assert np.allclose(w.traj[:, 1], SPEED * np.arange(1, 7)) and np.allclose(w.traj[:, 0], 0)
    assert np.allclose(parity[0].disp, [0.0, SPEED])  # displacement out of each frame


def _cli(stage: str, cfg: Path, tcfg: Path, root: Path, infos: Path, out: Path, *extra) -> int:
    return main(["train", stage, "--config", str(cfg), "--train-config", str(tcfg),
                 "--data-root", str(root), "--infos", str(infos), "--val-infos", str(infos),
                 "--out", str(out), "--no-progress", "--threads", "1", *extra])


def test_two_stages_through_the_cli(mini_split, tmp_path, capsys):
    root, infos = mini_split
    cfg, tcfg = tmp_path / "micro.yaml", tmp_path / "train.yaml"
    cfg.write_text(MICRO_MODEL)
    tcfg.write_text(MICRO_TRAIN)
    r1, r2 = tmp_path / "r1", tmp_path / "r2"
    assert _cli("tokenizer", cfg, tcfg, root, infos, r1) == 0
    printed = capsys.readouterr()
    assert "recon_miou" in printed.out
    record = json.loads((r1 / "run.json").read_text())
    assert record["steps"] == 2 and 0 <= record["val"]["recon_miou"] <= 1
    assert record["cpu"] and record["cpu_count"] >= 1  # wall times name their machine
    # 18 classes embedded in 2 dimensions: some rows lie inside the hull, and it says so
    unreachable = record["unreachable_classes"]
    assert unreachable and record["val"]["unreachable_classes"] == len(unreachable)
    assert f"never predict {len(unreachable)} classes" in printed.err
    tok = r1 / "tokenizer.safetensors"
    assert _cli("worldmodel", cfg, tcfg, root, infos, r2, "--tokenizer", str(tok)) == 0
    out = capsys.readouterr().out
    for key in ("forecast_miou_avg", "copy_paste_miou_avg", "plan_l2_avg", "const_vel_l2_avg"):
        assert key in out
    record = json.loads((r2 / "run.json").read_text())
    assert record["token_cache_rebuilt"] and (r2 / "occworld.safetensors").is_file()
    cache = read_token_cache(r2 / "token_cache.safetensors")
    assert cache.indices.shape == (12, 25, 25)
    # A finished run resumed: no new steps, and the cache is reused (same tokenizer, data).
    assert _cli("worldmodel", cfg, tcfg, root, infos, r2, "--tokenizer", str(tok),
                "--resume") == 0
    assert not json.loads((r2 / "run.json").read_text())["token_cache_rebuilt"]
    # Another tokenizer invalidates the cache.
    r1b = tmp_path / "r1b"
    assert _cli("tokenizer", cfg, tcfg, root, infos, r1b, "--seed", "9") == 0
    assert _cli("worldmodel", cfg, tcfg, root, infos, r2, "--tokenizer",
                str(r1b / "tokenizer.safetensors"), "--resume") == 2
    assert "checkpoint" in capsys.readouterr().err  # its weights came from another seed


def test_data_that_does_not_fit_the_config(mini_split, tmp_path, capsys):
    root, infos = mini_split
    cfg, tcfg = tmp_path / "m.yaml", tmp_path / "t.yaml"
    cfg.write_text(MICRO_MODEL.replace("{class_dim: 2,", "{grid_shape: [100, 100, 16], "
                                                          "class_dim: 2,"))
    tcfg.write_text(MICRO_TRAIN)
    assert _cli("tokenizer", cfg, tcfg, root, infos, tmp_path / "r") == 2
    assert "does not match the model config" in capsys.readouterr().err
    assert _cli("tokenizer", cfg, tcfg, root / "nowhere", infos, tmp_path / "r") == 2
    assert "directory not found" in capsys.readouterr().err


@pytest.mark.parametrize("protocol", ["clean", "occworld"])
def test_windows_agree_with_the_planning_dataset(synthetic_data, protocol):
    """Stage-2 windows and ``WindowDataset`` (what the planner and eval read) must agree."""
    from occplan.data.dataset import WindowDataset
    from occplan.data.formats import load_infos

    data = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path, protocol=protocol,
                         load_future_occ=False)
    infos = load_infos(synthetic_data.infos_path)
    windows = build_windows(infos, str(synthetic_data.data_root), 5, 6, protocol)
    assert len(windows) == len(data)
    for i in (0, len(data) // 2, len(data) - 1):
        sample, w = data[i], windows[i]
        assert w.keys[4] == f"{sample.scene}/{sample.token}"
        assert np.allclose(w.disp[:5], sample.history_disp, atol=1e-5)
        assert np.allclose(w.command[:5], sample.history_command)
        assert np.allclose(w.traj, sample.gt_traj, atol=1e-5)


def test_torchrun_entry_fails_in_one_line_as_the_cli_does(tmp_path, capsys):
    from worldmodel.train import cli as train_cli

    missing = tmp_path / "missing.yaml"
    args = ["tokenizer", "--config", str(missing), "--data-root", str(tmp_path),
            "--infos", str(tmp_path / "infos.pkl"), "--out", str(tmp_path / "r")]
    assert train_cli.main(args) == main(["train", *args]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2 and lines[0] == lines[1]
    assert lines[0].startswith("occplan train: error:") and "missing.yaml" in lines[0]
