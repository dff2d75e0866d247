"""Stage 1: train the VQ-VAE scene tokenizer on single occupancy frames.

Loss = ``ce_weight`` x voxel cross-entropy + ``lovasz_weight`` x Lovasz-softmax
+ ``vq_weight`` x codebook/commitment (:func:`~worldmodel.train.losses.tokenizer_loss`).
Validation reconstructs every val frame through the quantized latent and reports
reconstruction mIoU / IoU (OccWorld protocol, free excluded from the mean) and
the share of the codebook the split uses.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset

from occplan.errors import ConfigError
from occplan.metrics.occupancy import OccupancyMetricAccumulator
from worldmodel.tokenizer import SceneTokenizer
from worldmodel.train.config import TokenizerStageConfig
from worldmodel.train.distributed import DistContext
from worldmodel.train.losses import tokenizer_loss

STAGE_NAME = "tokenizer"


def crop_tokenizer(full: SceneTokenizer, crop_xy: int) -> SceneTokenizer:
    """A tokenizer for (crop_xy, crop_xy, Z) inputs holding a copy of ``full``'s weights.

    Every weight shape of the tokenizer is independent of the grid size, so weights
    trained on crops load into the full-grid model unchanged (and vice versa).
    """
    cfg = full.config
    factor = 2 ** (len(cfg.channel_mult) - 1)
    x, y, z = cfg.grid_shape
    if crop_xy % factor or crop_xy > min(x, y):
        raise ConfigError(f"tokenizer.crop_xy={crop_xy} must be a multiple of the "
                          f"downsampling factor {factor} and at most min(X, Y)={min(x, y)}")
    crop = SceneTokenizer(dataclasses.replace(cfg, grid_shape=(crop_xy, crop_xy, z)))
    crop.load_state_dict(full.state_dict())
    return crop.to(next(full.parameters()).device)


def random_crop(occ: torch.Tensor, size: int) -> torch.Tensor:
    """Independent random (size, size) X-Y windows of (B, X, Y, Z), from the global RNG."""
    b, x, y = occ.shape[:3]
    i = torch.randint(0, x - size + 1, (b,)).tolist()
    j = torch.randint(0, y - size + 1, (b,)).tolist()
    return torch.stack([occ[n, i[n]:i[n] + size, j[n]:j[n] + size] for n in range(b)])


class TokenizerObjective(nn.Module):
    """``forward(occ (B, X, Y, Z) int64) -> (loss, parts)`` around a ``SceneTokenizer``.

    With ``stage.crop_xy`` the frames are randomly cropped to the tokenizer's grid first.
    The codebook upkeep (``codebook_data_init``, ``dead_code_every``) edits the codebook
    in place before the quantization of a step, identically on every rank: code hits are
    summed over ranks and replacement latents come from rank 0 (broadcast). Its state
    (hit counts, step) lives in buffers, so checkpoints and ``--resume`` carry it.
    """

    def __init__(self, tokenizer: nn.Module, stage: TokenizerStageConfig,
                 ctx: DistContext | None = None,
                 class_weights: torch.Tensor | None = None) -> None:
        super().__init__()
        self.tokenizer = tokenizer
        self.stage = stage
        self.ctx = ctx
        if class_weights is not None:
            self.register_buffer("class_weights", class_weights.float().clone())
        else:
            self.class_weights = None
        k = tokenizer.config.codebook_size
        self.register_buffer("code_hits", torch.zeros(k, dtype=torch.float64))
        self.register_buffer("upkeep_step", torch.zeros((), dtype=torch.long))
        self.register_buffer("codes_reset", torch.zeros((), dtype=torch.long))

    def _broadcast(self, tensor: torch.Tensor) -> torch.Tensor:
        if self.ctx is not None and self.ctx.distributed:
            import torch.distributed as dist

            dist.broadcast(tensor, src=0)
        return tensor

    @torch.no_grad()
    def _reset_codes(self, latents: torch.Tensor, which: torch.Tensor) -> None:
        """Set codebook rows ``which`` (bool (K,)) to random rows of ``latents`` (N, D)."""
        n = int(which.sum())
        if n == 0:
            return
        pick = torch.randint(0, latents.shape[0], (n,), device=latents.device)
        new = self._broadcast(latents[pick].contiguous())
        self.tokenizer.quantizer.codebook.weight[which] = new.to(
            self.tokenizer.quantizer.codebook.weight.dtype)
        self.codes_reset += n

    @torch.no_grad()
    def _upkeep(self, z: torch.Tensor) -> None:
        stage = self.stage
        if not self.training or not (stage.codebook_data_init or stage.dead_code_every):
            return
        latents = z.detach().permute(0, 2, 3, 1).reshape(-1, z.shape[1]).float()  # (N, D)
        k = self.code_hits.numel()
        if stage.codebook_data_init and int(self.upkeep_step) == 0:
            self._reset_codes(latents, torch.ones(k, dtype=torch.bool, device=z.device))
        idx = self.tokenizer.quantizer.nearest(z.detach())
        hits = torch.bincount(idx.flatten(), minlength=k).double()
        if self.ctx is not None:
            self.ctx.all_reduce_sum_(hits)
        self.code_hits += hits.to(self.code_hits.device)
        self.upkeep_step += 1
        every = stage.dead_code_every
        if every and int(self.upkeep_step) % every == 0:
            self._reset_codes(latents, (self.code_hits == 0).to(z.device))
            self.code_hits.zero_()

    def forward(self, occ: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        tok = self.tokenizer
        grid = tuple(tok.config.grid_shape)
        if self.stage.crop_xy and tuple(occ.shape[1:]) != grid:
            occ = random_crop(occ, self.stage.crop_xy)
        # SceneTokenizer.forward, with the codebook upkeep between encoder and quantizer
        z = tok.encode_latent(occ)
        self._upkeep(z)
        q = tok.quantizer(z)
        logits = tok.decode(q.codes)
        loss, parts = tokenizer_loss(
            logits, occ.long(), q.loss,
            ce_weight=self.stage.ce_weight, lovasz_weight=self.stage.lovasz_weight,
            vq_weight=self.stage.vq_weight, lovasz_max_voxels=self.stage.lovasz_max_voxels,
            class_weights=self.class_weights,
        )
        parts["perplexity"] = q.perplexity.detach()
        parts["usage"] = q.usage.detach()
        parts["codes_reset"] = self.codes_reset.detach().double()
        return loss, parts


def shard(dataset: Dataset, ctx: DistContext, max_samples: int = 0) -> Dataset:
    """This rank's share of ``max_samples`` items spread evenly over the dataset (0 = all).

    No padding or repeats, so sums over ranks count every chosen item once.
    """
    n = len(dataset)
    if 0 < max_samples < n:
        chosen = sorted({round(i * (n - 1) / max(max_samples - 1, 1)) for i in range(max_samples)})
    else:
        chosen = list(range(n))
    return Subset(dataset, chosen[ctx.rank::ctx.world_size])


@torch.no_grad()
def evaluate_tokenizer(
    tokenizer: nn.Module,
    dataset: Dataset,
    ctx: DistContext,
    max_samples: int = 0,
    batch_size: int = 1,
) -> dict[str, float]:
    """Reconstruction quality on ``dataset`` (items (X, Y, Z) int64), summed over ranks.

    Returns ``recon_miou`` and ``recon_iou`` in [0, 1], ``codebook_usage`` (share of
    codes used anywhere in the split), ``codebook_perplexity`` (of the split's code
    histogram), ``unreachable_classes`` (how many classes the decoder can never
    predict: :meth:`~worldmodel.tokenizer.SceneTokenizer.unreachable_classes`) and
    ``val_frames``.
    """
    was_training = tokenizer.training
    tokenizer.eval()
    config = tokenizer.config
    counts = OccupancyMetricAccumulator(num_frames=1)  # occplan.eval: the published protocol
    hist = torch.zeros(config.codebook_size, dtype=torch.float64)
    n_frames = torch.zeros(1, dtype=torch.float64)
    loader = DataLoader(shard(dataset, ctx, max_samples), batch_size=batch_size)
    for occ in loader:
        occ = occ.to(ctx.device)
        indices, codes = tokenizer.encode(occ)
        pred = tokenizer.decode(codes).argmax(dim=1)  # (B, X, Y, Z)
        for p, g in zip(pred.to(torch.uint8).cpu().numpy(), occ.to(torch.uint8).cpu().numpy(),
                        strict=True):
            counts.add(p[None], g[None])
        hist += torch.bincount(indices.flatten().cpu(), minlength=config.codebook_size).double()
        n_frames += occ.shape[0]
    confusion = torch.from_numpy(counts.confusion)
    ctx.all_reduce_sum_(confusion)
    counts.confusion = confusion.numpy()
    ctx.all_reduce_sum_(hist)
    ctx.all_reduce_sum_(n_frames)
    tokenizer.train(was_training)
    probs = hist / hist.sum().clamp_min(1.0)
    perplexity = torch.exp(-(probs * probs.clamp_min(1e-12).log()).sum())
    scores = counts.per_frame(parity=False)  # [%], classes absent from both left out
    return {
        "recon_miou": float(scores["miou"][0]) / 100.0,
        "recon_iou": float(scores["iou"][0]) / 100.0,
        "codebook_usage": float((hist > 0).double().mean()),
        "codebook_perplexity": float(perplexity),
        "unreachable_classes": float(len(tokenizer.unreachable_classes())),
        "val_frames": float(n_frames.item()),
    }


def class_counts(dataset: Dataset, num_classes: int, max_frames: int) -> torch.Tensor:
    """(C,) float64 voxel count per class over up to ``max_frames`` frames spread evenly."""
    n = len(dataset)
    take = n if max_frames <= 0 or max_frames >= n else max_frames
    picks = sorted({round(i * (n - 1) / max(take - 1, 1)) for i in range(take)})
    counts = torch.zeros(num_classes, dtype=torch.float64)
    for i in picks:
        counts += torch.bincount(dataset[i].flatten(), minlength=num_classes).double()
    return counts
