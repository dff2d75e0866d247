"""The generic training loop both stages share.

An *objective* is an ``nn.Module`` whose ``forward(batch)`` returns
``(loss, parts)``: a scalar loss and a dict of detached scalar tensors to log.
:class:`Engine` owns everything around it: AdamW + warm-up/cosine schedule +
gradient clipping from :class:`~worldmodel.train.config.LoopConfig`, autocast
where the device supports it, DDP and the resumable distributed sampler, a tqdm
progress bar, the JSONL metrics log (and TensorBoard when installed), and
atomic, resumable checkpoints.

Run directory layout (written by rank 0)::

    RUN_DIR/metrics.jsonl               one JSON object per log / validation event
    RUN_DIR/checkpoints/step_XXXXXXX.pt resumable state every ``checkpoint_every`` steps
    RUN_DIR/checkpoints/last.pt         the newest of them (what ``--resume`` reads)

A resumable checkpoint holds the objective's ``state_dict``, the optimizer,
scheduler and grad-scaler states, the step / epoch / position in the epoch and
the RNG states (torch, CUDA, numpy, python) of every rank, so that a resumed
run performs exactly the same updates as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset

from occplan.atomic import atomic_path, atomic_write_text
from occplan.config import to_dict
from occplan.errors import CheckpointError, ConfigError
from worldmodel.train.config import AmpMode, LoopConfig, OptimConfig
from worldmodel.train.distributed import DistContext, ResumableDistributedSampler

CHECKPOINT_DIR = "checkpoints"
LAST_CHECKPOINT = "last.pt"
METRICS_FILE = "metrics.jsonl"
CHECKPOINT_FORMAT = 1
# LoopConfig fields that change the updates; the others (logging, checkpoint and
# validation cadence, validation size, workers) may differ between a run and its resume.
UPDATE_FIELDS: tuple[str, ...] = ("max_steps", "batch_size", "amp", "optim")

Validator = Callable[[int], dict[str, float]]


def warmup_cosine_factor(step: int, optim: OptimConfig, max_steps: int) -> float:
    """Learning rate at optimizer step ``step`` divided by ``optim.lr``.

    Linear from ``warmup_start_lr`` to ``lr`` over ``warmup_steps`` steps, then a
    half cosine from ``lr`` down to ``min_lr`` at ``max_steps``.
    """
    warm = min(optim.warmup_steps, max_steps)
    if step < warm:
        lr = optim.warmup_start_lr + (optim.lr - optim.warmup_start_lr) * step / warm
    else:
        span = max(max_steps - warm, 1)
        progress = min(max(step - warm, 0) / span, 1.0)
        lr = optim.min_lr + 0.5 * (optim.lr - optim.min_lr) * (1.0 + math.cos(math.pi * progress))
    return lr / optim.lr


def resolve_amp(mode: AmpMode, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for ``mode`` on ``device`` (None = full precision).

    ``auto`` uses bf16 on CUDA devices that support it, fp16 on older GPUs and
    full precision on CPU (CPUs without bf16 matrix units gain nothing from it).
    """
    if mode == "off":
        return None
    if mode == "auto":
        if device.type != "cuda":
            return None
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type != "cuda" and mode == "fp16":
        raise ConfigError("amp: fp16 autocast needs a CUDA device; use 'off' or 'bf16' on CPU")
    return torch.bfloat16 if mode == "bf16" else torch.float16


def _rng_state() -> dict[str, Any]:
    """The RNG states as tensors and plain Python values (``torch.load(weights_only=True)``
    reads them back without unpickling numpy objects)."""
    name, key, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 - legacy global RNG
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": str(name), "key": torch.from_numpy(key.astype(np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    npr = state["numpy"]
    if isinstance(npr, dict):
        npr = (npr["name"], npr["key"].numpy().astype(np.uint32), npr["pos"], npr["has_gauss"],
               npr["gauss"])
    np.random.set_state(npr)  # noqa: NPY002
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 - code may use the global RNG
    torch.manual_seed(seed)


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


