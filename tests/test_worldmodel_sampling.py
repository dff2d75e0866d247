"""Sampled futures: the argmax case, seeding, batch splitting, the frame cache, top-k,
settings validation and the occupancy probability of the samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from occplan.costmap import CostMapConfig
from occplan.costmap.build import bev_masks_reference
from occplan.costmap.probability import occupancy_probability
from occplan.errors import ConfigError, DataError
from tests.test_worldmodel import assert_same_forecast, inputs, scene_windows, small_config
from worldmodel import Forecaster, SampledForecast, SamplingConfig, build_occworld
from worldmodel.forecast import CodeSampler

STEPS = 3


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_occworld(small_config()).eval()


@pytest.fixture(scope="module")
def windows():
    return inputs(b=3, seed=4)


@pytest.fixture(scope="module")
def argmax(model, windows):
    return Forecaster(model).forecast(*windows, steps=STEPS)


def sample(model, windows, config, **forecaster_kw) -> SampledForecast:
    return Forecaster(model, **forecaster_kw).forecast(*windows, steps=STEPS, sampling=config)


@pytest.mark.parametrize("use_cache", [True, False])
def test_one_greedy_sample_is_the_argmax_rollout_bit_for_bit(model, windows, use_cache):
    ref = Forecaster(model, use_cache=use_cache).forecast(*windows, steps=STEPS)
    fc = sample(model, windows, SamplingConfig(), use_cache=use_cache)
    b = windows[0].shape[0]
    assert fc.occ.shape == (b, 1, STEPS, *windows[0].shape[2:])
    assert fc.disp.shape == (b, 1, STEPS, 2) and fc.disp_modes.shape == (b, 1, STEPS, 3, 2)
    for name in ("occ", "disp", "disp_modes", "code_indices"):
        assert torch.equal(getattr(fc, name)[:, 0], getattr(ref, name)), name
    assert torch.equal(fc.mode, ref.mode)


@pytest.mark.parametrize("config", [SamplingConfig(num_samples=4),
                                    SamplingConfig(num_samples=3, temperature=5.0, top_k=1)])
def test_greedy_samples_share_the_history_and_repeat_the_argmax(model, windows, argmax,
                                                                config):
    """K greedy samples run through the repeated history cache are K copies of the argmax
    rollout (codes exactly; displacements to float32 rounding of the larger batch)."""
    fc = sample(model, windows, config)
    for j in range(config.num_samples):
        assert torch.equal(fc.code_indices[:, j], argmax.code_indices)
        assert torch.equal(fc.occ[:, j], argmax.occ)
        assert torch.allclose(fc.disp[:, j], argmax.disp, atol=1e-5, rtol=0)


def test_same_seed_same_samples_split_or_not_cached_or_not(model, windows):
    config = SamplingConfig(num_samples=4, temperature=1.0, top_k=8, seed=7)
    ref = sample(model, windows, config)
    assert torch.equal(ref.mode, Forecaster(model).forecast(*windows, steps=STEPS).mode)
    for kw in ({}, {"batch_size": 1}, {"batch_size": 2}, {"use_cache": False},
               {"frame_cache_size": 0}):
        fc = sample(model, windows, config, **kw)
        assert torch.equal(fc.code_indices, ref.code_indices), kw
        assert torch.equal(fc.occ, ref.occ), kw
        assert torch.allclose(fc.disp_modes, ref.disp_modes, atol=1e-5, rtol=0), kw
    warm = Forecaster(model)  # the second call takes every history frame from the cache
    first = warm.forecast(*windows, steps=STEPS, sampling=config)
    second = warm.forecast(*windows, steps=STEPS, sampling=config)
    assert warm.frame_cache.hits > 0
    for fc in (first, second):
        assert torch.equal(fc.code_indices, ref.code_indices)
        assert torch.equal(fc.disp, ref.disp)


@pytest.mark.parametrize("override", [
    {"temporal_attention": False},
    {"use_ego": False},
    {"ego_temporal_attention": False},
])
def test_ablations_sample_the_same_cached_or_not(override):
    """The repeated history cache holds None where an ablation removed an attention."""
    torch.manual_seed(0)
    m = build_occworld(small_config(**override)).eval()
    windows = inputs(b=2)
    config = SamplingConfig(num_samples=3, temperature=1.0, seed=2)
    a = Forecaster(m).forecast(*windows, steps=2, sampling=config)
    b = Forecaster(m, use_cache=False).forecast(*windows, steps=2, sampling=config)
    assert a.occ.shape == (2, 3, 2, *windows[0].shape[2:])
    assert torch.equal(a.code_indices, b.code_indices)
    assert (a.disp is None) == (not m.config.transformer.use_ego)


def test_sampling_under_bf16_autocast_returns_float_displacements(model, windows):
    fc = Forecaster(model, autocast_dtype=torch.bfloat16).forecast(
        *windows, steps=2, sampling=SamplingConfig(num_samples=2, temperature=1.0))
    assert fc.disp.dtype == torch.float32 and fc.disp_modes.dtype == torch.float32
    assert fc.occ.shape[:3] == (windows[0].shape[0], 2, 2)


def test_a_window_samples_the_same_wherever_it_sits_in_the_call(model):
    """Window i's samples are seeded by (seed, i): a window's draws do not depend on the
    other windows of the call."""
    config = SamplingConfig(num_samples=2, temperature=1.0, seed=3)
    occ, disp, cmd = inputs(b=2, seed=9)
    both = Forecaster(model).forecast(occ, disp, cmd, steps=2, sampling=config)
    pair = torch.cat([occ[:1], occ[:1]]), torch.cat([disp[:1], disp[:1]]), torch.cat(
        [cmd[:1], cmd[:1]])
    again = Forecaster(model).forecast(*pair, steps=2, sampling=config)
    assert torch.equal(again.code_indices[0], both.code_indices[0])
    assert not torch.equal(again.code_indices[1], again.code_indices[0])  # window 1's seed


def test_different_seeds_and_samples_differ(model, windows, argmax):
    a = sample(model, windows, SamplingConfig(num_samples=2, temperature=2.0, seed=0))
    b = sample(model, windows, SamplingConfig(num_samples=2, temperature=2.0, seed=1))
    assert not torch.equal(a.code_indices, b.code_indices)
    assert not torch.equal(a.code_indices[:, 0], a.code_indices[:, 1])
    assert not torch.equal(a.code_indices[:, 0], argmax.code_indices)
    # the ego head runs per sample: different scenes give different displacements
    assert not torch.equal(a.disp[:, 0, 1:], a.disp[:, 1, 1:])


def test_top_k_draws_only_the_k_most_likely_codes(model, windows):
    fc = Forecaster(model).forecast(*windows, steps=1, return_logits=True)
    top = fc.code_logits.topk(2, dim=-1).indices  # (B, 1, H, W, 2)
    s = Forecaster(model).forecast(*windows, steps=1, sampling=SamplingConfig(
        num_samples=5, temperature=50.0, top_k=2))
    drawn = s.code_indices[..., None]  # (B, K, 1, H, W, 1)
    assert bool((drawn == top[:, None]).any(-1).all())
    assert bool((s.code_indices != fc.code_indices[:, None]).any())  # not only the argmax


@pytest.mark.parametrize("temperature, top_k", [(1.0, None), (2.0, None), (0.5, 2)])
def test_draws_follow_the_tempered_truncated_softmax(temperature, top_k):
    """10,000 positions with the same logits: the share of each code matches
    softmax(logits / T) over the top-k codes (4 sigma of a binomial share is 0.02)."""
    logits = torch.tensor([0.0, 1.0, 2.0, 3.0, -1.0])
    config = SamplingConfig(num_samples=2, temperature=temperature, top_k=top_k, seed=5)
    sampler = CodeSampler(config, first_window=0, num_windows=1, device=torch.device("cpu"))
    drawn = sampler.draw(logits[None, None, :, None, None].expand(2, 1, 5, 50, 100))
    share = torch.bincount(drawn.flatten(), minlength=5).double() / drawn.numel()
    keep = logits >= logits.topk(top_k or 5).values[-1]
    expected = torch.softmax((logits / temperature).masked_fill(~keep, -torch.inf), 0)
    assert torch.allclose(share, expected.double(), atol=0.02, rtol=0)
    assert bool((share[~keep] == 0).all())


def test_sampled_forecast_rejects_inconsistent_shapes(argmax):
    occ = argmax.occ[:, None]
    with pytest.raises(DataError, match="samples"):
        SampledForecast(occ=occ, disp=None, disp_modes=None, mode=argmax.mode,
                        code_indices=argmax.code_indices[:, None],
                        sampling=SamplingConfig(num_samples=2))


@pytest.mark.parametrize("kwargs, match", [
    ({"num_samples": 0}, "num_samples"),
    ({"num_samples": 2.0}, "num_samples"),
    ({"temperature": -0.1}, "temperature"),
    ({"temperature": float("nan")}, "temperature"),
    ({"top_k": 0}, "top_k"),
    ({"seed": 1.5}, "seed"),
    ({"seed": "1"}, "seed"),
    ({"seed": -1}, "seed"),
])
def test_bad_sampling_settings_fail_with_one_line(kwargs, match):
    with pytest.raises(ConfigError, match=match) as err:
        SamplingConfig(**kwargs)
    assert "\n" not in str(err.value)


def test_forecast_rejects_sampling_misuse(model, windows):
    fc = Forecaster(model)
    with pytest.raises(ConfigError, match="SamplingConfig"):
        fc.forecast(*windows, steps=1, sampling={"num_samples": 2})
    with pytest.raises(ConfigError, match="return_logits"):
        fc.forecast(*windows, steps=1, return_logits=True, sampling=SamplingConfig())


# --- occupancy probability ----------------------------------------------------------


def random_samples(k=4, s=3, seed=0, shape=(8, 6, 16)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 18, (k, s, *shape)).astype(np.uint8)


@pytest.mark.parametrize("config", [CostMapConfig(), CostMapConfig(
    obstacle_classes=(4, 15, 16), drivable_classes=(11,), z_max=0.5)])
@pytest.mark.parametrize("shape", [(8, 6, 16), (5, 7, 4)])  # fast path and reference path
def test_probability_is_the_share_of_samples_masks(config, shape):
    occ = random_samples(shape=shape)
    p = occupancy_probability(occ, config)
    masks = np.stack([bev_masks_reference(o, config)[0] for o in occ])  # (K, S, X, Y)
    assert p.shape == occ.shape[1:4] and p.dtype == np.float32
    assert p.min() >= 0 and p.max() <= 1
    np.testing.assert_array_equal(p, masks.mean(axis=0).astype(np.float32))


def test_a_cell_occupied_in_every_sample_has_probability_one():
    occ = random_samples(k=5)
    occ[..., 2, 3, :] = 17  # free column in every sample
    occ[:, :, 4, 1, 0] = 4  # a car at the grid bottom (inside the band) in every sample
    p = occupancy_probability(occ)
    assert np.all(p[:, 4, 1] == 1.0) and np.all(p[:, 2, 3] == 0.0)
    one = occupancy_probability(occ[:1])  # one sample: the argmax path's mask
    np.testing.assert_array_equal(one, bev_masks_reference(occ[0], CostMapConfig())[0])


def test_probability_of_sampled_forecasts(model):
    occ, disp, cmd = scene_windows()[0]
    fc = Forecaster(model).forecast(occ, disp, cmd, steps=2, sampling=SamplingConfig(
        num_samples=3, temperature=1.0))
    p = occupancy_probability(fc.occ[0].numpy())
    assert p.shape == (2, *fc.occ.shape[3:5])
    assert set(np.unique(p * 3).round(6)) <= {0.0, 1.0, 2.0, 3.0}


@pytest.mark.parametrize("bad, match", [
    (np.zeros((2, 3, 4, 4), np.uint8), "K, S, X, Y, Z"),
    (np.zeros((2, 3, 4, 4, 8), np.int64), "uint8"),
    (np.zeros((0, 3, 4, 4, 8), np.uint8), "K, S >= 1"),
    ([[0]], "numpy array"),
    (np.full((1, 1, 4, 4, 8), 18, np.uint8), "class id"),
])
def test_probability_rejects_bad_samples(bad, match):
    with pytest.raises(DataError, match=match):
        occupancy_probability(bad)


def test_forecast_outputs_unchanged_by_the_sampling_argument(model, windows, argmax):
    assert_same_forecast(Forecaster(model).forecast(*windows, steps=STEPS, sampling=None),
                         argmax)


def test_include_argmax_makes_sample_zero_the_argmax_and_leaves_the_others(model, windows,
                                                                          argmax):
    config = SamplingConfig(num_samples=3, temperature=2.0, seed=1)
    plain = sample(model, windows, config)
    with_argmax = sample(model, windows, SamplingConfig(num_samples=3, temperature=2.0,
                                                        seed=1, include_argmax=True))
    assert torch.equal(with_argmax.code_indices[:, 0], argmax.code_indices)
    assert torch.equal(with_argmax.code_indices[:, 1:], plain.code_indices[:, 1:])
    with pytest.raises(ConfigError, match="include_argmax"):
        SamplingConfig(include_argmax=1)
