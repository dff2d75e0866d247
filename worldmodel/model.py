"""OccWorld: the scene tokenizer and the generative transformer, built from one config."""

from __future__ import annotations

from torch import nn

from occplan.constants import VOXEL_SIZE
from worldmodel.config import OccWorldConfig
from worldmodel.tokenizer import SceneTokenizer
from worldmodel.transformer import WorldTransformer


class OccWorld(nn.Module):
    """Holds ``tokenizer`` (:class:`SceneTokenizer`) and ``transformer``
    (:class:`WorldTransformer`, reading codes through the tokenizer's codebook)."""

    def __init__(self, config: OccWorldConfig, tokenizer: SceneTokenizer,
                 transformer: WorldTransformer):
        super().__init__()
        self.config = config
        self.tokenizer = tokenizer
        self.transformer = transformer


def build_occworld(config: OccWorldConfig) -> OccWorld:
    """Build the model (random init) for ``config`` on the current default device."""
    tokenizer = SceneTokenizer(config.tokenizer)
    transformer = WorldTransformer(
        config.transformer,
        codebook_size=config.tokenizer.codebook_size,
        latent_shape=config.tokenizer.latent_shape,
        code_lookup=tokenizer.quantizer.lookup,
        extent=(config.tokenizer.grid_shape[0] * VOXEL_SIZE,
                config.tokenizer.grid_shape[1] * VOXEL_SIZE),  # [m] Occ3D voxels
    )
    return OccWorld(config, tokenizer, transformer)


def count_parameters(module: nn.Module) -> int:
    """Number of scalar parameters (shared ones counted once)."""
    return sum(p.numel() for p in module.parameters())