REQUIRED_CHECKPOINT_KEYS: tuple[str, ...] = (
    "format", "stage", "step", "epoch", "epoch_pos", "seed", "world_size", "loop",
    "fingerprint", "objective", "optimizer", "scheduler", "scaler", "rng")


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def read_training_checkpoint(path: Path) -> dict[str, Any]:
    """A resumable checkpoint's state, read with ``torch.load(weights_only=True)``: tensors
    and plain Python values only, so a crafted file cannot run code (docs/data.md, Trust
    model). Checkpoints written before the RNG states were stored as plain values hold a
    numpy RNG state; the numpy types it needs are admitted, nothing else. CheckpointError
    (one line) for an unreadable, foreign or incomplete file."""
    safe = [np.ndarray, np.dtype, type(np.dtype(np.uint32)), _numpy_reconstruct()]
    try:
        with torch.serialization.safe_globals(safe):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - a truncated, foreign or code-carrying file
        raise CheckpointError(f"{path}: cannot read checkpoint (only tensors and plain values "
                              f"are loaded): {_first_line(err)}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an occplan training checkpoint")
    missing = [k for k in REQUIRED_CHECKPOINT_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"{path}: incomplete training checkpoint, missing {missing}")
    return state


def _numpy_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy 1.x
        from numpy.core.multiarray import _reconstruct
    return _reconstruct


def _parse_event(line: str) -> dict[str, Any] | None:
    """One log line as a dict, or None for a blank or torn line (a run killed mid-write
    leaves a partial last line; the resumed run logs that event again)."""
    try:
        event = json.loads(line)
    except ValueError:
        return None
    return event if isinstance(event, dict) else None


class MetricsLog:
    """Append-only JSONL log (rank 0), mirrored to TensorBoard when it is installed."""

    def __init__(self, run_dir: Path, enabled: bool) -> None:
        self.path = run_dir / METRICS_FILE
        self.enabled = enabled
        self._tb = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional
                SummaryWriter = None  # noqa: N806
            if SummaryWriter is not None:
                self._tb = SummaryWriter(str(run_dir / "tensorboard"))

    def truncate_after(self, step: int) -> None:
        """Drop events logged after ``step`` (a resumed run logs them again)."""
        if not self.enabled or not self.path.is_file():
            return
        kept = [ln for ln in self.path.read_text(errors="replace").splitlines()
                if (event := _parse_event(ln)) is not None and event.get("step", 0) <= step]
        atomic_write_text(self.path, "".join(ln + "\n" for ln in kept))

    def write(self, event: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(event, sort_keys=True) + "\n")
        if self._tb is not None:
            prefix = f"{event.get('stage', 'train')}/{event.get('split', 'train')}"
            for key, value in event.items():
                if isinstance(value, (int, float)) and key not in ("step", "epoch"):
                    self._tb.add_scalar(f"{prefix}/{key}", value, event.get("step", 0))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


