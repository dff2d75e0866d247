"""A micro OccWorld checkpoint (random weights) for planner / evaluation tests."""

from __future__ import annotations

import dataclasses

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


# Wall-clock solve limits far above any solve: a test's outcome must not depend on how
# loaded the machine is (a 0.2 s OSQP limit hit on a busy CI host returned the fallback
# plan and failed a detour test). The limits themselves are tested with near-zero values.
UNTIMED_SECONDS = 600.0
UNTIMED_MPC = {"osqp": {"time_limit": UNTIMED_SECONDS}, "casadi": {"time_limit": UNTIMED_SECONDS}}


def with_solver_options(config, **fields):
    """``config`` (an :class:`controllers.MPCConfig`) with ``fields`` replaced in both back
    ends' options (``OSQPOptions`` and ``CasadiOptions``), e.g. ``time_limit=...``."""
    return dataclasses.replace(config, osqp=dataclasses.replace(config.osqp, **fields),
                               casadi=dataclasses.replace(config.casadi, **fields))  # fmt: skip


def untimed(config):
    """``config`` (an :class:`controllers.MPCConfig`) without a binding wall-clock limit."""
    return with_solver_options(config, time_limit=UNTIMED_SECONDS)
