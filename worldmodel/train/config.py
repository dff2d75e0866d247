"""Training hyper-parameters, one frozen dataclass per part, parsed from ``configs/train/*.yaml``.

A training YAML has two top-level sections, ``tokenizer`` (stage 1) and
``worldmodel`` (stage 2); each maps onto :class:`TokenizerStageConfig` /
:class:`WorldModelStageConfig`. The model architecture is NOT here: it lives in
``configs/worldmodel/*.yaml`` (``worldmodel.config``). Defaults are the
OccWorld paper's (AdamW lr 1e-3, weight decay 0.01, cosine schedule with
warm-up, grad-norm clip 35, loss weights CE 10 / Lovasz 1 / VQ 1 for the
tokenizer and CE 1 / displacement 0.1 for the transformer).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal

from occplan.config import from_dict, load_yaml
from occplan.errors import ConfigError
from worldmodel.config import NUM_COMMANDS

AmpMode = Literal["auto", "off", "bf16", "fp16"]


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with a linear warm-up followed by a cosine decay."""

    lr: float = 1e-3  # peak learning rate after warm-up
    weight_decay: float = 0.01  # AdamW decoupled weight decay
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW moment coefficients
    eps: float = 1e-8  # AdamW denominator epsilon
    warmup_steps: int = 200  # linear warm-up from warmup_start_lr to lr, in optimizer steps
    warmup_start_lr: float = 1e-6  # learning rate at step 0
    min_lr: float = 1e-6  # learning rate reached at the last step by the cosine decay
    grad_clip_norm: float = 35.0  # clip the global gradient L2 norm; <= 0 disables clipping

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"optim.warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0 <= self.min_lr <= self.lr:
            raise ValueError(f"optim.min_lr must lie in [0, lr={self.lr}], got {self.min_lr}")


@dataclass(frozen=True)
class LoopConfig:
    """How long to train and how often to log, validate and checkpoint (per stage)."""

    max_steps: int = 1000  # optimizer steps in total (all processes step together)
    batch_size: int = 1  # samples per process per step (the paper: 1 per GPU on 8 GPUs)
    num_workers: int = 0  # DataLoader worker processes per training process
    log_every: int = 10  # steps between metric log lines
    checkpoint_every: int = 200  # steps between resumable checkpoints; 0 = only at the end
    keep_checkpoints: int = 2  # resumable step checkpoints kept on disk (last.pt is extra)
    val_every: int = 0  # steps between validations; 0 = validate once at the end
    max_val_samples: int = 0  # cap on validation samples (0 = the whole val split)
    amp: AmpMode = "auto"  # auto = bf16/fp16 autocast on CUDA, none on CPU
    optim: OptimConfig = field(default_factory=OptimConfig)

    def __post_init__(self) -> None:
        for name in ("max_steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_workers", "log_every", "checkpoint_every", "val_every",
                     "max_val_samples", "keep_checkpoints"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.log_every == 0:
            raise ValueError("log_every must be >= 1")


@dataclass(frozen=True)
class TokenizerStageConfig:
    """Stage 1: the VQ-VAE scene tokenizer on single occupancy frames."""

    loop: LoopConfig = field(default_factory=LoopConfig)
    ce_weight: float = 10.0  # weight of the voxel cross-entropy (OccWorld: 10)
    lovasz_weight: float = 1.0  # weight of the Lovasz-softmax loss (OccWorld: 1)
    vq_weight: float = 1.0  # weight of the codebook + commitment loss (OccWorld: 1)
    lovasz_max_voxels: int = 0  # voxels per sample sampled for Lovasz (0 = all of them)
    # Train on random (crop_xy, crop_xy) windows of the X-Y plane (all of Z) instead of whole
    # frames (0 = whole frames). The tokenizer is convolutional, so the weights are those of
    # the full-grid model; a crop must be a multiple of the total downsampling factor.
    crop_xy: int = 0
    # Codebook upkeep against collapse: at the first step every code is set to a random
    # encoder latent of the batch (data init); every ``dead_code_every`` steps the codes
    # no latent chose during those steps are reset to random latents of the batch.
    codebook_data_init: bool = False
    dead_code_every: int = 0  # 0 = never reset unused codes
    # Cross-entropy class weights: "none" (the paper) or "enet", w_c = 1 / ln(1.02 + f_c)
    # with f_c the class frequency over up to class_weight_frames training frames
    # (spread evenly over the split), which lifts small objects against free space.
    class_weighting: Literal["none", "enet"] = "none"
    class_weight_frames: int = 200

    def __post_init__(self) -> None:
        if self.dead_code_every < 0:
            raise ValueError(f"dead_code_every must be >= 0, got {self.dead_code_every}")
        for name in ("ce_weight", "lovasz_weight", "vq_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lovasz_max_voxels < 0:
            raise ValueError(f"lovasz_max_voxels must be >= 0, got {self.lovasz_max_voxels}")
        if self.crop_xy < 0:
            raise ValueError(f"crop_xy must be >= 0, got {self.crop_xy}")


@dataclass(frozen=True)
class WorldModelStageConfig:
    """Stage 2: the spatial-temporal transformer on cached, frozen tokenizer codes."""

    loop: LoopConfig = field(default_factory=LoopConfig)
    protocol: Literal["clean", "occworld"] = "clean"  # windowing / ego-input protocol of the data
    code_weight: float = 1.0  # weight of the next-frame code cross-entropy
    disp_weight: float = 0.1  # weight of the ego displacement L2 (OccWorld: 0.1)
    # L2 on all 3 decoded modes (they learn alike) vs the commanded one only (the reference
    # OccWorld's pose loss, which weights each mode by the command one-hot)
    disp_all_modes: bool = True
    # [m] pseudo-Huber scale of the displacement L2, sqrt(|e|^2 + s^2) - s (0 = the plain
    # norm): smooth at zero error, so a residual ego head learns corrections (losses.py)
    disp_smooth: float = 0.0
    max_train_scenes: int = 0  # train on the first N scenes of the split only (0 = all)
    # Shares [right, left, straight] of each epoch's training windows by the command of the
    # window's current frame (index num_history - 1, the command the planner passes):
    # turning windows are a few percent of a split, so a mode trained on its command's
    # windows only sees few of them; () = the split's own mix (uniform over windows)
    command_shares: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("code_weight", "disp_weight", "disp_smooth", "max_train_scenes"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        shares = self.command_shares
        if shares and (len(shares) != NUM_COMMANDS or any(s < 0 for s in shares)
                       or abs(sum(shares) - 1.0) > 1e-6):
            raise ValueError(f"command_shares must be {NUM_COMMANDS} numbers >= 0 [right, left, "
                             f"straight] that sum to 1 (or [] for the split's own mix), "
                             f"got {list(shares)}")


@dataclass(frozen=True)
class TrainConfig:
    """Both stages of one training recipe (one ``configs/train/*.yaml``)."""

    seed: int = 0  # base seed: model init, data order and any sampling derive from it
    tokenizer: TokenizerStageConfig = field(default_factory=TokenizerStageConfig)
    worldmodel: WorldModelStageConfig = field(default_factory=WorldModelStageConfig)


def load_train_config(path: str | os.PathLike) -> TrainConfig:
    """Parse a training YAML into :class:`TrainConfig` (errors name the file and field)."""
    data = load_yaml(path)
    if not data:
        raise ConfigError(f"{path}: empty training config")
    return from_dict(TrainConfig, data, where=str(path))
