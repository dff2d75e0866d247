"""End-to-end runs of the two stages from files on disk (what ``occplan train`` calls).

Run directory of stage 1 (``--out RUN_DIR``)::

    run.json                 arguments, both configs, seed, process count, wall time, val metrics
    metrics.jsonl            training / validation log (see :mod:`worldmodel.train.engine`)
    checkpoints/             resumable state (``--resume`` reads ``checkpoints/last.pt``)
    tokenizer.safetensors    the model after stage 1 (``worldmodel.save_checkpoint``; its
                             transformer is untrained)

Stage 2 writes the same files plus ``token_cache.safetensors`` (the cached codes
of the training split, :mod:`worldmodel.train.token_cache`) and
``occworld.safetensors``, the trained world model.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from occplan.atomic import atomic_write_text
from occplan.config import to_dict
from occplan.constants import COMMAND_NAMES
from occplan.data.formats import load_infos
from occplan.errors import CheckpointError, ConfigError, DataError
from occplan.fingerprint import claim_dir, fingerprint, record_fingerprint
from occplan.geometry import protocol_trajectory_rule
from occplan.machine import describe_machine
from worldmodel.checkpoint import load_checkpoint, save_checkpoint
from worldmodel.config import OccWorldConfig, load_occworld_config
from worldmodel.model import build_occworld, count_parameters
from worldmodel.train.config import TrainConfig, load_train_config
from worldmodel.train.distributed import (
    ClassBalancedSampler,
    DistContext,
    init_distributed,
    shutdown_distributed,
)
from worldmodel.train.engine import CHECKPOINT_DIR, METRICS_FILE, Engine, seed_everything
from worldmodel.train.frames import FrameDataset, check_frames_match, list_frames
from worldmodel.train.losses import enet_class_weights
from worldmodel.train.token_cache import data_fingerprint, load_or_build_token_cache
from worldmodel.train.tokenizer_stage import (
    TokenizerObjective,
    class_counts,
    crop_tokenizer,
    evaluate_tokenizer,
)
from worldmodel.train.worldmodel_stage import (
    Window,
    WindowOcc,
    WindowTokens,
    WorldModelObjective,
    build_windows,
    evaluate_worldmodel,
)

TOKENIZER_FILE = "tokenizer.safetensors"
WORLDMODEL_FILE = "occworld.safetensors"
TOKEN_CACHE_FILE = "token_cache.safetensors"
RUN_FILE = "run.json"
RANK_SEED_STRIDE = 1_000_003  # per-rank seeds after the (shared) model initialisation


@dataclass(frozen=True)
class RunArgs:
    """What a stage needs from the command line (paths as given)."""

    model_config: str  # configs/worldmodel/*.yaml
    train_config: str | None  # configs/train/*.yaml (None = TrainConfig defaults)
    data_root: str  # training split data root
    infos: str  # training split info pickle
    out: str  # run directory
    val_data_root: str | None = None  # validation data root (default: data_root)
    val_infos: str | None = None  # validation info pickle (None = no validation)
    tokenizer: str | None = None  # stage 2: the stage-1 checkpoint
    resume: bool = False  # continue from out/checkpoints/last.pt
    force: bool = False  # without resume: delete a previous run's files in out first
    stop_at: int | None = None  # end after this many steps (the schedule still spans max_steps)
    seed: int | None = None  # overrides the train config's seed
    device: str = "auto"  # auto / cpu / cuda
    threads: int = 0  # torch intra-op threads (0 = torch's default)
    progress: bool = True  # tqdm bar on rank 0


def _setup(args: RunArgs) -> tuple[DistContext, OccWorldConfig, TrainConfig, int]:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    model_cfg = load_occworld_config(args.model_config)
    train_cfg = load_train_config(args.train_config) if args.train_config else TrainConfig()
    seed = train_cfg.seed if args.seed is None else args.seed
    ctx = init_distributed(args.device)
    return ctx, model_cfg, train_cfg, seed


def _write_run(out: Path, args: RunArgs, model_cfg: OccWorldConfig, train_cfg: TrainConfig,
               seed: int, ctx: DistContext, extra: dict[str, Any]) -> None:
    if not ctx.is_main:
        return
    record = {
        "args": to_dict(args), "model_config": to_dict(model_cfg),
        "train_config": to_dict(train_cfg), "seed": seed, "world_size": ctx.world_size,
        "device": str(ctx.device), **describe_machine(), **extra,
    }
    atomic_write_text(out / RUN_FILE, json.dumps(record, indent=2, sort_keys=True) + "\n")


def _prior_wall_s(out: Path, resume: bool) -> float:
    """Wall time already spent by an interrupted run (from its run.json), for the total."""
    if not resume or not (out / RUN_FILE).is_file():
        return 0.0
    return float(json.loads((out / RUN_FILE).read_text()).get("wall_s", 0.0))


def _split_frames(data_root: str, infos: str, model_cfg: OccWorldConfig):
    frames = list_frames(data_root, infos)
    tok = model_cfg.tokenizer
    check_frames_match(frames, tok.grid_shape, tok.num_classes, where=str(infos))
    return frames


def train_tokenizer(args: RunArgs) -> dict[str, float]:
    """Stage 1; returns the final validation metrics (empty without a val split)."""
    t0 = time.perf_counter()
    ctx, model_cfg, train_cfg, seed = _setup(args)
    try:
        out = Path(args.out)
        spent = _prior_wall_s(out, args.resume)
        stage = train_cfg.tokenizer
        frames = _split_frames(args.data_root, args.infos, model_cfg)
        keys = [f.key for f in frames]
        data_sha = data_fingerprint(args.infos, [f.path for f in frames], keys)
        if ctx.is_main:
            record_fingerprint(out, _fingerprint(args, "tokenizer", data_sha, model_cfg,
                                                 seed), "training run", args.resume)
        train_set = FrameDataset(frames)
        val_set = None
        if args.val_infos:
            val_root = args.val_data_root or args.data_root
            val_set = FrameDataset(_split_frames(val_root, args.val_infos, model_cfg))
        seed_everything(seed)  # identical initial weights on every rank
        model = build_occworld(model_cfg)
        seed_everything(seed + RANK_SEED_STRIDE * ctx.rank)
        # crops train a same-weights tokenizer of the crop size; weights sync back to the model
        trained = crop_tokenizer(model.tokenizer, stage.crop_xy) if stage.crop_xy else (
            model.tokenizer)
        weights = None
        if stage.class_weighting == "enet":
            counts = class_counts(train_set, model_cfg.tokenizer.num_classes,
                                  stage.class_weight_frames)
            weights = enet_class_weights(counts)
        objective = TokenizerObjective(trained, stage, ctx, class_weights=weights)
        engine = Engine(objective, stage.loop, out, ctx, seed, "tokenizer",
                        show_progress=args.progress, fingerprint={"data_sha256": data_sha})

        def sync() -> None:
            if trained is not model.tokenizer:
                model.tokenizer.load_state_dict(trained.state_dict())

        def validate(step: int) -> dict[str, float]:
            sync()
            return evaluate_tokenizer(model.tokenizer, val_set, ctx, stage.loop.max_val_samples)

        metrics = engine.fit(train_set, validate if val_set is not None else None,
                             resume=out if args.resume else None, stop_at=args.stop_at)
        sync()
        wall = spent + time.perf_counter() - t0
        info = {"stage": "tokenizer", "steps": engine.step, "wall_s": wall,
                "max_steps": stage.loop.max_steps,
                "class_weights": None if weights is None else [round(float(w), 4)
                                                               for w in weights],
                "train_frames": len(train_set), "val": metrics,
                "unreachable_classes": model.tokenizer.unreachable_classes(),
                "tokenizer_parameters": count_parameters(model.tokenizer)}
        if ctx.is_main:
            save_checkpoint(out / TOKENIZER_FILE, model, model_cfg, extra={
                **info, "seed": seed, "train_config": to_dict(stage)})
        _write_run(out, args, model_cfg, train_cfg, seed, ctx, info)
        ctx.barrier()
        return metrics
    finally:
        shutdown_distributed(ctx)


def load_stage1(path: str, model_cfg: OccWorldConfig, seed: int):
    """A fresh model of ``model_cfg`` (transformer initialised from ``seed``) holding the
    tokenizer weights of the stage-1 checkpoint ``path``, and that stage's record.

    ``path`` may also be a stage-2 checkpoint (a shipped model, to retrain its transformer
    on its tokenizer): its record is then the ``tokenizer_stage`` it carries, not its own
    stage-2 record."""
    trained, ckpt_cfg, extra = load_checkpoint(path)
    if extra.get("stage") == "worldmodel" and isinstance(extra.get("tokenizer_stage"), dict):
        extra = extra["tokenizer_stage"]
    if ckpt_cfg.tokenizer != model_cfg.tokenizer:
        raise ConfigError(f"{path}: its tokenizer config {to_dict(ckpt_cfg.tokenizer)} differs "
                          f"from --config's {to_dict(model_cfg.tokenizer)}")
    seed_everything(seed)
    model = build_occworld(model_cfg)
    model.tokenizer.load_state_dict(trained.tokenizer.state_dict())
    return model, extra


def train_worldmodel(args: RunArgs) -> dict[str, float]:
    """Stage 2; returns the final validation metrics (empty without a val split)."""
    t0 = time.perf_counter()
    if not args.tokenizer:
        raise CheckpointError("stage 2 needs --tokenizer (the stage-1 tokenizer.safetensors)")
    ctx, model_cfg, train_cfg, seed = _setup(args)
    try:
        out = Path(args.out)
        spent = _prior_wall_s(out, args.resume)
        stage = train_cfg.worldmodel
        n_hist, n_fut = model_cfg.num_history, model_cfg.num_future
        model, stage1 = load_stage1(args.tokenizer, model_cfg, seed)
        model.to(ctx.device)
        seed_everything(seed + RANK_SEED_STRIDE * ctx.rank)
        infos = load_infos(args.infos)
        if stage.max_train_scenes:
            infos = dict(list(infos.items())[: stage.max_train_scenes])
        frames = [f for f in _split_frames(args.data_root, args.infos, model_cfg)
                  if f.scene in infos]
        keys = [f.key for f in frames]
        windows = build_windows(infos, args.data_root, n_hist, n_fut, stage.protocol)
        labels = window_commands(windows, n_hist)
        sampler = None
        if stage.command_shares:
            sampler = command_balanced_sampler(labels, stage.command_shares)
        t_cache = time.perf_counter()
        data_sha = data_fingerprint(args.infos, [f.path for f in frames], keys)
        if ctx.is_main:
            record_fingerprint(out, _fingerprint(args, "worldmodel", data_sha, model_cfg,
                                                 seed), "training run", args.resume)
        cache, rebuilt = load_or_build_token_cache(
            out / TOKEN_CACHE_FILE, model.tokenizer, FrameDataset(frames), keys, data_sha, ctx)
        cache_s = time.perf_counter() - t_cache
        train_set = WindowTokens(windows, cache)
        val_set = None
        if args.val_infos:
            val_root = args.val_data_root or args.data_root
            _split_frames(val_root, args.val_infos, model_cfg)
            val_set = WindowOcc(build_windows(load_infos(args.val_infos), val_root, n_hist,
                                              n_fut, stage.protocol))
        objective = WorldModelObjective(model, stage)
        inputs = {"data_sha256": data_sha, "tokenizer_sha256": cache.tokenizer_sha256}
        if stage.command_shares:
            inputs["command_shares"] = json.dumps(list(stage.command_shares))
        engine = Engine(objective, stage.loop, out, ctx, seed, "worldmodel",
                        show_progress=args.progress, fingerprint=inputs, sampler=sampler)

        def validate(step: int) -> dict[str, float]:
            return evaluate_worldmodel(model, val_set, ctx, stage.loop.max_val_samples,
                                       trajectory_rule=protocol_trajectory_rule(stage.protocol))

        metrics = engine.fit(train_set, validate if val_set is not None else None,
                             resume=out if args.resume else None, stop_at=args.stop_at)
        wall = spent + time.perf_counter() - t0
        info = {"stage": "worldmodel", "steps": engine.step, "wall_s": wall,
                "max_steps": stage.loop.max_steps,
                "train_windows": len(train_set), "train_scenes": len(infos),
                "train_window_commands": dict(zip(COMMAND_NAMES, np.bincount(
                    labels, minlength=len(COMMAND_NAMES)).tolist(), strict=True)),
                "command_shares": list(stage.command_shares),
                "train_frames": len(frames), "token_cache_rebuilt": rebuilt,
                "token_cache_s": cache_s, "val": metrics,
                "tokenizer_stage": {k: stage1.get(k) for k in (
                    "steps", "wall_s", "val", "unreachable_classes")},
                "protocol": stage.protocol,
                "transformer_parameters": count_parameters(model.transformer)}
        if ctx.is_main:
            save_checkpoint(out / WORLDMODEL_FILE, model, model_cfg, extra={
                **info, "seed": seed, "train_config": to_dict(stage)})
        _write_run(out, args, model_cfg, train_cfg, seed, ctx, info)
        ctx.barrier()
        return metrics
    finally:
        shutdown_distributed(ctx)


RUN_OWNED = (CHECKPOINT_DIR, METRICS_FILE, RUN_FILE, TOKENIZER_FILE, WORLDMODEL_FILE,
             TOKEN_CACHE_FILE, "tensorboard")
"""What a training run writes into its run directory (``--force`` deletes these only)."""


def window_commands(windows: list[Window], num_history: int) -> list[int]:
    """Command index (0 right, 1 left, 2 straight) of each window's current frame
    (index ``num_history - 1``: the command the planner passes for that window)."""
    return [int(np.argmax(w.command[num_history - 1])) for w in windows]


def command_balanced_sampler(labels: list[int], shares: tuple[float, ...]):
    """Sampler factory for :class:`Engine`: each epoch draws windows of each command at
    ``shares`` [right, left, straight] (:class:`ClassBalancedSampler`); a command with a
    share but no window in the split is a ConfigError."""
    counts = np.bincount(labels, minlength=len(COMMAND_NAMES))
    missing = [COMMAND_NAMES[c] for c, s in enumerate(shares) if s > 0 and counts[c] == 0]
    if missing:
        raise ConfigError(f"command_shares gives {missing} a share but the training split has "
                          f"no window with that command (windows per command: "
                          f"{dict(zip(COMMAND_NAMES, counts.tolist(), strict=True))})")

    def build(num_samples: int, rank: int, world_size: int, seed: int) -> ClassBalancedSampler:
        if num_samples != len(labels):
            raise ConfigError(f"command_shares: {len(labels)} window commands for a dataset "
                              f"of {num_samples} windows")
        return ClassBalancedSampler(labels, tuple(shares), rank, world_size, seed)

    return build


def _fingerprint(args: RunArgs, stage: str, data_sha: str, model_cfg: OccWorldConfig,
                 seed: int) -> dict[str, Any]:
    """What made this run: stage, model config, seed, data hash, stage-1 checkpoint hash
    (the loop settings a resume may change, or not, are the engine's to check)."""
    fp = fingerprint({"stage": stage, "model_config": to_dict(model_cfg), "seed": seed},
                     checkpoints=[args.tokenizer] if args.tokenizer else [])
    return fp | {"data_sha256": data_sha}


def check_paths(args: RunArgs) -> None:
    """Clear errors for missing inputs and an occupied run directory, before any process
    group is started: a run without ``--resume`` needs a new or empty ``--out`` (a finished
    or interrupted run there would lose its tokenizer and checkpoints), or ``--force``."""
    for name in ("model_config", "train_config", "infos", "val_infos", "tokenizer"):
        value = getattr(args, name)
        if value and not os.path.isfile(value):
            raise DataError(f"--{name.replace('_', '-')}: file not found: {value}")
    for name in ("data_root", "val_data_root"):
        value = getattr(args, name)
        if value and not os.path.isdir(value):
            raise DataError(f"--{name.replace('_', '-')}: directory not found: {value}")
    if not args.resume and os.environ.get("RANK", "0") == "0":
        claim_dir(args.out, "training run", RUN_OWNED, args.force,
                  "pass --resume to continue the run there, --force to delete its files "
                  "and start afresh, or another --out")
