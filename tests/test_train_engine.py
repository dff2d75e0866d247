"""Training engine: schedule, loss decrease, exact resume, checkpoint errors, 2-process DDP."""

from __future__ import annotations

import json
import os

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn
from torch.utils.data import Dataset

from occplan.errors import CheckpointError
from worldmodel.config import TokenizerConfig
from worldmodel.tokenizer import SceneTokenizer
from worldmodel.train.config import LoopConfig, OptimConfig, TokenizerStageConfig
from worldmodel.train.distributed import (
    DistContext,
    ResumableDistributedSampler,
    init_distributed,
    shutdown_distributed,
)
from worldmodel.train.engine import Engine, seed_everything, warmup_cosine_factor
from worldmodel.train.tokenizer_stage import TokenizerObjective, evaluate_tokenizer

from .ports import free_port

CPU1 = DistContext(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"), backend=None)
MICRO_GRID = (8, 8, 4)


def micro_tokenizer() -> SceneTokenizer:
    config = TokenizerConfig(grid_shape=MICRO_GRID, num_classes=5, class_dim=4, base_channels=8,
                             channel_mult=(1, 2), num_res_blocks=1, latent_dim=8,
                             codebook_size=16)
    return SceneTokenizer(config)


class OccFrames(Dataset):
    """Random blocky (X, Y, Z) class-id frames."""

    def __init__(self, n: int, seed: int, fail_at: int | None = None) -> None:
        gen = torch.Generator().manual_seed(seed)
        coarse = torch.randint(0, 5, (n, 4, 4, 2), generator=gen)
        self.frames = coarse.repeat_interleave(2, 1).repeat_interleave(2, 2).repeat_interleave(2, 3)
        self.fail_at = fail_at
        self.calls = 0

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> torch.Tensor:
        self.calls += 1
        if self.fail_at is not None and self.calls == self.fail_at:
            raise KeyboardInterrupt("simulated interruption")
        return self.frames[i]


class NoisyRegression(nn.Module):
    """Toy objective with dropout, so that resume must restore the RNG too."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Dropout(0.3), nn.Linear(16, 1))

    def forward(self, batch):
        x, y = batch
        loss = ((self.net(x).squeeze(-1) - y) ** 2).mean()
        return loss, {"mse": loss.detach()}


class Pairs(Dataset):
    def __init__(self, n: int = 24, fail_at: int | None = None) -> None:
        gen = torch.Generator().manual_seed(3)
        self.x = torch.randn(n, 4, generator=gen)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5, 3.0])
        self.fail_at, self.calls = fail_at, 0

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i):
        self.calls += 1
        if self.fail_at is not None and self.calls == self.fail_at:
            raise KeyboardInterrupt("simulated interruption")
        return self.x[i], self.y[i]


def loop(**kw) -> LoopConfig:
    base = dict(max_steps=8, batch_size=4, log_every=2, checkpoint_every=3,
                optim=OptimConfig(lr=1e-2, warmup_steps=2, min_lr=1e-4))
    base.update(kw)
    return LoopConfig(**base)


def test_warmup_cosine_schedule():
    optim = OptimConfig(lr=1e-3, warmup_steps=10, warmup_start_lr=1e-6, min_lr=1e-5)
    assert warmup_cosine_factor(0, optim, 110) * 1e-3 == pytest.approx(1e-6)
    assert warmup_cosine_factor(5, optim, 110) * 1e-3 == pytest.approx((1e-6 + 1e-3) / 2)
    assert warmup_cosine_factor(10, optim, 110) == pytest.approx(1.0)
    assert warmup_cosine_factor(60, optim, 110) * 1e-3 == pytest.approx((1e-3 + 1e-5) / 2)
    assert warmup_cosine_factor(110, optim, 110) * 1e-3 == pytest.approx(1e-5)


def test_sampler_shards_and_resumes():
    full = [ResumableDistributedSampler(10, r, 3, seed=5) for r in range(3)]
    for s in full:
        s.set_epoch(2)
    shards = [s.indices() for s in full]
    assert all(len(x) == 4 for x in shards)
    assert set(sum(shards, [])) == set(range(10))  # every sample, padded by repetition
    late = ResumableDistributedSampler(10, 1, 3, seed=5)
    late.set_epoch(2, start=3)
    assert list(late) == shards[1][3:]


def test_tokenizer_steps_lower_the_loss(tmp_path):
    seed_everything(0)
    objective = TokenizerObjective(micro_tokenizer(), TokenizerStageConfig())
    data = OccFrames(4, seed=1)
    cfg = loop(max_steps=12, batch_size=2, checkpoint_every=0,
               optim=OptimConfig(lr=1e-2, warmup_steps=1))
    engine = Engine(objective, cfg, tmp_path, CPU1, seed=0, stage="tokenizer",
                    show_progress=False)
    engine.fit(data)
    events = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    losses = [e["loss"] for e in events if e["split"] == "train"]
    assert len(losses) == 6 and losses[-1] < 0.85 * losses[0]
    metrics = evaluate_tokenizer(objective.tokenizer, data, CPU1)
    assert 0.0 <= metrics["recon_miou"] <= 1.0 and metrics["val_frames"] == 4


def _train_toy(run_dir, fail_at=None, resume=None, stop_at=None) -> dict[str, torch.Tensor]:
    seed_everything(7)
    engine = Engine(NoisyRegression(), loop(), run_dir, CPU1, seed=7, stage="toy",
                    show_progress=False)
    engine.fit(Pairs(fail_at=fail_at), resume=resume, stop_at=stop_at)
    return {k: v.clone() for k, v in engine.objective.state_dict().items()}


def test_resume_after_interruption_is_exact(tmp_path):
    reference = _train_toy(tmp_path / "a")
    # 24 samples, batch 4: the checkpoint at step 3 holds 12 reads; die during step 5.
    with pytest.raises(KeyboardInterrupt):
        _train_toy(tmp_path / "b", fail_at=18)
    assert (tmp_path / "b" / "checkpoints" / "step_0000003.pt").is_file()
    resumed = _train_toy(tmp_path / "b", resume=tmp_path / "b")
    for key, value in reference.items():
        assert torch.equal(value, resumed[key]), key
    steps = [json.loads(x)["step"] for x in (tmp_path / "b" / "metrics.jsonl").read_text()
             .splitlines() if json.loads(x)["split"] == "train"]
    assert steps == [2, 4, 6, 8]  # events past the checkpoint were dropped, then re-logged
    # A run stopped early (schedule of 8 steps) and extended later is the same run too.
    _train_toy(tmp_path / "c", stop_at=5)
    extended = _train_toy(tmp_path / "c", resume=tmp_path / "c")
    for key, value in reference.items():
        assert torch.equal(value, extended[key]), key


def test_resume_refuses_other_setup(tmp_path):
    _train_toy(tmp_path)
    engine = Engine(NoisyRegression(), loop(batch_size=2), tmp_path, CPU1, seed=7, stage="toy",
                    show_progress=False)
    with pytest.raises(CheckpointError, match="loop"):
        engine.load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        engine.load_checkpoint(tmp_path / "nowhere")


def _ddp_worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ctx = init_distributed(device="cpu")
    try:
        seed_everything(0)
        stage = TokenizerStageConfig(codebook_data_init=True, dead_code_every=2)
        objective = TokenizerObjective(micro_tokenizer(), stage, ctx)
        seed_everything(100 + rank)  # ranks differ in everything but the initial weights
        cfg = loop(max_steps=3, batch_size=1, checkpoint_every=2)
        engine = Engine(objective, cfg, out_dir, ctx, seed=0, stage="tokenizer",
                        show_progress=False)
        engine.fit(OccFrames(4, seed=1))
        metrics = evaluate_tokenizer(objective.tokenizer, OccFrames(3, seed=2), ctx)
        torch.save({"state": objective.state_dict(), "metrics": metrics},
                   os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        shutdown_distributed(ctx)


def test_two_process_gloo_ddp_keeps_ranks_identical(tmp_path):
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt")
    r1 = torch.load(tmp_path / "rank1.pt")
    seed_everything(0)
    initial = micro_tokenizer().state_dict()
    moved = False
    for key, value in r0["state"].items():
        assert torch.equal(value, r1["state"][key]), key
        name = key.removeprefix("tokenizer.")
        if name in initial:  # the objective's own buffers (codebook upkeep) are not weights
            moved |= not torch.equal(value, initial[name])
    assert moved  # the ranks trained, and stayed in lock step
    assert r0["metrics"] == r1["metrics"] and r0["metrics"]["val_frames"] == 3
    assert r0["state"]["codes_reset"] >= 16  # the data init of all 16 codes, then resets
    assert (tmp_path / "checkpoints" / "last.pt").is_file()


def test_crop_training_shares_the_full_grid_weights():
    from occplan.errors import ConfigError
    from worldmodel.train.tokenizer_stage import crop_tokenizer, random_crop

    seed_everything(1)
    full = micro_tokenizer()
    crop = crop_tokenizer(full, 4)
    assert crop.config.grid_shape == (4, 4, 4)
    frames = OccFrames(2, seed=3).frames
    windows = random_crop(frames, 4)
    assert windows.shape == (2, 4, 4, 4)
    for n in range(2):  # each window is a sub-block of its own frame
        hits = [(i, j) for i in range(5) for j in range(5)
                if torch.equal(frames[n, i:i + 4, j:j + 4], windows[n])]
        assert hits
    objective = TokenizerObjective(crop, TokenizerStageConfig(crop_xy=4))
    loss, _ = objective(frames)
    loss.backward()
    with torch.no_grad():
        for p in crop.parameters():
            p -= 0.1 * p.grad
    full.load_state_dict(crop.state_dict())  # same names and shapes
    assert torch.equal(full.encoder.conv_in.weight, crop.encoder.conv_in.weight)
    with pytest.raises(ConfigError, match="multiple"):
        crop_tokenizer(full, 3)


def test_codebook_data_init_and_dead_code_reset():
    seed_everything(4)
    tok = micro_tokenizer()
    objective = TokenizerObjective(tok, TokenizerStageConfig(codebook_data_init=True,
                                                             dead_code_every=1))
    occ = OccFrames(2, seed=5).frames
    with torch.no_grad():
        z = tok.encode_latent(occ)
        latents = z.permute(0, 2, 3, 1).reshape(-1, z.shape[1])
        objective._upkeep(z)  # step 1: data init, then unused codes reset again
    book = tok.quantizer.codebook.weight
    dist_to_latent = (book[:, None] - latents[None]).abs().amax(-1).min(dim=1).values
    assert torch.all(dist_to_latent < 1e-5)  # every code is one of the batch's latents
    assert int(objective.codes_reset) >= 16 and int(objective.upkeep_step) == 1
    objective.eval()
    before = book.clone()
    objective._upkeep(z)  # no upkeep outside training
    assert torch.equal(before, book)


def test_train_recipes_parse_and_the_previous_recipe_differs_in_two_budgets_only():
    # MODEL_CARD.md: the shipped recipe is the previous one (tiny-synth-2500.yaml) with
    # 8000 instead of 2500 tokenizer steps and stage 2 on all 24 train scenes instead of 8
    import dataclasses
    from pathlib import Path

    from worldmodel.train.config import load_train_config

    root = Path(__file__).resolve().parents[1] / "configs" / "train"
    shipped = load_train_config(root / "tiny-synth.yaml")
    previous = load_train_config(root / "tiny-synth-2500.yaml")
    load_train_config(root / "occworld.yaml")
    assert (shipped.tokenizer.loop.max_steps, previous.tokenizer.loop.max_steps) == (8000, 2500)
    assert (shipped.worldmodel.max_train_scenes, previous.worldmodel.max_train_scenes) == (24, 8)
    loop = dataclasses.replace(previous.tokenizer.loop, max_steps=8000)
    rebuilt = dataclasses.replace(
        previous,
        tokenizer=dataclasses.replace(previous.tokenizer, loop=loop),
        worldmodel=dataclasses.replace(previous.worldmodel, max_train_scenes=24),
    )
    assert rebuilt == shipped


def test_mixed_recipe_keeps_the_tokenizer_and_changes_the_ego_loss():
    # MODEL_CARD.md: tiny-synth-mixed.yaml retrains stage 2 only, on the shipped tokenizer
    # (its stage 1 is tiny-synth.yaml's); stage 2 trains each mode on its command's windows
    # with the smooth displacement loss, drawing the windows command-balanced
    import dataclasses
    from pathlib import Path

    from worldmodel.train.config import load_train_config

    root = Path(__file__).resolve().parents[1] / "configs" / "train"
    mixed = load_train_config(root / "tiny-synth-mixed.yaml")
    urban = load_train_config(root / "tiny-synth.yaml")
    assert mixed.tokenizer == urban.tokenizer and mixed.seed == urban.seed
    wm = mixed.worldmodel
    assert (wm.disp_all_modes, wm.disp_smooth, wm.disp_weight) == (False, 0.5, 1.0)
    assert (urban.worldmodel.disp_all_modes, urban.worldmodel.disp_smooth) == (True, 0.0)
    assert wm.command_shares == (0.25, 0.25, 0.5) and urban.worldmodel.command_shares == ()
    same_loop = dataclasses.replace(urban.worldmodel.loop, max_steps=wm.loop.max_steps,
                                    max_val_samples=wm.loop.max_val_samples,
                                    checkpoint_every=wm.loop.checkpoint_every)
    assert wm.loop == same_loop


@pytest.mark.parametrize("stage", ["tokenizer", "worldmodel"])
def test_stage2_on_a_shipped_model_keeps_its_tokenizer_record(tmp_path, stage):
    # retraining the transformer on a stage-2 checkpoint's tokenizer (tiny-synth-mixed.yaml)
    # records that checkpoint's tokenizer stage, not its stage-2 record
    from worldmodel import OccWorldConfig, TokenizerConfig, TransformerConfig, build_occworld
    from worldmodel.checkpoint import save_checkpoint
    from worldmodel.train.run import load_stage1

    tok = TokenizerConfig(grid_shape=(16, 16, 4), class_dim=4, base_channels=8,
                          channel_mult=(1, 2, 4), latent_dim=16, codebook_size=32)
    cfg = OccWorldConfig(tokenizer=tok, transformer=TransformerConfig(
        channels=(16, 32, 64), num_heads=2, temporal_layers=1, ego_layers=1, ego_dim=16))
    tokenizer_record = {"stage": "tokenizer", "steps": 8000, "unreachable_classes": []}
    extra = tokenizer_record if stage == "tokenizer" else {
        "stage": "worldmodel", "steps": 240, "tokenizer_stage": tokenizer_record}
    model = build_occworld(cfg)
    save_checkpoint(tmp_path / "m.safetensors", model, cfg, extra=extra)
    fresh, record = load_stage1(str(tmp_path / "m.safetensors"), cfg, seed=0)
    assert record["steps"] == 8000 and record["unreachable_classes"] == []
    for a, b in zip(fresh.tokenizer.state_dict().values(), model.tokenizer.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
