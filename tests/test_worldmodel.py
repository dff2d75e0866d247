"""World model: shapes, parameter count, causality, cache equivalence, bad inputs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from occplan.errors import DataError
from worldmodel import (
    Forecaster,
    OccWorldConfig,
    TokenizerConfig,
    TransformerConfig,
    build_occworld,
    count_parameters,
    load_occworld_config,
)
from worldmodel.tokenizer import unreachable_rows

ROOT = Path(__file__).resolve().parents[1]
GRID = (16, 16, 4)


def small_config(**transformer_overrides) -> OccWorldConfig:
    tok = TokenizerConfig(grid_shape=GRID, class_dim=4, base_channels=8, channel_mult=(1, 2, 4),
                          latent_dim=16, codebook_size=32)
    tr = TransformerConfig(channels=(16, 32, 64), num_heads=2, temporal_layers=2, ego_layers=1,
                           ego_dim=16, **transformer_overrides)
    return OccWorldConfig(tokenizer=tok, transformer=tr)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_occworld(small_config()).eval()


def inputs(b=2, t=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    occ = torch.randint(0, 18, (b, t, *GRID), generator=g)
    disp = torch.randn(b, t, 2, generator=g)
    cmd = torch.nn.functional.one_hot(torch.randint(0, 3, (b,), generator=g), 3)
    return occ, disp, cmd[:, None].expand(b, t, 3).float()


def test_paper_config_parameter_count():
    cfg = load_occworld_config(ROOT / "configs/worldmodel/occworld.yaml")
    assert cfg == OccWorldConfig()  # the defaults are the paper's configuration
    with torch.device("meta"):
        m = build_occworld(cfg)
    assert count_parameters(m) == 72_385_578
    assert count_parameters(m.transformer) == 58_217_306  # trainable with the VAE frozen


def test_tiny_config_fits_checkpoint_budget():
    cfg = load_occworld_config(ROOT / "configs/worldmodel/tiny.yaml")
    with torch.device("meta"):
        m = build_occworld(cfg)
    assert count_parameters(m) * 4 < 20e6
    assert cfg.tokenizer.latent_shape == (50, 50)


def test_tokenizer_shapes_and_single_decode_path(model):
    occ, _, _ = inputs()
    tok = model.tokenizer
    out = tok(occ[:, 0])
    assert out.logits.shape == (2, 18, *GRID)
    assert out.indices.shape == (2, 4, 4) and out.indices.dtype == torch.long
    assert out.vq_loss.ndim == 0 and 1.0 <= float(out.perplexity) <= 32
    idx, codes = tok.encode(occ[:, 0])
    assert torch.equal(idx, out.indices)
    assert torch.allclose(tok.decode(idx), tok.decode(codes))
    assert torch.allclose(tok.decode(idx), out.logits, atol=1e-5)  # straight-through value


def test_unreachable_classes_are_the_embeddings_inside_the_hull(model):
    angles = torch.arange(6) * (2 * torch.pi / 6)
    table = torch.stack([angles.cos(), angles.sin()], dim=1).double()  # hexagon: all vertices
    inner = 0.5 * (table[0] + table[1])  # midpoint of an edge: never the argmax
    table = torch.cat([table, inner[None], 0.1 * table[3:4]])  # rows 6 and 7 inside
    assert unreachable_rows(table.numpy()) == [6, 7]
    winners = (torch.randn(20000, 2, dtype=torch.float64) @ table.t()).argmax(dim=1)
    assert set(winners.unique().tolist()) == set(range(6))  # what the LP says, sampled
    table[6] *= 1.2  # pushed out of the hull, it wins the directions around its edge
    assert unreachable_rows(table.numpy()) == [7]
    tok = model.tokenizer
    assert tok.unreachable_classes() == unreachable_rows(tok.class_embed.weight.detach().numpy())
    with pytest.raises(ValueError, match=r"finite \(C, D\) table"):
        unreachable_rows([1.0, float("nan")])


def test_quantizer_matches_brute_force_nearest(model):
    q = model.tokenizer.quantizer
    z = torch.randn(3, 16, 4, 5) * 0.01
    flat = z.permute(0, 2, 3, 1).reshape(-1, 16)
    ref = torch.cdist(flat.double(), q.codebook.weight.double()).argmin(1).view(3, 4, 5)
    assert torch.equal(q.nearest(z), ref)


def test_transformer_shapes_and_causality(model):
    tr = model.transformer
    g = torch.Generator().manual_seed(2)
    idx = torch.randint(0, 32, (2, 6, 4, 4), generator=g)
    disp = torch.randn(2, 6, 2, generator=g)
    logits, modes = tr(idx, disp, None)
    assert logits.shape == (2, 6, 4, 4, 32) and modes.shape == (2, 6, 3, 2)
    idx2, disp2 = idx.clone(), disp.clone()
    idx2[:, 4:] = (idx2[:, 4:] + 7) % 32  # change frames 4 and 5 only
    disp2[:, 4:] += 3.0
    logits2, modes2 = tr(idx2, disp2, None)
    assert torch.allclose(logits[:, :4], logits2[:, :4], atol=1e-5)
    assert torch.allclose(modes[:, :4], modes2[:, :4], atol=1e-5)
    assert not torch.allclose(logits[:, 4:], logits2[:, 4:], atol=1e-3)


def test_incremental_steps_equal_teacher_forcing(model):
    tr = model.transformer
    g = torch.Generator().manual_seed(3)
    codes = tr.lookup(torch.randint(0, 32, (1, 5, 4, 4), generator=g))
    ego = tr.encode_ego(torch.randn(1, 5, 2, generator=g), None)
    full_logits, full_ego = tr.forward_codes(codes, ego)
    cache = tr.kv_path(codes[:, :2], ego[:, :2], 0)  # history keys/values, batched
    one = tr.kv_path(codes[:, 2:3], ego[:, 2:3], 2)
    for t in range(2, 5):
        logits, e, cache = tr.step(codes[:, t:t + 1], ego[:, t:t + 1], t, cache)
        assert cache.length == t + 1
        assert torch.allclose(logits, full_logits[:, t:t + 1], atol=1e-5)
        assert torch.allclose(e, full_ego[:, t:t + 1], atol=1e-5)
        if t == 2:  # step's keys/values of frame 2 = the key/value path alone
            k_step, k_alone = cache.scene[0][0][0][:, :, 2:3], one.scene[0][0][0]
            assert torch.allclose(k_step, k_alone, atol=1e-6)


@pytest.mark.parametrize("with_command", [True, False])
def test_cached_forecast_equals_uncached(model, with_command):
    occ, disp, cmd = inputs()
    cmd = cmd if with_command else None
    a = Forecaster(model).forecast(occ, disp, cmd, steps=4, return_logits=True)
    b = Forecaster(model, use_cache=False).forecast(occ, disp, cmd, steps=4, return_logits=True)
    assert a.occ.shape == (2, 4, *GRID) and a.occ.dtype == torch.uint8
    assert torch.equal(a.code_indices, b.code_indices) and torch.equal(a.occ, b.occ)
    assert torch.allclose(a.code_logits, b.code_logits, atol=1e-5)
    assert torch.allclose(a.disp_modes, b.disp_modes, atol=1e-5)
    assert torch.equal(a.occ, a.logits.argmax(2).to(torch.uint8))
    expected_mode = cmd[:, -1].argmax(-1) if with_command else torch.full((2,), 2)
    assert torch.equal(a.mode, expected_mode)
    assert torch.equal(a.disp, a.disp_modes[torch.arange(2), :, a.mode])


@pytest.mark.parametrize("override", [
    {"spatial_mixing": False},
    {"temporal_attention": False},
    {"use_ego": False},
    {"ego_temporal_attention": False},
])
def test_ablations_run(override):
    torch.manual_seed(0)
    m = build_occworld(small_config(**override))
    occ, disp, cmd = inputs(b=1)
    fc = Forecaster(m).forecast(occ, disp, cmd, steps=2)
    ref = Forecaster(m, use_cache=False).forecast(occ, disp, cmd, steps=2)
    assert fc.occ.shape == (1, 2, *GRID) and torch.equal(fc.occ, ref.occ)
    assert (fc.disp is None) == (not m.config.transformer.use_ego)


@pytest.mark.parametrize("case, match", [
    ("grid", "expected shape"),
    ("class_range", "class ids must lie"),
    ("float_occ", "integer class ids"),
    ("frames", "history frames"),
    ("nan_disp", "NaN"),
    ("disp_shape", "disp: expected shape"),
    ("command", "one-hot"),
    ("steps", "exceeds max_frames"),
])
def test_bad_inputs_raise_clear_errors(model, case, match):
    occ, disp, cmd = inputs(b=1)
    steps = 2
    if case == "grid":
        occ = occ[..., :3]
    elif case == "class_range":
        occ[0, 0, 0, 0, 0] = 18
    elif case == "float_occ":
        occ = occ.float()
    elif case == "frames":
        occ = occ[:, :4]
    elif case == "nan_disp":
        disp[0, 2, 1] = float("nan")
    elif case == "disp_shape":
        disp = disp[:, :, :1]
    elif case == "command":
        cmd = cmd * 2
    elif case == "steps":
        steps = 20
    with pytest.raises(DataError, match=match):
        Forecaster(model).forecast(occ, disp, cmd, steps=steps)


def test_config_validation():
    with pytest.raises(ValueError, match="latent_dim"):
        OccWorldConfig(tokenizer=TokenizerConfig(latent_dim=64))
    with pytest.raises(ValueError, match="num_heads"):
        dataclasses.replace(TransformerConfig(), num_heads=7)


def test_bf16_autocast_is_opt_in(model):
    occ, disp, cmd = inputs(b=1)
    fp32 = Forecaster(model).forecast(occ, disp, cmd, steps=2, return_logits=True)
    bf16 = Forecaster(model, autocast_dtype=torch.bfloat16).forecast(occ, disp, cmd, steps=2,
                                                                    return_logits=True)
    assert fp32.code_logits.dtype == torch.float32 and bf16.code_logits.dtype == torch.float32
    assert bf16.occ.shape == fp32.occ.shape and bf16.disp.dtype == torch.float32
    assert torch.allclose(bf16.disp_modes, fp32.disp_modes, atol=0.1)
    with pytest.raises(ValueError, match="autocast_dtype"):
        Forecaster(model, autocast_dtype=torch.float64)


def test_ego_residual_starts_at_constant_velocity():
    """With ego_residual an untrained model repeats the last history displacement in every
    mode (the decoder's last layer starts at zero); the reference's head does not."""
    torch.manual_seed(0)
    m = build_occworld(small_config(ego_residual=True)).eval()
    occ, disp, cmd = inputs()
    fc = Forecaster(m).forecast(occ, disp, cmd, steps=4)
    cv = disp[:, -1:, None, :].expand(2, 4, 3, 2)
    assert torch.equal(fc.disp_modes, cv)
    torch.manual_seed(0)
    plain = build_occworld(small_config()).eval()
    assert not torch.allclose(Forecaster(plain).forecast(occ, disp, cmd, steps=4).disp_modes,
                              cv, atol=1e-2)


@pytest.mark.parametrize("use_cache", [True, False])
def test_copy_prior_starts_as_token_copy_and_adds_to_teacher_forcing(use_cache):
    """With a large copy logit an untrained model repeats the last frame's tokens in every
    step (cached and uncached rollouts); teacher forcing adds the logit to each position's
    input code and nowhere else; off, the logits are the reference's."""
    torch.manual_seed(0)
    m = build_occworld(small_config(code_copy_logit=50.0)).eval()
    occ, disp, cmd = inputs()
    fc = Forecaster(m, use_cache=use_cache).forecast(occ, disp, cmd, steps=3)
    last, _ = m.tokenizer.encode(occ[:, -1])
    assert torch.equal(fc.code_indices, last[:, None].expand(2, 3, *last.shape[1:]))
    idx, _ = m.tokenizer.encode(occ.flatten(0, 1))
    idx = idx.view(2, 5, *idx.shape[1:])
    tr = m.transformer
    with torch.no_grad():
        logits, _ = tr(idx, disp, cmd)  # (B, T, H, W, K)
        plain, _ = tr.forward_codes(tr.lookup(idx), tr.encode_ego(disp, cmd))
    diff = logits - plain.permute(0, 1, 3, 4, 2)
    hot = torch.nn.functional.one_hot(idx, 32).float()
    assert torch.allclose(diff, 50.0 * hot, atol=1e-4)
    torch.manual_seed(0)
    off = build_occworld(small_config()).eval()
    assert not hasattr(off.transformer, "copy_logit")
    with pytest.raises(ValueError, match="code_copy_logit"):
        small_config(code_copy_logit=-1.0)


@pytest.mark.parametrize("use_cache", [True, False])
def test_warped_copy_prior_moves_the_tokens_with_the_ego(use_cache):
    """With code_copy_warp and a large copy logit, an untrained model driving straight at
    one latent cell per frame forecasts the last frame's tokens moved one row towards the
    ego per step (each place comes closer), in both rollouts and in teacher forcing; rows
    whose source is off the grid get no copy logit."""

    torch.manual_seed(0)
    m = build_occworld(small_config(code_copy_logit=50.0, code_copy_warp=True,
                                    ego_residual=True, ego_acceleration=True)).eval()
    tr = m.transformer
    cell = tr.extent[0] / m.config.tokenizer.latent_shape[0]  # [m]
    occ, _, cmd = inputs()
    disp = torch.zeros(2, 5, 2)
    disp[..., 1] = cell  # lidar +y = forward, one cell per frame, constant speed
    fc = Forecaster(m, use_cache=use_cache).forecast(occ, disp, cmd, steps=2)
    last, _ = m.tokenizer.encode(occ[:, -1])
    h = last.shape[1]
    assert torch.equal(fc.code_indices[:, 0, : h - 1], last[:, 1:])
    assert torch.equal(fc.code_indices[:, 1, : h - 2], last[:, 2:])
    idx, _ = m.tokenizer.encode(occ.flatten(0, 1))
    idx = idx.view(2, 5, *idx.shape[1:])
    with torch.no_grad():
        logits, _ = tr(idx, disp, cmd)  # (B, T, H, W, K)
        plain, _ = tr.forward_codes(tr.lookup(idx), tr.encode_ego(disp, cmd))
    diff = logits - plain.permute(0, 1, 3, 4, 2)
    hot = torch.nn.functional.one_hot(idx[:, :, 1:], 32).float()
    assert torch.allclose(diff[:, :, : h - 1], 50.0 * hot, atol=1e-4)
    assert torch.allclose(diff[:, :, h - 1], torch.zeros_like(diff[:, :, h - 1]), atol=1e-4)
    with pytest.raises(ValueError, match="code_copy_warp"):
        small_config(code_copy_warp=True)


def test_still_logit_adds_the_unwarped_code_beside_the_warped_one():
    """code_still_logit: teacher forcing adds the warped copy logit to the code each place
    came from and the still logit to the same cell's input code (what moves with the ego);
    a still logit larger than the copy logit makes an untrained model keep the tokens in
    place; it needs the warp."""
    torch.manual_seed(0)
    m = build_occworld(small_config(code_copy_logit=50.0, code_copy_warp=True,
                                    code_still_logit=20.0, ego_residual=True,
                                    ego_acceleration=True)).eval()
    tr = m.transformer
    cell = tr.extent[0] / m.config.tokenizer.latent_shape[0]
    occ, _, cmd = inputs()
    disp = torch.zeros(2, 5, 2)
    disp[..., 1] = cell
    idx, _ = m.tokenizer.encode(occ.flatten(0, 1))
    idx = idx.view(2, 5, *idx.shape[1:])
    h = idx.shape[2]
    with torch.no_grad():
        logits, _ = tr(idx, disp, cmd)
        plain, _ = tr.forward_codes(tr.lookup(idx), tr.encode_ego(disp, cmd))
    diff = logits - plain.permute(0, 1, 3, 4, 2)
    hot = torch.nn.functional.one_hot
    expect = 20.0 * hot(idx, 32).float()
    expect[:, :, : h - 1] += 50.0 * hot(idx[:, :, 1:], 32).float()
    assert torch.allclose(diff, expect, atol=1e-4)
    torch.manual_seed(0)
    still = build_occworld(small_config(code_copy_logit=20.0, code_copy_warp=True,
                                        code_still_logit=80.0, ego_residual=True,
                                        ego_acceleration=True)).eval()
    fc = Forecaster(still).forecast(occ, disp, cmd, steps=2)
    last, _ = still.tokenizer.encode(occ[:, -1])
    assert torch.equal(fc.code_indices[:, 1], last)
    with pytest.raises(ValueError, match="code_still_logit needs code_copy_warp"):
        small_config(code_copy_logit=5.0, code_still_logit=1.0)
    with pytest.raises(ValueError, match="code_still_logit must be"):
        small_config(code_copy_logit=5.0, code_copy_warp=True, code_still_logit=-1.0)


@pytest.mark.parametrize("turn, chord", [(0.1, 4.0), (-0.15, 6.0), (0.2, 1.2)])
def test_motion_source_cells_follow_the_arc_motion(turn, chord):
    """The rear axle drives an arc (chord [m], heading change [rad]); from the lidar's
    displacement the heading change is estimated (occplan.geometry, the arc rule), the
    next frame's pose composed from 3D transforms (lidar-to-lidar motion conjugated by
    lidar2ego), each next-frame latent cell centre mapped into the current ego frame, and
    its cell is the one returned."""
    from occplan.geometry import invert_se3, lidar2ego_matrix, se2, step_heading_change
    from worldmodel.transformer import OCC3D_EXTENT, motion_source_cells

    true_step = np.eye(4)  # T_now <- next of the rear axle
    true_step[:2, :2] = se2(0.0, 0.0, turn)[:2, :2]
    true_step[:2, 3] = chord * np.array([np.cos(turn / 2), np.sin(turn / 2)])
    lid = lidar2ego_matrix()
    disp = -(invert_se3(true_step @ lid) @ lid)[:2, 3]  # into the next frame, its lidar frame
    est = float(step_heading_change(disp))
    if chord > 2.5:  # away from the unobservable chord 2a the estimate is close
        assert abs(est - turn) < 0.1 * abs(turn)
    rot = np.eye(4)
    rot[:2, :2] = se2(0.0, 0.0, est)[:2, :2]
    lidar_step = rot.copy()
    lidar_step[:2, 3] = rot[:2, :2] @ disp  # next lidar origin in the current lidar frame
    step = lid @ lidar_step @ invert_se3(lid)  # T_now <- next, ego frames
    h = w = 50
    src, inside = motion_source_cells(torch.tensor(disp), (h, w))
    cx = OCC3D_EXTENT[0] / h
    grid = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1).reshape(-1, 2)
    centres = -40.0 + cx * (grid + 0.5)
    pts = np.c_[centres, np.zeros(len(centres)), np.ones(len(centres))] @ step.T
    ij = np.floor((pts[:, :2] + 40.0) / cx).astype(int)
    ok = np.all((ij >= 0) & (ij < h), axis=1)
    assert np.array_equal(inside.numpy(), ok)
    np.testing.assert_array_equal(src.numpy()[ok], (ij[:, 0] * w + ij[:, 1])[ok])


