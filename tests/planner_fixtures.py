"""A micro OccWorld checkpoint (random weights) for planner / evaluation tests."""

from __future__ import annotations

import torch

from worldmodel import build_occworld, save_checkpoint
from worldmodel.config import config_from_dict

MICRO_CONFIG = {
    "tokenizer": {"class_dim": 2, "base_channels": 8, "channel_mult": [1, 2, 4],
                  "num_res_blocks": 1, "attn_at_latent": False, "latent_dim": 8,
                  "codebook_size": 16},
    "transformer": {"channels": [8, 16, 32], "num_heads": 2, "temporal_layers": 1,
                    "ego_layers": 1, "ego_dim": 8},
}  # fmt: skip


def write_micro_checkpoint(path, seed: int = 0):
    torch.manual_seed(seed)
    config = config_from_dict(MICRO_CONFIG)
    model = build_occworld(config)
    return save_checkpoint(path, model, config, extra={"purpose": "tests"})
