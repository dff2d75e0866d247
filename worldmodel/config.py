"""Frozen configuration of the OccWorld world model (tokenizer + transformer).

YAML files in ``configs/worldmodel/`` are parsed into these dataclasses by
:func:`load_occworld_config` (through :mod:`occplan.config`). The defaults are the
published OccWorld configuration (``configs/worldmodel/occworld.yaml``,
72,385,578 parameters); ``tiny.yaml`` shrinks the widths of the same architecture.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

from occplan.config import from_dict, load_config, to_dict
from occplan.constants import GRID_SHAPE, NUM_CLASSES, NUM_FUTURE, NUM_HISTORY
from occplan.errors import ConfigError

NUM_COMMANDS = 3  # driving command one-hot: [right, left, straight]
DISP_DIM = 2  # per-frame ego displacement (dx, dy) [m], lidar frame


@dataclass(frozen=True)
class TokenizerConfig:
    """Scene tokenizer (VQ-VAE over BEV-folded occupancy).

    The occupancy grid (X, Y, Z) of class ids is embedded per voxel
    (``class_dim`` features), the Z column is folded into Z * class_dim BEV
    channels, and a 2-D ResNet encodes it to a (H, W) latent of ``latent_dim``
    channels, quantized against ``codebook_size`` codes.
    """

    grid_shape: tuple[int, int, int] = GRID_SHAPE  # (X, Y, Z) voxels of the input grid
    num_classes: int = NUM_CLASSES  # C: semantic classes including free
    class_dim: int = 8  # per-voxel class embedding width ("expansion")
    base_channels: int = 64  # ResNet width at full resolution
    channel_mult: tuple[int, ...] = (1, 2, 4)  # width multiplier per resolution level
    num_res_blocks: int = 2  # residual blocks per level
    attn_at_latent: bool = True  # self-attention after each block of the latent level
    latent_dim: int = 128  # channels of the latent and of each code
    codebook_size: int = 512  # number of codes
    beta: float = 1.0  # commitment weight (reference "legacy" form)
    norm_groups: int = 32  # GroupNorm groups (channels <= 32 use channels // 4)
    norm_eps: float = 1e-6  # GroupNorm epsilon

    def __post_init__(self) -> None:
        if len(self.grid_shape) != 3 or min(self.grid_shape) < 1:
            raise ValueError(f"grid_shape must be 3 positive ints, got {self.grid_shape}")
        for name in ("num_classes", "class_dim", "base_channels", "num_res_blocks",
                     "latent_dim", "codebook_size", "norm_groups"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.channel_mult or min(self.channel_mult) < 1:
            raise ValueError(f"channel_mult must be positive ints, got {self.channel_mult}")
        for mult in self.channel_mult:
            ch = self.base_channels * mult
            groups = ch // 4 if ch <= 32 else self.norm_groups
            if groups < 1 or ch % groups:
                raise ValueError(f"width {ch} is not divisible into {groups} GroupNorm groups")

    @property
    def bev_channels(self) -> int:
        """Channels of the BEV input: Z * class_dim."""
        return self.grid_shape[2] * self.class_dim

    @property
    def latent_shape(self) -> tuple[int, int]:
        """(H, W) of the latent: each downsample (3x3, stride 2, pad 1) maps s -> ceil(s / 2)."""
        h, w = self.grid_shape[:2]
        for _ in range(len(self.channel_mult) - 1):
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w


@dataclass(frozen=True)
class TransformerConfig:
    """Spatial-temporal generative transformer with the ego token path.

    A U-net over ``len(channels)`` scales (stride-2 2x2 conv down, transposed
    conv up); at every scale but the last, ``temporal_layers`` causal temporal
    attention layers per spatial position and ``ego_layers`` ego-token layers.
    """

    channels: tuple[int, ...] = (128, 256, 512)  # width per scale; channels[0] = latent_dim
    num_heads: int = 8  # attention heads everywhere
    temporal_layers: int = 6  # temporal attention layers per scale (encoder and decoder side)
    ego_layers: int = 2  # ego-token layers per scale
    ffn_mult: int = 4  # FFN hidden width = ffn_mult * width
    max_frames: int = 15  # longest input sequence T; time embeddings = max_frames + 1
    ego_dim: int = 128  # width of the ego token (pose encoder output)
    spatial_mixing: bool = True  # False: Table-4 "w/o spatial" (1x1 blocks instead of 3x3)
    temporal_attention: bool = True  # False: Table-4 "w/o temporal" (no scene temporal attn)
    use_ego: bool = True  # False: Table-4 "w/o ego" (no ego token, no displacement output)
    ego_temporal_attention: bool = True  # False: ego token without temporal attention
    # True: each decoded mode is the frame's input displacement plus the decoder's output
    # (a constant-velocity prior; the decoder's last layer starts at zero, so an untrained
    # model extrapolates the last displacement). occplan extension, not in the reference.
    ego_residual: bool = False
    # With ego_residual, True: the prior extrapolates the speed change too (constant
    # acceleration along the frame's displacement: speed 2 |d_t| - |d_t-1|, at least 0;
    # the first frame of a sequence keeps its speed). occplan extension.
    ego_acceleration: bool = False
    # > 0: a learned logit, starting at this value, is added to each position's code of the
    # input frame when predicting the next (a copy prior: an untrained model repeats the
    # frame's tokens). occplan extension; 0 = off (the reference).
    code_copy_logit: float = 0.0
    # With code_copy_logit > 0 and use_ego, True: the copy prior takes each position's code
    # from where that place was in the input frame, moved by the ego motion the frame's
    # constant-acceleration prior extrapolates (heading change by the arc rule), instead of
    # from the same latent cell. occplan extension.
    code_copy_warp: bool = False
    # With code_copy_warp, > 0: a second learned logit, starting at this value, on each
    # position's unwarped input code (the same latent cell: what moves with the ego, such as
    # a followed vehicle, which the warp assumes static in the world). occplan extension.
    code_still_logit: float = 0.0
    norm_eps: float = 1e-5  # LayerNorm epsilon

    def __post_init__(self) -> None:
        if len(self.channels) < 2:
            raise ValueError(f"channels needs at least 2 scales, got {self.channels}")
        if self.ego_acceleration and not self.ego_residual:
            raise ValueError("ego_acceleration needs ego_residual (it is a residual prior)")
        if not (math.isfinite(self.code_copy_logit) and self.code_copy_logit >= 0):
            raise ValueError(f"code_copy_logit must be a finite value >= 0, "
                             f"got {self.code_copy_logit}")
        if self.code_copy_warp and not (self.code_copy_logit > 0 and self.use_ego):
            raise ValueError("code_copy_warp needs code_copy_logit > 0 and use_ego (it moves "
                             "the copy prior by the ego motion)")
        if not (math.isfinite(self.code_still_logit) and self.code_still_logit >= 0):
            raise ValueError(f"code_still_logit must be a finite value >= 0, "
                             f"got {self.code_still_logit}")
        if self.code_still_logit > 0 and not self.code_copy_warp:
            raise ValueError("code_still_logit needs code_copy_warp (without the warp the "
                             "copy prior already takes the unwarped code)")
        for name in ("num_heads", "temporal_layers", "ego_layers", "ffn_mult", "max_frames",
                     "ego_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        widths = list(self.channels[:-1]) + [2 * c for c in self.channels[:-1]]
        for c in widths:
            if c % self.num_heads:
                raise ValueError(f"attention width {c} is not divisible by num_heads "
                                 f"{self.num_heads}")
        if self.ego_dim != self.channels[0]:
            raise ValueError(f"ego_dim ({self.ego_dim}) must equal channels[0] "
                             f"({self.channels[0]}): the ego token joins scale 0")


@dataclass(frozen=True)
class OccWorldConfig:
    """The whole world model: tokenizer, transformer and the forecast protocol."""

    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    num_history: int = NUM_HISTORY  # history frames fed to a forecast (current included)
    num_future: int = NUM_FUTURE  # default forecast length (0.5 s steps)

    def __post_init__(self) -> None:
        if self.tokenizer.latent_dim != self.transformer.channels[0]:
            raise ValueError(
                f"transformer.channels[0] ({self.transformer.channels[0]}) must equal "
                f"tokenizer.latent_dim ({self.tokenizer.latent_dim})")
        if self.num_history < 1 or self.num_future < 1:
            raise ValueError("num_history and num_future must be >= 1")
        if self.num_history + self.num_future - 1 > self.transformer.max_frames:
            raise ValueError(
                f"num_history + num_future - 1 = {self.num_history + self.num_future - 1} "
                f"exceeds transformer.max_frames {self.transformer.max_frames}")


def load_occworld_config(path: str | os.PathLike) -> OccWorldConfig:
    """Parse a YAML file (``configs/worldmodel/*.yaml``) into an :class:`OccWorldConfig`."""
    return load_config(OccWorldConfig, path)


def config_from_dict(data: dict) -> OccWorldConfig:
    """Inverse of :func:`config_to_dict` (used by checkpoints)."""
    return from_dict(OccWorldConfig, data, where="OccWorldConfig")


def config_to_dict(config: OccWorldConfig) -> dict:
    """Plain dict (lists for tuples) for JSON / YAML."""
    if not isinstance(config, OccWorldConfig):
        raise ConfigError(f"expected an OccWorldConfig, got {type(config).__name__}")
    return to_dict(config)


__all__ = [
    "DISP_DIM",
    "NUM_COMMANDS",
    "OccWorldConfig",
    "TokenizerConfig",
    "TransformerConfig",
    "config_from_dict",
    "config_to_dict",
    "load_occworld_config",
]