def test_ego_residual_adds_each_frames_input_displacement():
    """Teacher forcing and the cached rollout both add the query frame's own input
    displacement (not another frame's) to the decoded correction."""
    torch.manual_seed(0)
    m = build_occworld(small_config(ego_residual=True)).eval()
    torch.nn.init.normal_(m.transformer.ego_decoder[-1].weight, std=0.1)  # non-zero correction
    occ, disp, cmd = inputs()
    idx, _ = m.tokenizer.encode(occ.flatten(0, 1))
    idx = idx.view(2, 5, *idx.shape[1:])
    tr = m.transformer
    _, modes = tr(idx, disp, cmd)
    ego_out = tr.forward_codes(tr.lookup(idx), tr.encode_ego(disp, cmd))[1]
    correction = tr.ego_decoder(ego_out).view(2, 5, 3, 2)
    assert torch.allclose(modes, correction + disp[:, :, None, :], atol=1e-6)
    # the rollout = teacher forcing on the history extended by its own fed-back outputs
    fc = Forecaster(m).forecast(occ, disp, cmd, steps=3)
    ext_idx = torch.cat([idx, fc.code_indices[:, :2]], 1)
    ext_disp = torch.cat([disp, fc.disp[:, :2]], 1)
    ext_cmd = torch.cat([cmd, cmd[:, -1:].expand(2, 2, 3)], 1)
    _, ext_modes = tr(ext_idx, ext_disp, ext_cmd)
    assert torch.allclose(fc.disp_modes, ext_modes[:, 4:], atol=1e-5)


