"""Stage-2 ego modes: trained on the commanded mode only, they follow the command.

A few optimiser steps of the real objective (:class:`WorldModelObjective`) on a tiny
model and two hand-made windows. Invariants, not timings: with the loss on every mode
(``disp_all_modes``) the residual head's three modes get identical gradients and stay
identical; with the commanded-mode loss (the reference OccWorld's rule) each window's
commanded mode fits that window better than the other modes do, and the ego head,
which sees the scene through cross attention, tells apart two windows whose ego inputs
are the same.
"""

from __future__ import annotations

import pytest
import torch

from occplan.constants import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT
from worldmodel import OccWorldConfig, TokenizerConfig, TransformerConfig, build_occworld
from worldmodel.train.config import WorldModelStageConfig
from worldmodel.train.worldmodel_stage import WorldModelObjective

GRID = (16, 16, 4)  # latent 4 x 4
CODES = 32
T = 4  # frames per window


def tiny_model() -> torch.nn.Module:
    tok = TokenizerConfig(grid_shape=GRID, class_dim=4, base_channels=8, channel_mult=(1, 2, 4),
                          latent_dim=16, codebook_size=CODES)
    tr = TransformerConfig(channels=(16, 32, 64), num_heads=2, temporal_layers=1, ego_layers=1,
                           ego_dim=16, ego_residual=True, ego_acceleration=True)
    torch.manual_seed(0)
    return build_occworld(OccWorldConfig(tokenizer=tok, transformer=tr))


def one_hot(cmd: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.full((T,), cmd), 3).float()  # (T, 3)


def fit(batch: dict[str, torch.Tensor], all_modes: bool, steps: int = 20, smooth: float = 0.0,
        lr: float = 1e-2) -> torch.nn.Module:
    model = tiny_model()
    stage = WorldModelStageConfig(disp_weight=1.0, disp_all_modes=all_modes, disp_smooth=smooth)
    objective = WorldModelObjective(model, stage).train()
    opt = torch.optim.Adam([p for p in objective.parameters() if p.requires_grad], lr=lr)
    for _ in range(steps):
        loss, _ = objective(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


@torch.no_grad()
def mode_errors(model, batch) -> torch.Tensor:
    """(B, T-1, 3) L2 [m] of every mode to the next frame's displacement."""
    _, modes = model.transformer(batch["indices"][:, :-1], batch["disp"][:, :-1],
                                 batch["command"][:, :-1])
    return (modes - batch["disp"][:, 1:, None, :]).norm(dim=-1)


def turning_windows() -> dict[str, torch.Tensor]:
    """Two windows, one turning right (command right), one left (command left): the same
    speed, lateral displacements [m] growing to +-0.9 (x right, y forward)."""
    g = torch.Generator().manual_seed(3)
    lateral = torch.tensor([0.0, 0.3, 0.6, 0.9])
    right = torch.stack([lateral, torch.full((T,), 2.0)], dim=-1)  # (T, 2)
    left = right * torch.tensor([-1.0, 1.0])
    return {"indices": torch.randint(0, CODES, (2, T, 4, 4), generator=g),
            "disp": torch.stack([right, left]),
            "command": torch.stack([one_hot(CMD_RIGHT), one_hot(CMD_LEFT)])}


@pytest.mark.parametrize("all_modes", [True, False])
def test_modes_follow_the_command_only_when_trained_on_it(all_modes):
    batch = turning_windows()
    err = mode_errors(fit(batch, all_modes), batch)  # (2, T-1, 3)
    spread = (err.max(dim=-1).values - err.min(dim=-1).values).max().item()
    if all_modes:  # identical gradients: the modes stay together (up to float rounding,
        assert spread < 0.01  # which the L2's unit-vector gradient amplifies near zero error)
        return
    assert spread > 0.05
    own = torch.stack([err[0, :, CMD_RIGHT], err[1, :, CMD_LEFT]])  # (2, T-1)
    other = torch.stack([err[0, :, CMD_LEFT], err[1, :, CMD_RIGHT]])
    assert (own < other).all()  # each commanded mode fits its own window best
    assert own.mean() < 0.5 * other.mean()


def test_ego_head_reads_the_scene():
    """Same ego inputs and command, different scenes and last displacements: only a head
    that reads the scene can fit both. With the smooth (pseudo-Huber) displacement loss
    it does; with the plain norm the unit-length gradients of the frames the prior gets
    right kept pulling it back to the prior (1 m off in both, in probes of 100 steps)."""
    g = torch.Generator().manual_seed(4)
    disp = torch.tensor([[0.0, 2.0], [0.0, 2.0], [0.0, 2.0], [0.0, 2.0]]).repeat(2, 1, 1)
    disp[0, -1] = torch.tensor([0.0, 1.0])  # the first scene brakes, the second does not
    disp[1, -1] = torch.tensor([0.0, 3.0])
    indices = torch.randint(0, CODES, (2, T, 4, 4), generator=g)
    batch = {"indices": indices, "disp": disp,
             "command": one_hot(CMD_STRAIGHT).repeat(2, 1, 1)}
    model = fit(batch, all_modes=False, steps=60, smooth=0.5, lr=3e-3)
    err = mode_errors(model, batch)[:, -1, CMD_STRAIGHT]
    # the prior (constant speed, 2 m) is 1 m off in both; ignoring the scene, the best
    # common answer stays 1 m off in one of them
    assert err.max().item() < 0.5
