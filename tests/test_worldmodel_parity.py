"""Numerical parity with the public OccWorld reference (golden outputs, reduced widths).

``tests/data/worldmodel_reference_small.npz`` holds, for a reduced-width configuration of
the same architecture (grid 24x24x4, see :func:`golden_config`): the reference model's
random-init weights under the reference's own state_dict keys (``w/<key>``), one input
(5 history frames, displacements, a constant command) and the reference's outputs of
``TransVQVAE.forward_autoreg_with_pose`` (5 history -> 6 future frames). How it was made is
described in docs/worldmodel.md; no reference code is part of this repository.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from worldmodel import (
    Forecaster,
    OccWorldConfig,
    TokenizerConfig,
    TransformerConfig,
    build_occworld,
)
from worldmodel.convert import convert_state_dict

GOLDEN = Path(__file__).resolve().parent / "data" / "worldmodel_reference_small.npz"
TOL = 1e-4  # float32 agreement required by the issue


def golden_config() -> OccWorldConfig:
    tok = TokenizerConfig(grid_shape=(24, 24, 4), class_dim=4, base_channels=8,
                          channel_mult=(1, 2, 4), latent_dim=16, codebook_size=32)
    tr = TransformerConfig(channels=(16, 32, 64), num_heads=2, temporal_layers=2, ego_layers=1,
                           ego_dim=16)
    return OccWorldConfig(tokenizer=tok, transformer=tr)


@pytest.fixture(scope="module")
def golden():
    data = np.load(GOLDEN)
    ref = {k[2:]: torch.from_numpy(data[k]) for k in data.files if k.startswith("w/")}
    state, report = convert_state_dict(ref, golden_config())
    assert report.ok, report.summary()
    model = build_occworld(golden_config())
    model.load_state_dict(state, strict=True)
    return model.eval(), data


def test_tokenizer_indices_identical(golden):
    model, data = golden
    occ = torch.from_numpy(data["occ_history"]).long()
    idx, _ = model.tokenizer.encode(occ.flatten(0, 1))
    assert torch.equal(idx.view(data["token_indices"].shape),
                       torch.from_numpy(data["token_indices"]))


@pytest.mark.parametrize("use_cache", [True, False])
def test_forecast_matches_reference(golden, use_cache):
    model, data = golden
    fc = Forecaster(model, use_cache=use_cache).forecast(
        torch.from_numpy(data["occ_history"]).long(),
        torch.from_numpy(data["disp_history"]),
        torch.from_numpy(data["command_history"]),
        steps=6, return_logits=True)
    code_logits = fc.code_logits.permute(0, 1, 4, 2, 3).numpy()  # reference: (B, S, K, H, W)
    np.testing.assert_allclose(code_logits, data["code_logits"], atol=TOL, rtol=0)
    np.testing.assert_allclose(fc.disp_modes.numpy(), data["disp_modes"], atol=TOL, rtol=0)
    np.testing.assert_allclose(fc.disp.numpy(), data["disp"], atol=TOL, rtol=0)
    ref_logits = data["class_logits"]  # (B, S, X, Y, Z, C)
    ours = fc.logits.permute(0, 1, 3, 4, 5, 2).numpy()
    np.testing.assert_allclose(ours, ref_logits, atol=TOL, rtol=0)
    assert np.array_equal(fc.occ.numpy(), ref_logits.argmax(-1).astype(np.uint8))
    assert int(fc.mode[0]) == int(data["command_history"][0, -1].argmax())