def test_acceleration_prior_extrapolates_the_speed_change():
    """ego_acceleration: an untrained model's rollout is the constant-acceleration
    extrapolation of the last two history displacements (speed clipped at zero, direction
    kept), in every mode; teacher forcing uses each frame's own previous displacement."""
    from worldmodel.transformer import acceleration_prior

    d = torch.tensor([[3.0, 4.0]])  # speed 5
    assert torch.allclose(acceleration_prior(d, torch.tensor([[0.0, 4.0]])), d * 6 / 5)
    assert torch.equal(acceleration_prior(d, torch.tensor([[0.0, 11.0]])), torch.zeros(1, 2))
    assert torch.equal(acceleration_prior(torch.zeros(1, 2), torch.zeros(1, 2)),
                       torch.zeros(1, 2))
    with pytest.raises(ValueError, match="ego_residual"):
        small_config(ego_acceleration=True)
    torch.manual_seed(0)
    m = build_occworld(small_config(ego_residual=True, ego_acceleration=True)).eval()
    occ, disp, cmd = inputs()
    disp = disp.clone()
    disp[0, -2:] = torch.tensor([[2.0, 0.0], [2.5, 0.0]])  # accelerating: +0.5 m per frame
    disp[1, -2:] = torch.tensor([[0.0, 2.0], [0.0, 1.2]])  # braking: 1.2, 0.4, then stopped
    fc = Forecaster(m).forecast(occ, disp, cmd, steps=4)
    expect = torch.tensor([[[3.0, 0.0], [3.5, 0.0], [4.0, 0.0], [4.5, 0.0]],
                           [[0.0, 0.4], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    assert torch.allclose(fc.disp_modes, expect[:, :, None].expand(2, 4, 3, 2), atol=1e-6)
    idx, _ = m.tokenizer.encode(occ.flatten(0, 1))
    _, modes = m.transformer(idx.view(2, 5, *idx.shape[1:]), disp, cmd)
    prev = torch.cat([disp[:, :1], disp[:, :-1]], 1)
    assert torch.allclose(modes, acceleration_prior(disp, prev)[:, :, None].expand(2, 5, 3, 2),
                          atol=1e-6)


def test_checkpoint_config_without_ego_residual_loads_as_the_reference_head():
    """Checkpoints written before the option existed keep the reference's ego head."""
    from worldmodel.config import config_from_dict, config_to_dict

    d = config_to_dict(small_config())
    del d["transformer"]["ego_residual"]
    del d["transformer"]["ego_acceleration"]
    assert config_from_dict(d).transformer.ego_residual is False
    assert config_from_dict(d).transformer.ego_acceleration is False


def scene_windows(n_frames=8, seed=3):
    """Sliding 5-frame windows over one random scene (the frames shared between windows
    are the same tensors' values, as an evaluation walking a scene sees them)."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 18, (n_frames, *GRID), generator=g, dtype=torch.uint8)
    disp = torch.randn(n_frames, 2, generator=g)
    cmd = torch.zeros(n_frames, 3)
    cmd[:, 2] = 1
    return [(frames[i:i + 5][None].clone(), disp[i:i + 5][None], cmd[i:i + 5][None])
            for i in range(n_frames - 4)]


def assert_same_forecast(a, b):
    for name in ("occ", "disp", "disp_modes", "mode", "code_indices", "logits", "code_logits"):
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            assert torch.equal(va, vb), name


@pytest.mark.parametrize("return_logits", [False, True])
def test_frame_cache_sequential_is_bit_identical(model, return_logits):
    """Walking a scene, the cached forecaster encodes one new frame per window and gives
    the same bits as encoding every frame at every call."""
    cached, plain = Forecaster(model), Forecaster(model, frame_cache_size=0)
    windows = scene_windows()
    for occ, disp, cmd in windows:
        a = cached.forecast(occ, disp, cmd, steps=2, return_logits=return_logits)
        b = plain.forecast(occ, disp, cmd, steps=2, return_logits=return_logits)
        assert_same_forecast(a, b)
    assert cached.frame_cache.misses == 5 + len(windows) - 1
    assert cached.frame_cache.hits == 4 * (len(windows) - 1)
    assert len(plain.frame_cache) == 0 and plain.frame_cache.hits == 0


def test_frame_cache_is_bounded_lru(model):
    fc = Forecaster(model, frame_cache_size=3)
    occ, disp, cmd = scene_windows(n_frames=6)[0]
    fc.forecast(occ, disp, cmd, steps=1)
    assert len(fc.frame_cache) == 3
    fc.forecast(occ, disp, cmd, steps=1)  # frames 0, 1 were evicted; 2..4 hit first, then lost
    assert fc.frame_cache.hits == 0
    fc.clear_frame_cache()
    assert len(fc.frame_cache) == 0
    with pytest.raises(ValueError, match="capacity"):
        Forecaster(model, frame_cache_size=-1)


def test_fused_class_decode_matches_logits_argmax(model):
    idx = torch.randint(0, 32, (3, *model.config.tokenizer.latent_shape),
                        generator=torch.Generator().manual_seed(0))
    ref = model.tokenizer.decode(idx).argmax(1).to(torch.uint8)
    for rows in (1, 5, 64):
        assert torch.equal(model.tokenizer.decode_classes(idx, rows=rows), ref)


@pytest.mark.parametrize("batch_size", [None, 2])
def test_batched_windows_match_one_at_a_time(model, batch_size):
    """Windows batched through the transformer give the same codes and classes as one at a
    time; the float outputs agree to float32 rounding (a matmul's summation order depends
    on how many rows it gets), the tokenizer's logits exactly (it runs frame by frame)."""
    windows = scene_windows()
    occ, disp, cmd = (torch.cat(parts) for parts in zip(*windows, strict=True))
    batched = Forecaster(model, batch_size=batch_size).forecast(occ, disp, cmd, steps=3,
                                                                return_logits=True)
    for i, (o, d, c) in enumerate(windows):
        one = Forecaster(model).forecast(o, d, c, steps=3, return_logits=True)
        assert torch.equal(batched.occ[i], one.occ[0])
        assert torch.equal(batched.code_indices[i], one.code_indices[0])
        assert torch.equal(batched.mode[i], one.mode[0])
        assert torch.equal(batched.logits[i], one.logits[0])
        assert torch.allclose(batched.disp_modes[i], one.disp_modes[0], atol=1e-6, rtol=0)
        assert torch.allclose(batched.code_logits[i], one.code_logits[0], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="batch_size"):
        Forecaster(model, batch_size=0)
