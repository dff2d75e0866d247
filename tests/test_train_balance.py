"""Command-balanced stage-2 sampling: shares, seeding, exact resume, sharding, validation."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from occplan.errors import ConfigError
from worldmodel.train.config import LoopConfig, OptimConfig, load_train_config
from worldmodel.train.distributed import (
    ClassBalancedSampler,
    DistContext,
    ResumableDistributedSampler,
    share_counts,
)
from worldmodel.train.engine import Engine, seed_everything
from worldmodel.train.run import command_balanced_sampler, window_commands
from worldmodel.train.worldmodel_stage import Window

CPU1 = DistContext(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"), backend=None)
CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "train"
# 3 right, 5 left, 40 straight: the rare-turn mix of a driving split
LABELS = [0] * 3 + [1] * 5 + [2] * 40
SHARES = (0.25, 0.25, 0.5)


def _shuffled_labels(seed: int = 0) -> list[int]:
    order = np.random.default_rng(seed).permutation(len(LABELS))
    return [LABELS[i] for i in order]


def test_share_counts_sum_to_the_total():
    assert share_counts((0.25, 0.25, 0.5), 48) == [12, 12, 24]
    assert share_counts((1 / 3, 1 / 3, 1 / 3), 10) == [4, 3, 3]  # remainder to the first
    assert sum(share_counts((0.1, 0.3, 0.6), 7)) == 7


def test_epoch_holds_each_command_at_its_share():
    labels = _shuffled_labels()
    sampler = ClassBalancedSampler(labels, SHARES, rank=0, world_size=1, seed=3)
    for epoch in range(3):
        sampler.set_epoch(epoch)
        drawn = list(sampler)
        assert len(drawn) == len(labels) == len(sampler)
        assert Counter(labels[i] for i in drawn) == {0: 12, 1: 12, 2: 24}
        # a rare class cycles through all its windows: 3 right windows drawn 4 times each
        per_window = Counter(i for i in drawn if labels[i] == 0)
        assert sorted(per_window.values()) == [4, 4, 4]
        # 5 left windows, 12 draws: each drawn 2 or 3 times
        assert set(Counter(i for i in drawn if labels[i] == 1).values()) <= {2, 3}
        # 40 straight windows, 24 draws: a subsample without repeats
        assert max(Counter(i for i in drawn if labels[i] == 2).values()) == 1


def test_same_seed_same_order_and_epochs_differ():
    labels = _shuffled_labels()
    a = ClassBalancedSampler(labels, SHARES, 0, 1, seed=3)
    b = ClassBalancedSampler(labels, SHARES, 0, 1, seed=3)
    c = ClassBalancedSampler(labels, SHARES, 0, 1, seed=4)
    a.set_epoch(1), b.set_epoch(1), c.set_epoch(1)
    assert a.indices() == b.indices() and a.indices() != c.indices()
    b.set_epoch(2)
    assert a.indices() != b.indices()


@pytest.mark.parametrize("world_size", [2, 3])
def test_shards_are_disjoint_and_cover_one_process_order(world_size):
    labels = _shuffled_labels()  # 48 windows: a multiple of 2 and 3, so no padding
    single = ClassBalancedSampler(labels, SHARES, 0, 1, seed=8)
    shards = [ClassBalancedSampler(labels, SHARES, r, world_size, seed=8)
              for r in range(world_size)]
    for s in (single, *shards):
        s.set_epoch(5)
    order = single.indices()
    got = [s.indices() for s in shards]
    assert all(len(x) == len(order) // world_size for x in got)
    # dealt round-robin: rank r holds the one-process order's positions r, r + W, ...
    interleaved = [got[p % world_size][p // world_size] for p in range(len(order))]
    assert interleaved == order


def test_padding_matches_the_uniform_sampler():
    labels = _shuffled_labels()[:47]  # 47 windows over 2 ranks: one draw repeats
    shards = [ClassBalancedSampler(labels, SHARES, r, 2, seed=1) for r in range(2)]
    uniform = ResumableDistributedSampler(47, 0, 2, seed=1)
    assert [len(s) for s in shards] == [len(uniform)] * 2 == [24, 24]


def test_resume_mid_epoch_continues_the_uninterrupted_order():
    labels = _shuffled_labels()
    full = ClassBalancedSampler(labels, SHARES, 1, 2, seed=2)
    full.set_epoch(4)
    order = full.indices()
    late = ClassBalancedSampler(labels, SHARES, 1, 2, seed=2)
    late.set_epoch(4, start=7)
    assert list(late) == order[7:] and len(late) == len(order) - 7


def test_sampler_refuses_bad_shares_and_labels():
    with pytest.raises(ValueError, match="sum to 1"):
        ClassBalancedSampler(LABELS, (0.5, 0.5, 0.5), 0, 1, seed=0)
    with pytest.raises(ValueError, match="no sample"):
        ClassBalancedSampler([2, 2, 1], SHARES, 0, 1, seed=0)
    with pytest.raises(ValueError, match="not in"):
        ClassBalancedSampler([0, 3, 1], SHARES, 0, 1, seed=0)


def _write_cfg(tmp_path: Path, shares: str) -> Path:
    path = tmp_path / "t.yaml"
    path.write_text(f"worldmodel:\n  command_shares: {shares}\n")
    return path


@pytest.mark.parametrize("shares", ["[0.5, 0.5]", "[0.5, 0.6, -0.1]", "[0.2, 0.2, 0.2]"])
def test_config_refuses_bad_shares(tmp_path, shares):
    with pytest.raises(ConfigError, match="command_shares must be 3 numbers"):
        load_train_config(_write_cfg(tmp_path, shares))


def test_config_default_is_off_and_the_mixed_recipe_balances(tmp_path):
    assert load_train_config(_write_cfg(tmp_path, "[]")).worldmodel.command_shares == ()
    assert load_train_config(CONFIGS / "tiny-synth.yaml").worldmodel.command_shares == ()
    mixed = load_train_config(CONFIGS / "tiny-synth-mixed.yaml").worldmodel
    assert len(mixed.command_shares) == 3 and sum(mixed.command_shares) == pytest.approx(1.0)


def _window(command_now: int, num_history: int = 5, total: int = 11) -> Window:
    cmd = np.zeros((total, 3), np.float32)
    cmd[:, 2] = 1.0  # straight everywhere but the current frame
    cmd[num_history - 1] = np.eye(3, dtype=np.float32)[command_now]
    return Window(keys=tuple(f"s/{t}" for t in range(total)), paths=("",) * total,
                  disp=np.zeros((total, 2), np.float32), command=cmd,
                  traj=np.zeros((6, 2), np.float32))


def test_window_command_is_the_current_frame_and_missing_commands_are_refused():
    windows = [_window(c) for c in (2, 0, 1, 2)]
    labels = window_commands(windows, num_history=5)
    assert labels == [2, 0, 1, 2]
    build = command_balanced_sampler(labels, SHARES)
    assert isinstance(build(4, 0, 1, 0), ClassBalancedSampler)
    with pytest.raises(ConfigError, match="4 window commands for a dataset of 5"):
        build(5, 0, 1, 0)
    with pytest.raises(ConfigError, match=r"\['right'\] a share but"):
        command_balanced_sampler([2, 1, 2], SHARES)
    command_balanced_sampler([2, 1, 2], (0.0, 0.5, 0.5))  # a zero share needs no window


class Recorded(Dataset):
    """(x, y) pairs that log which index each read took; can die at read ``fail_at``."""

    def __init__(self, reads: list[int], n: int = 24, fail_at: int | None = None) -> None:
        gen = torch.Generator().manual_seed(3)
        self.x = torch.randn(n, 4, generator=gen)
        self.y = self.x.sum(-1)
        self.reads, self.fail_at = reads, fail_at

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i):
        if self.fail_at is not None and len(self.reads) + 1 == self.fail_at:
            raise KeyboardInterrupt("simulated interruption")
        self.reads.append(int(i))
        return self.x[i], self.y[i]


class Regression(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(4, 1)

    def forward(self, batch):
        x, y = batch
        loss = ((self.net(x).squeeze(-1) - y) ** 2).mean()
        return loss, {"mse": loss.detach()}


def _fit(run_dir: Path, reads: list[int], fail_at=None, resume=None):
    labels = [0, 1] + [2] * 22  # 1 right, 1 left window in 24
    seed_everything(7)
    cfg = LoopConfig(max_steps=9, batch_size=4, log_every=3, checkpoint_every=3,
                     optim=OptimConfig(lr=1e-2, warmup_steps=1, min_lr=1e-4))
    engine = Engine(Regression(), cfg, run_dir, CPU1, seed=7, stage="toy", show_progress=False,
                    sampler=command_balanced_sampler(labels, SHARES))
    engine.fit(Recorded(reads, fail_at=fail_at), resume=resume)
    return labels, {k: v.clone() for k, v in engine.objective.state_dict().items()}


def test_engine_trains_on_the_balanced_order_and_resumes_it_exactly(tmp_path):
    reads: list[int] = []
    labels, reference = _fit(tmp_path / "a", reads)
    assert len(reads) == 9 * 4
    # 24 draws per epoch: 6 of the one right window, 6 of the one left window
    assert Counter(labels[i] for i in reads[:24]) == {0: 6, 1: 6, 2: 12}
    with pytest.raises(KeyboardInterrupt):  # dies during step 8; last checkpoint: step 6
        _fit(tmp_path / "b", [], fail_at=30)
    resumed_reads: list[int] = []
    _, resumed = _fit(tmp_path / "b", resumed_reads, resume=tmp_path / "b")
    assert resumed_reads == reads[6 * 4:]
    for key, value in reference.items():
        assert torch.equal(value, resumed[key]), key