class Engine:
    """Trains one objective for ``loop.max_steps`` optimizer steps.

    Args:
        objective: module whose ``forward(batch)`` returns ``(loss, parts)``;
            only its parameters with ``requires_grad`` are optimised.
        loop: steps, batch size, logging / checkpoint / validation cadence, AMP, optimizer.
        run_dir: where checkpoints and the metrics log go.
        ctx: the process's place in the job (see :func:`.distributed.init_distributed`).
        seed: base seed of the data order (the model is initialised by the caller).
        stage: a name written into the log and checked on resume ("tokenizer", ...).
        collate_fn: DataLoader collate function (default: torch's).
        show_progress: draw a tqdm bar on rank 0.
        fingerprint: identities of the inputs (e.g. data and frozen-tokenizer hashes),
            stored in every checkpoint; a resume with different inputs is refused.
        sampler: ``sampler(num_samples, rank, world_size, seed)`` builds the training
            order (a :class:`ResumableDistributedSampler` or a subclass, which
            ``set_epoch(e, start=k)`` positions for an exact resume); default the
            uniform one.
    """

    def __init__(
        self,
        objective: nn.Module,
        loop: LoopConfig,
        run_dir: str | os.PathLike,
        ctx: DistContext,
        seed: int,
        stage: str,
        collate_fn: Callable[[list[Any]], Any] | None = None,
        show_progress: bool = True,
        fingerprint: dict[str, str] | None = None,
        sampler: Callable[[int, int, int, int], ResumableDistributedSampler] | None = None,
    ) -> None:
        self.loop = loop
        self.make_sampler = sampler or ResumableDistributedSampler
        self.fingerprint = dict(fingerprint or {})
        self.run_dir = Path(run_dir)
        self.ctx = ctx
        self.seed = seed
        self.stage = stage
        self.collate_fn = collate_fn
        self.show_progress = show_progress
        self.objective = objective.to(ctx.device)
        self.model = ctx.wrap(self.objective)
        self.params = [p for p in self.objective.parameters() if p.requires_grad]
        if not self.params:
            raise ConfigError(f"{stage}: the objective has no trainable parameters")
        optim = loop.optim
        self.optimizer = torch.optim.AdamW(
            self.params, lr=optim.lr, betas=optim.betas, eps=optim.eps,
            weight_decay=optim.weight_decay,
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: warmup_cosine_factor(s, optim, loop.max_steps)
        )
        self.amp_dtype = resolve_amp(loop.amp, ctx.device)
        self.scaler = torch.amp.GradScaler(
            ctx.device.type, enabled=self.amp_dtype == torch.float16
        )
        self.step = 0
        self.epoch = 0
        self.epoch_pos = 0  # batches of the current epoch already consumed
        self._saved_step = -1  # step of the newest checkpoint written or loaded
        self.log = MetricsLog(self.run_dir, enabled=ctx.is_main)

    # ----------------------------------------------------------------- checkpoints
    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / CHECKPOINT_DIR

    def state_dict(self) -> dict[str, Any]:
        rng = _rng_state()
        if self.ctx.distributed:
            gathered: list[Any] = [None] * self.ctx.world_size
            dist.all_gather_object(gathered, rng)
            rngs = gathered
        else:
            rngs = [rng]
        return {
            "format": CHECKPOINT_FORMAT,
            "stage": self.stage,
            "step": self.step,
            "epoch": self.epoch,
            "epoch_pos": self.epoch_pos,
            "seed": self.seed,
            "world_size": self.ctx.world_size,
            "loop": to_dict(self.loop),
            "fingerprint": self.fingerprint,
            "objective": self.objective.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": rngs,
        }

    def save_checkpoint(self) -> Path | None:
        """Write ``step_XXXXXXX.pt`` and ``last.pt`` atomically (rank 0); prune old ones."""
        state = self.state_dict()  # collective: every rank takes part
        path = self.checkpoint_dir / f"step_{self.step:07d}.pt"
        if self.ctx.is_main:
            with atomic_path(path) as tmp:
                torch.save(state, tmp)
            last = self.checkpoint_dir / LAST_CHECKPOINT
            with atomic_path(last) as tmp:
                tmp.unlink()
                os.link(path, tmp)
            steps = sorted(self.checkpoint_dir.glob("step_*.pt"))
            for old in steps[: max(len(steps) - max(self.loop.keep_checkpoints, 1), 0)]:
                old.unlink()
        self.ctx.barrier()
        self._saved_step = self.step
        return path if self.ctx.is_main else None

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Restore everything a checkpoint holds; refuses one from another stage or setup."""
        path = Path(path)
        if path.is_dir():
            path = path / CHECKPOINT_DIR / LAST_CHECKPOINT
        if not path.is_file():
            raise CheckpointError(f"{path}: no checkpoint to resume from")
        state = read_training_checkpoint(path)
        now_loop = to_dict(self.loop)
        expect = {"stage": self.stage, "world_size": self.ctx.world_size, "seed": self.seed,
                  "fingerprint": self.fingerprint}
        expect.update({f"loop.{k}": now_loop[k] for k in UPDATE_FIELDS})
        saved = dict(state)
        saved.update({f"loop.{k}": state["loop"].get(k) for k in UPDATE_FIELDS})
        for key, want in expect.items():
            if saved.get(key) != want:
                raise CheckpointError(
                    f"{path}: '{key}' is {saved.get(key)!r} in the checkpoint but {want!r} now; "
                    "an exact resume needs the same stage, process count, seed, loop config "
                    "and inputs (data, frozen tokenizer)"
                )
        try:
            self.objective.load_state_dict(state["objective"])
        except RuntimeError as err:
            raise CheckpointError(f"{path}: weights do not match the model: "
                                  f"{_first_line(err)}") from None
        try:
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.scaler.load_state_dict(state["scaler"])
            _set_rng_state(state["rng"][self.ctx.rank])
        except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as err:
            raise CheckpointError(f"{path}: damaged training state "
                                  f"({type(err).__name__}: {_first_line(err)})") from None
        self.step, self.epoch, self.epoch_pos = state["step"], state["epoch"], state["epoch_pos"]
        self._saved_step = self.step
        self.log.truncate_after(self.step)
        self.log.write({"stage": self.stage, "step": self.step, "split": "resume",
                        "checkpoint": str(path)})

    # ----------------------------------------------------------------- training
    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.ctx.device.type, dtype=self.amp_dtype)

    def _batches(self, dataset: Dataset) -> Iterable[Any]:
        """Batches from the current (epoch, position) on, forever, advancing epochs."""
        sampler = self.make_sampler(len(dataset), self.ctx.rank, self.ctx.world_size, self.seed)
        while True:
            sampler.set_epoch(self.epoch, start=self.epoch_pos * self.loop.batch_size)
            loader = DataLoader(
                dataset, batch_size=self.loop.batch_size, sampler=sampler,
                num_workers=self.loop.num_workers, collate_fn=self.collate_fn,
                generator=torch.Generator().manual_seed(self.seed * 100_003 + self.epoch),
                persistent_workers=False, pin_memory=self.ctx.device.type == "cuda",
            )
            yielded = False
            for batch in loader:
                yielded = True
                yield batch
            if not yielded and self.epoch_pos == 0:
                raise ConfigError(f"{self.stage}: the training set yields no batch")
            self.epoch += 1
            self.epoch_pos = 0

    def train_step(self, batch: Any) -> dict[str, float]:
        """One optimizer step on ``batch``; returns the logged scalars of this step."""
        self.model.train()
        batch = _to_device(batch, self.ctx.device)
        with self._autocast():
            loss, parts = self.model(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{self.stage}: non-finite loss {loss.item()} at step "
                                     f"{self.step}")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        clip = self.loop.optim.grad_clip_norm
        max_norm = clip if clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, max_norm)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.step += 1
        self.epoch_pos += 1
        out = {"loss": float(loss.detach()), "grad_norm": float(grad_norm)}
        out.update({k: float(v) for k, v in parts.items()})
        return out

    def fit(
        self,
        dataset: Dataset,
        validate: Validator | None = None,
        resume: str | os.PathLike | None = None,
        stop_at: int | None = None,
    ) -> dict[str, float]:
        """Train to ``loop.max_steps``; returns the last validation metrics (or {}).

        Args:
            dataset: training samples (each process reads its shard).
            validate: ``validate(step) -> metrics``, called on every rank (it may
                compute on rank 0 only) every ``val_every`` steps and at the end.
            resume: a checkpoint file or run directory to continue from.
            stop_at: end after this many steps although the learning-rate schedule runs
                to ``max_steps`` (a shortened run that a later ``resume`` can extend,
                or that a rerun with the same ``stop_at`` reproduces exactly).
        """
        if resume is not None:
            self.load_checkpoint(resume)
        loop = self.loop
        end = loop.max_steps if stop_at is None else min(stop_at, loop.max_steps)
        progress = None
        if self.show_progress and self.ctx.is_main:
            from tqdm import tqdm

            progress = tqdm(total=end, initial=self.step, desc=self.stage,
                            unit="step", dynamic_ncols=True)
        window: dict[str, float] = {}
        window_n = 0
        window_t0 = time.perf_counter()
        val_metrics: dict[str, float] = {}
        batches = iter(self._batches(dataset)) if self.step < end else iter(())
        try:
            while self.step < end:
                scalars = self.train_step(next(batches))
                for k, v in scalars.items():
                    window[k] = window.get(k, 0.0) + v
                window_n += 1
                if progress is not None:
                    progress.update(1)
                if self.step % loop.log_every == 0 or self.step == end:
                    elapsed = time.perf_counter() - window_t0
                    mean = self.ctx.all_reduce_mean({k: v / window_n for k, v in window.items()})
                    rate = window_n * loop.batch_size * self.ctx.world_size / max(elapsed, 1e-9)
                    event = {"stage": self.stage, "split": "train", "step": self.step,
                             "epoch": self.epoch, "lr": self.scheduler.get_last_lr()[0],
                             "samples_per_s": rate, "time": time.time(), **mean}
                    self.log.write(event)
                    if progress is not None:
                        progress.set_postfix(loss=f"{mean['loss']:.4f}", sps=f"{rate:.2f}")
                    window, window_n, window_t0 = {}, 0, time.perf_counter()
                last = self.step == end
                if loop.checkpoint_every and self.step % loop.checkpoint_every == 0 and not last:
                    self.save_checkpoint()
                if validate is not None and (
                    last or (loop.val_every and self.step % loop.val_every == 0)
                ):
                    val_metrics = validate(self.step)
                    self.log.write({"stage": self.stage, "split": "val", "step": self.step,
                                    "time": time.time(), **val_metrics})
                    if progress is not None:
                        progress.write(f"[{self.stage}] step {self.step} val: "
                                       + ", ".join(f"{k}={v:.4g}" for k, v in val_metrics.items()))
            if self._saved_step != self.step:
                self.save_checkpoint()
        finally:
            if progress is not None:
                progress.close()
            self.log.close()
        return val_metrics
