"""The planning decode (only the cost maps' height band) and the rollout's in-place
key/value cache: the same values as the full decode and as concatenation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from occplan.constants import FREE, GRID_SHAPE, NUM_CLASSES
from occplan.costmap import build_costmaps
from occplan.errors import ConfigError, DataError
from occplan.planner import default_planner_config, planning_layers, poses_from_waypoints
from occplan.static_world import carry_static_world
from worldmodel import (
    Forecaster,
    OccWorldConfig,
    TokenizerConfig,
    TransformerConfig,
    build_occworld,
)
from worldmodel.forecast import SamplingConfig
from worldmodel.transformer import _append

GRID = (16, 16, 4)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    tok = TokenizerConfig(grid_shape=GRID, class_dim=4, base_channels=8, channel_mult=(1, 2, 4),
                          latent_dim=16, codebook_size=32)
    tr = TransformerConfig(channels=(16, 32, 64), num_heads=2, temporal_layers=2, ego_layers=1,
                           ego_dim=16, code_copy_logit=2.0, code_copy_warp=True,
                           code_still_logit=1.0)
    return build_occworld(OccWorldConfig(tokenizer=tok, transformer=tr)).eval()


def inputs(seed=1):
    g = torch.Generator().manual_seed(seed)
    occ = torch.randint(0, NUM_CLASSES, (2, 5, *GRID), generator=g)
    disp = torch.randn(2, 5, 2, generator=g)
    cmd = torch.zeros(2, 5, 3)
    cmd[..., 2] = 1
    return occ, disp, cmd


@pytest.mark.parametrize("layers", [(0, 2), (1, 4), (0, 4)])
def test_band_decode_equals_full_decode_in_the_band(model, layers):
    idx = torch.randint(0, 32, (2, *model.config.tokenizer.latent_shape),
                        generator=torch.Generator().manual_seed(2))
    tok = model.tokenizer
    full = tok.decode(idx).argmax(1).to(torch.uint8)  # (B, X, Y, Z)
    band = tok.decode_classes(idx, rows=5, layers=layers)
    lo, hi = layers
    assert torch.equal(band[..., lo:hi], full[..., lo:hi])
    outside = torch.ones(GRID[2], dtype=torch.bool)
    outside[lo:hi] = False
    assert bool((band[..., outside] == FREE).all())
    with pytest.raises(DataError, match="layers"):
        tok.decode_classes(idx, layers=(3, 3))


@pytest.mark.parametrize("sampling", [None, SamplingConfig(num_samples=2, temperature=1.0)])
def test_forecast_with_layers_keeps_codes_and_band(model, sampling):
    occ, disp, cmd = inputs()
    full = Forecaster(model).forecast(occ, disp, cmd, steps=3, sampling=sampling)
    band = Forecaster(model).forecast(occ, disp, cmd, steps=3, sampling=sampling, layers=(1, 3))
    assert torch.equal(full.code_indices, band.code_indices)
    assert torch.equal(full.disp_modes, band.disp_modes)
    assert torch.equal(full.occ[..., 1:3], band.occ[..., 1:3])
    if sampling is None:
        with pytest.raises(ConfigError, match="logits"):
            Forecaster(model).forecast(occ, disp, cmd, steps=1, return_logits=True,
                                       layers=(0, 1))


def test_cost_maps_and_static_carry_read_the_band_only():
    """What the planning decode relies on: the voxels above and below the height band
    change neither the cost maps nor the band after the static-world carry."""
    cfg = default_planner_config()
    lo, hi = planning_layers(cfg.costmap)
    assert (lo, hi) == (0, 8)  # z centres -0.8 .. 2.0 m of the [-1, 2] m band
    rng = np.random.default_rng(0)
    occ = rng.integers(0, NUM_CLASSES, (3, *GRID_SHAPE), dtype=np.uint8)
    other = occ.copy()
    other[..., :lo] = FREE
    other[..., hi:] = rng.integers(0, NUM_CLASSES, other[..., hi:].shape, dtype=np.uint8)
    plan = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], axis=1)  # 4 m/s ahead, lidar frame
    poses = poses_from_waypoints(plan, np.eye(4))[:3]
    a = build_costmaps(occ, poses, cfg.costmap)
    b = build_costmaps(other, poses, cfg.costmap)
    assert np.array_equal(a.obstacle, b.obstacle) and np.array_equal(a.drivable, b.drivable)
    assert np.array_equal(a.sdf, b.sdf) and np.array_equal(a.offroad_dist, b.offroad_dist)
    current = rng.integers(0, NUM_CLASSES, GRID_SHAPE, dtype=np.uint8)
    ca = carry_static_world(occ, current, poses)
    cb = carry_static_world(other, current, poses)
    assert np.array_equal(ca[..., lo:hi], cb[..., lo:hi])
    with pytest.raises(ConfigError, match="forecast_decode"):
        replace(cfg, forecast_decode="crop")


def test_append_equals_cat_and_never_changes_an_extended_cache():
    g = torch.Generator().manual_seed(0)
    old = torch.randn(6, 2, 4, 3, generator=g)
    fill: dict = {}
    a = _append(old, torch.randn(6, 2, 1, 3, generator=g), fill)
    assert torch.equal(a, torch.cat([old, a[:, :, 4:]], 2))
    nxt = torch.randn(6, 2, 1, 3, generator=g)
    b = _append(a, nxt, fill)  # written into a's room
    assert b.untyped_storage().data_ptr() == a.untyped_storage().data_ptr()
    assert torch.equal(b, torch.cat([a, nxt], 2))
    snapshot = b.clone()
    branch = torch.randn(6, 2, 1, 3, generator=g)
    c = _append(a, branch, fill)  # a second extension of a: copied, b stays as it was
    assert torch.equal(b, snapshot) and torch.equal(c, torch.cat([a, branch], 2))
    # attention reads the same values through the strided view as from a contiguous copy
    q = torch.randn(6, 2, 1, 3, generator=g)
    assert torch.equal(F.scaled_dot_product_attention(q, b, b),
                       F.scaled_dot_product_attention(q, b.contiguous(), b.contiguous()))


def test_copy_prior_scatter_equals_one_hot_sum(model):
    tr = model.transformer
    g = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 3, 32, 4, 4, generator=g)
    idx = torch.randint(0, 32, (2, 3, 4, 4), generator=g)
    valid = torch.rand(2, 3, 1, 4, 4, generator=g) > 0.5
    hot = F.one_hot(idx, 32).permute(0, 1, 4, 2, 3).float() * valid.float()
    expected = logits + tr.copy_logit * hot
    assert torch.equal(tr._add_code_logit(logits, idx, tr.copy_logit, valid), expected)
